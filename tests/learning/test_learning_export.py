"""Deployable policy export (TorchScript + ONNX + JSON) round-trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lalo.learning.export import (
    ExportedPolicy,
    export_policy,
    load_exported_policy,
    make_deployable_policy,
)
from lalo.learning.runner import LaloRunner

# TorchScript is deprecated in recent torch (still the requested deployment format); the dynamo ONNX exporter emits a
# pytree FutureWarning. Neither is an error of ours.
pytestmark = [
    pytest.mark.filterwarnings("ignore:.*torch.jit.* is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning"),
]

METADATA = {
    "joint_names": [f"joint_{i}" for i in range(27)],
    "default_pose": torch.linspace(-0.5, 0.5, 12),
    "action_scale": 0.25,
    "history_length": 6,
    "kp": np.full(12, 100.0),
    "obs_scales": {"ang_vel": 0.25, "dof_vel": 0.05},
}


@pytest.fixture(scope="module")
def exported(make_runner, tmp_path_factory: pytest.TempPathFactory):
    """A briefly trained runner (non-trivial normalisers) exported once for all tests of this module."""
    runner: LaloRunner = make_runner()
    runner.learn(2)
    out = tmp_path_factory.mktemp("export")
    paths = export_policy(runner, out, METADATA)
    return runner, out, paths


def _history_batch(runner: LaloRunner, steps: int = 3) -> tuple[list, list]:
    """Observations from a few env steps with the inference policy."""
    policy = runner.get_inference_policy()
    obs = runner.env.get_observations()
    obs_list, actions = [], []
    with torch.inference_mode():
        for _ in range(steps):
            a = policy(obs)
            obs_list.append(obs.clone())
            actions.append(a.clone())
            obs, *_ = runner.env.step(a)
    return obs_list, actions


def test_files_and_metadata(exported) -> None:
    _, out, paths = exported
    assert {Path(p).name for p in paths.values()} == {"policy.pt", "policy.onnx", "policy.json"}
    meta = json.loads((out / "policy.json").read_text())
    assert meta["joint_names"] == METADATA["joint_names"]
    assert meta["default_pose"] == pytest.approx(METADATA["default_pose"].tolist())
    assert meta["kp"] == [100.0] * 12
    model = meta["model"]
    assert model["input_name"] == "history" and model["output_name"] == "actions"
    assert model["input_shape"] == ["batch", 6 * 78] and model["output_shape"] == ["batch", 12]
    assert model["history_length"] == 6 and model["frame_dim"] == 78 and model["actor_input_dim"] == 114
    assert model["actor_input"] == ["policy", "estimate"]
    assert model["estimate_layout"] == {"base_lin_vel": [0, 3], "base_height": [3, 4], "latent": [4, 36]}
    assert not list(out.glob(".*tmp"))


def test_torchscript_and_onnx_match_inference_policy(exported) -> None:
    import onnx
    from onnx.reference import ReferenceEvaluator

    runner, out, _ = exported
    obs_list, actions = _history_batch(runner)
    loaded = load_exported_policy(out)
    assert isinstance(loaded, ExportedPolicy)
    assert loaded.metadata["action_scale"] == 0.25
    model = onnx.load(str(out / "policy.onnx"))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["history"]
    assert [o.name for o in model.graph.output] == ["actions"]
    evaluator = ReferenceEvaluator(model)
    for obs, ref in zip(obs_list, actions):
        history = obs["history"]
        torch.testing.assert_close(loaded(history), ref, atol=1e-5, rtol=1e-5)
        (onnx_actions,) = evaluator.run(None, {"history": history.numpy().astype(np.float32)})
        torch.testing.assert_close(torch.from_numpy(onnx_actions), ref, atol=1e-5, rtol=1e-5)
    # estimator outputs are exposed for telemetry
    h = obs_list[0]["history"]
    torch.testing.assert_close(loaded.estimate(h), runner.alg.estimator.estimate(h), atol=1e-5, rtol=1e-5)


def test_loaded_policy_input_handling(exported) -> None:
    runner, out, _ = exported
    loaded = load_exported_policy(out)
    h = runner.env.get_observations()["history"]
    single = loaded(h[0].numpy())
    assert single.shape == (12,)
    torch.testing.assert_close(single, loaded(h)[0])
    with pytest.raises(ValueError, match="468"):
        loaded(torch.zeros(2, 100))


def test_export_validation(exported, tmp_path: Path) -> None:
    runner, _, _ = exported
    with pytest.raises(ValueError, match="history_length"):
        export_policy(runner, tmp_path / "a", {"history_length": 5})
    with pytest.raises(ValueError, match="reserved"):
        export_policy(runner, tmp_path / "b", {"model": {}})
    with pytest.raises(TypeError, match="meta.obj"):
        export_policy(runner, tmp_path / "c", {"meta": {"obj": object()}})
    assert not (tmp_path / "c" / "policy.pt").exists()  # nothing written on bad metadata
    with pytest.raises(FileNotFoundError, match="policy.pt"):
        load_exported_policy(tmp_path / "missing")


def test_modules_input_and_runner_export_methods(exported, tmp_path: Path) -> None:
    runner, _, _ = exported
    alg = runner.alg
    policy = make_deployable_policy({"estimator": alg.estimator, "actor": alg.get_policy()})
    h = runner.env.get_observations()["history"]
    torch.testing.assert_close(policy(h), make_deployable_policy(runner)(h))
    runner.export_policy_to_jit(str(tmp_path), "p.pt")
    torch.testing.assert_close(torch.jit.load(str(tmp_path / "p.pt"))(h), policy(h), atol=1e-6, rtol=1e-6)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # legacy exporter is deprecated by torch
def test_legacy_onnx_exporter_matches(exported, tmp_path: Path) -> None:
    from onnx.reference import ReferenceEvaluator

    from lalo.learning.export import export_onnx

    runner, _, _ = exported
    path = export_onnx(runner, tmp_path / "legacy.onnx", dynamo=False)
    h = runner.env.get_observations()["history"]
    (out,) = ReferenceEvaluator(path).run(None, {"history": h.numpy()})
    ref = runner.get_inference_policy()(runner.env.get_observations())
    torch.testing.assert_close(torch.from_numpy(out), ref, atol=1e-5, rtol=1e-5)
