"""Golden metrics of the shipped policy (``lalo.default_policy()``): ``lalo-eval``'s protocol on 32 CPU worlds for
1 s (seed 0, the full Table III), recorded before the randomization rows became objects (issue #21 item 2), so a
refactor of the env, the randomization or the evaluation that changes what the policy meets shows up here.

It runs :func:`lalo.eval.protocol.evaluate_source` (what ``lalo-eval default --num-envs 32 --duration 1 --device
cpu`` runs) and a second rollout of 0.5 s on the same env config that records the mean absolute actuator torque.

Why rtol = 1e-3 and not exact: the values come from 100 steps of contact-rich MuJoCo Warp physics driven by a
neural network. The CPU float32 results depend on the kernel schedule and on the BLAS / torch thread count and
instruction set of the machine (e.g. the MLP's matrix products and the reductions in the metrics sum in a
different order), and such last-bit differences grow through the contacts over the rollout. A behavioural change
(another draw, another model value, another observation) moves these metrics by far more than 1e-3 (the same
policy on the next seed differs by several percent). Regenerate only for an intended change with
``LALO_REGEN_GOLDEN=1 pytest tests/eval/test_shipped_policy_golden.py``.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch

import lalo
from lalo.eval.options import EvalOptions
from lalo.eval.protocol import evaluate_source
from lalo.eval.sources import build_env, load_policy, resolve_source

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "shipped_policy_golden.json"
OPTS = EvalOptions(num_envs=32, duration_s=1.0, device="cpu", seeds=(0,), plots=False, targets=None,
                   steady_after_s=0.3)
RTOL = 1e-3


def _measure() -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        source = resolve_source(lalo.default_policy())
        run = evaluate_source(source, OPTS, 0, "cpu")
        env = build_env(source, OPTS, 0, "cpu")
        policy = load_policy(source, env)
        obs, tau = env.get_observations(), torch.zeros((), dtype=torch.float64)
        with torch.no_grad():
            for _ in range(50):
                obs = env.step(policy(obs["history"]))[0]
                tau += env.sim.actuator_force.abs().mean().double()
    finally:
        torch.set_num_threads(threads)
    return {"metrics": run["metrics"],
            "height_bins": [b["height_error"] for b in run["height_bins"]],
            "fall_factor_world_s": {f["name"]: f["world_s"] for f in run["fall_factors"]},
            "randomization_level": run["env"]["randomization_level"],
            "mean_abs_torque_nm": float(tau / 50)}


def _flat(d, prefix=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _flat(v, f"{prefix}{k}/")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _flat(v, f"{prefix}{i}/")
    else:
        yield prefix.rstrip("/"), d


@pytest.fixture(scope="module")
def measured() -> dict:
    got = _measure()
    if os.environ.get("LALO_REGEN_GOLDEN"):
        GOLDEN.write_text(json.dumps(got, indent=1) + "\n")
    return got


def test_shipped_policy_metrics_match_the_golden_record(measured):
    want = dict(_flat(json.loads(GOLDEN.read_text())))
    got = dict(_flat(measured))
    assert sorted(got) == sorted(want)
    bad = {k: (got[k], v) for k, v in want.items()
           if (v is None) != (got[k] is None)
           or (v is not None and not math.isclose(got[k], v, rel_tol=RTOL, abs_tol=1e-9))}
    assert not bad, f"metrics moved (got, golden): {bad}"


def test_the_record_is_a_walking_policy(measured):
    """The golden record is not degenerate: the policy survives, tracks and draws torque."""
    m = json.loads(GOLDEN.read_text())
    assert m["metrics"]["survival_rate"] == 1.0 and m["metrics"]["lin_vel_error"] < 0.5
    assert m["metrics"]["touchdowns"] > 0 and m["mean_abs_torque_nm"] > 1.0
    assert m["randomization_level"] == 1.0
