"""Empirical normalization that leaves a frame's pre-scaled fields as they are (ours).

rsl-rl's :class:`EmpiricalNormalization` divides every column by its running std + 1e-2. The critic frame's
Table III parameters (and ``rho``) are already ``(v - c) / h`` in [-1, 1] (:func:`lalo.frames.privileged_layout`),
and under the per-world randomization curriculum they are exactly 0 until the first worlds leave level 0. Their
running std is then ~0, and as it is a mean over all samples seen (1.7e7 by iteration 175 at 4096 worlds) it stays
near 0 long after the curriculum has moved on: on 2026-12-25 (H100) the push columns still had std 0.001-0.002 at
iteration 325, with 54 % of the worlds at level 0.25, so a push entered the critic amplified up to 25x. The three
collapses of that day came as the first worlds reached level 0.25 (value loss up 10-60x, then the falls).
:class:`PrescaledPassThrough` keeps the statistics (its buffers and state dict are rsl-rl's) but passes the
fields marked ``prescaled`` through unchanged.

The actor's input has such columns too: the estimator's latent z is L2-normalised (each entry in [-1, 1]), and it
is nearly the same vector for every sample (2026-12-25: mean pairwise cosine 0.996-1.000 over 6400 rollout
histories of a trained policy), so its running std is tiny (~0.066) and normalising it amplified a shift of
the latent ~15x: a coherent rotation of 1 - cos = 0.05 dropped that policy's survival from 0.70 to 0.17 in
closed loop. With ``agent.actor.raw_prescaled_fields`` the latent columns pass through. Which columns an
actor passed through is saved with its checkpoint (``actor_raw_columns``), so a policy loads as it was trained.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from rsl_rl.modules import EmpiricalNormalization

__all__ = ["PrescaledPassThrough", "prescaled_mask", "pass_prescaled_through"]


class PrescaledPassThrough(EmpiricalNormalization):
    """:class:`EmpiricalNormalization` whose columns ``raw`` (a bool mask) are passed through unnormalized."""

    def __init__(self, shape: int, raw: torch.Tensor, eps: float = 1e-2, until: int | None = None) -> None:
        super().__init__(shape, eps=eps, until=until)
        if raw.shape != (shape,) or raw.dtype != torch.bool:
            raise ValueError(f"PrescaledPassThrough: raw must be a bool mask of {shape} columns, got "
                             f"{tuple(raw.shape)} {raw.dtype}")
        self.register_buffer("_raw", raw.unsqueeze(0), persistent=False)  # not in checkpoints: rsl-rl's keys only

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.where(self._raw, x, (x - self._mean) / (self._std + self.eps))


def prescaled_mask(frames: Mapping[str, Any], groups: Sequence[str], widths: Mapping[str, int],
                   extra: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
    """The columns of ``groups`` concatenated (a model's input) that belong to a field marked ``prescaled`` in
    the env's frame layouts ``frames`` (group name -> :class:`lalo.frames.FrameLayout`); a group without a layout
    has the mask ``extra[group]`` (the estimator's outputs: the unit-norm latent), else none. ``widths``: each
    group's column count."""
    parts = []
    for g in groups:
        layout = frames.get(g)
        if layout is None:
            mask = (extra or {}).get(g)
            if mask is not None and mask.numel() != int(widths[g]):
                raise ValueError(f"observation group {g!r} has {widths[g]} columns but its mask {mask.numel()}")
            parts.append(mask.to(torch.bool).cpu() if mask is not None else torch.zeros(int(widths[g]), dtype=torch.bool))
            continue
        if layout.dim != int(widths[g]):
            raise ValueError(f"observation group {g!r} has {widths[g]} columns but its frame layout {layout.dim}")
        parts.append(torch.tensor([f.prescaled for f in layout.fields for _ in range(f.size)], dtype=torch.bool))
    return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.bool)


def pass_prescaled_through(owner: torch.nn.Module, attr: str, mask: torch.Tensor) -> bool:
    """Replace ``owner.<attr>`` (an :class:`EmpiricalNormalization`) by a :class:`PrescaledPassThrough` with the
    same statistics when ``mask`` marks any column. Returns whether it did."""
    old = getattr(owner, attr)
    if not bool(mask.any()) or not isinstance(old, EmpiricalNormalization):
        return False
    device = old._mean.device
    new = PrescaledPassThrough(int(mask.numel()), mask.to(device), eps=old.eps, until=old.until).to(device)
    new.load_state_dict(old.state_dict())
    new.train(old.training)
    setattr(owner, attr, new)
    return True
