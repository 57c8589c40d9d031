"""Fault test (issue 19, item 1): a non-finite or absurd world is reset and the run goes on.

A NaN joint velocity, a 1e5 m/s base velocity and a 60 m/s one (below the old 1e3 bound, above any
robot's speed) are injected into single worlds of a real 4-world CPU LaloEnv at physics steps in the
middle of ``LaloRunner.learn()``. The run must finish its 3 iterations, every observation group must
stay finite, the normaliser statistics bounded, and the counts must be in the log.
"""
from __future__ import annotations

import glob

import pytest
import torch

import lalo
from lalo.learning.runner import LaloRunner, default_train_cfg

N, STEPS, ITERATIONS = 4, 8, 3
# (policy step of the run, world, what is written into the state just before that step's physics)
INJECT = {
    5: (1, "nan"),        # a NaN joint velocity
    11: (2, "1e5"),       # a 1e5 m/s base velocity
    17: (3, "60"),        # 60 m/s: finite, under the old |qvel| > 1e3 bound, but no robot moves so fast
}


def _inject(env, kind: str, world: int) -> None:
    v = env.sim.qvel.clone()
    if kind == "nan":
        v[world, 10] = float("nan")
    elif kind == "1e5":
        v[world, 0] = 1e5
    else:
        v[world, 0:3] = torch.tensor([60.0, 0.0, 0.0])
    env.sim.qvel.copy_(v)


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    env = lalo.make_env(sim={"num_worlds": N, "device": "cpu"}, seed=5)
    step, calls, groups = env.sim.step, {"n": 0}, []

    def faulty_step():
        calls["n"] += 1
        if calls["n"] in INJECT:
            world, kind = INJECT[calls["n"]]
            _inject(env, kind, world)
        step()

    env.sim.step = faulty_step
    env_step = env.step

    def recording_step(actions):
        out = env_step(actions)
        groups.append({k: v.clone() for k, v in out[0].items()})
        return out

    env.step = recording_step
    log_dir = str(tmp_path_factory.mktemp("bad_worlds"))
    runner = LaloRunner(env, default_train_cfg(num_steps_per_env=STEPS, save_interval=1, num_mini_batches=2),
                        log_dir=log_dir, device="cpu")
    try:
        runner.learn(ITERATIONS)
    finally:
        torch.set_num_threads(threads)
    return runner, env, groups, log_dir


def test_the_run_finishes(faulty_run):
    runner, env, groups, _ = faulty_run
    assert runner.current_learning_iteration == ITERATIONS - 1
    assert len(groups) == ITERATIONS * STEPS


def test_every_observation_group_stays_finite_and_physical(faulty_run):
    runner, _, groups, _ = faulty_run
    for i, obs in enumerate(groups):
        for name, t in obs.items():
            assert torch.isfinite(t).all(), f"step {i + 1}: group {name!r} is not finite"
            # the base velocity columns of the privileged frames: nothing a robot reaches is above 10 m/s
            if name in ("critic", "successor"):
                assert t[:, runner.env.frames[name].slice("lin_vel")].abs().max() < 20, f"step {i + 1}: group {name!r} carries a non-physical speed"


def test_normaliser_statistics_stay_bounded(faulty_run):
    runner, _, _, _ = faulty_run
    norms = {"actor": runner.alg.actor.obs_normalizer, "critic": runner.alg.critic.obs_normalizer,
             "estimator history": runner.estimator.source.normalizer,
             "estimator history, the policy's copy": runner.estimator.policy_encoder.normalizer,
             "estimator successor": runner.estimator.target.normalizer}
    for name, nrm in norms.items():
        assert torch.isfinite(nrm._mean).all() and torch.isfinite(nrm._var).all(), name
        assert nrm._mean.abs().max() < 1e3, f"{name} normaliser mean {nrm._mean.abs().max():.3g}"
        assert nrm._std.max() < 1e3, f"{name} normaliser std {nrm._std.max():.3g}"


def test_the_counts_are_in_the_log(faulty_run):
    _, env, _, log_dir = faulty_run
    assert int(env.nonfinite_count) >= 2  # the NaN and the 1e5 m/s world
    assert int(env.nonphysical_count) >= 1  # the 60 m/s world
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(glob.glob(f"{log_dir}/events.out.tfevents.*")[0])
    acc.Reload()
    tags = acc.Tags()["scalars"]
    for tag in ("Sim/nonfinite_resets_total", "Sim/nonphysical_resets_total"):
        assert tag in tags, f"{tag} not logged; logged: {sorted(tags)}"
    assert acc.Scalars("Sim/nonfinite_resets_total")[-1].value >= 2
    assert acc.Scalars("Sim/nonphysical_resets_total")[-1].value >= 1
    for tag in tags:  # nothing logged became NaN
        assert all(torch.isfinite(torch.tensor(e.value)) for e in acc.Scalars(tag)), tag


@pytest.mark.parametrize("key, value", [("max_base_speed", 0.0), ("max_base_speed", float("nan")),
                                        ("max_base_ang_speed", -1.0), ("max_base_height", 0.3)])
def test_bad_nonphysical_thresholds_are_named(key, value):
    from lalo.env.config import EnvConfigError, env_config_from_dict

    with pytest.raises(EnvConfigError, match=f"terminations.{key}"):
        env_config_from_dict({"terminations": {key: value}})


def test_a_world_above_the_height_bound_is_a_numerical_failure():
    env = lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, seed=1)
    q = env.sim.qpos.clone()
    q[0, 2] = 50.0  # a pelvis 50 m above the floor
    env.sim.qpos.copy_(q)
    obs, rew, dones, extras = env.step(torch.zeros(2, 12))
    assert dones[0] and not dones[1] and env.termination_reason[0] == env.NUMERICAL
    assert int(env.nonphysical_count) == 1 and int(env.nonfinite_count) == 0
    h = env.frames["successor"].index("height")
    assert rew[0] == 0 and obs["successor"][0, h] < 1.5  # the reset pose's height, not 50 m
