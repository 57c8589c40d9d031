"""Unit tests for the Table II reward terms and the RewardManager (CPU, < 10 s)."""

from __future__ import annotations

import inspect
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import yaml

from lalo.env.reward_state import RewardState
from lalo.env.rewards import REGISTRY, RewardConfigError, RewardManager
import lalo.env.rewards as R

REPO = Path(__file__).resolve().parents[2]
YAML_PATH = REPO / "conf" / "reward" / "lalo.yaml"
DT = 0.01

# Table II, in the table's order: term -> weight (independent of the YAML, to check it).
TABLE_II = {
    "lin_vel_tracking": 1.2,
    "ang_vel_tracking": 1.1,
    "base_height_tracking": 2.0,
    "low_speed_consistency": 0.2,
    "orientation": 1.0,
    "velocity_mismatch": 0.5,
    "base_acceleration": 0.2,
    "feet_contact_consistency": 1.2,
    "joint_imitation": 1.0,
    "foot_height_tracking": 1.0,
    "foot_slip": -0.25,
    "foot_stumble": -1.5,
    "contact_force": -0.005,
    "contact_momentum": -0.005,
    "hip_deviation": 0.5,
    "action_smoothness": -0.02,
    "torque": -1e-5,
    "joint_vel": -1e-4,
    "joint_acc": -1e-7,
    "joint_vel_limit": -0.1,
    "torque_limit": -0.1,
    "joint_pos_limit": -2.0,
    "stand_still": -3.0,
    "collision": -1.0,
}

# Documented range of each raw term (lo, hi), checked on random states.
RANGES = {
    "lin_vel_tracking": (0, 1), "ang_vel_tracking": (0, 1), "base_height_tracking": (0, 1),
    "low_speed_consistency": (-2, 1.2), "orientation": (0, 1), "velocity_mismatch": (0, 1),
    "base_acceleration": (0, 1), "feet_contact_consistency": (-0.5, 1),
    "joint_imitation": (0, 1), "foot_height_tracking": (0, 2), "foot_slip": (0, math.inf),
    "foot_stumble": (0, 1), "contact_force": (0, math.inf), "contact_momentum": (0, math.inf),
    "hip_deviation": (-math.inf, 1), "action_smoothness": (0, math.inf),
    "torque": (0, math.inf), "joint_vel": (0, math.inf), "joint_acc": (0, math.inf),
    "joint_vel_limit": (0, math.inf), "torque_limit": (0, math.inf),
    "joint_pos_limit": (0, math.inf), "stand_still": (0, math.inf), "collision": (0, math.inf),
}


def random_state(n: int = 64, seed: int = 0) -> RewardState:
    return RewardState.random(n, generator=torch.Generator().manual_seed(seed))


def neutral_state(n: int = 1) -> RewardState:
    """Upright, perfectly tracking, still robot at its nominal pose; feet in stance on ground."""
    s = random_state(n)
    z = lambda *shape: torch.zeros(*shape)  # noqa: E731
    q = z(n, 27)
    q[:, :12] = s.leg_nominal
    force = z(n, 2, 3)
    force[..., 2] = 300.0
    return replace(
        s,
        command=torch.tensor([[0.0, 0.0, 0.0, 0.8]]).expand(n, 4).clone(),
        base_lin_vel=z(n, 3), base_ang_vel=z(n, 3),
        projected_gravity=torch.tensor([[0.0, 0.0, -1.0]]).expand(n, 3).clone(),
        base_height=torch.full((n,), 0.8), root_vel_delta=z(n, 3),
        joint_pos=q, joint_vel=z(n, 27), joint_vel_prev=z(n, 27), joint_torque=z(n, 27),
        leg_stand=s.leg_nominal.clone(), leg_ref=s.leg_nominal.clone(),
        stance_mask=torch.ones(n, 2, dtype=torch.bool), foot_force=force, foot_vel=z(n, 2, 3),
        foot_height=z(n, 2), foot_height_ref=z(n, 2),
        actions=z(n, 12), last_actions=z(n, 12), last_last_actions=z(n, 12),
        undesired_contacts=z(n), stand_still=torch.zeros(n, dtype=torch.bool),
    )


def val(name: str, s: RewardState, **kw) -> float:
    out = REGISTRY[name](s, **kw)
    assert out.shape == (s.num_envs,)
    return float(out[0])


# ------------------------------------------------------------------------------------------
# state
# ------------------------------------------------------------------------------------------
def test_random_state_is_valid_and_reproducible() -> None:
    a, b = random_state(32, seed=3), random_state(32, seed=3)
    a.check()
    assert torch.equal(a.joint_pos, b.joint_pos) and torch.equal(a.foot_force, b.foot_force)
    assert not a.stand_still.any() or (a.command[a.stand_still, :3] == 0).all()


def test_check_rejects_bad_shape() -> None:
    s = replace(random_state(4), base_height=torch.zeros(4, 1))
    with pytest.raises(ValueError, match="base_height"):
        s.check()


# ------------------------------------------------------------------------------------------
# every term: shape, dtype, finiteness, range, weight sign
# ------------------------------------------------------------------------------------------
OURS = ("vel_tracking_hard",)  # registered after Table II, off in conf/reward/lalo.yaml


def test_registry_is_table_ii_in_order() -> None:
    assert list(REGISTRY) == [*TABLE_II, *OURS]
    assert len(TABLE_II) == 24


def test_vel_tracking_hard_pays_the_last_cm_per_second() -> None:
    s = random_state(3)
    s.command[:] = torch.tensor([0.15, 0.0, 0.0, 0.85])
    s.base_lin_vel[:] = 0.0
    s.base_ang_vel[:] = 0.0
    s.base_lin_vel[1, 0] = 0.15  # on target
    s.base_lin_vel[2, 0] = 0.10  # 5 cm/s short
    r = REGISTRY["vel_tracking_hard"](s)
    assert r[1] == pytest.approx(1.0)
    assert r[0] == pytest.approx(0.5 * (math.exp(-1.5) + 1.0) - 0.2 * 0.15, rel=1e-5)
    assert r[0] < r[2] < r[1]


@pytest.mark.parametrize("name", list(TABLE_II))
def test_term_shape_and_range(name: str) -> None:
    s = random_state(256)
    out = REGISTRY[name](s)
    assert out.shape == (256,) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    lo, hi = RANGES[name]
    assert (out >= lo - 1e-6).all() and (out <= hi + 1e-6).all(), (out.min(), out.max())


def test_neutral_state_maximises_rewards_and_zeroes_penalties() -> None:
    s = neutral_state(3)
    _, terms = RewardManager(
        {k: {"weight": w} for k, w in TABLE_II.items()}, dt=DT, scale_by_dt=False
    ).compute(s)
    for name, w in TABLE_II.items():
        raw = terms[name] / w
        if name in ("low_speed_consistency", "foot_height_tracking"):
            assert torch.allclose(raw, torch.zeros(3)), name  # gated off / no swing foot
        elif w > 0:
            assert torch.allclose(raw, torch.ones(3)), name
        else:
            assert torch.allclose(raw, torch.zeros(3)), name


# ------------------------------------------------------------------------------------------
# hand-computed values, one test per row
# ------------------------------------------------------------------------------------------
def test_lin_vel_tracking() -> None:
    s = neutral_state()
    s.command[:, :2] = torch.tensor([0.5, 0.0])
    assert val("lin_vel_tracking", s) == pytest.approx(math.exp(-4 * 0.25))
    s.base_lin_vel[:, :2] = torch.tensor([0.2, 0.4])  # error (0.3, -0.4), |e|^2 = 0.25
    assert val("lin_vel_tracking", s) == pytest.approx(math.exp(-1.0))
    assert val("lin_vel_tracking", s, sigma=2.0) == pytest.approx(math.exp(-0.5))


def test_ang_vel_tracking() -> None:
    s = neutral_state()
    s.base_ang_vel[:, 2] = -0.5
    s.base_ang_vel[:, 0] = 3.0  # roll rate is not tracked here
    assert val("ang_vel_tracking", s) == pytest.approx(math.exp(-1.0))


def test_base_height_tracking() -> None:
    s = neutral_state()
    s.base_height[:] = 0.78  # command 0.8
    assert val("base_height_tracking", s) == pytest.approx(math.exp(-50 * 0.02), rel=1e-5)


@pytest.mark.parametrize(
    ("cmd", "v", "expected"),
    [(0.05, 0.3, 0.0), (1.0, 0.3, -1.0), (1.0, 1.0, 1.2), (1.0, 1.5, 0.0), (1.0, -1.0, -2.0),
     (-1.0, -1.1, 1.2), (-0.5, 0.5, -2.0), (0.5, 0.0, -2.0)],
)
def test_low_speed_consistency(cmd: float, v: float, expected: float) -> None:
    s = neutral_state()
    s.command[:, 0], s.base_lin_vel[:, 0] = cmd, v
    assert val("low_speed_consistency", s) == pytest.approx(expected)


def test_orientation() -> None:
    s = neutral_state()
    s.projected_gravity[:] = torch.tensor([0.06, 0.08, -(1 - 0.01) ** 0.5])
    assert val("orientation", s) == pytest.approx(math.exp(-1.0), rel=1e-5)


def test_velocity_mismatch() -> None:
    s = neutral_state()
    s.base_lin_vel[:, 2] = 0.1 ** 0.5
    s.base_ang_vel[:, :2] = torch.tensor([0.12, 0.16])  # |w_xy| = 0.2
    expected = 0.5 * (math.exp(-1.0) + math.exp(-1.0))
    assert val("velocity_mismatch", s) == pytest.approx(expected, rel=1e-5)


def test_base_acceleration() -> None:
    s = neutral_state()
    s.root_vel_delta[:] = torch.tensor([0.3, 0.0, 0.4])
    assert val("base_acceleration", s) == pytest.approx(math.exp(-0.5))


def test_feet_contact_consistency() -> None:
    s = neutral_state()
    assert val("feet_contact_consistency", s) == pytest.approx(1.0)  # both in stance, loaded
    s.foot_force[:, 1, 2] = 4.0  # right unloaded (< 5 N) while its reference is stance
    assert val("feet_contact_consistency", s) == pytest.approx(0.5 * (1 - 0.5))
    s.stance_mask[:] = torch.tensor([False, True])  # left loaded in swing, right unloaded in stance
    assert val("feet_contact_consistency", s) == pytest.approx(-0.5)
    assert val("feet_contact_consistency", s, force_threshold=3.0) == pytest.approx(0.25)


def test_joint_imitation() -> None:
    s = neutral_state()
    s.leg_ref[:, 3] += 0.3
    s.leg_ref[:, 9] -= 0.4  # ||q - q_ref|| = 0.5
    assert val("joint_imitation", s) == pytest.approx(math.exp(-1.0), rel=1e-5)
    s.joint_pos[:, 20] = 1.0  # arms are not part of the reference
    assert val("joint_imitation", s) == pytest.approx(math.exp(-1.0), rel=1e-5)


def test_foot_height_tracking() -> None:
    s = neutral_state()
    s.stance_mask[:] = False
    s.foot_height_ref[:] = torch.tensor([0.05, 0.05])
    s.foot_height[:] = torch.tensor([0.045, 0.070])  # left within 8 mm, right 2 cm too high
    assert val("foot_height_tracking", s) == pytest.approx(1.0)  # printed formula would give 2
    s.foot_height[:, 1] = 0.055
    assert val("foot_height_tracking", s) == pytest.approx(2.0)
    s.stance_mask[:, 0] = True  # stance feet do not count
    assert val("foot_height_tracking", s) == pytest.approx(1.0)


def test_foot_slip() -> None:
    s = neutral_state()
    s.foot_vel[:, 0] = torch.tensor([0.3, 0.4, -1.0])  # loaded left foot slides 0.5 m/s
    s.foot_vel[:, 1] = torch.tensor([2.0, 0.0, 0.0])
    s.foot_force[:, 1, 2] = 0.5  # right foot in the air (<= 1 N): no slip
    assert val("foot_slip", s) == pytest.approx(0.5)


def test_foot_stumble() -> None:
    s = neutral_state()
    s.foot_force[:, 0] = torch.tensor([20.0, 0.0, 10.0])
    assert val("foot_stumble", s) == 0.0
    s.foot_force[:, 1] = torch.tensor([24.0, 18.0, 10.0])  # |F_xy| = 30 = 3 |F_z|: not >
    assert val("foot_stumble", s) == 0.0
    s.foot_force[:, 0] = torch.tensor([0.0, -40.0, 10.0])
    assert val("foot_stumble", s) == 1.0
    s.foot_force[:, 1] = torch.tensor([0.0, -40.0, 10.0])  # both stumble: still 1
    assert val("foot_stumble", s) == 1.0


def test_contact_force() -> None:
    s = neutral_state()
    s.foot_force[:, 0] = torch.tensor([0.0, 360.0, 480.0])  # ||F|| = 600
    assert val("contact_force", s, max_force=550.0) == pytest.approx(50.0)
    assert val("contact_force", s, max_force=700.0) == 0.0
    # the default F_max lies above the weight of the robot with the paper's +15 kg on one foot
    s.foot_force[:, 0] = torch.tensor([0.0, 0.0, (74.0 + 15.0) * 9.81])
    s.foot_force[:, 1] = 0.0
    assert val("contact_force", s) == 0.0


def test_contact_momentum_is_a_non_negative_impact_measure() -> None:
    s = neutral_state()
    s.foot_force[:, :, 2] = torch.tensor([150.0, 150.0])
    s.foot_vel[:, 0, 2] = -0.5  # landing: 0.5 * (150 - 50) = 50
    s.foot_vel[:, 1, 2] = +0.5  # lifting: 0
    assert val("contact_momentum", s) == pytest.approx(50.0)
    assert (R.contact_momentum(random_state(512)) >= 0).all()
    total, _ = RewardManager({"contact_momentum": {"weight": -0.005}}, dt=DT).compute(s)
    assert float(total[0]) < 0  # penalised, not rewarded


def test_hip_deviation() -> None:
    s = neutral_state()
    assert val("hip_deviation", s) == pytest.approx(1.0)
    s.joint_pos[:, 0] += 0.15  # left hip roll 0.05 past the dead band
    s.joint_pos[:, 8] -= 0.05  # right hip yaw inside the dead band
    expected = math.exp(-50 * 0.05) - 0.01 * math.hypot(0.15, 0.05)
    assert val("hip_deviation", s) == pytest.approx(expected, rel=1e-5)
    s2 = neutral_state()
    s2.joint_pos[:, 3] += 0.5  # knee: only the norm part
    assert val("hip_deviation", s2) == pytest.approx(1.0 - 0.005, rel=1e-6)


def test_action_smoothness() -> None:
    s = neutral_state()
    s.actions[:, 0] = 1.0  # first diff 1, second diff 1
    s.last_actions[:, 1], s.last_last_actions[:, 1] = 1.0, 2.0  # linear ramp: 1 + 0
    assert val("action_smoothness", s) == pytest.approx(1 + 1 + 1 + 0)


@pytest.mark.parametrize(
    ("name", "field"), [("torque", "joint_torque"), ("joint_vel", "joint_vel")]
)
def test_squared_regularisers_legs_vs_all(name: str, field: str) -> None:
    s = neutral_state()
    getattr(s, field)[:, 0] = 2.0  # leg
    getattr(s, field)[:, 20] = 3.0  # arm
    assert val(name, s) == pytest.approx(4.0)
    assert val(name, s, joints="all") == pytest.approx(13.0)


def test_joint_acc() -> None:
    s = neutral_state()
    s.joint_vel[:, 4], s.joint_vel_prev[:, 4] = 1.02, 1.0  # 2 rad/s^2 over dt = 0.01
    s.joint_vel[:, 15] = 5.0  # arm ignored by default
    assert val("joint_acc", s) == pytest.approx(4.0, rel=1e-3)
    assert val("joint_acc", s, joints="all") == pytest.approx(4.0 + 500.0 ** 2, rel=1e-3)


def test_joint_vel_limit() -> None:
    s = neutral_state()
    s.joint_vel[:, 1] = -12.0  # limit 12 -> soft 10.8
    s.joint_vel[:, 2] = 10.0
    assert val("joint_vel_limit", s) == pytest.approx(1.2, rel=1e-5)
    assert val("joint_vel_limit", s, soft_ratio=1.0) == pytest.approx(0.0)


def test_torque_limit() -> None:
    s = neutral_state()
    s.joint_torque[:, 3] = 150.0  # limit 150 -> soft 135
    s.joint_torque[:, 25] = 1000.0  # arm ignored by default
    assert val("torque_limit", s) == pytest.approx(15.0)
    assert val("torque_limit", s, joints="all") == pytest.approx(15.0 + 865.0)


def test_joint_pos_limit() -> None:
    s = neutral_state()
    s.joint_pos[:, 0] = 0.885  # hip roll limit +-0.785
    s.joint_pos[:, 3] = -0.05  # knee limit [0, 2.391]
    assert val("joint_pos_limit", s) == pytest.approx(0.15, rel=1e-5)
    s.joint_pos[:, 3] = 1.0  # back to nominal (inside the shrunk knee range too)
    s.joint_pos[:, 0] = 0.5  # soft 0.5 -> +-0.3925
    assert val("joint_pos_limit", s, soft_ratio=0.5) == pytest.approx(0.1075, rel=1e-4)


def test_stand_still_gate() -> None:
    s = neutral_state()
    s.joint_pos[:, 1] += 0.2  # deviation from the stand pose
    assert val("stand_still", s) == 0.0  # walking mode
    s.stand_still[:] = True
    assert val("stand_still", s) == pytest.approx(0.2)  # at commanded height (0.8)
    s.base_height[:] = 0.75  # still moving to the commanded height: gated off
    assert val("stand_still", s) == 0.0
    assert val("stand_still", s, height_tolerance=None) == pytest.approx(0.2)
    s2 = neutral_state()
    s2.stand_still[:] = True
    assert val("stand_still", s2) == 0.0  # good height tracking at the stand pose costs nothing


def test_collision() -> None:
    s = neutral_state()
    s.undesired_contacts[:] = 2
    assert val("collision", s) == 2.0
    s = replace(s, undesired_contacts=torch.tensor([3]))  # integer counts work too
    assert val("collision", s) == 3.0


# ------------------------------------------------------------------------------------------
# manager
# ------------------------------------------------------------------------------------------
def test_unknown_term_error_suggests_close_match() -> None:
    msg = r"unknown reward term 'foot_slipp'.*did you mean 'foot_slip'"
    with pytest.raises(ValueError, match=msg):
        RewardManager({"foot_slipp": {"weight": -1.0}}, dt=DT)
    with pytest.raises(RewardConfigError, match="Known terms: lin_vel_tracking"):
        RewardManager({"zzz": {"weight": 1.0}}, dt=DT)


def test_unknown_param_error_names_term_and_param() -> None:
    msg = r"'foot_slip'.*unknown parameter 'force_treshold'.*did you mean 'force_threshold'"
    with pytest.raises(ValueError, match=msg):
        RewardManager({"foot_slip": {"weight": -0.25, "force_treshold": 1.0}}, dt=DT)
    with pytest.raises(ValueError, match=r"'collision'.*unknown parameter 'sigma'.*takes none"):
        RewardManager({"collision": {"weight": -1.0, "sigma": 1.0}}, dt=DT)


def test_unknown_param_is_caught_even_when_disabled() -> None:
    with pytest.raises(ValueError, match="tolerence"):
        RewardManager(
            {"foot_height_tracking": {"weight": 1.0, "enabled": False, "tolerence": 1.0}}, dt=DT
        )


@pytest.mark.parametrize("weight", [float("nan"), float("inf"), "1e-5", True, None, [1.0]])
def test_weight_must_be_finite_number(weight: object) -> None:
    with pytest.raises(ValueError, match="weight must be a finite number"):
        RewardManager({"torque": {"weight": weight}}, dt=DT)


def test_other_config_errors() -> None:
    with pytest.raises(ValueError, match="missing 'weight'"):
        RewardManager({"torque": {"joints": "legs"}}, dt=DT)
    with pytest.raises(ValueError, match=r"'joints' must be one of \['legs', 'all'\]"):
        RewardManager({"torque": {"weight": -1e-5, "joints": "arms"}}, dt=DT)
    with pytest.raises(ValueError, match="'sigma' must be a finite number"):
        RewardManager({"orientation": {"weight": 1.0, "sigma": "10"}}, dt=DT)
    with pytest.raises(ValueError, match="'enabled' must be true/false"):
        RewardManager({"orientation": {"weight": 1.0, "enabled": "no"}}, dt=DT)
    with pytest.raises(ValueError, match="dt"):
        RewardManager({}, dt=0.0)
    with pytest.raises(ValueError, match="unknown reward config keys"):
        RewardManager.from_config({"terms": {}, "clip": True}, dt=DT)


def test_disabled_terms_are_not_computed() -> None:
    mgr = RewardManager(
        {"torque": {"weight": -1e-5}, "collision": {"weight": -1.0, "enabled": False},
         "foot_slip": {"weight": 0.0}},
        dt=DT,
    )
    assert mgr.active_terms == ("torque",)
    assert mgr.disabled_terms == ("collision", "foot_slip")
    _, terms = mgr.compute(random_state(8))
    assert set(terms) == {"torque"}


@pytest.mark.parametrize("scale_by_dt", [True, False])
def test_total_is_sum_of_weighted_terms(scale_by_dt: bool) -> None:
    s = random_state(128)
    cfg = {k: {"weight": w} for k, w in TABLE_II.items()}
    mgr = RewardManager(cfg, dt=DT, scale_by_dt=scale_by_dt)
    total, terms = mgr.compute(s)
    scale = DT if scale_by_dt else 1.0
    expected = sum(w * scale * REGISTRY[k](s) for k, w in TABLE_II.items())
    assert torch.allclose(total, expected, rtol=1e-5, atol=1e-6)
    assert torch.allclose(total, sum(terms.values()), rtol=1e-5, atol=1e-5)  # up to float32 summation order
    for k, w in TABLE_II.items():
        assert torch.allclose(terms[k], w * scale * REGISTRY[k](s))
        assert mgr.weights[k] == pytest.approx(w * scale)


def test_params_are_passed_to_terms() -> None:
    s = neutral_state()
    s.command[:, 0] = 0.5
    total, _ = RewardManager({"lin_vel_tracking": {"weight": 1.0, "sigma": 2.0}}, dt=1.0).compute(s)
    assert float(total[0]) == pytest.approx(math.exp(-0.5))


def test_episode_sums_reset_with_mask_or_ids() -> None:
    s = random_state(6)
    mgr = RewardManager({"torque": {"weight": -1.0}, "orientation": {"weight": 1.0}}, dt=DT)
    assert mgr.reset_episode_sums(torch.ones(6, dtype=torch.bool)) == {}  # before any step
    _, t1 = mgr.compute(s)
    _, t2 = mgr.compute(s)
    assert torch.allclose(mgr.episode_sums["torque"], 2 * t1["torque"])
    mask = torch.tensor([True, False, True, False, False, False])
    means = mgr.reset_episode_sums(mask)
    assert means["orientation"].dim() == 0
    assert torch.allclose(means["orientation"], 2 * t1["orientation"][mask].mean())
    assert (mgr.episode_sums["torque"][mask] == 0).all()
    assert torch.allclose(mgr.episode_sums["torque"][~mask], 2 * t1["torque"][~mask])
    ids = torch.tensor([1])
    assert torch.allclose(mgr.reset_episode_sums(ids)["torque"], 2 * t1["torque"][1])
    assert mgr.episode_sums["torque"][1] == 0
    none = mgr.episode_means(torch.zeros(6, dtype=torch.bool))
    assert float(none["torque"]) == 0.0  # nothing selected: 0, not NaN
    mgr.compute(s, accumulate=False)
    assert torch.allclose(mgr.episode_means()["torque"], mgr.episode_sums["torque"].mean())
    mgr.reset_episode_sums()
    assert all((v == 0).all() for v in mgr.episode_sums.values())


def test_nonfinite_policy() -> None:
    """compute() passes a non-finite reward through (the env zeroes it); the episode sums stay finite."""
    s = random_state(4)
    s.base_height[2] = float("nan")
    cfg = {"base_height_tracking": {"weight": 2.0}, "torque": {"weight": -1e-5}}
    mgr = RewardManager(cfg, dt=DT)
    total, _ = mgr.compute(s)
    assert (~torch.isfinite(total)).tolist() == [False, False, True, False]
    assert torch.isfinite(mgr.episode_sums["base_height_tracking"]).all()


# ------------------------------------------------------------------------------------------
# YAML / Hydra
# ------------------------------------------------------------------------------------------
def load_yaml() -> dict:
    return yaml.safe_load(YAML_PATH.read_text())


def test_yaml_is_table_ii() -> None:
    cfg = load_yaml()
    assert R.load_config() == cfg  # the packaged default is this file
    assert cfg["scale_by_dt"] is True
    assert list(cfg["terms"]) == [*TABLE_II, *OURS] == list(REGISTRY)  # complete, in table order
    assert all(cfg["terms"][k]["enabled"] is False for k in OURS)  # the paper's table alone
    for name, w in TABLE_II.items():
        assert cfg["terms"][name]["weight"] == pytest.approx(w), name
        assert cfg["terms"][name]["enabled"] is True
    mgr = RewardManager.from_config(cfg, dt=DT)
    assert mgr.active_terms == tuple(TABLE_II)
    total, terms = mgr.compute(random_state(32))
    assert total.shape == (32,) and len(terms) == 24


def test_yaml_lists_every_parameter_with_the_function_default() -> None:
    """Every parameter is overridable from the command line, and code and YAML agree."""
    terms = load_yaml()["terms"]
    for name, fn in REGISTRY.items():
        params = list(inspect.signature(fn).parameters.values())[1:]
        listed = {k: v for k, v in terms[name].items() if k not in ("weight", "enabled")}
        assert set(listed) == {p.name for p in params}, name
        for p in params:
            assert listed[p.name] == p.default, (name, p.name)


def test_hydra_overrides() -> None:
    pytest.importorskip("hydra")
    from hydra import compose, initialize_config_dir

    overrides = [
        "+reward=lalo",
        "reward.terms.foot_slip.weight=-0.5",
        "reward.terms.collision.enabled=false",
        "reward.terms.torque.joints=all",
        "reward.terms.stand_still.height_tolerance=null",
    ]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base=None):
        cfg = compose(overrides=overrides)
    mgr = RewardManager.from_config(cfg.reward, dt=DT)
    assert "collision" not in mgr.active_terms and len(mgr.active_terms) == 23
    assert mgr.weights["foot_slip"] == pytest.approx(-0.5 * DT)
    s = random_state(16)
    _, terms = mgr.compute(s)
    assert torch.allclose(terms["torque"], -1e-5 * DT * R.torque(s, joints="all"))
    assert torch.allclose(terms["stand_still"], -3.0 * DT * R.stand_still(s, height_tolerance=None))


# ------------------------------------------------------------------------------------------
# GPU: no host sync in compute (runs only where CUDA is available)
# ------------------------------------------------------------------------------------------
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_compute_has_no_host_sync_on_cuda() -> None:
    s = random_state(4096).to("cuda")
    mgr = RewardManager.from_config(load_yaml(), dt=DT)
    mgr.compute(s)  # warm-up (allocations)
    mask = torch.zeros(4096, dtype=torch.bool, device="cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        total, _ = mgr.compute(s)
        total = torch.where(~torch.isfinite(total), torch.zeros_like(total), total)  # as LaloEnv does
        mgr.reset_episode_sums(mask)
    finally:
        torch.cuda.set_sync_debug_mode("default")
