"""LaloRunner / LaloPPO on the ToyLaloEnv test double (see conftest.py)."""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import pytest

import torch

FRAME_DIM = 78  # contracts.md "policy" frame
PRIV_DIM = 12  # ToyLaloEnv.priv_dim (checked below)

from lalo.learning.runner import (  # noqa: E402
    ESTIMATE_GROUP,
    CheckpointError,
    LaloPPO,
    LaloRunner,
    default_train_cfg,
    load_checkpoint,
)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _param_ids(module: torch.nn.Module) -> set[int]:
    return {id(p) for p in module.parameters()}


def test_default_train_cfg_matches_table_iv() -> None:
    cfg = default_train_cfg()
    alg = cfg["algorithm"]
    assert alg["class_name"] == "lalo.learning.runner:LaloPPO"
    assert (alg["value_loss_coef"], alg["num_learning_epochs"], alg["clip_param"]) == (1.0, 5, 0.2)
    assert (alg["entropy_coef"], alg["gamma"], alg["lam"], alg["desired_kl"]) == (0.003, 0.99, 0.95, 0.01)
    assert (alg["learning_rate"], alg["schedule"], alg["num_mini_batches"]) == (1e-3, "adaptive", 4)
    assert cfg["actor"]["hidden_dims"] == [512, 256, 256] and cfg["actor"]["activation"] == "elu"
    assert cfg["critic"]["hidden_dims"] == [512, 256, 256]
    assert cfg["actor"]["obs_normalization"] and cfg["critic"]["obs_normalization"]
    assert cfg["num_steps_per_env"] == 24
    assert cfg["obs_groups"] == {"actor": ["policy", "estimate"], "critic": ["critic"]}
    est = alg["estimator_cfg"]
    assert est["encoder_hidden_dims"] == [256, 256] and est["target_hidden_dims"] == [256, 256]
    assert est["history_length"] == 6 and est["latent_dim"] == 32
    with pytest.raises(ValueError, match="temperature"):
        default_train_cfg(estimator={"temperature": -1.0})


def test_structure_and_optimizer_separation(make_runner) -> None:
    runner: LaloRunner = make_runner()
    alg = runner.alg
    assert isinstance(alg, LaloPPO)
    assert alg.get_policy().obs_dim == FRAME_DIM + 3 + 1 + 32 == 114
    ppo_params = {id(p) for g in alg.optimizer.param_groups for p in g["params"]}
    est_opt_params = {id(p) for g in alg.estimator.optimizer.param_groups for p in g["params"]}
    assert ppo_params.isdisjoint(_param_ids(alg.estimator))
    assert ppo_params == _param_ids(alg.actor) | _param_ids(alg.critic)
    assert est_opt_params == {id(p) for p in alg.estimator.trained_parameters()}
    assert est_opt_params.isdisjoint(_param_ids(alg.estimator.policy_source))  # the policy's copy is averaged, not trained
    # the actor holds no reference to the estimator
    assert _param_ids(alg.actor).isdisjoint(_param_ids(alg.estimator))


def test_act_injects_detached_estimate(make_runner, rollout) -> None:
    runner: LaloRunner = make_runner()
    obs = runner.env.get_observations()
    aug = runner.alg.augment_obs(obs)
    assert not aug[ESTIMATE_GROUP].requires_grad
    torch.testing.assert_close(aug[ESTIMATE_GROUP], runner.alg.estimator.estimate(obs["history"]))
    assert ESTIMATE_GROUP not in obs.keys()  # the env's TensorDict is not modified
    rollout(runner)
    st = runner.alg.storage.observations
    assert st[ESTIMATE_GROUP].shape == (runner.cfg["num_steps_per_env"], runner.env.num_envs, 36)
    # stored estimate == estimator output on the stored history (the estimator has not been updated yet)
    flat = st.flatten(0, 1)
    torch.testing.assert_close(flat[ESTIMATE_GROUP], runner.alg.estimator.estimate(flat["history"]))


def test_no_ppo_gradient_reaches_estimator(make_runner, rollout) -> None:
    runner: LaloRunner = make_runner()
    alg = runner.alg
    rollout(runner)
    alg.estimator.update = lambda *batch, **kwargs: {}  # type: ignore[method-assign]  # isolate PPO's own optimisation
    before = {k: v.clone() for k, v in alg.estimator.named_parameters()}
    actor_before = [p.clone() for p in alg.actor.parameters()]
    alg.estimator.zero_grad(set_to_none=True)
    alg.update()
    for name, p in alg.estimator.named_parameters():
        assert p.grad is None, name
        torch.testing.assert_close(p, before[name], rtol=0, atol=0)
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, alg.actor.parameters()))
    # also with the estimate computed under grad mode: the injected group is detached
    obs = alg.augment_obs(runner.env.get_observations())
    alg.actor(obs, stochastic_output=False).sum().backward()
    assert all(p.grad is None for p in alg.estimator.parameters())


def test_no_estimator_gradient_reaches_actor_or_critic(make_runner, rollout) -> None:
    runner: LaloRunner = make_runner()
    alg = runner.alg
    rollout(runner)
    alg.actor.zero_grad(set_to_none=True)
    alg.critic.zero_grad(set_to_none=True)
    actor_before = [p.clone() for p in alg.actor.parameters()]
    est_before = [p.clone() for p in alg.estimator.parameters()]
    batch = next(iter(super(type(alg.storage), alg.storage).mini_batch_generator(4, 1)))
    alg.estimator.update(batch.observations["history"], batch.observations["est_target"],
                         batch.observations["successor"])
    assert all(p.grad is None for p in alg.actor.parameters())
    assert all(p.grad is None for p in alg.critic.parameters())
    assert all(torch.equal(a, b) for a, b in zip(actor_before, alg.actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(est_before, alg.estimator.parameters()))


def test_estimator_trained_on_every_ppo_mini_batch(make_runner, rollout) -> None:
    runner: LaloRunner = make_runner()
    alg = runner.alg
    rollout(runner)
    seen: list[torch.Tensor] = []
    original = alg.estimator.update

    def spy(history, est_target, successor, **kwargs):
        seen.append(history)
        return original(history, est_target, successor, **kwargs)

    alg.estimator.update = spy  # type: ignore[method-assign]
    alg.update()
    cfg = runner.cfg["algorithm"]
    assert len(seen) == cfg["num_learning_epochs"] * cfg["num_mini_batches"]
    batch = runner.env.num_envs * runner.cfg["num_steps_per_env"] // cfg["num_mini_batches"]
    assert all(h.shape == (batch, 6 * FRAME_DIM) for h in seen)
    assert set(alg.estimator_stats) >= {"vel", "height", "swap", "vx_mse", "vy_mse", "height_mse"}


def test_successor_pairs_with_previous_obs(make_runner, rollout) -> None:
    """storage.successor[t] is the state reached from obs[t] (== critic privileged tail of obs[t+1] unless reset)."""
    runner: LaloRunner = make_runner(max_episode_length=5)
    assert runner.env.priv_dim == PRIV_DIM and runner.env.frame_dim == FRAME_DIM
    rollout(runner)
    st = runner.alg.storage
    succ, critic, hist, pol = (st.observations[k] for k in ("successor", "critic", "history", "policy"))
    dones = st.dones.squeeze(-1).bool()
    steps = runner.cfg["num_steps_per_env"]
    for t in range(steps - 1):
        keep = ~dones[t]
        torch.testing.assert_close(succ[t][keep, -PRIV_DIM:], critic[t + 1][keep, -PRIV_DIM:])
        # stored obs are the ones the action was computed from (env buffers are updated in place)
        torch.testing.assert_close(pol[t], hist[t][:, -FRAME_DIM:])
        torch.testing.assert_close(hist[t + 1][keep, -2 * FRAME_DIM : -FRAME_DIM], pol[t][keep])
    assert dones.any(), "toy env should reset some worlds within the rollout"
    t, i = torch.nonzero(dones[:-1], as_tuple=True)
    assert not torch.allclose(succ[t, i, -PRIV_DIM:], critic[t + 1, i, -PRIV_DIM:])


def test_learn_logs_estimator_and_env_scalars(make_runner, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runner: LaloRunner = make_runner(log_dir=str(tmp_path))
    runner.learn(2)
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for key in ("vel", "height", "swap", "vx_mse", "vy_mse", "height_mse", "shift_vel", "shift_latent", "shift_latent_trained",
                "rollout_vx_mse", "rollout_vy_mse", "rollout_height_mse"):
        assert f"Estimator/{key}" in tags
    assert "/toy/rho" in tags and "Episode/toy_reward" in tags  # env extras["log"] (rsl-rl Logger)
    assert "Loss/surrogate" in tags
    assert [e.step for e in acc.Scalars("Estimator/vel")] == [0, 1]


def test_save_load_identical_actions(make_runner, tmp_path: Path) -> None:
    a: LaloRunner = make_runner(log_dir=str(tmp_path / "a"))
    a.learn(2)
    ckpt = tmp_path / "a" / "model_1.pt"
    assert ckpt.is_file()
    data = load_checkpoint(ckpt)
    for key in ("actor_state_dict", "critic_state_dict", "optimizer_state_dict", "estimator_state_dict",
                "estimator_optimizer_state_dict", "extra_state", "iter"):
        assert key in data
    assert "source.normalizer._mean" in data["estimator_state_dict"]
    assert "obs_normalizer._mean" in data["actor_state_dict"]
    assert data["iter"] == 1

    b: LaloRunner = make_runner(seed=5)  # different init and env seed
    b.load(str(ckpt))
    obs = a.env.get_observations()
    pa, pb = a.get_inference_policy(), b.get_inference_policy()
    torch.testing.assert_close(pa(obs), pb(obs), rtol=0, atol=0)
    torch.testing.assert_close(b.env.rho, a.env.rho)  # env extra_state restored
    assert b.alg.learning_rate == pytest.approx(a.alg.learning_rate)
    opt_a, opt_b = a.alg.estimator.optimizer.state_dict(), b.alg.estimator.optimizer.state_dict()
    assert opt_a["state"].keys() == opt_b["state"].keys()
    torch.testing.assert_close(opt_a["state"][0]["exp_avg"], opt_b["state"][0]["exp_avg"])


def test_resume_continues_iterations_without_overwriting(make_runner, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log_dir = tmp_path / "run"
    a: LaloRunner = make_runner(log_dir=str(log_dir))
    a.learn(2)
    assert sorted(p.name for p in log_dir.glob("model_*.pt")) == ["model_0.pt", "model_1.pt"]
    hashes = {p.name: _sha(p) for p in log_dir.glob("model_*.pt")}

    b: LaloRunner = make_runner(log_dir=str(log_dir), seed=3)
    b.load(str(log_dir / "model_1.pt"))
    assert b.current_learning_iteration == 1
    b.learn(2)
    assert b.current_learning_iteration == 3
    names = sorted(p.name for p in log_dir.glob("model_*.pt"))
    assert names == ["model_0.pt", "model_1.pt", "model_2.pt", "model_3.pt"]
    assert {n: _sha(log_dir / n) for n in hashes} == hashes  # older checkpoints untouched
    assert load_checkpoint(log_dir / "model_3.pt")["iter"] == 3
    per_iteration = a.env.num_envs * a.cfg["num_steps_per_env"]
    # the logger's totals continue over the resume ("Total steps" of iteration 3 = 4 collections)
    assert load_checkpoint(log_dir / "model_1.pt")["progress"]["env_steps"] == 2 * per_iteration
    assert load_checkpoint(log_dir / "model_3.pt")["progress"]["env_steps"] == 4 * per_iteration
    # and so does the wall clock (time to target counts the whole run, not the resumed process)
    wall_1, wall_3 = (load_checkpoint(log_dir / f"model_{i}.pt")["progress"]["wall_s"] for i in (1, 3))
    assert 0 < wall_1 < wall_3 and b.run_wall_s() > wall_3
    assert b.target_watch is not None and abs((time.time() - b.target_watch.t0) - b.run_wall_s()) < 1.0
    assert not list(log_dir.glob(".*tmp*"))  # no temporary files left behind
    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    assert sorted({e.step for e in acc.Scalars("Estimator/vel")}) == [0, 1, 2, 3]
    # a second learn() on the same runner keeps counting
    b.learn(1)
    assert b.current_learning_iteration == 4 and (log_dir / "model_4.pt").is_file()


def test_save_never_overwrites(make_runner, tmp_path: Path) -> None:
    runner: LaloRunner = make_runner()
    path = tmp_path / "ckpt.pt"
    assert runner.save(str(path)) == str(path)
    assert runner.save(str(path)) == str(path)  # same iteration, same request: not written twice
    digest = _sha(path)
    runner.current_learning_iteration = 7
    with pytest.warns(UserWarning, match="not overwriting"):
        other = runner.save(str(path))
    assert other == str(tmp_path / "ckpt.1.pt")
    assert _sha(path) == digest
    assert load_checkpoint(other)["iter"] == 7
    assert runner.save(str(path)) == other  # repeated request for the same iteration → same redirected file
    assert not (tmp_path / "ckpt.2.pt").exists()


def test_load_checkpoint_errors_name_the_path(make_runner, tmp_path: Path) -> None:
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(missing)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt.pt"):
        load_checkpoint(corrupt)
    runner: LaloRunner = make_runner()
    good = tmp_path / "good.pt"
    runner.save(str(good))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: os.path.getsize(good) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        runner.load(str(truncated))
    foreign = tmp_path / "foreign.pt"
    torch.save({"model_state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt.*missing"):
        load_checkpoint(foreign)


def test_rejects_bad_env_observations(make_env) -> None:
    env = make_env()
    cfg = default_train_cfg(estimator={"history_length": 5})
    with pytest.raises(ValueError, match="history_length"):
        LaloRunner(env, cfg, device="cpu")


@pytest.mark.parametrize("follow", [False, True])
def test_estimator_learning_rate(make_runner, rollout, follow: bool) -> None:
    runner: LaloRunner = make_runner(estimator={"lr_follows_ppo": follow})
    runner.alg.learning_rate = 3e-4
    rollout(runner)
    runner.alg.update()
    lr = runner.alg.estimator.optimizer.param_groups[0]["lr"]
    if follow:
        assert lr != pytest.approx(1e-3) and 1e-5 <= lr <= 1e-2  # PPO's adaptive lr (HIMLoco behaviour)
    else:
        assert lr == pytest.approx(1e-3)  # own fixed lr (brief / prior-work)


def test_update_fails_loudly_if_estimator_hook_is_bypassed(make_runner, rollout) -> None:
    runner: LaloRunner = make_runner()
    rollout(runner)
    runner.alg.storage.batch_hook = None
    with pytest.raises(RuntimeError, match="estimator took 0 steps"):
        runner.alg.update()


def test_fused_adam_keeps_parameters_and_settings():
    """On CUDA LaloPPO swaps rsl-rl's and the estimator's Adam for fused ones: same parameters, same settings."""
    import torch

    from lalo.learning.runner import _fused_adam

    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Linear(8, 2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-4, eps=1e-6)
    fused = _fused_adam(opt)
    assert fused.defaults["fused"] and fused.defaults["lr"] == 3e-4 and fused.defaults["eps"] == 1e-6
    assert [id(p) for p in fused.param_groups[0]["params"]] == [id(p) for p in net.parameters()]
    sgd = torch.optim.SGD(net.parameters(), lr=0.1)
    assert _fused_adam(sgd) is sgd  # other optimisers are left alone
    net(torch.randn(3, 4)).sum().backward()
    opt.step()
    assert _fused_adam(opt) is opt  # never drops existing optimiser state


def test_estimator_shift_measures_how_far_an_update_moves_the_policy_input(make_runner) -> None:
    runner: LaloRunner = make_runner()
    runner.learn(1)
    alg = runner.alg
    probe = alg._estimator_probe()
    hist, target, before, _ = probe
    assert hist.shape[0] <= alg.SHIFT_PROBE and target.shape == (hist.shape[0], 4)
    shift = alg._estimator_shift(probe)
    assert shift["shift_vel"] == 0.0 and shift["shift_latent"] == 0.0  # nothing changed
    # the rollout MSE is the pre-update estimate's error on the probe samples, per component
    for i, k in ((0, "vx"), (1, "vy"), (3, "height")):
        assert shift[f"rollout_{k}_mse"] == pytest.approx(float((before[:, i] - target[:, i]).square().mean()), rel=1e-5)
    with torch.no_grad():
        alg.estimator.policy_encoder.mlp[-1].bias.add_(0.1)  # every output the policy reads moves by 0.1
    shift = alg._estimator_shift(probe)
    assert shift["shift_vel"] == pytest.approx(0.1 * 3**0.5, rel=1e-4) and shift["shift_latent"] > 0
    assert shift["shift_latent_trained"] == 0.0  # the trained encoder did not move
    with torch.no_grad():
        alg.estimator.source.mlp[-1].bias.add_(0.5)
    moved = alg._estimator_shift(probe)
    assert moved["shift_latent_trained"] > 0 and moved["shift_latent"] == shift["shift_latent"]
    assert shift["rollout_vx_mse"] == pytest.approx(float((before[:, 0] - target[:, 0]).square().mean()), rel=1e-5)
    stats = alg.estimator_stats
    assert stats["shift_vel"] > 0 and 0 <= stats["shift_latent"] <= 2  # the last update's, logged as Estimator/*


def test_each_update_moves_the_policy_copy_tau_of_the_way(make_runner) -> None:
    """agent.estimator.policy_tau: after every PPO update the estimator the policy reads is
    copy + tau x (trained - copy), weights and normaliser statistics alike."""
    runner: LaloRunner = make_runner()
    est = runner.alg.estimator
    tau = est.cfg.policy_tau
    assert 0 < tau < 1  # the default
    c0 = [p.detach().clone() for p in est.policy_source.parameters()]
    m0 = est.policy_source.normalizer._mean.clone()
    runner.learn(1)
    for old, new, trained in zip(c0, est.policy_source.parameters(), est.source.parameters()):
        torch.testing.assert_close(new, old + tau * (trained - old), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(est.policy_source.normalizer._mean, m0 + tau * (est.source.normalizer._mean - m0))
