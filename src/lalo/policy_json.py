"""The keys of an exported policy's ``policy.json`` and the one check every consumer runs on them.

``lalo-train`` / ``lalo-export`` write ``LaloEnv.metadata()`` plus a ``"model"`` section
(:func:`lalo.learning.export.export_policy`). ``lalo-eval``, ``lalo-play`` / the sim-to-sim loop
(:class:`lalo.eval.sim2sim.DeploymentSpec`) and :class:`lalo.learning.export.ExportedPolicy` read it. None of them
falls back to a default for a key that is missing, and none ignores a key it does not know (a renamed key would
otherwise run with the env's default and report different numbers): both fail with :class:`MetadataError`
naming the keys. A new key is added here and in the writer together (tests/faults/test_policy_json.py checks
that ``LaloEnv.metadata()`` writes exactly :data:`DEPLOYMENT_KEYS`). Torch-free, so the sim-to-sim controller
side can import it.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["DEPLOYMENT_KEYS", "MODEL_KEYS", "OPTIONAL_KEYS", "MetadataError", "check_model_section", "check_policy_json"]

DEPLOYMENT_KEYS = (
    "robot", "joint_names", "leg_joint_ids", "default_joint_pos", "kp", "kd", "effort_limit", "policy_dt",
    "physics_dt", "action_scale", "action_clip", "offset", "offset_table", "observation_layout", "frame_layouts",
    "observation_scales", "joint_pos_obs", "history_length", "gait_cycle_time", "height_range", "offset_nodes",
    "phase", "command", "imu", "last_actions", "history_init", "upper_body", "trained_latency_ms", "pd_convention",
    "armature", "model",
)
"""Top-level keys of a deployable ``policy.json`` (all required; ``offset_nodes`` may be null)."""
OPTIONAL_KEYS = ("source_checkpoint",)
"""Keys a writer may add (``lalo-export``: the checkpoint it exported)."""
MODEL_KEYS = (
    "format_version", "files", "input_name", "input_shape", "input_dtype", "history_length", "frame_dim",
    "frame_order", "output_name", "output_shape", "num_actions", "actor_input", "actor_input_dim", "estimate_layout",
    "onnx_opset", "torch_version",
)
"""Keys of the ``"model"`` section written by :func:`lalo.learning.export.export_policy` (all required)."""


class MetadataError(ValueError):
    """policy.json lacks something a consumer needs, has a key no consumer knows, or contradicts itself / the plant."""


def _diff(meta: Mapping[str, Any], required: tuple[str, ...], optional: tuple[str, ...] = ()) -> tuple[list, list]:
    missing = [k for k in required if k not in meta]
    unknown = sorted(str(k) for k in meta if k not in required and k not in optional)
    return missing, unknown


def _raise(where: str, section: str, missing: list, unknown: list, known: tuple[str, ...]) -> None:
    parts = []
    if missing:
        parts.append(f"lacks key(s) {missing}")
    if unknown:
        parts.append(f"has unknown key(s) {unknown}")
    raise MetadataError(f"{where}: {section} {' and '.join(parts)}; the keys are {sorted(known)} "
                        "(lalo.policy_json); re-export the policy with lalo-export")


def check_model_section(meta: Mapping[str, Any], where: str = "policy.json") -> None:
    """Raise :class:`MetadataError` unless ``meta["model"]`` holds exactly :data:`MODEL_KEYS`."""
    model = meta.get("model")
    if not isinstance(model, Mapping):
        raise MetadataError(f"{where}: no 'model' section (a mapping); re-export the policy with lalo-export")
    missing, unknown = _diff(model, MODEL_KEYS)
    if missing or unknown:
        _raise(where, "the 'model' section", missing, unknown, MODEL_KEYS)


def check_policy_json(meta: Mapping[str, Any], where: str = "policy.json") -> None:
    """Raise :class:`MetadataError` naming every missing and every unknown key of a deployable policy.json."""
    if not isinstance(meta, Mapping):
        raise MetadataError(f"{where}: not a JSON object")
    missing, unknown = _diff(meta, DEPLOYMENT_KEYS, OPTIONAL_KEYS)
    if missing or unknown:
        _raise(where, "policy.json", missing, unknown, DEPLOYMENT_KEYS + OPTIONAL_KEYS)
    check_model_section(meta, where)
