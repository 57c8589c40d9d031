"""experiments/latent_sensitivity.py on a real (untrained) CPU smoke run: it measures what docs/training.md reports."""
import importlib.util
from pathlib import Path

import pytest
import torch


def _script():
    spec = importlib.util.spec_from_file_location(
        "latent_sensitivity", Path(__file__).resolve().parents[2] / "experiments" / "latent_sensitivity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rotation_turns_every_vector_by_the_same_angle():
    m = _script()
    R = m.rotation(32, 0.05)
    torch.testing.assert_close(R @ R.t(), torch.eye(32), atol=1e-5, rtol=0)
    z = torch.nn.functional.normalize(torch.randn(100, 32), dim=-1)
    torch.testing.assert_close((z * (z @ R.t())).sum(-1), torch.full((100,), 0.95), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="even"):
        m.rotation(3, 0.1)


def test_it_runs_on_a_checkpoint(smoke_run):
    ck = sorted(smoke_run.glob("model_*.pt"))[-1]
    out = _script().main([str(ck), "--num-envs", "2", "--duration", "0.1", "--closed-loop", "--rotations", "0.2"])
    assert -1 <= out["latent_mean_pairwise_cosine"] <= 1 and out["latent_passed_through"]  # a new run passes it
    assert out["action_shift_per_std"]["0.2"] > 0 and set(out["closed_loop"]) == {"none", "0.2"}
