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
    losses of both updates agree (float32 learning-rate arithmetic is the only difference). The generator is
    reseeded per iteration: rsl-rl's update draws action samples that it drops, the static-buffer one does not."""
    ref, new = _runner(False, **alg), _runner(True, **alg)
    for r in (ref, new):
        for it in range(3):
            torch.manual_seed(7 + it)  # action noise and mini-batch order come from the global generator
            r.learn(1)
    assert isinstance(new.alg._graphed, GraphedMiniBatchUpdate) and ref.alg._graphed is None
    a, b = _params(ref), _params(new)
    other = _runner(False, **alg)
    for it in range(3):
        torch.manual_seed(8 + it)
        other.learn(1)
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


def _snapshot(r: LaloRunner) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(tensor, copy) of everything one mini-batch step writes: parameters, optimiser states, lr, loss sums."""
    g = r.alg._graphed
    live = [p.data for m in (r.alg.actor, r.alg.critic, r.alg.estimator) for p in m.parameters()]
    for opt in (r.alg.optimizer, r.alg.estimator.optimizer):
        live += [v for st in opt.state.values() for v in st.values() if torch.is_tensor(v)]
    live += [g.lr, g.loss_sums] + ([g.est_sums] if g.est_sums is not None else [])
    return [(t, t.detach().clone()) for t in live]


def test_a_step_from_a_restored_snapshot_repeats_exactly():
    """The snapshot of the CUDA test below holds all the state a step reads and writes (CPU, eager)."""
    r = _runner(True)
    r.learn(1)
    g = r.alg._graphed
    state = _snapshot(r)
    g._step()
    first = [t.detach().clone() for t, _ in state]
    assert any(not torch.equal(f, saved) for f, (_, saved) in zip(first, state))
    for t, saved in state:
        t.copy_(saved)
    g._step()
    assert all(torch.equal(t, f) for (t, _), f in zip(state, first))


def test_the_step_draws_no_random_numbers():
    """A captured step may not sample: torch.normal with a tensor std checks std >= 0 with a host read, which
    failed the capture on an H100 (2026-12-14: 'operation not permitted when stream is capturing')."""
    r = _runner(True)
    r.learn(1)
    before = torch.get_rng_state()
    r.alg._graphed._step()
    assert torch.equal(torch.get_rng_state(), before)


def test_captured_buffers_stay_bound_across_normaliser_updates():
    """rsl-rl's EmpiricalNormalization.update rebinds ``_std``; a CUDA graph captured before would keep reading the old
    tensor (H100, 2026-12-14: replay and eager step differed in value and surrogate loss, not in entropy). After each
    update every buffer the captured step reads is again the captured tensor, holding the new statistics."""
    r = _runner(True)
    r.learn(1)
    g = r.alg._graphed
    g._record_buffers()  # as right after a CUDA capture
    recorded = list(g._captured_buffers)
    stds = [(mod, t) for mod, name, t in recorded if name == "_std"]
    assert stds, "no normaliser std among the buffers"
    before = [t.clone() for _, t in stds]
    step, checked = g._step, []

    def checking_step():  # every mini-batch step reads the captured tensors, holding the current statistics
        assert all(mod._buffers[name] is t for mod, name, t in recorded)
        checked.append(all(torch.allclose(t, torch.sqrt(mod._var)) for mod, t in stds))
        step()

    g._step = checking_step
    for _ in range(2):
        r.learn(1)  # rollout, update (actor and critic normalisers at its end), then the estimator's normalisers
    assert g.buffer_rebinds > 0  # rsl-rl did rebind: the checks above can fail
    assert checked and all(checked)
    assert any(not torch.equal(t, old) for (_, t), old in zip(stds, before))


def _grads(r: LaloRunner) -> list[torch.Tensor]:
    mods = (r.alg.actor, r.alg.critic, r.alg.estimator)
    return [torch.zeros_like(p) if p.grad is None else p.grad.detach().clone() for m in mods for p in m.parameters()]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graph_replay_equals_an_eager_step():
    """On CUDA the first update captures the mini-batch step (no fallback), and one replay from a given state
    computes what one eager step from that state computes: the same losses, the same gradients, and the same
    parameter update wherever the gradient is above float32 noise."""
    torch.manual_seed(0)
    env = ToyLaloEnv(num_envs=64, max_episode_length=30, seed=0, device="cuda")
    cfg = small_train_cfg(console="none")
    cfg["algorithm"].update(graph_update=True)
    r = LaloRunner(env, cfg, log_dir=None, device="cuda")
    r.learn(1)  # 20 mini-batch steps: WARMUP eager ones, the capture, then replays
    g = r.alg._graphed
    assert g.fallback is None, f"capture failed: {g.fallback}"
    assert g.graph is not None
    g._rebind_buffers()  # as the next update does first: the estimator's normalisers were updated after this one
    state = _snapshot(r)
    n_params = sum(1 for m in (r.alg.actor, r.alg.critic, r.alg.estimator) for _ in m.parameters())
    results = {}
    for mode in ("replay", "eager"):  # replay first: the eager step rebinds .grad to new tensors
        for t, saved in state:
            t.copy_(saved)
        g.graph.replay() if mode == "replay" else g._step()
        torch.cuda.synchronize()
        results[mode] = ([t.detach().clone() for t, _ in state], _grads(r))
    (rep, rep_g), (eag, eag_g) = results["replay"], results["eager"]
    # Not bitwise: cuBLAS may pick other kernels inside the graph and GPU reductions are unordered. An input column
    # that is (nearly) constant gets a gradient of pure rounding noise, which Adam turns into a step of about lr in a
    # random direction (H100, 2026-12-14: the actor's first layer differed by half its step). So the losses and
    # gradients must agree to float32 accuracy, and the parameters where the gradient is above its noise.
    eps = torch.finfo(torch.float32).eps
    k = next(i for i, (t, _) in enumerate(state) if t is g.loss_sums)
    loss_r, loss_e = rep[k] - state[k][1], eag[k] - state[k][1]  # this step's value, surrogate and entropy
    assert torch.allclose(loss_r, loss_e, rtol=1e-4, atol=1e-6), f"loss sums: replay {loss_r.tolist()} eager {loss_e.tolist()}"
    for i, (a, b) in enumerate(zip(rep_g, eag_g)):
        diff, scale = float((a - b).double().norm()), float(b.double().norm())
        assert diff <= 1e-3 * scale + 1e-9, f"grad {i} {tuple(a.shape)}: replay - eager {diff:.3g} (|grad| {scale:.3g})"
    for i, ((t, saved), a, b, gr) in enumerate(zip(state[:n_params], rep[:n_params], eag[:n_params], eag_g)):
        live = gr.abs() > 1e-3 * float(gr.abs().max()) + 1e-12  # elements whose gradient is above its noise
        if not bool(live.any()):
            continue
        diff = float((a - b)[live].double().norm())
        step = float((b - saved)[live].double().norm())
        tol = 0.02 * step + 16 * eps * float(saved[live].double().norm()) + 1e-7
        assert diff <= tol, f"param {i} {tuple(a.shape)}: replay - eager {diff:.3g} > {tol:.3g} (eager step {step:.3g})"
    r.learn(2)  # replays keep training finite
    assert all(bool(torch.isfinite(p).all()) for p in r.alg.actor.parameters())
