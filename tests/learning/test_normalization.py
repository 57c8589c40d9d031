"""The critic's and the estimator target's normalizers pass the pre-scaled frame fields (Table III parameters, rho)
through: a column that was 0 while every world sat at curriculum level 0 has a running std of ~0, and rsl-rl's
normalizer would multiply its first non-zero values by up to 1 / eps = 100."""
import pytest
import torch
from rsl_rl.modules import EmpiricalNormalization

from lalo.frames import Field, FrameLayout, frame_layouts
from lalo.learning.normalization import PrescaledPassThrough, pass_prescaled_through, prescaled_mask
from lalo.learning.runner import LaloRunner, default_train_cfg


def _trained(norm, x):
    norm.train()
    norm.update(x)
    return norm


def test_a_column_that_was_zero_is_not_amplified():
    """The push columns of 2026-12-25: 0 for 1.7e7 samples, then a push at level 0.25."""
    zeros = torch.zeros(4096, 3)
    zeros[:, 0] = torch.randn(4096)  # a normal column
    plain = _trained(EmpiricalNormalization(3), zeros)
    ours = _trained(PrescaledPassThrough(3, torch.tensor([False, True, True])), zeros)
    push = torch.tensor([[0.5, 0.25, -0.25]])
    assert plain(push)[0, 1:].abs().min() > 20  # 0.25 / (0 + 1e-2)
    assert torch.equal(ours(push)[0, 1:], push[0, 1:])
    assert torch.allclose(ours(push)[0, 0], plain(push)[0, 0])
    assert set(ours.state_dict()) == set(plain.state_dict())  # checkpoints stay rsl-rl's


def test_the_real_critic_frame_marks_the_table_iii_columns_and_rho():
    frames = frame_layouts(27, 12, [f"p{i}" for i in range(52)])
    critic = frames["critic"]
    mask = prescaled_mask(frames, ["critic"], {"critic": critic.dim})
    sl = critic.slice("randomization")
    assert int(mask.sum()) == 53 and bool(mask[sl].all()) and bool(mask[critic.slice("rho")].all())
    assert not bool(mask[: sl.start].any())
    # the actor's input (policy frame + the estimator's outputs) has none
    assert not bool(prescaled_mask(frames, ["policy", "estimate"], {"policy": 78, "estimate": 36}).any())
    with pytest.raises(ValueError, match="139"):
        prescaled_mask(frames, ["critic"], {"critic": 140})


def test_replacing_keeps_the_statistics():
    norm = _trained(EmpiricalNormalization(4), torch.randn(64, 4) * 3 + 1)
    owner = torch.nn.Module()
    owner.norm = norm
    assert not pass_prescaled_through(owner, "norm", torch.zeros(4, dtype=torch.bool))
    assert pass_prescaled_through(owner, "norm", torch.tensor([False, False, True, True]))
    assert isinstance(owner.norm, PrescaledPassThrough)
    assert torch.equal(owner.norm._std, norm._std) and int(owner.norm.count) == 64


@pytest.fixture
def framed_env(make_env):
    """The toy env with frame layouts whose privileged tail is marked pre-scaled, as the real env's Table III."""

    class FramedToyEnv(make_env):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            obs = self.get_observations()
            priv = Field("priv", self.priv_dim, "-", "toy privileged features", prescaled=True)
            rest = {g: obs[g].shape[-1] - self.priv_dim for g in ("critic", "successor")}
            self.frames = {g: FrameLayout(g, (Field("rest", rest[g], "-", "-"), priv)) for g in rest}

    return FramedToyEnv


@pytest.mark.parametrize("raw", [True, False])
def test_the_runner_builds_them_and_its_checkpoints_load_either_way(tmp_path, framed_env, raw):
    torch.manual_seed(0)
    env = framed_env(num_envs=8, max_episode_length=20)
    cfg = default_train_cfg(num_steps_per_env=4, save_interval=100, console="none")
    cfg["critic"]["raw_prescaled_fields"] = raw
    cfg["algorithm"]["estimator_cfg"]["raw_prescaled_fields"] = raw
    r = LaloRunner(env, cfg, log_dir=str(tmp_path), device="cpu")
    kind = PrescaledPassThrough if raw else EmpiricalNormalization
    assert type(r.alg.critic.obs_normalizer) is kind and type(r.alg.estimator.target.normalizer) is kind
    # the actor (agent.actor.raw_prescaled_fields, default true) passes the estimator's unit-norm latent through
    assert type(r.alg.actor.obs_normalizer) is PrescaledPassThrough
    latent_cols = r.alg.actor_raw_columns()
    assert sum(latent_cols) == r.alg.estimator.cfg.latent_dim and latent_cols[-1] and not latent_cols[0]
    r.learn(2)
    p = env.priv_dim
    x = torch.randn(3, env.get_observations()["critic"].shape[-1]) * 5
    out = r.alg.critic.obs_normalizer(x)
    assert torch.equal(out[:, -p:], x[:, -p:]) == raw
    path = r.save(str(tmp_path / "ck.pt"))
    cfg2 = default_train_cfg(num_steps_per_env=4, save_interval=100, console="none")
    cfg2["critic"]["raw_prescaled_fields"] = not raw
    r2 = LaloRunner(framed_env(num_envs=8, max_episode_length=20), cfg2, log_dir=str(tmp_path / "b"), device="cpu")
    r2.load(path)  # strict: the same keys
    assert torch.equal(r2.alg.critic.obs_normalizer._std, r.alg.critic.obs_normalizer._std)


def test_critic_input_check_sees_the_amplification(tmp_path):
    """experiments/critic_input_check.py on a critic whose Table III columns never varied (std 0): a level-0.25
    world enters at 0.25 / 1e-2 = 25 through rsl-rl's normalizer, and moves the value more than passed through."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "critic_input_check", Path(__file__).resolve().parents[2] / "experiments" / "critic_input_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    torch.manual_seed(0)
    critic = frame_layouts(27, 12, [f"p{i}" for i in range(52)])["critic"]
    mlp = torch.nn.Sequential(torch.nn.Linear(critic.dim, 64), torch.nn.ELU(), torch.nn.Linear(64, 1))
    std = torch.ones(1, critic.dim)
    std[0, critic.slice("randomization")] = 0.0
    sd = {"obs_normalizer._mean": torch.zeros(1, critic.dim), "obs_normalizer._std": std,
          **{f"mlp.{k}": v for k, v in mlp.state_dict().items()}}
    torch.save({"critic_state_dict": sd}, tmp_path / "ck.pt")
    r = mod.check(str(tmp_path / "ck.pt"), level=0.25)
    assert r["tiny_std_columns"] == 52 and abs(r["max_input_rsl_rl"] - 100.0) < 1e-3   # push_active: 1 / 1e-2
    assert r["dvalue_rsl_rl"] > 5 * r["dvalue_passed_through"]


def test_an_actor_loads_with_the_columns_it_was_trained_with(tmp_path, framed_env):
    """The columns an actor passed through travel with its checkpoint: a checkpoint from before they did
    (2026-12-25; no ``actor_raw_columns``) loads with every column normalised, as it was trained, and so does its
    export; a new one passes the latent through whatever the loading run's config says."""
    from lalo.learning.export import make_deployable_policy

    torch.manual_seed(0)
    cfg = default_train_cfg(num_steps_per_env=4, save_interval=100, console="none")
    r = LaloRunner(framed_env(num_envs=8, max_episode_length=20), cfg, log_dir=str(tmp_path), device="cpu")
    r.learn(2)
    path = r.save(str(tmp_path / "new.pt"))
    old = torch.load(path, weights_only=False)
    del old["actor_raw_columns"]
    torch.save(old, tmp_path / "old.pt")
    x = torch.randn(5, r.alg.actor.obs_dim)
    for name, raw in (("new.pt", True), ("old.pt", False)):
        off = default_train_cfg(num_steps_per_env=4, save_interval=100, console="none")
        off["actor"]["raw_prescaled_fields"] = False  # the loading run's setting does not decide
        r2 = LaloRunner(framed_env(num_envs=8, max_episode_length=20), off, log_dir=str(tmp_path / name[:3]), device="cpu")
        r2.load(str(tmp_path / name))
        assert any(r2.alg.actor_raw_columns()) == raw, name
        norm = r2.alg.actor.obs_normalizer
        plain = (x - norm._mean) / (norm._std + norm.eps)
        assert torch.equal(norm(x), plain) != raw, name
        exported = make_deployable_policy(r2).actor_normalizer
        torch.testing.assert_close(exported(x), norm(x))
