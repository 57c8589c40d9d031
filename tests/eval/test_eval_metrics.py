"""lalo.eval.metrics without the simulator: hand-built steps through the accumulator, hand-computed results."""
from __future__ import annotations

import math

import pytest
import torch

from lalo.eval.metrics import (
    METRICS,
    MetricAccumulator,
    MetricConfig,
    StepSample,
    aggregate,
    aggregate_grids,
    height_bin_edges,
    histogram_quantiles,
)


def _cfg(**kw) -> MetricConfig:
    base = dict(policy_dt=0.01, height_edges=(0.6, 0.7, 0.8, 0.9), settle_steps=0, steady_steps=1,
                action_range=(-1.0, 1.0), action_bins=4, num_actions=2, trace_env=0, trace_steps=3)
    base.update(kw)
    return MetricConfig(**base)


def _step(n: int, *, done, fell, episode_step, k: int = 1, force=None, vel=None, **over) -> StepSample:
    t = torch.tensor
    s = dict(
        command=t([[0.5, 0.0, 0.2, 0.85], [0.0, 0.0, 0.0, 0.65], [0.0, 0.0, 0.0, 0.891]]),
        lin_vel=t([[0.4, 0.1, 0.0], [0.0, 0.0, 0.0], [0.3, 0.4, 0.0]]),
        yaw_rate=t([0.0, 0.1, -0.1]),
        height=t([0.80, 0.70, 0.891]),
        mode=t([0, 2, 1]), standing=t([False, True, True]),
        est=t([[0.5, 0.0, 0.0, 0.8], [0.0, 0.0, 0.0, 0.7], [0.0, 0.0, 0.0, 0.9]]),
        est_target=t([[0.4, 0.1, 0.0, 0.8], [0.1, 0.0, 0.0, 0.6], [0.0, 0.0, 0.0, 0.9]]),
        actions=t([[0.25, -0.6], [1.5, 0.0], [-1.0, -2.0]]),
    )
    s.update(over)
    return StepSample(**s, episode_step=t(episode_step), done=t(done), fell=t(fell),
                      foot_force=torch.zeros(k, n, 2, 3) if force is None else force,
                      foot_vel=torch.zeros(k, n, 2, 3) if vel is None else vel)


def _two_steps(acc: MetricAccumulator) -> None:
    acc.update(_step(3, done=[False, True, False], fell=[False, True, False], episode_step=[0, 0, 0]))
    # env 2 times out: not a fall
    acc.update(_step(3, done=[False, False, True], fell=[False, False, False], episode_step=[1, 0, 1]))


def test_tracking_survival_estimator_actions_by_hand():
    acc = MetricAccumulator(3, _cfg())
    _two_steps(acc)
    (r,) = acc.results()
    m = r["metrics"]
    assert set(METRICS) - {"numerical_failures"} <= set(m)
    assert m["env_steps"] == 6
    assert m["height_error"] == pytest.approx((0.05 + 0.05 + 0.0) / 3)
    assert m["height_error_walk"] == pytest.approx(0.05)
    assert m["height_error_squat"] == pytest.approx(0.05)
    assert m["height_error_stand"] == pytest.approx(0.0, abs=1e-7)
    assert m["lin_vel_error"] == pytest.approx((math.sqrt(0.02) + 0.0 + 0.5) / 3)
    assert m["lin_vel_error_x"] == pytest.approx((0.1 + 0.0 + 0.3) / 3)
    assert m["lin_vel_error_y"] == pytest.approx((0.1 + 0.0 + 0.4) / 3)
    assert m["yaw_rate_error"] == pytest.approx((0.2 + 0.1 + 0.1) / 3)
    # env 1 fell at its first step (then reset, continues); env 2's time-out is survival
    assert m["survival_rate"] == pytest.approx(2 / 3)
    assert m["falls"] == 1 and m["falls_per_env"] == pytest.approx(1 / 3)
    assert m["mean_episode_length"] == pytest.approx((2 + 1 + 2) / 3 * 0.01)
    assert m["est_mse_vx"] == pytest.approx(0.02 / 3)
    assert m["est_mse_vy"] == pytest.approx(0.01 / 3)
    assert m["est_mse_vz"] == pytest.approx(0.0)
    assert m["est_mse_height"] == pytest.approx(0.01 / 3)
    # no contact at all: contact metrics undefined, not zero
    assert m["touchdowns"] == 0 and m["impact_force_peak"] is None and m["impact_force_mean"] is None
    assert m["slip_speed_mean"] is None and m["stumble_rate"] is None
    # commanded-height bins [0.6,0.7) [0.7,0.8) [0.8,0.9)
    bins = r["height_bins"]
    assert [b["count"] for b in bins] == [2, 0, 4]
    assert bins[0]["height_error"] == pytest.approx(0.05) and bins[1]["height_error"] is None
    assert bins[2]["height_error"] == pytest.approx(0.025)
    # actions: edges -1, -0.5, 0, 0.5, 1 (+ under/overflow); steady walking = env 0 in step 2 only
    a = r["actions"]
    assert a["edges"] == pytest.approx([-1.0, -0.5, 0.0, 0.5, 1.0])
    assert a["steady_walk"]["samples"] == 1
    assert a["steady_walk"]["counts"] == [[0, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0]]
    assert a["steady_walk"]["mean"] == pytest.approx([0.25, -0.6])
    assert a["steady_walk"]["std"] == pytest.approx([0, 0], abs=1e-6)
    assert a["all"]["samples"] == 6
    assert a["all"]["counts"] == [[0, 2, 0, 2, 0, 2], [2, 2, 0, 2, 0, 0]]
    # trace of world 0: command | truth | estimate | done
    tr = acc.trace_dict()
    assert tr["t"] == pytest.approx([0.0, 0.01])
    assert tr["cmd_vx"] == pytest.approx([0.5, 0.5]) and tr["true_vx"] == pytest.approx([0.4, 0.4])
    assert tr["est_vx"] == pytest.approx([0.5, 0.5]) and tr["done"] == [0.0, 0.0]


def test_groups_split_the_same_steps():
    acc = MetricAccumulator(3, _cfg(), groups=torch.tensor([0, 1, 0]), num_groups=2)
    _two_steps(acc)
    g0, g1 = (r["metrics"] for r in acc.results())
    assert g0["survival_rate"] == 1.0 and g1["survival_rate"] == 0.0
    assert g0["height_error"] == pytest.approx(0.025) and g1["height_error"] == pytest.approx(0.05)
    assert g0["env_steps"] == 4 and g1["env_steps"] == 2
    with pytest.raises(ValueError, match="group indices"):
        MetricAccumulator(3, _cfg(), groups=torch.tensor([0, 2, 0]), num_groups=2)


def test_contact_metrics_by_hand():
    """One world, 2 substeps per step, impact window 2 substeps, the first policy step is settle time."""
    acc = MetricAccumulator(1, _cfg(settle_steps=1, impact_window=2, trace_env=None, num_actions=2))
    Z = torch.zeros

    def step(ep: int, fz_left, fz_right, fx_right=(0.0, 0.0), v_left=((0, 0), (0, 0)), v_right=((0, 0), (0, 0))):
        f = Z(2, 1, 2, 3)
        f[:, 0, 0, 2] = torch.tensor(fz_left)
        f[:, 0, 1, 2] = torch.tensor(fz_right)
        f[:, 0, 1, 0] = torch.tensor(fx_right)
        v = Z(2, 1, 2, 3)
        v[:, 0, 0, :2] = torch.tensor(v_left, dtype=torch.float32)
        v[:, 0, 1, :2] = torch.tensor(v_right, dtype=torch.float32)
        one = dict(command=torch.tensor([[0.0, 0.0, 0.0, 0.8]]), lin_vel=Z(1, 3), yaw_rate=Z(1),
                   height=torch.tensor([0.8]), mode=torch.tensor([1]), standing=torch.tensor([True]),
                   est=Z(1, 4), est_target=Z(1, 4), actions=Z(1, 2))
        acc.update(_step(1, done=[False], fell=[False], episode_step=[ep], k=2, force=f, vel=v, **one))

    step(0, [0, 0], [50, 50], v_right=((1, 0), (1, 0)))       # settle: the right foot's landing is not counted
    step(1, [0, 300], [60, 60], fx_right=(200, 0), v_left=((0, 0), (0.3, 0.4)), v_right=((0.1, 0), (0.1, 0)))
    step(2, [500, 400], [0, 80])                               # left window closes at 500 N; right touches down
    step(3, [0, 0], [120, 0])                                  # right window closes at 120 N
    m = acc.results()[0]["metrics"]
    assert m["touchdowns"] == 2
    assert m["steps_per_s"] == 0.0  # no foot was in the air for min_air_time (0.1 s) before landing
    assert m["impact_force_peak"] == pytest.approx(500.0)
    assert m["impact_force_mean"] == pytest.approx((500.0 + 120.0) / 2)
    assert m["slip_speed_mean"] == pytest.approx(0.7 / 7)     # 0.5 + 0.1 + 0.1 over 7 valid contact samples
    assert m["slip_speed_max"] == pytest.approx(0.5)
    assert m["stumble_rate"] == pytest.approx(1 / 5)          # 200 N > 3 * 60 N once in 5 loaded foot-steps


def test_aggregate_mean_and_sample_std():
    agg = aggregate([{"a": 1.0, "b": None, "c": float("nan")}, {"a": 3.0, "b": 2.0, "c": 1.0}])
    assert agg["a"] == {"mean": 2.0, "std": pytest.approx(math.sqrt(2.0)), "n": 2}
    assert agg["b"] == {"mean": 2.0, "std": 0.0, "n": 1}
    assert agg["c"]["n"] == 1
    assert aggregate([{"x": None}])["x"] == {"mean": None, "std": None, "n": 0}
    g = aggregate_grids([[[1.0, None]], [[3.0, 4.0]]])
    assert g["mean"] == [[2.0, 4.0]] and g["std"][0][0] == pytest.approx(math.sqrt(2.0)) and g["std"][0][1] == 0.0
    assert g["n"] == [[2, 1]]


def test_height_bins_and_histogram_quantiles():
    assert height_bin_edges(0.60, 0.93, 0.05) == pytest.approx([0.60, 0.65, 0.70, 0.75, 0.80, 0.85, 0.90, 0.95])
    assert height_bin_edges(0.8, 0.8, 0.05) == pytest.approx([0.8, 0.85])
    with pytest.raises(ValueError):
        height_bin_edges(0.6, 0.9, 0.0)
    edges = torch.tensor([0.0, 1.0, 2.0])
    q = histogram_quantiles(edges, torch.tensor([[0.0, 5.0, 5.0, 0.0]]), (0.25, 0.5, 0.75))
    assert q["q25"] == pytest.approx([0.5]) and q["q50"] == pytest.approx([1.0]) and q["q75"] == pytest.approx([1.5])
    assert histogram_quantiles(edges, torch.zeros(1, 4), (0.5,)) is None


def test_steps_need_air_time():
    """A touch-down is a foot-step only after min_air_time without contact: a lift-off of one substep (chatter)
    is not; reset worlds start on the ground."""
    acc = MetricAccumulator(1, _cfg(physics_dt=0.005, min_air_time=0.015, trace_env=None, num_actions=2))
    Z = torch.zeros
    one = dict(command=torch.tensor([[0.3, 0.0, 0.0, 0.8]]), lin_vel=Z(1, 3), yaw_rate=Z(1), height=torch.tensor([0.8]),
               mode=torch.tensor([0]), standing=torch.tensor([False]), est=Z(1, 4), est_target=Z(1, 4), actions=Z(1, 2))

    def step(fz_left, done=False):
        f = Z(2, 1, 2, 3)
        f[:, 0, 0, 2] = torch.tensor(fz_left, dtype=torch.float32)
        f[:, 0, 1, 2] = 100.0  # the right foot stands throughout
        acc.update(_step(1, done=[done], fell=[False], episode_step=[5], k=2, force=f, vel=Z(2, 1, 2, 3), **one))

    step([100, 0])     # lift-off
    step([100, 0])     # 1 substep in the air, lands: chatter, not a step
    step([0, 0])       # 3 substeps in the air (>= 0.015 s / 0.005 s)
    step([0, 100])     # ... lands: a step
    step([0, 0], done=True)  # in the air at a reset: the new episode starts on the ground
    step([100, 100])
    m = acc.results()[0]["metrics"]
    assert m["touchdowns"] == 2 and m["steps_per_s"] == pytest.approx(1 / (6 * 0.01))
    # swings (>= min_swing_time, default 0.02 s = 4 substeps of 0.005 s): the 4-substep flight is one, the chatter not
    assert m["swings_per_s"] == pytest.approx(1 / (6 * 0.01)) and m["swing_time_mean"] == pytest.approx(0.02)


def test_swings_count_short_steps_and_their_air_time():
    """A shuffling gait: touch-downs after 0.03 s in the air are swings (not foot-steps of >= 0.1 s)."""
    acc = MetricAccumulator(1, _cfg(physics_dt=0.005, trace_env=None, num_actions=2))  # min_swing_time 0.02 s
    Z = torch.zeros
    one = dict(command=torch.tensor([[0.3, 0.0, 0.0, 0.8]]), lin_vel=Z(1, 3), yaw_rate=Z(1), height=torch.tensor([0.8]),
               mode=torch.tensor([0]), standing=torch.tensor([False]), est=Z(1, 4), est_target=Z(1, 4), actions=Z(1, 2))

    def step(fz_left):
        f = Z(len(fz_left), 1, 2, 3)
        f[:, 0, 0, 2] = torch.tensor(fz_left, dtype=torch.float32)
        f[:, 0, 1, 2] = 100.0
        acc.update(_step(1, done=[False], fell=[False], episode_step=[5], k=len(fz_left), force=f, vel=Z(len(fz_left), 1, 2, 3), **one))

    step([100, 0, 0, 0, 0, 0, 0, 100])    # 6 substeps (0.03 s) in the air, lands
    step([100, 0, 0, 0, 0, 0, 0, 0])
    step([0, 0, 0, 0, 100, 100, 100, 100])  # 11 substeps (0.055 s) in the air, lands
    m = acc.results()[0]["metrics"]
    assert m["steps_per_s"] == 0.0
    assert m["swings_per_s"] == pytest.approx(2 / (3 * 0.01))
    assert m["swing_time_mean"] == pytest.approx((0.03 + 0.055) / 2)


def test_falls_split_by_command_mode_and_recent_push():
    acc = MetricAccumulator(3, _cfg())
    # step 1: world 0 (walk) falls right after a push, world 1 (squat) falls unpushed
    acc.update(_step(3, done=[True, True, False], fell=[True, True, False], episode_step=[0, 0, 0],
                     recent_push=torch.tensor([True, False, True])))
    # step 2: world 2 (stand) falls after a push; world 0 times out (not a fall)
    acc.update(_step(3, done=[True, False, True], fell=[False, False, True], episode_step=[1, 1, 1],
                     recent_push=torch.tensor([False, False, True])))
    m = acc.results()[0]["metrics"]
    assert m["falls"] == 3
    assert (m["falls_walk"], m["falls_stand"], m["falls_squat"]) == (1, 1, 1)
    assert m["falls_after_push"] == 2


def test_falls_after_push_is_unknown_without_push_information():
    acc = MetricAccumulator(3, _cfg())
    _two_steps(acc)
    m = acc.results()[0]["metrics"]
    assert m["falls_after_push"] is None and m["falls_squat"] == 1 and m["falls_walk"] == 0


def test_falls_and_exposure_per_factor_bin():
    factors = (("command_speed", "m/s", 0.0, 1.0), ("command_yaw_rate", "rad/s", 0.0, 0.8),
               ("command_height", "m", 0.6, 1.0), ("ground_friction", "-", 0.0, 2.0))
    acc = MetricAccumulator(3, _cfg(factors=factors, factor_bins=2))
    fr = torch.tensor([[0.3], [1.5], [5.0]])  # 5.0 lies above the range: the top bin
    acc.update(_step(3, done=[False, True, False], fell=[False, True, False], episode_step=[0, 0, 0], factors=fr))
    acc.update(_step(3, done=[False, False, False], fell=[False, False, False], episode_step=[1, 1, 1], factors=fr))
    ff = {f["name"]: f for f in acc.results()[0]["fall_factors"]}
    # speeds 0.5, 0, 0 -> bins [0, 0.5) [0.5, 1]: worlds 1, 2 | 0; world 1 fell once
    assert ff["command_speed"]["world_s"] == pytest.approx([0.04, 0.02]) and ff["command_speed"]["falls"] == [1, 0]
    assert ff["command_speed"]["falls_per_min"] == pytest.approx([1 / (0.04 / 60), 0.0])
    # heights 0.85, 0.65, 0.891 -> [0.6, 0.8) [0.8, 1.0]: world 1 (fell) in the low bin
    assert ff["command_height"]["falls"] == [1, 0] and ff["command_height"]["edges"] == pytest.approx([0.6, 0.8, 1.0])
    assert ff["ground_friction"]["world_s"] == pytest.approx([0.02, 0.04]) and ff["ground_friction"]["falls"] == [0, 1]
    with pytest.raises(ValueError, match="2 columns"):
        acc.update(_step(3, done=[False] * 3, fell=[False] * 3, episode_step=[2, 2, 2], factors=torch.zeros(3, 2)))


def test_factor_config_is_validated():
    with pytest.raises(ValueError, match="range"):
        _cfg(factors=(("command_speed", "m/s", 0.0, 1.0), ("command_yaw_rate", "rad/s", 0.0, 0.8),
                      ("command_height", "m", 0.6, 1.0), ("kp_factor", "-", 1.0, 1.0))).validate()
    with pytest.raises(ValueError, match="command"):
        _cfg(factors=(("ground_friction", "-", 0.0, 2.0),)).validate()


def test_tracking_by_command_direction_tells_a_walker_from_a_stander():
    """Forward / backward / sideways / turn-in-place commands: a world that stands scores speed ratio 0 and the
    full command as its error; one that goes as told scores 1 and no error; the still world counts in none."""
    t = torch.tensor
    cmd = t([[0.5, 0.2, 0.0, 0.85], [-0.4, 0.0, 0.0, 0.85], [0.05, 0.3, 0.0, 0.85], [0.0, 0.0, 0.6, 0.85],
             [0.0, 0.0, 0.0, 0.85]])
    vel = t([[0.5, 0.2, 0.0], [0.0, 0.0, 0.0], [0.05, 0.15, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    n = 5
    acc = MetricAccumulator(n, _cfg(trace_steps=0))
    acc.update(_step(n, done=[False] * n, fell=[False] * n, episode_step=[5] * n, command=cmd, lin_vel=vel,
                     yaw_rate=t([0.0, 0.0, 0.0, 0.3, 0.0]), height=torch.full((n,), 0.85),
                     mode=torch.zeros(n, dtype=torch.long), standing=t([False] * 4 + [True]),
                     est=torch.zeros(n, 4), est_target=torch.zeros(n, 4), actions=torch.zeros(n, 2)))
    m = acc.results()[0]["metrics"]
    assert m["lin_vel_error_forward"] == pytest.approx(0.0, abs=1e-7)
    assert m["speed_ratio_forward"] == pytest.approx(1.0)
    assert m["lin_vel_error_backward"] == pytest.approx(0.4) and m["speed_ratio_backward"] == pytest.approx(0.0)
    assert m["lin_vel_error_sideways"] == pytest.approx(0.15)
    assert m["speed_ratio_sideways"] == pytest.approx((0.05 ** 2 + 0.3 * 0.15) / (0.05 ** 2 + 0.3 ** 2))
    assert m["yaw_rate_error_turn"] == pytest.approx(0.3) and m["yaw_ratio_turn"] == pytest.approx(0.5)
    # a class without world-steps is undefined, not zero
    acc = MetricAccumulator(n, _cfg(trace_steps=0))
    acc.update(_step(n, done=[False] * n, fell=[False] * n, episode_step=[5] * n, command=torch.zeros(n, 4),
                     lin_vel=vel, yaw_rate=torch.zeros(n), height=torch.zeros(n), mode=torch.zeros(n, dtype=torch.long),
                     standing=torch.ones(n, dtype=torch.bool), est=torch.zeros(n, 4), est_target=torch.zeros(n, 4),
                     actions=torch.zeros(n, 2)))
    m = acc.results()[0]["metrics"]
    assert m["speed_ratio_backward"] is None and m["yaw_ratio_turn"] is None and m["lin_vel_error_forward"] is None


def test_stepping_in_place_and_the_impact_percentile_by_hand():
    """World 0 steps at a zero walk command (a foot up half the substeps), world 1 stands there in the stand mode."""
    acc = MetricAccumulator(2, _cfg(trace_env=None, impact_window=1, body_weight=700.0))
    Z = torch.zeros
    for k in range(4):
        f = Z(2, 2, 2, 3)
        f[:, :, :, 2] = 400.0
        if k % 2:
            f[:, 0, 0, 2] = 0.0  # world 0: left foot up on odd steps (both substeps)
        one = dict(command=Z(2, 4) + torch.tensor([0.0, 0.0, 0.0, 0.85]), lin_vel=Z(2, 3), yaw_rate=Z(2),
                   height=torch.tensor([0.85, 0.85]), mode=torch.tensor([0, 1]), standing=torch.tensor([False, True]),
                   est=Z(2, 4), est_target=Z(2, 4), actions=Z(2, 2))
        acc.update(_step(2, done=[False, False], fell=[False, False], episode_step=[k, k], k=2, force=f, **one))
    m = acc.results()[0]["metrics"]
    assert m["in_place_swing_fraction"] == pytest.approx(0.5)  # world 1 (stand mode) is not a zero walk command
    assert m["impact_force_p99"] == pytest.approx(400.0, abs=100.0)  # every touch-down lands at 400 N
    assert m["impact_force_p99_bw"] == pytest.approx(m["impact_force_p99"] / 700.0)


def test_command_factors_and_modes_have_one_home():
    """The fall-attribution command ranges come from the command config, the modes from lalo.env.commands."""
    import dataclasses

    import lalo.env.commands
    import lalo.eval.metrics as M
    from lalo.env.config import CommandConfig

    assert M.MODES is lalo.env.commands.MODES
    default = CommandConfig()
    assert M.COMMAND_FACTORS == M.command_factors(default)
    assert M.COMMAND_FACTORS[2][2:] == M.command_height_range(default) == (0.60, 0.93)
    narrow = dataclasses.replace(default, walk_height=(0.82, 0.9), squat_height=(0.7, 0.9), stand_height=0.88,
                                 lin_vel_x=(-0.3, 0.4), lin_vel_y=(0.0, 0.3), ang_vel_z=(-0.5, 0.2))
    speed, yaw, height = M.command_factors(narrow)
    assert speed[3] == pytest.approx(0.5) and yaw[3] == pytest.approx(0.5) and height[2:] == (0.7, 0.9)
