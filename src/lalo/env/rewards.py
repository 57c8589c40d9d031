"""The manager that sums the reward terms of Table II (:mod:`lalo.env.reward_terms`), their config, and its
Hydra schema.

The :class:`RewardManager` multiplies each term by its weight mu_i (times the policy dt when ``scale_by_dt``, as
legged_gym / humanoid-gym do) and sums them: r_t = sum_i mu_i dt r_i. The total is not clipped.
The term functions are re-exported here (``from lalo.env.rewards import foot_slip``).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

import torch
from torch import Tensor

from lalo.config_checks import did_you_mean, is_number, yaml_float_hint
from lalo.env.reward_state import RewardState
from lalo.env.reward_terms import *  # noqa: F403  (the term functions, under their old import path)
from lalo.env.reward_terms import REFERENCE_TERMS, REGISTRY, Joints, RewardFn, reward_term
from lalo.paths import conf_dir

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "REFERENCE_TERMS",
    "REGISTRY",
    "Joints",
    "RewardConfigError",
    "RewardFn",
    "RewardManager",
    "load_config",
    "reward_schema",
    "reward_term",
]

class RewardConfigError(ValueError):
    """A reward configuration that cannot be built (bad term name, parameter or weight)."""


DEFAULT_CONFIG_PATH = conf_dir() / "reward" / "lalo.yaml"
"""Table II as YAML (``conf/reward/lalo.yaml``)."""


def load_config(path: str | Path | None = None) -> dict[str, Any]:
    """Read a reward config file (default :data:`DEFAULT_CONFIG_PATH`) as a plain dict,
    for use without Hydra: ``RewardManager.from_config(load_config(), dt=0.01)``."""
    import yaml

    with open(path or DEFAULT_CONFIG_PATH) as f:
        return yaml.safe_load(f)


_RESERVED = ("weight", "enabled")


def _check_value(term: str, param: str, value: Any, hint: Any) -> None:
    """Check a parameter value against the term function's annotation."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        if value not in args:
            raise RewardConfigError(
                f"reward term {term!r}: parameter {param!r} must be one of {list(args)}, "
                f"got {value!r}"
            )
        return
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return
        non_none = [a for a in args if a is not type(None)]
        hint = non_none[0] if len(non_none) == 1 else hint
    if hint is float:
        if not is_number(value) or not math.isfinite(float(value)):
            raise RewardConfigError(
                f"reward term {term!r}: parameter {param!r} must be a finite number, "
                f"got {value!r}{yaml_float_hint(value)}"
            )
    elif hint is bool and not isinstance(value, bool):
        raise RewardConfigError(
            f"reward term {term!r}: parameter {param!r} must be true/false, got {value!r}"
        )


def reward_schema() -> type:
    """Hydra's schema of the ``reward`` group (conf/reward/lalo.yaml): ``scale_by_dt`` and, per registered term, a
    dataclass made from the term function's signature: ``weight`` (0 = off, the default of a term the YAML does not
    list), ``enabled``, then the function's parameters with their types and defaults."""
    fields = []
    for name, fn in REGISTRY.items():
        hints = typing.get_type_hints(fn)
        params: list[tuple[str, Any, Any]] = [("weight", float, dataclasses.field(default=0.0)),
                                              ("enabled", bool, dataclasses.field(default=True))]
        for p in list(inspect.signature(fn).parameters.values())[1:]:
            default = dataclasses.MISSING if p.default is inspect.Parameter.empty else p.default
            params.append((p.name, _schema_type(hints.get(p.name, Any)), dataclasses.field(default=default)))
        term = dataclasses.make_dataclass("".join(w.title() for w in name.split("_")) + "Term", params)
        fields.append((name, term, dataclasses.field(default_factory=term)))
    terms = dataclasses.make_dataclass("RewardTerms", fields)
    return dataclasses.make_dataclass("RewardConfig", [("scale_by_dt", bool, dataclasses.field(default=True)),
                                                       ("terms", terms, dataclasses.field(default_factory=terms))])


def _schema_type(hint: Any) -> Any:
    """A term parameter's annotation as OmegaConf types it: a ``Literal`` of strings is a ``str`` (its values are
    checked by :class:`RewardManager`), ``X | None`` is ``Optional[X]``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return str
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        inner = [a for a in args if a is not type(None)]
        return Optional[_schema_type(inner[0])] if len(inner) == 1 else Any
    return hint


@dataclass(frozen=True)
class _ActiveTerm:
    name: str
    fn: RewardFn
    params: dict[str, Any]
    weight: float
    """Weight as configured (mu_i)."""
    scale: float
    """Weight actually applied: mu_i * dt when scale_by_dt, else mu_i."""


class RewardManager:
    """Validates a reward configuration and computes the weighted reward each policy step.

    Args:
        terms: ``{name: {"weight": mu, "enabled": bool (optional), **params}}``; a plain dict
            or an OmegaConf ``DictConfig`` (e.g. ``cfg.reward.terms``).
        dt: policy step in seconds (0.01).
        scale_by_dt: multiply every weight by ``dt`` (legged_gym / humanoid-gym convention).

    A term with ``weight: 0`` or ``enabled: false`` is validated but never computed and does
    not appear in the outputs. Construction raises :class:`RewardConfigError` (a
    ``ValueError``) for an unknown term (with a close-match suggestion), an unknown or
    ill-typed parameter, or a weight that is not a finite number.
    """

    def __init__(
        self, terms: Mapping[str, Mapping[str, Any]], dt: float, scale_by_dt: bool = True
    ) -> None:
        if not is_number(dt) or not math.isfinite(dt) or dt <= 0:
            raise RewardConfigError(f"dt must be a positive number, got {dt!r}")
        if not isinstance(scale_by_dt, bool):
            raise RewardConfigError(f"scale_by_dt must be true/false, got {scale_by_dt!r}")
        if not isinstance(terms, Mapping):
            raise RewardConfigError(f"terms must be a mapping name -> settings, got {type(terms)}")
        self.dt = float(dt)
        self.scale_by_dt = scale_by_dt
        self._terms: list[_ActiveTerm] = []
        self._disabled: list[str] = []
        for name, cfg in terms.items():
            term = self._build(str(name), cfg)
            if term is None:
                self._disabled.append(str(name))
            else:
                self._terms.append(term)
        self._sums: dict[str, Tensor] = {}  # name -> column view of _sum_table
        self._sum_table: Tensor | None = None  # [N, n_terms] episode sums, one tensor (few kernels per step)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], dt: float) -> RewardManager:
        """Build from the ``reward`` config group: ``{scale_by_dt: bool, terms: {...}}``."""
        unknown = set(cfg.keys()) - {"scale_by_dt", "terms"}
        if unknown:
            raise RewardConfigError(
                f"unknown reward config keys {sorted(unknown)}; expected 'scale_by_dt', 'terms'"
            )
        if "terms" not in cfg:
            raise RewardConfigError("reward config needs a 'terms' mapping")
        return cls(cfg["terms"], dt=dt, scale_by_dt=cfg.get("scale_by_dt", True))

    def _build(self, name: str, cfg: Any) -> _ActiveTerm | None:
        known = list(REGISTRY)
        if name not in REGISTRY:
            raise RewardConfigError(
                f"unknown reward term {name!r}{did_you_mean(name, known)}. "
                f"Known terms: {', '.join(known)}"
            )
        if not isinstance(cfg, Mapping):
            raise RewardConfigError(
                f"reward term {name!r}: settings must be a mapping with 'weight', got {cfg!r}"
            )
        fn = REGISTRY[name]
        if "weight" not in cfg:
            raise RewardConfigError(f"reward term {name!r}: missing 'weight'")
        weight = cfg["weight"]
        if not is_number(weight) or not math.isfinite(float(weight)):
            raise RewardConfigError(
                f"reward term {name!r}: weight must be a finite number, got {weight!r}"
                f"{yaml_float_hint(weight)}"
            )
        enabled = cfg.get("enabled", True)
        if not isinstance(enabled, bool):
            raise RewardConfigError(
                f"reward term {name!r}: 'enabled' must be true/false, got {enabled!r}"
            )
        sig = inspect.signature(fn)
        hints = typing.get_type_hints(fn)
        accepted = list(sig.parameters)[1:]
        params: dict[str, Any] = {}
        for key, value in cfg.items():
            key = str(key)
            if key in _RESERVED:
                continue
            if key not in accepted:
                what = f"accepted: {', '.join(accepted)}" if accepted else "it takes none"
                raise RewardConfigError(
                    f"reward term {name!r}: unknown parameter {key!r}"
                    f"{did_you_mean(key, accepted)}; {what}"
                )
            _check_value(name, key, value, hints.get(key))
            params[key] = value
        if not enabled or weight == 0:
            return None
        scale = float(weight) * (self.dt if self.scale_by_dt else 1.0)
        return _ActiveTerm(name, fn, params, float(weight), scale)

    # --------------------------------------------------------------------------------------
    @property
    def active_terms(self) -> tuple[str, ...]:
        """Names of the terms computed each step, in configuration order."""
        return tuple(t.name for t in self._terms)

    @property
    def disabled_terms(self) -> tuple[str, ...]:
        """Configured terms that are off (``enabled: false`` or weight 0)."""
        return tuple(self._disabled)

    @property
    def weights(self) -> dict[str, float]:
        """Applied weight per active term (mu_i * dt when ``scale_by_dt``)."""
        return {t.name: t.scale for t in self._terms}

    def compute(
        self, state: RewardState, accumulate: bool = True
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Weighted reward for one policy step.

        Returns ``(total [N], {name: weighted term [N]})`` with
        ``total = sum(terms.values())`` (up to float32 summation order), each term = applied weight * r_i. No host sync and no
        value checks: a non-finite reward passes through (``LaloEnv`` zeroes it and resets the world). With ``accumulate`` the weighted terms are
        added to the per-env episode sums (non-finite entries are added as 0 so one blown-up
        world cannot turn the logged means into NaN).
        """
        if not self._terms:
            return torch.zeros(state.num_envs, dtype=state.base_lin_vel.dtype, device=state.device), {}
        values = torch.stack([t.fn(state, **t.params) * t.scale for t in self._terms], dim=1)  # [N, T]
        terms = {t.name: values[:, i] for i, t in enumerate(self._terms)}
        if accumulate:
            self._accumulate(values)
        return values.sum(dim=1), terms

    # --------------------------------------------------------------------------------------
    # episode sums (for logging)
    # --------------------------------------------------------------------------------------
    def _accumulate(self, values: Tensor) -> None:
        finite = torch.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)
        table = self._sum_table
        if table is None or table.shape != values.shape or table.device != values.device or table.dtype != values.dtype:
            self._sum_table = table = finite.clone()
            self._sums = {t.name: table[:, i] for i, t in enumerate(self._terms)}
        else:
            table.add_(finite)

    @property
    def episode_sums(self) -> dict[str, Tensor]:
        """Per-env running sums of each weighted term since its last reset ({} before the
        first :meth:`compute`). Live tensors: do not modify."""
        return self._sums

    def _as_mask(self, envs: Tensor, like: Tensor) -> Tensor:
        if envs.dtype == torch.bool:
            return envs.to(like.device)
        mask = torch.zeros(like.shape[0], dtype=torch.bool, device=like.device)
        return mask.index_fill_(0, envs.to(like.device, torch.long), True)

    def episode_means(self, envs: Tensor | None = None) -> dict[str, Tensor]:
        """Mean episode sum per term over the selected envs (bool mask [N] or env ids), as
        0-d tensors (no host sync); 0 where none is selected. ``None`` = all envs."""
        means = self._mean_table(envs)
        return {} if means is None else {name: means[i] for i, name in enumerate(self._sums)}

    def _mean_table(self, envs: Tensor | None) -> Tensor | None:
        table = self._sum_table
        if table is None:
            return None
        if envs is None:
            return table.mean(dim=0)
        m = self._as_mask(envs, table).to(table.dtype)
        return (table * m[:, None]).sum(dim=0) / m.sum().clamp(min=1.0)

    def reset_episode_sums(self, envs: Tensor | None = None) -> dict[str, Tensor]:
        """Zero the episode sums of the selected envs (bool mask or ids; ``None`` = all) and
        return their means from before the reset (as :meth:`episode_means`).

        Typical use on reset: ``extras["log"].update({f"rew_{k}": v / episode_length_s for k,
        v in mgr.reset_episode_sums(done).items()})``.
        """
        means = self.episode_means(envs)
        self.zero_episode_sums(envs)
        return means

    def reset_episode_sum_means(self, envs: Tensor | None = None) -> Tensor | None:
        """As :meth:`reset_episode_sums`, as one tensor [n_terms] in the order of :attr:`weights`
        (``None`` before the first :meth:`compute`)."""
        means = self._mean_table(envs)
        self.zero_episode_sums(envs)
        return means

    def zero_episode_sums(self, envs: Tensor | None = None) -> None:
        """Zero the episode sums of the selected envs without computing their means."""
        table = self._sum_table
        if table is None:
            return
        if envs is None:
            table.zero_()
        else:
            table.masked_fill_(self._as_mask(envs, table)[:, None], 0.0)

    def __repr__(self) -> str:
        lines = [f"RewardManager(dt={self.dt}, scale_by_dt={self.scale_by_dt})"]
        for t in self._terms:
            params = ", ".join(f"{k}={v}" for k, v in t.params.items())
            lines.append(f"  {t.name:26s} w={t.weight:+.3g} (applied {t.scale:+.3g}) {params}")
        if self._disabled:
            lines.append(f"  disabled: {', '.join(self._disabled)}")
        return "\n".join(lines)
