"""LaloRunner checkpoints: the file format, its reader, and atomic never-overwriting writes.

A checkpoint is rsl-rl's dict (``actor_state_dict``, ``critic_state_dict``, ``optimizer_state_dict``, ``iter``,
``infos``) plus ``estimator_state_dict`` / ``estimator_optimizer_state_dict`` (:meth:`LaloPPO.save`), the env's
``extra_state`` (curriculum), ``progress`` (env steps so far) and ``lalo_checkpoint_version``.
"""

from __future__ import annotations

import os
from typing import Any

import torch

__all__ = ["CHECKPOINT_VERSION", "CheckpointError", "atomic_torch_save", "free_path", "load_checkpoint"]

CHECKPOINT_VERSION = 1
_REQUIRED_CHECKPOINT_KEYS = ("actor_state_dict", "critic_state_dict", "estimator_state_dict", "iter")


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable or does not contain a LaloRunner state."""


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = None) -> dict[str, Any]:
    """Read a :class:`LaloRunner` checkpoint, raising a clear error that names ``path`` on any problem.

    Note:
        Uses ``torch.load(weights_only=False)`` like rsl-rl (the file may hold env state / infos);
        only load checkpoints you trust.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Checkpoint not found: {path!r}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # truncated zip, bad pickle, ...
        raise CheckpointError(f"Checkpoint {path!r} is corrupt or unreadable: {type(exc).__name__}: {exc}") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"Checkpoint {path!r} does not contain a dict (got {type(ckpt).__name__}).")
    missing = [k for k in _REQUIRED_CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"Checkpoint {path!r} is not a LaloRunner checkpoint: missing {missing}.")
    return ckpt


def free_path(path: str) -> str:
    """``path`` if no file is there, else the first free ``<stem>.<k><ext>`` (k = 1, 2, ...)."""
    if not os.path.exists(path):
        return path
    stem, ext = os.path.splitext(path)
    k = 1
    while os.path.exists(f"{stem}.{k}{ext}"):
        k += 1
    return f"{stem}.{k}{ext}"


def atomic_torch_save(obj: Any, path: str) -> None:
    """``torch.save`` to a temporary file in the same directory, fsync, then rename: a reader (or a killed run)
    never sees a half-written ``path``; :func:`lalo.learning.run_record.remove_stale_checkpoint_temps` cleans up."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp.{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
