"""Collapse guard: when a run's episodes collapse, LaloRunner returns to its last healthy checkpoint."""
import glob
import json
import os

import numpy as np
import pytest
import torch

from lalo.learning.collapse_guard import CollapseGuard, CollapseGuardConfig, TrainingCollapsedError
from lalo.learning.runner import LaloRunner, default_train_cfg, load_checkpoint


def _feed(guard: CollapseGuard, lengths, start: int = 0, save_every: int = 25):
    """Observe one length per iteration, 'saving' every ``save_every``; returns (iteration, target) of the first
    rollback decision."""
    for i, n in enumerate(lengths):
        it = start + i
        target = guard.observe(it, n)
        if target is not None:
            return it, target
        if it % save_every == 0:
            guard.record_save(it, f"model_{it}.pt", n)
    return None, None


def test_the_2026_12_14_collapse_returns_to_the_checkpoint_before_it():
    """Iterations 2126-2450 of the H100 run, as logged: the length climbs after the resume, holds ~1800, then
    falls to 41 within 16 iterations (2420-2436)."""
    rng = np.random.default_rng(0)
    guard = CollapseGuard(CollapseGuardConfig(), max_episode_length=2000, steps_per_iteration=24)
    assert guard.warmup == 84  # one full episode
    lengths = list(np.linspace(13, 1750, 40)) + list(1800 + 40 * rng.standard_normal(254))  # 2126..2419
    lengths += [1774, 1764, 1500, 1311, 1200, 1045, 1020, 1002, 1100, 1119, 1000, 1081, 800, 656, 300, 133, 80, 41]
    it, target = _feed(guard, lengths, start=2126)
    assert it is not None and 2434 <= it <= 2440
    assert target.iteration == 2400 and target.path == "model_2400.pt"


def test_a_slow_decline_as_the_curriculum_hardens_is_not_a_collapse():
    guard = CollapseGuard(CollapseGuardConfig(), max_episode_length=2000)
    it, _ = _feed(guard, list(np.linspace(1900, 700, 800)))  # -60 % over 800 iterations, beyond the 200-it window
    assert it is None


def test_short_first_episodes_do_not_arm_it():
    """A fresh or resumed run starts with short episodes; a run that never gets long is not guarded."""
    guard = CollapseGuard(CollapseGuardConfig(), max_episode_length=2000)
    assert _feed(guard, [400.0] * 100 + [10.0] * 50)[0] is None  # peak 400 < 0.25 x 2000
    guard = CollapseGuard(CollapseGuardConfig(warmup=50), max_episode_length=2000, steps_per_iteration=2000)
    assert _feed(guard, [1800.0] * 10 + [20.0] * 40)[0] is None  # within the warm-up


def test_no_healthy_checkpoint_means_no_rollback():
    guard = CollapseGuard(CollapseGuardConfig(warmup=0), max_episode_length=2000, steps_per_iteration=2000)
    for it in range(60):
        assert guard.observe(it, 1800.0 if it < 50 else 50.0) is None
    assert guard.no_target_warnings >= 1


@pytest.mark.parametrize("bad, match", [({"drop_ratio": 1.5}, "drop_ratio"), ({"patience": 0}, "patience"),
                                        ({"windows": 3}, "unknown key 'windows'"), ({"enabled": "yes"}, "enabled"),
                                        ({"drop_ratio": 0.9, "healthy_ratio": 0.8}, "healthy_ratio")])
def test_bad_config_names_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        CollapseGuardConfig.from_dict(bad)


GUARD = {"warmup": 3, "patience": 2, "window": 50, "arm_fraction": 0.25}


@pytest.fixture
def make(make_env, tmp_path):
    """A runner on the toy env (conftest.py) whose every world terminates at every step while ``env.collapsed()``."""

    class CollapsingToyEnv(make_env):
        collapsed = staticmethod(lambda: False)

        def step(self, actions):
            obs, rewards, dones, extras = super().step(actions)
            if self.collapsed():
                dones = torch.ones_like(dones)
                extras["time_outs"] = torch.zeros_like(extras["time_outs"])
                self.episode_length_buf.zero_()
            return obs, rewards, dones, extras

    def _make(graph_update=False, **guard):
        torch.manual_seed(0)
        env = CollapsingToyEnv(num_envs=16, max_episode_length=30, seed=0)
        cfg = default_train_cfg(num_steps_per_env=8, save_interval=1, console="none", collapse_guard={**GUARD, **guard})
        cfg["algorithm"]["graph_update"] = graph_update
        return LaloRunner(env, cfg, log_dir=str(tmp_path), device="cpu"), env

    return _make


@pytest.mark.parametrize("graph_update", [False, True], ids=["rsl_rl_update", "graph_update"])
def test_a_collapsed_run_is_rolled_back_and_goes_on(make, tmp_path, graph_update):
    r, env = make(graph_update=graph_update)
    r.learn(12)  # healthy: episodes of ~30 steps (the toy's time-out)
    healthy = r.logger.mean_episode_length()
    assert healthy is not None and healthy > 20
    graphed_before = r.alg._graphed
    env.collapsed = lambda: r.collapse_guard.rollbacks == 0  # until the guard acts, every episode lasts one step
    r.learn(8)  # rolled back after `patience` iterations; the restored policy's episodes last again
    events = [json.loads(line) for line in open(tmp_path / "rollbacks.jsonl")]
    assert len(events) == 1 and r.collapse_guard.rollbacks == 1
    ev = events[0]
    assert 12 <= ev["iteration"] <= 15 and ev["restored_iteration"] < 12
    assert ev["restored_mean_episode_length"] >= 0.8 * ev["peak_mean_episode_length"] and ev["mean_episode_length"] < 5
    # the run kept counting: one checkpoint per iteration, none overwritten, env steps as run
    assert sorted(int(os.path.basename(p)[6:-3]) for p in glob.glob(str(tmp_path / "model_*.pt"))) == list(range(20))
    assert r.current_learning_iteration == 19
    assert r.logger.tot_timesteps == 20 * 16 * 8
    ck = load_checkpoint(str(tmp_path / "model_19.pt"))
    assert ck["progress"]["env_steps"] == 20 * 16 * 8
    assert all(bool(torch.isfinite(p).all()) for p in r.alg.actor.parameters())
    if graph_update:  # rebuilt on the loaded optimiser state, and stepping it
        assert graphed_before is not None and r.alg._graphed is not None and r.alg._graphed is not graphed_before


def test_roll_back_restores_weights_and_lowers_the_learning_rate(make):
    r, env = make()
    r.learn(6)
    target = r.collapse_guard.saved[2]
    lr = load_checkpoint(target.path)["optimizer_state_dict"]["param_groups"][0]["lr"]
    with torch.no_grad():
        for p in r.alg.actor.parameters():
            p.add_(1.0)
    r.alg.learning_rate = 1e-9  # what the adaptive schedule does during a collapse
    r.roll_back(target, it=5)
    saved = load_checkpoint(target.path)["actor_state_dict"]
    for k, v in r.alg.actor.state_dict().items():
        assert torch.equal(v, saved[k]), k
    assert r.current_learning_iteration == 5
    assert float(r.alg.learning_rate) == pytest.approx(0.5 * lr)  # half the checkpoint's, not the collapsed run's
    assert all(g["lr"] == r.alg.learning_rate for g in r.alg.optimizer.param_groups)


def test_too_many_collapses_stop_the_run_naming_the_checkpoint(make, tmp_path):
    r, env = make(max_rollbacks=0)
    r.learn(12)
    env.collapsed = lambda: True
    with pytest.raises(TrainingCollapsedError, match=r"last healthy checkpoint is .*model_\d+\.pt"):
        r.learn(6)
    assert len(glob.glob(str(tmp_path / "model_*.pt"))) >= 12  # nothing deleted
