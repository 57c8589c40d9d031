"""Golden values of the Table III randomization: the exact draws of a fixed seed, recorded before the rows
became objects (issue #21 item 2) so that the redesign provably keeps the draw order and every value it writes.

Each scenario builds a small CPU env (8 worlds, fixed seed) and records, after startup, a masked reset, a few
env steps and a forced push: the critic's randomization columns (``Randomizer.privileged()``), the fall-
attribution factors, the ``log_stats`` scalars and every model field or runtime buffer the rows write (contact
friction/solref, body mass/inertia/COM, dof friction/armature, actuator gains, latencies, joint offsets, pushes).
The torch CPU generator is deterministic, so the values must agree to float32 rounding (rtol = atol = 1e-6).
Regenerate (only for an intended behaviour change) with
``LALO_REGEN_GOLDEN=1 pytest tests/env/test_randomization_golden.py``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

import lalo
from lalo.env.randomization import at_full_table, at_level, load_config

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "randomization_golden.npz"
N = 8
FIELDS = ("geom_friction", "geom_solref", "body_mass", "body_inertia", "body_ipos", "dof_frictionloss",
          "dof_armature", "actuator_gainprm", "actuator_biasprm", "body_subtreemass")
BUFFERS = ("action_delay", "obs_delay", "joint_pos_offset", "kp_factor", "kd_factor", "torque_factor",
           "push_lin_vel", "push_ang_vel", "push_active", "next_push_step", "time_since_push", "box_mass", "level")


def _scenarios() -> dict[str, dict]:
    table = load_config()
    box = {**at_level(table, 0.5), "carried_box": {"enabled": True, "fraction": 0.5, "mass": [0.0, 6.0]}}
    return {
        "training_default": table,                      # conf/randomization/lalo.yaml: curriculum on, level 0
        "full_table": at_full_table(table),             # what lalo-eval meets (level 1)
        "level_half_with_box": box,                     # every world held at level 0.5, carried box on
        "friction_at_reset": {**at_full_table(table), "ground_friction": {"sampled": "reset"},
                              "joint_friction": {"sampled": "reset", "operator": "scaling", "range": [0.5, 1.5]}},
    }


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float32).numpy().copy()  # a copy: the buffers change in place


def _snapshot(env) -> dict[str, np.ndarray]:
    rz, sim = env.randomizer, env.sim
    out = {f"field/{f}": _np(sim.model_field(f)) for f in FIELDS}
    out.update({f"buf/{b}": _np(getattr(rz, b)) for b in BUFFERS})
    out["privileged"] = _np(rz.privileged())
    out["factors"] = _np(rz.factors())
    out.update({f"log/{k}": _np(v) for k, v in rz.log_stats().items()})
    out["qvel"] = _np(sim.qvel)
    return out


def record(rand_cfg: dict) -> dict[str, dict[str, np.ndarray]]:
    env = lalo.make_env(sim={"num_worlds": N, "device": "cpu"}, seed=7, randomization=rand_cfg)
    snaps = {"startup": _snapshot(env)}
    env.randomizer.reset(torch.tensor([True, False] * (N // 2)))  # a masked per-episode redraw
    snaps["masked_reset"] = _snapshot(env)
    zero = torch.zeros(N, env.num_actions)
    for _ in range(3):
        env.step(zero)
    snaps["after_steps"] = _snapshot(env)
    env.randomizer.step(torch.tensor([10_000] * (N // 2) + [0] * (N // 2)))  # half the push timers fire
    snaps["pushed"] = _snapshot(env)
    env.randomizer.startup()  # rebuilt from the nominal model, new draws
    snaps["second_startup"] = _snapshot(env)
    return snaps


@pytest.fixture(scope="module")
def golden() -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``{scenario: {stage: {key: array}}}`` from the npz (flat keys ``scenario|stage|key``)."""
    if os.environ.get("LALO_REGEN_GOLDEN"):
        torch.set_num_threads(1)
        flat = {f"{name}|{stage}|{key}": v for name, cfg in _scenarios().items()
                for stage, snap in record(cfg).items() for key, v in snap.items()}
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(GOLDEN, **flat)
    out: dict = {}
    with np.load(GOLDEN) as z:
        for k in z.files:
            name, stage, key = k.split("|")
            out.setdefault(name, {}).setdefault(stage, {})[key] = z[k]
    return out


@pytest.mark.parametrize("name", list(_scenarios()))
def test_randomization_draws_match_the_golden_record(golden, name):
    torch.set_num_threads(1)
    got, want = record(_scenarios()[name]), golden[name]
    assert sorted(got) == sorted(want)
    for stage, values in want.items():
        assert sorted(got[stage]) == sorted(values), stage
        for key, v in values.items():
            a = got[stage][key]
            assert a.shape == v.shape, f"{name}/{stage}/{key}: shape {a.shape} != {v.shape}"
            np.testing.assert_allclose(a, v, rtol=1e-6, atol=1e-6, err_msg=f"{name}/{stage}/{key}")


def test_golden_record_is_not_trivial(golden):
    """The record holds real draws: worlds differ, and the stages differ where a row was redrawn."""
    full = golden["full_table"]
    for key in ("field/geom_friction", "buf/kp_factor", "buf/action_delay", "privileged"):
        x = full["startup"][key].reshape(N, -1)
        assert (x.std(0) > 0).any(), key
    assert not np.array_equal(full["masked_reset"]["buf/kp_factor"], full["startup"]["buf/kp_factor"])
    assert not np.array_equal(full["second_startup"]["field/body_mass"], full["startup"]["field/body_mass"])
    assert golden["level_half_with_box"]["startup"]["buf/box_mass"].max() > 0
    assert full["pushed"]["buf/push_lin_vel"].any()
    assert not golden["training_default"]["startup"]["buf/kp_factor"].std(0).any()  # level 0: nominal factors
