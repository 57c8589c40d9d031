"""The §IV-B ablation variants (conf/variant/*.yaml) differ only in the joint offset, the kinematic
reference and the base-height weight; nothing of IK(z_b*) reaches a fixed-offset env, nothing of the
reference reaches the env without one (the IK table / the reference are made to raise when used)."""
from __future__ import annotations

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import lalo
from lalo.cli.train import CONF_DIR
from lalo.env.config import EnvConfigError
from lalo.env.reference import GaitReference
from lalo.env.rewards import REFERENCE_TERMS, RewardManager
from lalo.kinematics.leg_ik import LegKinematics
from lalo.kinematics.offset import HeightOffsetTable

VARIANTS = ("lalo", "fixed_offset_ref", "fixed_offset_no_ref")
N = 2


def _cfg(variant: str, *overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=[f"variant={variant}", *overrides])


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _diff(a, b) -> set[str]:
    fa, fb = (_flat(OmegaConf.to_container(c, resolve=True)) for c in (a, b))
    return {k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k)}


def test_each_variant_config():
    ours, fixed_ref, base = (_cfg(v) for v in VARIANTS)
    assert (ours.env.actions.offset, fixed_ref.env.actions.offset, base.env.actions.offset) == ("ik", "fixed", "fixed")
    assert [c.env.reference.enabled for c in (ours, fixed_ref, base)] == [True, True, False]
    for c in (ours, fixed_ref):
        assert all(c.reward.terms[t].enabled for t in REFERENCE_TERMS)
    assert not any(base.reward.terms[t].enabled for t in REFERENCE_TERMS)
    # the base-height weight is a recorded per-variant value, applied to the Table II row
    table_ii = yaml.safe_load(open(f"{CONF_DIR}/reward/lalo.yaml"))["terms"]["base_height_tracking"]["weight"]
    for c in (ours, fixed_ref, base):
        assert c.reward.terms.base_height_tracking.weight == c.variant.base_height_weight
    assert ours.variant.base_height_weight == table_ii  # "Ours" trains with Table II as printed
    tuned = _cfg("fixed_offset_ref", "variant.base_height_weight=4.0")
    assert tuned.reward.terms.base_height_tracking.weight == 4.0


def test_variants_differ_only_in_offset_reference_and_base_height_weight():
    """§IV-B: "same policy architecture, training procedure and domain randomization, differ only in the
    formulation of the joint offset and the use of kinematics-based reference trajectories"."""
    ours, fixed_ref, base = (_cfg(v) for v in VARIANTS)
    weight = {"variant.base_height_weight", "reward.terms.base_height_tracking.weight"}
    named = {"variant.name", "run_name"}
    assert _diff(ours, fixed_ref) - weight == named | {"env.actions.offset"}
    reference = {"env.reference.enabled"} | {f"reward.terms.{t}.enabled" for t in REFERENCE_TERMS}
    assert _diff(fixed_ref, base) - weight == named | reference


def _variant_env(variant: str, **env_overrides):
    """The env of a variant as lalo-train builds it (config, reward, randomization), small and on the CPU."""
    cfg = _cfg(variant)
    env_cfg = OmegaConf.to_container(cfg.env, resolve=True)
    env_cfg["sim"] = {**env_cfg["sim"], "num_worlds": N, "device": "cpu"}
    env_cfg["seed"] = 4
    env_cfg["reward"] = OmegaConf.to_container(cfg.reward, resolve=True)
    env_cfg["randomization"] = OmegaConf.to_container(cfg.randomization, resolve=True)
    env_cfg["terminations"] = {**env_cfg["terminations"], "episode_length_s": 0.06}  # resets within the test
    env_cfg["commands"] = {**env_cfg["commands"], "resample_interval_s": [0.03, 0.05],
                           "mode_probs": {"walk": 0.0, "stand": 0.0, "squat": 1.0}, "squat_height": [0.6, 0.7]}
    # deep squats only: IK(z*) is 3-4 rad (L1 over the legs) from the default pose
    for k, v in env_overrides.items():
        env_cfg[k] = {**env_cfg.get(k, {}), **v}
    return lalo.make_env(env_cfg)


def _forbid(monkeypatch, *what: tuple[type, str]) -> None:
    def poisoned(*args, **kwargs):
        raise AssertionError("a variant without it used it")

    for cls, name in what:
        monkeypatch.setattr(cls, name, poisoned)


def _run_and_check_fixed_offset(env) -> None:
    default_legs = env.default_pos[env.leg_ids]
    resets = 0
    for k in range(10):
        a = 0.3 * torch.randn(N, 12, generator=torch.Generator().manual_seed(k))
        obs, rew, dones, _ = env.step(a)
        assert torch.isfinite(rew).all() and all(torch.isfinite(v).all() for v in obs.values())
        # PD targets: the default pose + residuals, whatever z_b* is
        want = default_legs + env.cfg.actions.scale * a.clamp(-10, 10)
        torch.testing.assert_close(env.q_target[:, env.leg_ids], want)
        if dones.any():  # reset worlds start in the default pose at its own height, not in q_off(z_b*)
            resets += 1
            q = env.joint_pos[dones][:, env.leg_ids]
            torch.testing.assert_close(q, default_legs.expand_as(q))
            z = env.sim.qpos[dones, 2]
            torch.testing.assert_close(z, torch.full_like(z, env.robot.default_base_height + env.RESET_CLEARANCE))
    assert resets > 0
    # the stand-still row holds the default pose, as every other offset-relative row
    state = env._reward_state(None if not env.cfg.reference.enabled else env.reference.compute(env.commands.command),
                              env._leg_nominal)
    torch.testing.assert_close(state.leg_stand, default_legs.expand(N, -1))
    torch.testing.assert_close(state.leg_nominal, default_legs.expand(N, -1))
    # policy.json: the offset table is the default pose at every height, no IK nodes
    meta = env.metadata()
    assert meta["offset"] == "fixed" and meta["offset_nodes"] is None
    assert torch.allclose(torch.tensor(meta["offset_table"]["q_leg"]), default_legs.expand(64, -1))


def test_no_ik_reaches_the_fixed_offset_variant(monkeypatch):
    HeightOffsetTable.from_robot()  # built (memoised) before its evaluation is forbidden
    _forbid(monkeypatch, (HeightOffsetTable, "__call__"))
    env = _variant_env("fixed_offset_ref")
    assert (env.commands.command[:, 3] <= 0.7).all()
    _run_and_check_fixed_offset(env)


def test_no_ik_and_no_reference_reach_the_baseline(monkeypatch):
    HeightOffsetTable.from_robot()
    _forbid(monkeypatch, (HeightOffsetTable, "__call__"), (GaitReference, "compute"), (GaitReference, "update"),
            (LegKinematics, "ik"))
    env = _variant_env("fixed_offset_no_ref")
    assert not set(REFERENCE_TERMS) & set(env.rewards.active_terms)
    phase0 = env.reference.phase.clone()
    _run_and_check_fixed_offset(env)
    assert not torch.equal(env.reference.phase, phase0)  # the phase clock of the observation still runs


def test_the_poisoning_is_seen_where_the_variant_uses_it(monkeypatch):
    """The same poisoning breaks the variants that use IK(z*) / the reference (the tests above can fail)."""
    HeightOffsetTable.from_robot()
    with monkeypatch.context() as m:
        _forbid(m, (HeightOffsetTable, "__call__"))
        with pytest.raises(AssertionError, match="used it"):
            _variant_env("lalo")
    env = _variant_env("fixed_offset_ref")
    _forbid(monkeypatch, (GaitReference, "update"))
    with pytest.raises(AssertionError, match="used it"):
        env.step(torch.zeros(N, 12))


def test_reference_terms_without_a_reference_are_named():
    from lalo.env.config import env_config_from_dict
    from lalo.env.env import _check_variant
    from lalo.env.rewards import load_config

    rewards = RewardManager.from_config(load_config(), dt=0.01)
    with pytest.raises(EnvConfigError, match="feet_contact_consistency"):
        _check_variant(env_config_from_dict({"reference": {"enabled": False}}), rewards)
    _check_variant(env_config_from_dict({"reference": {"enabled": True}}), rewards)


def test_base_height_probe_of_the_fixed_offset_variants():
    """The static probe of docs/ablation.md: at the default pose's height the default-pose stand-still costs nothing;
    deep squats cost more than the height row's gate pays at Table II's weight (w_h = 2)."""
    from lalo.eval.ablation import base_height_probe

    rows = {round(r["z"], 3): r for r in base_height_probe((0.6, 0.65, 0.8, 0.891))}
    assert rows[0.891]["D"] < 0.01
    assert rows[0.6]["D"] > rows[0.65]["D"] > rows[0.8]["D"] > 1.0
    assert rows[0.65]["w_h_min"] == pytest.approx(3.0 * rows[0.65]["D"] / (1 - torch.exp(torch.tensor(-0.5)).item()))
    assert rows[0.65]["stand_still_per_s"] > rows[0.65]["height_gain_per_s"]  # w_h = 2 does not pay for the squat
