"""CUDA graphs of the torch side of ``LaloEnv.step`` and the contract that makes them valid.

MuJoCo Warp's physics is already one CUDA graph per policy step (``Simulator.step``). What is
left of a step is ~1k small torch kernels (actions, rewards, terminations, resets, observations)
whose launch cost, not their work, dominates at thousands of worlds. :class:`StepGraphs` captures

    pre   : actions -> joint targets -> latency buffers -> ``sim.ctrl_substeps``
    post  : rewards, terminations, resets, commands, randomization, observations
    post_log : the same plus the ``extras["log"]`` statistics (every ``LOG_INTERVAL_STEPS``)

as ``torch.cuda.CUDAGraph`` s, replayed around the Warp physics graph on one stream.

A function can be captured only if it (1) keeps every piece of state in tensors that are
updated in place (no attribute rebinding), (2) never reads a value back to the host, and
(3) creates no tensors from host data. (1) is checked by :func:`tensor_addresses`, (2) and (3) by
:class:`forbid_host_sync`; both run on the CPU in the tests, so a violation is caught without a
GPU. If capture still fails on a machine, the env logs a warning and steps eagerly.
"""
from __future__ import annotations

import logging
from typing import Any, Callable

import torch
from torch.overrides import TorchFunctionMode

log = logging.getLogger(__name__)

_SYNCING = {
    torch.Tensor.item, torch.Tensor.tolist, torch.Tensor.numpy, torch.Tensor.cpu,
    torch.Tensor.__bool__, torch.Tensor.__int__, torch.Tensor.__float__, torch.Tensor.__index__,
    torch.Tensor.nonzero, torch.nonzero, torch.argwhere, torch.Tensor.masked_select, torch.masked_select,
    torch.unique, torch.Tensor.unique,
}
_FROM_HOST = {torch.tensor, torch.as_tensor, torch.from_numpy, torch.Tensor.new_tensor}


class HostSyncError(RuntimeError):
    """An op in the step path would read device memory on the host (or copy host data in)."""


class forbid_host_sync(TorchFunctionMode):
    """Raise :class:`HostSyncError` on any torch op that would synchronise with the host:
    ``.item()``, ``bool(t)``, ``float(t)``, boolean-mask indexing, ``nonzero``, ``.cpu()``, and
    tensors made from host data (``torch.tensor(...)``). Works on the CPU, where nothing actually
    syncs, so tests can enforce the CUDA-graph contract without a GPU."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _SYNCING:
            raise HostSyncError(f"host sync in the step path: {getattr(func, '__qualname__', func)}")
        data = (args[1] if func is torch.Tensor.new_tensor else args[0]) if args else kwargs.get("data")
        if func in _FROM_HOST and not isinstance(data, torch.Tensor):
            raise HostSyncError(f"tensor created from host data in the step path: {func.__name__}")
        if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__):
            index = args[1] if len(args) > 1 else None
            if _has_bool_index(index):
                raise HostSyncError("boolean-mask indexing in the step path (use torch.where)")
            if _has_host_sequence_index(index):
                raise HostSyncError("indexing with a Python list copies it to the device in the step path "
                                    "(keep the index as a device tensor or a slice)")
        if func in (torch.Tensor.to, torch.Tensor.copy_) and _targets_host(func, args, kwargs):
            raise HostSyncError(f"device-to-host copy in the step path: {func.__name__}")
        return func(*args, **kwargs)


def _has_bool_index(index: Any) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)


def _has_host_sequence_index(index: Any) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, (list, tuple)) for i in items)


def _targets_host(func, args, kwargs) -> bool:
    if func is torch.Tensor.copy_:
        dst, src = args[0], args[1]
        return isinstance(src, torch.Tensor) and dst.device.type == "cpu" and src.device.type != "cpu"
    src = args[0]
    dev = kwargs.get("device", next((a for a in args[1:] if isinstance(a, (str, torch.device))), None))
    return dev is not None and torch.device(dev).type == "cpu" and src.device.type != "cpu"


def _walk(root: Any, prefix: str, visit: Callable[[Any, str], bool]) -> None:
    """Depth-first over ``root``, its dicts/lists/tuples and the lalo objects below it (each object
    once). ``visit(obj, path)`` sees every value first; returning True stops the descent there."""
    seen: set[int] = set()

    def walk(obj: Any, path: str) -> None:
        if visit(obj, path) or id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, f"{path}[{k}]")
        elif isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                walk(v, f"{path}[{i}]")
        elif type(obj).__module__.startswith("lalo") and hasattr(obj, "__dict__"):
            for k, v in vars(obj).items():
                walk(v, f"{path}.{k}")

    walk(root, prefix)


def tensor_addresses(root: Any, prefix: str = "env") -> dict[str, int]:
    """``{attribute path: data_ptr}`` of every tensor held by ``root`` and the lalo objects below
    it. A captured graph reads and writes fixed addresses: two snapshots around a step must agree."""
    out: dict[str, int] = {}

    def visit(obj: Any, path: str) -> bool:
        if isinstance(obj, torch.Tensor):
            out[path] = obj.data_ptr()
            return True
        return False

    _walk(root, prefix, visit)
    return out


def python_state(root: Any, prefix: str = "env") -> dict[str, Any]:
    """``{attribute path: value}`` of the plain Python values (numbers, strings, bools, container
    lengths) held by ``root`` and the lalo objects below it. A replayed graph re-runs kernels, not
    Python: the captured step functions must leave these unchanged."""
    out: dict[str, Any] = {}

    def visit(obj: Any, path: str) -> bool:
        if isinstance(obj, (bool, int, float, str)) or obj is None:
            out[path] = obj
            return True
        if isinstance(obj, (dict, list, tuple)):
            out[f"{path}.__len__"] = len(obj)
        return isinstance(obj, torch.Tensor)

    _walk(root, prefix, visit)
    return out


class StepGraphs:
    """The captured ``pre``, ``post`` and ``post_log`` graphs of one env, with their static outputs.

    ``generators``: every ``torch.Generator`` the captured code draws from; each replay advances
    them, so random draws differ from replay to replay as they do eagerly."""

    def __init__(self, pre: Callable[[], None], post: Callable[[bool], Any], generators: list[torch.Generator]):
        self._fns = (pre, post)
        self._gens = generators
        self.pre: torch.cuda.CUDAGraph | None = None
        self.post: dict[bool, torch.cuda.CUDAGraph] = {}
        self.outputs: dict[bool, Any] = {}

    def _capture(self, fn: Callable[[], Any]) -> tuple[torch.cuda.CUDAGraph, Any]:
        torch.cuda.synchronize()
        g = torch.cuda.CUDAGraph()
        for gen in self._gens:
            g.register_generator_state(gen)
        with torch.cuda.graph(g, capture_error_mode="thread_local"), forbid_host_sync():
            out = fn()
        return g, out

    def capture_pre(self) -> None:
        self.pre, _ = self._capture(self._fns[0])

    def capture_post(self) -> None:
        for with_log in (False, True):
            self.post[with_log], self.outputs[with_log] = self._capture(lambda: self._fns[1](with_log))
