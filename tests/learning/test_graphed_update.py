"""The static-buffer mini-batch update (agent.algorithm.graph_update) against rsl-rl's PPO.update, on the CPU
(where it runs eagerly; the CUDA capture is covered by a CUDA-only test)."""
from __future__ import annotations

import pytest
import torch

from lalo.learning.graphed_update import GraphedMiniBatchUpdate
from lalo.learning.runner import LaloRunner, default_train_cfg

ToyLaloEnv = None  # the test double of conftest.py, set by the autouse fixture below


@pytest.fixture(autouse=True)
def _toy_env(make_env):
    global ToyLaloEnv
    ToyLaloEnv = make_env


def small_train_cfg(**kw):
    return default_train_cfg(num_steps_per_env=8, save_interval=1, **kw)


def _runner(graph_update: bool, seed: int = 0, **alg) -> LaloRunner:
    torch.manual_seed(seed)
    env = ToyLaloEnv(num_envs=16, max_episode_length=30, seed=seed)
    cfg = small_train_cfg(console="none")
    cfg["algorithm"].update(graph_update=graph_update, **alg)
    return LaloRunner(env, cfg, log_dir=None, device="cpu")


def _params(r: LaloRunner) -> torch.Tensor:
    mods = (r.alg.actor, r.alg.critic, r.alg.estimator)
    return torch.cat([p.detach().flatten() for m in mods for p in m.parameters()])


@pytest.mark.parametrize("alg", [{}, {"normalize_advantage_per_mini_batch": True, "use_clipped_value_loss": False}])
def test_matches_rsl_rl_update(alg):
    """Same seeds, same rollouts: after three iterations the networks, the adaptive learning rate and the logged
    losses of both updates agree (float32 learning-rate arithmetic is the only difference)."""
    ref, new = _runner(False, **alg), _runner(True, **alg)
    for r in (ref, new):
        torch.manual_seed(7)  # action noise and mini-batch order come from the global generator
        r.learn(3)
    assert isinstance(new.alg._graphed, GraphedMiniBatchUpdate) and ref.alg._graphed is None
    a, b = _params(ref), _params(new)
    other = _runner(False, **alg)
    torch.manual_seed(8)
    other.learn(3)
    assert not torch.allclose(a, _params(other), rtol=1e-4, atol=1e-5)  # the comparison can tell runs apart
    assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), float((a - b).abs().max())
    assert new.alg.learning_rate == pytest.approx(ref.alg.learning_rate, rel=1e-5)
    for k, v in ref.alg.estimator_stats.items():
        assert new.alg.estimator_stats[k] == pytest.approx(v, rel=1e-3, abs=1e-6), k
    assert ref.alg.learning_rate != 1.0e-3  # the adaptive rule moved it, so its device version was exercised


def test_learning_rate_survives_checkpoint_load(tmp_path):
    """A loaded checkpoint's optimiser state replaces the param groups (a float lr): the next update rebinds them."""
    r = _runner(True)
    r.learn(1)
    path = tmp_path / "m.pt"
    r.save(str(path))
    fresh = _runner(True, seed=3)
    fresh.load(str(path))
    fresh.learn(1)
    g = fresh.alg._graphed
    assert all(group["lr"] is g.lr for group in fresh.alg.optimizer.param_groups)
    assert fresh.alg.learning_rate == pytest.approx(float(g.lr))


def test_unsupported_setups_fall_back_with_a_warning():
    env = ToyLaloEnv(num_envs=16, max_episode_length=30, seed=0)
    cfg = small_train_cfg(console="none")
    cfg["algorithm"].update(graph_update=True, use_mixed_precision=True)
    with pytest.warns(UserWarning, match="graph_update is off: it does not support mixed precision"):
        r = LaloRunner(env, cfg, log_dir=None, device="cpu")
    assert not r.alg.graph_update
    with pytest.raises(ValueError, match="capture needs a CUDA device"):
        GraphedMiniBatchUpdate(_runner(True).alg, capture=True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graph_replays_the_eager_step():
    """On CUDA the step is captured after the warm-up and replayed; training stays finite and matches the eager
    static-buffer step closely over the first iterations."""
    def run(capture: bool) -> tuple[torch.Tensor, LaloRunner]:
        torch.manual_seed(0)
        env = ToyLaloEnv(num_envs=64, max_episode_length=30, seed=0, device="cuda")
        cfg = small_train_cfg(console="none")
        cfg["algorithm"].update(graph_update=True)
        r = LaloRunner(env, cfg, log_dir=None, device="cuda")
        r.alg._graphed = GraphedMiniBatchUpdate(r.alg, capture=capture)
        r.learn(3)
        return _params(r), r

    eager, _ = run(False)
    graphed, r = run(True)
    assert r.alg._graphed.graph is not None and r.alg._graphed.fallback is None
    assert bool(torch.isfinite(graphed).all())
    assert torch.allclose(eager, graphed, rtol=1e-3, atol=1e-4), float((eager - graphed).abs().max())
