"""What lalo-eval measures (§IV-B): the metric definitions and the settings of the accumulators.

:data:`METRICS` (name -> unit, definition; the report's order) is the one list of the metrics, by concern:
tracking, per command direction, survival and falls, the estimator, gait and contacts. :class:`MetricConfig` holds
the rates, thresholds and bins the accumulators (:mod:`lalo.eval.accumulator`) use.
"""
from __future__ import annotations

import dataclasses
import math

from lalo.env.commands import MODES
from lalo.env.config import CommandConfig

__all__ = ["COMMAND_FACTORS", "IMPACT_HIST_BIN", "IMPACT_HIST_MAX", "METRICS", "MetricConfig", "command_factors",
           "command_height_range", "height_bin_edges"]


TRACKING_METRICS: dict[str, tuple[str, str]] = {
    "height_error": ("m", "mean |h_b - z_b*| over all world-steps (h_b: pelvis height above the lowest sole)"),
    **{f"height_error_{mode}": ("m", f"height_error over the world-steps in {mode} mode") for mode in MODES},
    "lin_vel_error": ("m/s", "mean ||v_xy - c_xy|| (base-frame planar velocity vs command) over all world-steps"),
    "lin_vel_error_x": ("m/s", "mean |v_x - c_vx|: the forward part of lin_vel_error"),
    "lin_vel_error_y": ("m/s", "mean |v_y - c_vy|: the lateral part (a policy that ignores c_vy scores ~E|c_vy|)"),
    "yaw_rate_error": ("rad/s", "mean |w_z - c_wz| (base-frame yaw rate vs command) over all world-steps"),
}
"""Tracking of the velocity and height command, over all world-steps and per mode."""

DIRECTION_METRICS: dict[str, tuple[str, str]] = {
    "lin_vel_error_forward": ("m/s", "lin_vel_error over the world-steps with c_vx >= 0.1 m/s"),
    "lin_vel_error_backward": ("m/s", "lin_vel_error over the world-steps with c_vx <= -0.1 m/s"),
    "lin_vel_error_sideways": ("m/s", "lin_vel_error over the world-steps with |c_vx| < 0.1 and |c_vy| >= 0.1 m/s"),
    "yaw_rate_error_turn": ("rad/s", "yaw_rate_error over the world-steps that only turn (|c_xy| < 0.1, |c_wz| >= 0.1)"),
    "speed_ratio_forward": ("-", "sum(v_xy . c_xy) / sum(|c_xy|^2) over the forward world-steps: "
                                 "1 = goes at the commanded velocity, 0 = stands"),
    **{f"speed_ratio_{d}": ("-", f"the same over the {d} world-steps") for d in ("backward", "sideways")},
    "yaw_ratio_turn": ("-", "sum(w_z c_wz) / sum(c_wz^2) over the turn-in-place world-steps (1 turns as told, 0 does not)"),
}
"""Per command direction (:data:`~lalo.env.commands.DIRECTIONS`): does the policy go where it is told, or stand?"""

SURVIVAL_METRICS: dict[str, tuple[str, str]] = {
    "survival_rate": ("-", "fraction of worlds with no fall termination during the evaluation (time-outs survive)"),
    "falls": ("-", "fall terminations (all episodes, a fallen world is reset and continues)"),
    "falls_per_env": ("-", "falls / worlds"),
    **{f"falls_{mode}": ("-", f"falls while the command was in {mode} mode") for mode in MODES},
    "falls_after_push": ("-", "falls within push_window (2 s) after an external push (Table III push rows)"),
    "mean_episode_length": ("s", "mean length of each world's first episode, cut at the end of the evaluation"),
    "numerical_failures": ("-", "worlds reset for non-finite state or fatal overflow (counted in falls too)"),
}
"""Survival and falls (a fallen world is reset and goes on)."""

ESTIMATOR_METRICS: dict[str, tuple[str, str]] = {
    "est_mse_vx": ("(m/s)^2", "mean (v_hat_x - v_x)^2 of the policy's estimator on the history vs est_target"),
    **{f"est_mse_v{a}": ("(m/s)^2", f"mean (v_hat_{a} - v_{a})^2") for a in "yz"},
    "est_mse_height": ("m^2", "mean (z_hat - h_b)^2"),
}
"""The policy's history estimator against the true base velocity and height (est_target)."""

GAIT_METRICS: dict[str, tuple[str, str]] = {
    "touchdowns": ("-", "counted foot touch-downs (F_z crosses 5 N upwards, after the settle time)"),
    "steps_per_s": ("1/s", "foot-steps per world-second: touch-downs after >= min_air_time (0.1 s) without "
                           "contact; ~0 for a policy that stands (contact chatter is not a step), "
                           "2 / T_c (3.1 at T_c = 0.64 s) for one that walks with the reference gait"),
    "swings_per_s": ("1/s", "swings per world-second: touch-downs after >= min_swing_time (0.02 s) without contact, "
                            "so short shuffling steps count and contact chatter does not"),
    "swing_time_mean": ("s", "mean time in the air of those swings; (1 - stance fraction) x T_c for the reference gait"),
    "impact_force_peak": ("N", "largest touch-down impact force (max F_z within the impact window after a touch-down)"),
    "impact_force_mean": ("N", "mean touch-down impact force"),
    "impact_force_p99": ("N", "99th percentile of the touch-down impact forces (histogram of 100 N bins)"),
    "impact_force_p99_bw": ("-", "impact_force_p99 / the nominal robot weight (metric_config_for_env's body_weight)"),
    "in_place_swing_fraction": ("-", "fraction of physics substeps with a foot off the ground (F_z <= 5 N) at a zero walk "
                                     "command (walk mode, c = 0), after the settle time: ~0 for a policy that stands "
                                     "there, ~0.9 for one that steps in place with the reference gait"),
    "slip_speed_mean": ("m/s", "mean planar foot speed ||v_foot,xy|| over physics substeps in contact (F_z > 5 N)"),
    "slip_speed_max": ("m/s", "largest planar foot speed in contact"),
    "stumble_rate": ("-", "fraction of loaded foot-steps (||F|| > 5 N) with ||F_xy|| > 3 |F_z| at some substep"),
}
"""Gait and contacts, from the feet's contact forces and velocities at every physics substep."""

METRICS: dict[str, tuple[str, str]] = {
    **TRACKING_METRICS, **DIRECTION_METRICS, **SURVIVAL_METRICS, **ESTIMATOR_METRICS, **GAIT_METRICS,
    "env_steps": ("-", "world-steps accumulated"),
}
"""Every metric: name -> (unit, definition), in the report's order."""

IMPACT_HIST_BIN, IMPACT_HIST_MAX = 100.0, 30000.0  # N: touch-down impact histogram (for impact_force_p99)


def command_height_range(c: CommandConfig) -> tuple[float, float]:
    """The commanded heights z_b* over all modes (walk, squat, stand) of a command config."""
    return (min(c.walk_height[0], c.squat_height[0], c.stand_height),
            max(c.walk_height[1], c.squat_height[1], c.stand_height))


def command_factors(c: CommandConfig) -> tuple[tuple[str, str, float, float], ...]:
    """Fall attribution by the command in effect: planar speed ||c_xy||, |yaw rate| and commanded height,
    each over the range the command config samples (name, unit, lo, hi)."""
    lo, hi = command_height_range(c)
    vx, vy = max(abs(c.lin_vel_x[0]), abs(c.lin_vel_x[1])), max(abs(c.lin_vel_y[0]), abs(c.lin_vel_y[1]))
    vmax = max(math.hypot(vx, vy), 1e-3)
    wmax = max(abs(c.ang_vel_z[0]), abs(c.ang_vel_z[1]), 1e-3)
    return (("command_speed", "m/s", 0.0, vmax), ("command_yaw_rate", "rad/s", 0.0, wmax),
            ("command_height", "m", lo, hi if hi > lo else lo + 1e-3))


COMMAND_FACTORS = command_factors(CommandConfig())
"""The command factors of the default command config (an env's own come from :func:`metric_config_for_env`)."""


def height_bin_edges(lo: float, hi: float, width: float = 0.05) -> list[float]:
    """Bin edges of width ``width`` on a grid of multiples of ``width`` that covers [lo, hi]."""
    if not (width > 0 and math.isfinite(width)):
        raise ValueError(f"height bin width must be > 0, got {width}")
    if hi < lo:
        raise ValueError(f"height range [{lo}, {hi}] is empty")
    a = math.floor(lo / width + 1e-9)
    b = max(a + 1, math.ceil(hi / width - 1e-9))
    return [round(k * width, 10) for k in range(a, b + 1)]


@dataclasses.dataclass
class MetricConfig:
    """Settings of the accumulators (defaults: the env's rates and thresholds)."""

    policy_dt: float = 0.01
    physics_dt: float = 0.002
    height_edges: tuple[float, ...] = (0.60, 0.65, 0.70, 0.75, 0.80, 0.85, 0.90, 0.95)
    contact_threshold: float = 5.0     # N: a foot is in contact when F_z > this (the env's contact flag)
    stumble_ratio: float = 3.0         # ||F_xy|| > ratio * |F_z| is a stumble
    impact_window: int = 10            # physics substeps (20 ms) after a touch-down over which the peak F_z is taken
    min_air_time: float = 0.1          # s without contact before a touch-down counts as a foot-step (steps_per_s)
    min_swing_time: float = 0.02       # s without contact before a touch-down counts as a swing (swings_per_s, swing_time_mean)
    push_window: float = 2.0          # s after a push within which a fall counts as falls_after_push
    # fall attribution: (name, unit, lo, hi) per factor, cut into factor_bins equal bins (values outside go
    # to the edge bins). The first three are the command's; the rest come as StepSample.factors.
    factors: tuple[tuple[str, str, float, float], ...] = COMMAND_FACTORS
    factor_bins: int = 4
    settle_steps: int = 10             # policy steps after each reset that the contact metrics ignore (the drop-in)
    steady_steps: int = 200            # policy steps into an episode after which walking counts as steady (2 s)
    action_range: tuple[float, float] = (-3.0, 3.0)
    action_bins: int = 120
    num_actions: int = 12
    trace_env: int | None = 0          # world whose estimator trace is recorded (None: no trace)
    trace_steps: int = 0               # length of the trace buffer (policy steps)
    body_weight: float | None = None   # N: the nominal robot's weight (impact_force_p99_bw); None = not reported

    def validate(self) -> None:
        e = self.height_edges
        if len(e) < 2 or any(b <= a for a, b in zip(e, e[1:])):
            raise ValueError(f"height_edges must be increasing with >= 2 entries, got {e}")
        lo, hi = self.action_range
        if not hi > lo or self.action_bins < 1:
            raise ValueError(f"bad action histogram range {self.action_range} / bins {self.action_bins}")
        if self.impact_window < 1:
            raise ValueError(f"impact_window must be >= 1 physics substep, got {self.impact_window}")
        if self.settle_steps < 0 or self.steady_steps < 0:
            raise ValueError("settle_steps and steady_steps must be >= 0")
        if self.factor_bins < 1:
            raise ValueError(f"factor_bins must be >= 1, got {self.factor_bins}")
        if [f[0] for f in self.factors[:3]] != [f[0] for f in COMMAND_FACTORS]:
            raise ValueError(f"the first three factors must be the command's {[f[0] for f in COMMAND_FACTORS]}")
        for name, _, lo, hi in self.factors:
            if not hi > lo:
                raise ValueError(f"factor {name!r}: range [{lo}, {hi}] is empty")
