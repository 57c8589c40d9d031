"""Export of the deployable policy: flattened history [B, H·F] → leg actions [B, 12].

One module chains the estimator's source encoder (with its history normaliser), the actor's observation normaliser
and the actor's mean head; the current policy observation is the newest history frame (docs/dev/contracts.md).
Files written to the export directory:

* ``policy.pt``   TorchScript (``forward(history)``; ``estimate(history)`` gives ``[v̂, ẑ, z]`` for telemetry),
* ``policy.onnx`` ONNX, input ``"history"`` [batch, H·F] float32, output ``"actions"`` [batch, 12],
* ``policy.json`` env metadata given by the caller plus a ``"model"`` section written here.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from lalo.learning.estimator import HEIGHT_DIM, VEL_DIM, HistoryEstimator, HistorySourceEncoder
from lalo.learning.run_record import process_alive
from lalo.policy_json import MetadataError, check_model_section

__all__ = [
    "EXPORT_FORMAT_VERSION",
    "TORCHSCRIPT_FILE",
    "ONNX_FILE",
    "METADATA_FILE",
    "INPUT_NAME",
    "OUTPUT_NAME",
    "DeployablePolicy",
    "ExportedPolicy",
    "make_deployable_policy",
    "export_policy",
    "export_torchscript",
    "export_onnx",
    "load_exported_policy",
]

EXPORT_FORMAT_VERSION = 1
TORCHSCRIPT_FILE = "policy.pt"
ONNX_FILE = "policy.onnx"
METADATA_FILE = "policy.json"
EXPORT_FILES = (TORCHSCRIPT_FILE, ONNX_FILE, METADATA_FILE)
INPUT_NAME = "history"
OUTPUT_NAME = "actions"
ONNX_OPSET = 18


class DeployablePolicy(nn.Module):
    """history [B, H·F] (oldest → newest frame) → deterministic actions [B, A]."""

    def __init__(
        self,
        source: HistorySourceEncoder,
        actor_normalizer: nn.Module,
        actor_mlp: nn.Module,
        deterministic_output: nn.Module,
        frame_dim: int,
        history_length: int,
        num_actions: int,
        estimate_first: bool = False,
    ) -> None:
        super().__init__()
        self.source = source
        self.actor_normalizer = actor_normalizer
        self.actor_mlp = actor_mlp
        self.deterministic_output = deterministic_output
        self.frame_dim = frame_dim
        self.history_length = history_length
        self.input_dim = frame_dim * history_length
        self.num_actions = num_actions
        self.estimate_first = estimate_first

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        obs = history[:, self.input_dim - self.frame_dim :]  # newest frame == current "policy" observation
        vel, height, latent = self.source(history)
        if self.estimate_first:
            x = torch.cat([vel, height, latent, obs], dim=-1)
        else:
            x = torch.cat([obs, vel, height, latent], dim=-1)
        return self.deterministic_output(self.actor_mlp(self.actor_normalizer(x)))

    @torch.jit.export
    def estimate(self, history: torch.Tensor) -> torch.Tensor:
        """Estimator outputs [v̂ (3), ẑ (1), z (D)] for logging / diagnostics."""
        vel, height, latent = self.source(history)
        return torch.cat([vel, height, latent], dim=-1)


def _resolve_modules(runner_or_modules: Any) -> tuple[HistoryEstimator, Any, list[str]]:
    """Accept a LaloRunner, a LaloPPO, a mapping {"estimator", "actor"[, "actor_obs_groups"]} or a tuple."""
    alg = getattr(runner_or_modules, "alg", runner_or_modules)
    if hasattr(alg, "estimator") and hasattr(alg, "get_policy"):
        actor = alg.get_policy()
        return alg.estimator, actor, list(actor.obs_groups)
    if isinstance(runner_or_modules, Mapping):
        estimator, actor = runner_or_modules["estimator"], runner_or_modules["actor"]
        groups = runner_or_modules.get("actor_obs_groups", getattr(actor, "obs_groups", None))
    elif isinstance(runner_or_modules, (tuple, list)) and len(runner_or_modules) == 2:
        estimator, actor = runner_or_modules
        groups = getattr(actor, "obs_groups", None)
    else:
        raise TypeError(
            "export expects a LaloRunner, a LaloPPO, (estimator, actor) or {'estimator': ..., 'actor': ...}, "
            f"got {type(runner_or_modules).__name__}"
        )
    if not isinstance(estimator, HistoryEstimator):
        raise TypeError(f"estimator must be a HistoryEstimator, got {type(estimator).__name__}")
    if groups is None:
        raise ValueError("Cannot infer the actor's input groups; pass 'actor_obs_groups'.")
    return estimator, actor, list(groups)


def make_deployable_policy(runner_or_modules: Any) -> DeployablePolicy:
    """Build a CPU, eval-mode :class:`DeployablePolicy` from deep copies of the trained modules."""
    from lalo.learning.algorithm import ESTIMATE_GROUP, POLICY_GROUP

    estimator, actor, groups = _resolve_modules(runner_or_modules)
    if sorted(groups) != sorted([POLICY_GROUP, ESTIMATE_GROUP]):
        raise ValueError(
            f"Only actors on ['{POLICY_GROUP}', '{ESTIMATE_GROUP}'] can be exported from the history, got {groups}."
        )
    expected = estimator.frame_dim + estimator.estimate_dim
    if getattr(actor, "obs_dim", expected) != expected:
        raise ValueError(
            f"Actor input dim {actor.obs_dim} != frame ({estimator.frame_dim}) + estimate "
            f"({estimator.estimate_dim}) = {expected}."
        )
    if getattr(actor, "distribution", None) is not None:
        det = actor.distribution.as_deterministic_output_module()
    else:
        det = nn.Identity()
    mlp = copy.deepcopy(actor.mlp)
    policy = DeployablePolicy(
        source=copy.deepcopy(estimator.policy_encoder),  # what the policy read in training
        actor_normalizer=copy.deepcopy(actor.obs_normalizer),
        actor_mlp=mlp,
        deterministic_output=det,
        frame_dim=estimator.frame_dim,
        history_length=estimator.cfg.history_length,
        num_actions=_num_actions(mlp, actor),
        estimate_first=groups[0] == ESTIMATE_GROUP,
    )
    return policy.cpu().eval()


def _num_actions(mlp: nn.Module, actor: Any) -> int:
    dist = getattr(actor, "distribution", None)
    if dist is not None and hasattr(dist, "output_dim"):
        return int(dist.output_dim)
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    return int(last.out_features)


def export_torchscript(runner_or_modules: Any, path: str | os.PathLike) -> str:
    """Script the deployable policy and save it to ``path`` (atomically)."""
    return _save_torchscript(make_deployable_policy(runner_or_modules), os.fspath(path))


def _save_torchscript(policy: DeployablePolicy, path: str) -> str:
    with _AtomicPath(path) as tmp:
        torch.jit.script(policy).save(tmp)
    return path


def export_onnx(runner_or_modules: Any, path: str | os.PathLike, dynamo: bool = True, verbose: bool = False) -> str:
    """Export the deployable policy to ONNX (opset 18, dynamic batch).

    Uses the ``torch.export``-based exporter; if it fails, falls back to the legacy TorchScript exporter
    (``dynamo=False``) with a warning.
    """
    return _save_onnx(make_deployable_policy(runner_or_modules), os.fspath(path), dynamo, verbose)


def _save_onnx(policy: DeployablePolicy, path: str, dynamo: bool = True, verbose: bool = False) -> str:
    dummy = torch.zeros(2, policy.input_dim)  # batch 2: torch.export specialises a batch of 1
    with _AtomicPath(path) as tmp:
        if dynamo:
            try:
                torch.onnx.export(
                    policy, (dummy,), tmp, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                    opset_version=ONNX_OPSET, dynamo=True, external_data=False, verbose=verbose,
                    dynamic_shapes=({0: torch.export.Dim("batch")},),
                )
            except Exception as exc:  # pragma: no cover - depends on the torch build
                warnings.warn(f"dynamo ONNX export failed ({type(exc).__name__}: {exc}); using dynamo=False.")
                dynamo = False
        if not dynamo:
            torch.onnx.export(
                policy, (dummy,), tmp, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                opset_version=ONNX_OPSET, dynamo=False, verbose=verbose,
                dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            )
    return path


def export_policy(
    runner_or_modules: Any, path_dir: str | os.PathLike, metadata: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """Write ``policy.pt``, ``policy.onnx`` and ``policy.json`` into ``path_dir``.

    Args:
        runner_or_modules: :class:`~lalo.learning.runner.LaloRunner`, ``LaloPPO``, ``(estimator, actor)`` or
            ``{"estimator": ..., "actor": ...}``.
        path_dir: Output directory. The three files are written into a hidden temporary folder beside it
            (``.<name>.tmp.<pid>``) that is then renamed to ``path_dir``, so a killed export never leaves a
            folder with ``policy.pt`` but no ``policy.json``. An existing ``path_dir`` holding only export files
            is replaced (it is renamed aside first and removed after the rename); one holding anything else
            raises ``FileExistsError``. Temporary folders of killed exports are removed.
        metadata: Env-side deployment metadata (joint order, default pose, offset table, gains, obs layout and
            scales, history length, action scale, ...). Must be JSON-serialisable (tensors / numpy arrays are
            converted to lists); the key ``"model"`` is reserved for the section written here.

    Returns:
        Paths of the written files keyed by ``"torchscript"``, ``"onnx"``, ``"metadata"``.
    """
    metadata = dict(metadata or {})
    if "model" in metadata:
        raise ValueError("metadata key 'model' is reserved for the exporter")
    policy = make_deployable_policy(runner_or_modules)
    if "history_length" in metadata and int(metadata["history_length"]) != policy.history_length:
        raise ValueError(
            f"metadata['history_length'] = {metadata['history_length']} but the estimator uses "
            f"{policy.history_length} frames"
        )
    out_dir = Path(path_dir)
    foreign = sorted(p.name for p in out_dir.iterdir() if p.name not in EXPORT_FILES) if out_dir.is_dir() else []
    if foreign or (out_dir.exists() and not out_dir.is_dir()):
        raise FileExistsError(f"{str(out_dir)!r} exists and is not an export folder (it holds {foreign or 'a file'});"
                              " choose another output folder")
    paths = {
        "torchscript": str(out_dir / TORCHSCRIPT_FILE),
        "onnx": str(out_dir / ONNX_FILE),
        "metadata": str(out_dir / METADATA_FILE),
    }
    latent_dim = policy.source.latent_dim
    metadata["model"] = {
        "format_version": EXPORT_FORMAT_VERSION,
        "files": {"torchscript": TORCHSCRIPT_FILE, "onnx": ONNX_FILE},
        "input_name": INPUT_NAME,
        "input_shape": ["batch", policy.input_dim],
        "input_dtype": "float32",
        "history_length": policy.history_length,
        "frame_dim": policy.frame_dim,
        "frame_order": "oldest_to_newest",
        "output_name": OUTPUT_NAME,
        "output_shape": ["batch", policy.num_actions],
        "num_actions": policy.num_actions,
        "actor_input": ["estimate", "policy"] if policy.estimate_first else ["policy", "estimate"],
        "actor_input_dim": policy.frame_dim + VEL_DIM + HEIGHT_DIM + latent_dim,
        "estimate_layout": {
            "base_lin_vel": [0, VEL_DIM],
            "base_height": [VEL_DIM, VEL_DIM + HEIGHT_DIM],
            "latent": [VEL_DIM + HEIGHT_DIM, VEL_DIM + HEIGHT_DIM + latent_dim],
        },
        "onnx_opset": ONNX_OPSET,
        "torch_version": torch.__version__,
    }
    text = json.dumps(_to_jsonable(metadata, "metadata"), indent=2)  # fail before writing any model file
    remove_stale_export_folders(out_dir)
    tmp_dir = out_dir.parent / f".{out_dir.name}.tmp.{os.getpid()}"
    tmp_dir.mkdir(parents=True)
    try:
        _save_torchscript(policy, str(tmp_dir / TORCHSCRIPT_FILE))
        _save_onnx(policy, str(tmp_dir / ONNX_FILE))
        with _AtomicPath(str(tmp_dir / METADATA_FILE)) as tmp:
            Path(tmp).write_text(text + "\n", encoding="utf-8")
        _fsync_dir(tmp_dir)
        _replace_folder(tmp_dir, out_dir)
    finally:
        if tmp_dir.exists():
            shutil.rmtree(tmp_dir, ignore_errors=True)
    return paths


def remove_stale_export_folders(out_dir: str | os.PathLike) -> list[str]:
    """Remove the hidden ``.<name>.tmp.<pid>`` / ``.<name>.old.<pid>`` folders beside ``out_dir`` left by killed
    exports (their process is gone); returns what was removed."""
    out_dir = Path(out_dir)
    removed = []
    for kind in ("tmp", "old"):
        for p in out_dir.parent.glob(f".{out_dir.name}.{kind}.*") if out_dir.parent.is_dir() else []:
            pid = p.name.rsplit(".", 1)[-1]
            if p.is_dir() and pid.isdigit() and not process_alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(str(p))
    if removed:
        warnings.warn(f"removed the temporary folder(s) of killed export(s): {removed}")
    return removed


def _fsync_dir(folder: Path) -> None:
    for f in folder.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def _replace_folder(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``; an existing ``dst`` is renamed aside first and removed afterwards."""
    if not dst.exists():
        os.rename(src, dst)
        return
    old = dst.parent / f".{dst.name}.old.{os.getpid()}"
    os.rename(dst, old)
    os.rename(src, dst)
    shutil.rmtree(old, ignore_errors=True)


class ExportedPolicy:
    """TorchScript policy loaded by :func:`load_exported_policy`; ``policy(history) -> actions``."""

    def __init__(self, module: torch.jit.ScriptModule, metadata: dict[str, Any], device: str | torch.device) -> None:
        self.module = module
        self.metadata = metadata
        self.device = torch.device(device)
        model = metadata["model"]  # checked by load_exported_policy (lalo.policy_json.check_model_section)
        self.input_dim = int(model["input_shape"][1])
        self.num_actions = int(model["num_actions"])
        self.history_length = int(model["history_length"])
        self.frame_dim = int(model["frame_dim"])
        got = (module.input_dim, module.num_actions, module.history_length, module.frame_dim)
        if got != (self.input_dim, self.num_actions, self.history_length, self.frame_dim):
            raise MetadataError(f"policy.json model section (input {self.input_dim}, actions {self.num_actions}, "
                                f"history {self.history_length} x {self.frame_dim}) disagrees with policy.pt "
                                f"(input {got[0]}, actions {got[1]}, history {got[2]} x {got[3]})")

    def _prepare(self, history: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, bool]:
        x = torch.as_tensor(history, dtype=torch.float32, device=self.device)
        single = x.dim() == 1
        if single:
            x = x.unsqueeze(0)
        if x.dim() != 2 or x.shape[-1] != self.input_dim:
            raise ValueError(
                f"history must have shape [B, {self.input_dim}] or [{self.input_dim}], got {tuple(x.shape)}"
            )
        return x, single

    @torch.no_grad()
    def __call__(self, history: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Actions [B, A] (or [A] for a single unbatched history) from the flattened history."""
        x, single = self._prepare(history)
        actions = self.module(x)
        return actions[0] if single else actions

    @torch.no_grad()
    def estimate(self, history: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Estimator outputs [v̂, ẑ, z]."""
        x, single = self._prepare(history)
        out = self.module.estimate(x)
        return out[0] if single else out


def load_exported_policy(path_dir: str | os.PathLike, device: str | torch.device = "cpu") -> ExportedPolicy:
    """Load ``policy.pt`` + ``policy.json`` written by :func:`export_policy`.

    The ``"model"`` section must hold exactly the keys :func:`export_policy` writes (:class:`MetadataError`
    names missing and unknown ones); the env-side keys are checked by their consumers (lalo-eval, lalo-play:
    :func:`lalo.policy_json.check_policy_json`), as library users may export their own."""
    path_dir = Path(path_dir)
    ts_path, meta_path = path_dir / TORCHSCRIPT_FILE, path_dir / METADATA_FILE
    for p in (ts_path, meta_path):
        if not p.is_file():
            raise FileNotFoundError(f"Exported policy file not found: {str(p)!r}")
    try:
        metadata = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"Cannot read policy metadata {str(meta_path)!r}: {exc}") from exc
    model = metadata.get("model") if isinstance(metadata, dict) else None
    version = model.get("format_version") if isinstance(model, dict) else None
    if version != EXPORT_FORMAT_VERSION:
        raise MetadataError(f"{str(meta_path)!r}: unsupported export format_version {version!r}")
    check_model_section(metadata, str(meta_path))
    try:
        module = torch.jit.load(str(ts_path), map_location=device)
    except Exception as exc:
        raise ValueError(f"Cannot load TorchScript policy {str(ts_path)!r}: {exc}") from exc
    module.eval()
    return ExportedPolicy(module, metadata, device)


# ---------------------------------------------------------------------- helpers
class _AtomicPath:
    """Context manager yielding a temporary path that replaces ``path`` on success."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __enter__(self) -> str:
        directory = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(directory, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(prefix=f".{os.path.basename(self.path)}.", suffix=".tmp", dir=directory)
        os.close(fd)
        return self.tmp

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            os.chmod(self.tmp, 0o644)  # mkstemp creates 0600; exported files are for others to read
            os.replace(self.tmp, self.path)
        elif os.path.exists(self.tmp):
            os.remove(self.tmp)


def _to_jsonable(value: Any, key: str) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _to_jsonable(dataclasses.asdict(value), key)
    if isinstance(value, Mapping):
        return {str(k): _to_jsonable(v, f"{key}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{key} = {value} is not representable in JSON")
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise TypeError(f"{key} of type {type(value).__name__} is not JSON-serialisable")
