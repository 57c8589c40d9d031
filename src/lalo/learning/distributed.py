"""Multi-process training (one process per GPU, launched by ``torchrun``): ranks, devices, process group.

``torchrun --nproc_per_node=N`` starts N processes and gives each ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK`` and
the rendezvous address (``MASTER_ADDR``/``MASTER_PORT``). :func:`dist_info_from_env` reads and checks them,
:func:`check_device` checks the device a rank is about to use and :func:`init_distributed` joins the process group
with the backend that fits the device: NCCL for ``cuda:{LOCAL_RANK}``, gloo for ``cpu`` (CI tests 2 processes on a
CPU this way). Without ``WORLD_SIZE`` (or with ``WORLD_SIZE=1``) everything here is a no-op. See docs/multi_gpu.md.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist

__all__ = [
    "DistInfo",
    "DistributedConfigError",
    "backend_for_device",
    "check_device",
    "dist_info_from_env",
    "init_distributed",
    "run_on_main",
    "shutdown_distributed",
]

T = TypeVar("T")
_BACKENDS = {"cpu": "gloo", "cuda": "nccl"}


class DistributedConfigError(ValueError):
    """The torchrun environment, the device or an existing process group do not fit together."""


@dataclass(frozen=True)
class DistInfo:
    """This process's place in a (possibly single-process) training run."""

    world_size: int = 1
    rank: int = 0
    """Global rank; rank 0 is the main process (the only one that writes files)."""
    local_rank: int = 0
    """Rank on this host; selects the GPU (``cuda:{local_rank}``)."""

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(environ: Mapping[str, str], name: str, default: int | None) -> int:
    raw = environ.get(name)
    if raw is None or raw == "":
        if default is None:
            raise DistributedConfigError(
                f"WORLD_SIZE={environ.get('WORLD_SIZE')} but {name} is not set: launch multi-process training with"
                " torchrun, which sets WORLD_SIZE, RANK and LOCAL_RANK for every process"
            )
        return default
    try:
        return int(raw)
    except ValueError:
        raise DistributedConfigError(f"environment variable {name}={raw!r} is not an integer") from None


def dist_info_from_env(environ: Mapping[str, str] | None = None) -> DistInfo:
    """Rank and world size from torchrun's environment variables (single process if ``WORLD_SIZE`` is unset)."""
    environ = os.environ if environ is None else environ
    world_size = _env_int(environ, "WORLD_SIZE", 1)
    if world_size < 1:
        raise DistributedConfigError(f"WORLD_SIZE must be >= 1, got {world_size}")
    if world_size == 1:
        return DistInfo()
    rank = _env_int(environ, "RANK", None)
    local_rank = _env_int(environ, "LOCAL_RANK", None)
    if not 0 <= rank < world_size:
        raise DistributedConfigError(f"RANK={rank} is outside [0, WORLD_SIZE={world_size})")
    local_world_size = _env_int(environ, "LOCAL_WORLD_SIZE", world_size)
    if not 0 <= local_rank < min(local_world_size, world_size):
        raise DistributedConfigError(
            f"LOCAL_RANK={local_rank} is outside [0, {min(local_world_size, world_size)})"
            f" (WORLD_SIZE={world_size}, LOCAL_WORLD_SIZE={local_world_size})"
        )
    return DistInfo(world_size=world_size, rank=rank, local_rank=local_rank)


def backend_for_device(device: str | torch.device) -> str:
    """The process-group backend for a training device: ``"nccl"`` for CUDA, ``"gloo"`` for the CPU."""
    kind = torch.device(device).type
    if kind not in _BACKENDS:
        raise DistributedConfigError(
            f"multi-process training supports devices {sorted(_BACKENDS)} (backends {_BACKENDS}), got {str(device)!r}"
        )
    return _BACKENDS[kind]


def check_device(device: str | torch.device, info: DistInfo) -> None:
    """Check that ``device`` is this rank's device: ``cpu`` or exactly ``cuda:{LOCAL_RANK}`` (one process per GPU)."""
    if not info.is_distributed:
        return
    backend_for_device(device)
    dev = torch.device(device)
    if dev.type != "cuda":
        return
    expected = f"cuda:{info.local_rank}"
    if dev.index != info.local_rank:
        raise DistributedConfigError(
            f"rank {info.rank} (LOCAL_RANK={info.local_rank}) must train on {expected!r}, got device={str(device)!r}:"
            " with torchrun every process uses the GPU of its local rank (pass device=auto or device=cuda)"
        )
    if not torch.cuda.is_available():
        raise DistributedConfigError(f"device={expected!r} requested but CUDA is not available")
    count = torch.cuda.device_count()
    if info.local_rank >= count:
        raise DistributedConfigError(
            f"LOCAL_RANK={info.local_rank} needs {expected!r} but only {count} CUDA device(s) are visible"
            f" (CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES')!r}): --nproc_per_node must not exceed"
            " the number of GPUs"
        )


def init_distributed(device: str | torch.device, info: DistInfo | None = None) -> bool:
    """Join the torchrun process group for ``device`` (no-op for a single process).

    Checks the device (:func:`check_device`), selects the CUDA device and initialises the default process group
    from the environment (``MASTER_ADDR``, ``MASTER_PORT``) with :func:`backend_for_device`. An existing group is
    reused if its rank, world size and backend match.

    Returns:
        True if this call created the process group (the caller then owns :func:`shutdown_distributed`).
    """
    info = dist_info_from_env() if info is None else info
    if not info.is_distributed:
        return False
    check_device(device, info)
    backend = backend_for_device(device)
    if torch.device(device).type == "cuda":
        torch.cuda.set_device(info.local_rank)
    if dist.is_initialized():
        got = (dist.get_world_size(), dist.get_rank())
        if got != (info.world_size, info.rank) or backend not in str(dist.get_backend()):
            raise DistributedConfigError(
                f"an existing process group (world size {got[0]}, rank {got[1]}, backend {dist.get_backend()!r})"
                f" does not match this process (WORLD_SIZE={info.world_size}, RANK={info.rank}, {backend!r} for"
                f" device {str(device)!r})"
            )
        return False
    kwargs: dict[str, torch.device] = {}
    if torch.device(device).type == "cuda":
        kwargs["device_id"] = torch.device("cuda", info.local_rank)  # binds NCCL to this rank's GPU
    dist.init_process_group(backend=backend, rank=info.rank, world_size=info.world_size, **kwargs)
    return True


def shutdown_distributed(wait: bool = True) -> None:
    """Destroy the default process group (if any), after a barrier with ``wait`` (skip it when a rank failed)."""
    if dist.is_available() and dist.is_initialized():
        if wait:
            dist.barrier()
        dist.destroy_process_group()


def run_on_main(fn: Callable[[], T], info: DistInfo) -> T:
    """Evaluate ``fn`` on rank 0 only and return its result on every rank (or raise its exception on every rank).

    Used for decisions that must be identical on all ranks, e.g. the run directory or the checkpoint to resume.
    The result must be picklable.
    """
    if not info.is_distributed:
        return fn()
    payload: list[tuple[bool, object] | None] = [None]
    if info.is_main:
        try:
            payload[0] = (True, fn())
        except Exception as exc:  # re-raised below on every rank, so no rank waits forever
            payload[0] = (False, exc)
    dist.broadcast_object_list(payload, src=0)
    assert payload[0] is not None
    ok, value = payload[0]
    if not ok:
        assert isinstance(value, BaseException)
        raise value
    return value  # type: ignore[return-value]
