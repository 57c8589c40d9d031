"""Evaluation metrics of the paper's protocol (§IV-B): vectorised accumulators, rollouts, payload sweeps.

The protocol: N worlds (2000 in the paper) run a policy for 20 s under the env's randomly sampled
velocity and base-height commands, with domain randomization on. Every quantity is accumulated in
torch tensors on the env's device; a step of the rollout runs no Python loop over worlds and reads
nothing back to the host. The only syncs are at the start (group sizes) and in
:meth:`MetricAccumulator.results`.

Pieces:

* :class:`StepSample` -- the tensors of one policy step that the metrics read (built from the env by
  :func:`sample_from_env`, or by hand in tests).
* :class:`MetricAccumulator` -- sums / counts / maxima per *group* of worlds (one group for the main
  evaluation, one per grid cell in a payload sweep); :meth:`~MetricAccumulator.results` turns them
  into plain Python dicts.
* :func:`rollout` -- runs a policy in a :class:`~lalo.env.env.LaloEnv` and accumulates.
* :func:`payload_sweep` -- extra base mass x carried box mass grid, one grid cell per group of worlds.
* :func:`aggregate` -- mean and sample standard deviation of metric dicts over runs (checkpoints, seeds).

Definitions of every metric: :data:`METRICS` and ``docs/evaluation.md``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch

from lalo.env.commands import DIRECTIONS, MODES, command_direction
from lalo.env.config import CommandConfig

__all__ = [
    "METRICS",
    "DIRECTIONS",
    "MetricConfig",
    "MetricAccumulator",
    "StepSample",
    "aggregate",
    "height_bin_edges",
    "level_sweep",
    "metric_config_for_env",
    "payload_sweep",
    "rollout",
    "sample_from_env",
]


# name -> (unit, definition). The order is the report's order.
METRICS: dict[str, tuple[str, str]] = {
    "height_error": ("m", "mean |h_b - z_b*| over all world-steps (h_b: pelvis height above the lowest sole)"),
    "height_error_walk": ("m", "height_error over the world-steps in walk mode"),
    "height_error_stand": ("m", "height_error over the world-steps in stand mode"),
    "height_error_squat": ("m", "height_error over the world-steps in squat mode"),
    "lin_vel_error": ("m/s", "mean ||v_xy - c_xy|| (base-frame planar velocity vs command) over all world-steps"),
    "lin_vel_error_x": ("m/s", "mean |v_x - c_vx|: the forward part of lin_vel_error"),
    "lin_vel_error_y": ("m/s", "mean |v_y - c_vy|: the lateral part (a policy that ignores c_vy scores ~E|c_vy|)"),
    "yaw_rate_error": ("rad/s", "mean |w_z - c_wz| (base-frame yaw rate vs command) over all world-steps"),
    # by command direction (DIRECTIONS): does the policy go where it is told, or stand?
    "lin_vel_error_forward": ("m/s", "lin_vel_error over the world-steps with c_vx >= 0.1 m/s"),
    "lin_vel_error_backward": ("m/s", "lin_vel_error over the world-steps with c_vx <= -0.1 m/s"),
    "lin_vel_error_sideways": ("m/s", "lin_vel_error over the world-steps with |c_vx| < 0.1 and |c_vy| >= 0.1 m/s"),
    "yaw_rate_error_turn": ("rad/s", "yaw_rate_error over the world-steps that only turn (|c_xy| < 0.1, |c_wz| >= 0.1)"),
    "speed_ratio_forward": ("-", "sum(v_xy . c_xy) / sum(|c_xy|^2) over the forward world-steps: "
                                 "1 = goes at the commanded velocity, 0 = stands"),
    "speed_ratio_backward": ("-", "the same over the backward world-steps"),
    "speed_ratio_sideways": ("-", "the same over the sideways world-steps"),
    "yaw_ratio_turn": ("-", "sum(w_z c_wz) / sum(c_wz^2) over the turn-in-place world-steps (1 turns as told, 0 does not)"),
    "survival_rate": ("-", "fraction of worlds with no fall termination during the evaluation (time-outs survive)"),
    "falls": ("-", "fall terminations (all episodes, a fallen world is reset and continues)"),
    "falls_per_env": ("-", "falls / worlds"),
    "falls_walk": ("-", "falls while the command was in walk mode"),
    "falls_stand": ("-", "falls while the command was in stand mode"),
    "falls_squat": ("-", "falls while the command was in squat mode"),
    "falls_after_push": ("-", "falls within push_window (2 s) after an external push (Table III push rows)"),
    "mean_episode_length": ("s", "mean length of each world's first episode, cut at the end of the evaluation"),
    "numerical_failures": ("-", "worlds reset for non-finite state or fatal overflow (counted in falls too)"),
    "est_mse_vx": ("(m/s)^2", "mean (v_hat_x - v_x)^2 of the policy's estimator on the history vs est_target"),
    "est_mse_vy": ("(m/s)^2", "mean (v_hat_y - v_y)^2"),
    "est_mse_vz": ("(m/s)^2", "mean (v_hat_z - v_z)^2"),
    "est_mse_height": ("m^2", "mean (z_hat - h_b)^2"),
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
    "env_steps": ("-", "world-steps accumulated"),
}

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


@dataclasses.dataclass
class StepSample:
    """What the metrics read from one policy step (N worlds, K physics substeps).

    Quantities that describe the state reached by the step (``command`` ... ``height``) come from the
    env's ``successor`` group (before resets); ``est``/``est_target`` and ``mode``/``standing``/
    ``episode_step`` belong to the observation the action was computed from.
    """

    command: torch.Tensor       # [N, 4] c = [vx*, vy*, wz*, z_b*] in effect during the step
    lin_vel: torch.Tensor       # [N, 3] true base linear velocity, base frame
    yaw_rate: torch.Tensor      # [N]    true base yaw rate (base frame z)
    height: torch.Tensor        # [N]    true base height h_b
    mode: torch.Tensor          # [N]    long: 0 walk, 1 stand, 2 squat
    standing: torch.Tensor      # [N]    bool: zero velocity command
    episode_step: torch.Tensor  # [N]    long: policy steps since the world's last reset, before this step
    est: torch.Tensor           # [N, 4] estimator [v_hat (3), z_hat (1)]
    est_target: torch.Tensor    # [N, 4] true [v (3), h_b (1)] of the same observation
    actions: torch.Tensor       # [N, A] actions as applied (clipped)
    done: torch.Tensor          # [N]    bool
    fell: torch.Tensor          # [N]    bool: done and not a time-out
    foot_force: torch.Tensor    # [K, N, 2, 3] contact force on each foot (world frame, +z up)
    foot_vel: torch.Tensor      # [K, N, 2, 3] foot linear velocity (world frame)
    recent_push: torch.Tensor | None = None  # [N] bool: pushed within push_window before the step (None: unknown)
    factors: torch.Tensor | None = None      # [N, F] randomization draws of MetricConfig.factors[3:] (None: unknown)


class MetricAccumulator:
    """Sums, counts and maxima of every metric, per group of worlds (``groups`` [N] long in [0, G))."""

    def __init__(self, num_envs: int, cfg: MetricConfig | None = None, *, device: str | torch.device = "cpu",
                 groups: torch.Tensor | None = None, num_groups: int = 1):
        cfg = cfg or MetricConfig()
        cfg.validate()
        self.cfg, self.n, self.device = cfg, int(num_envs), torch.device(device)
        if groups is None:
            groups = torch.zeros(self.n, dtype=torch.long)
        groups = torch.as_tensor(groups, dtype=torch.long).to(self.device)
        if groups.shape != (self.n,):
            raise ValueError(f"groups must have shape [{self.n}], got {tuple(groups.shape)}")
        if num_groups < 1 or int(groups.min()) < 0 or int(groups.max()) >= num_groups:  # setup-time sync
            raise ValueError(f"group indices must lie in [0, {num_groups})")
        self.groups, self.G = groups, int(num_groups)
        G, dev, f64 = self.G, self.device, torch.float64
        z = lambda *s, dt=f64: torch.zeros(s, dtype=dt, device=dev)  # noqa: E731
        self.envs_per_group = torch.bincount(groups, minlength=G).to(f64)
        B = len(cfg.height_edges) - 1
        self._h_edges = torch.tensor(cfg.height_edges[1:-1], dtype=torch.float32, device=dev)
        self._B = B
        # tracking
        self.n_track, self.h_err, self.v_err, self.w_err = z(G), z(G), z(G), z(G)
        self.vxy_err = z(G, 2)  # per-axis |v - c| (x, y)
        self.mode_err, self.mode_n = z(G, len(MODES)), z(G, len(MODES))
        D = len(DIRECTIONS)  # per command direction: n, ||v - c||, |w - c_w|, v . c, |c|^2, w c_w, c_w^2
        self.dir_n, self.dir_v_err, self.dir_w_err = z(G, D), z(G, D), z(G, D)
        self.dir_vc, self.dir_cc, self.dir_wc, self.dir_ww = z(G, D), z(G, D), z(G, D), z(G, D)
        self.bin_err, self.bin_n = z(G, B), z(G, B)
        # survival
        self.in_first = torch.ones(self.n, dtype=torch.bool, device=dev)
        self.fell_any = torch.zeros(self.n, dtype=torch.bool, device=dev)
        self.first_len = torch.zeros(self.n, dtype=torch.long, device=dev)
        self.falls = z(G)
        self.mode_falls, self.push_falls = z(G, len(MODES)), z(G)
        F, FB = len(cfg.factors), cfg.factor_bins
        self._f_lo = torch.tensor([f[2] for f in cfg.factors], device=dev)
        self._f_width = torch.tensor([(f[3] - f[2]) / FB for f in cfg.factors], device=dev)
        self._f_col = torch.arange(F, device=dev)
        self.factor_steps, self.factor_falls = z(G, F, FB), z(G, F, FB)  # world-steps and falls per factor bin
        # estimator
        self.est_se, self.est_n = z(G, 4), z(G)
        # contacts
        self.c_prev = torch.zeros(self.n, 2, dtype=torch.bool, device=dev)
        self.win = torch.zeros(self.n, 2, dtype=torch.long, device=dev)
        self.wmax = torch.zeros(self.n, 2, device=dev)
        self.wvalid = torch.zeros(self.n, 2, dtype=torch.bool, device=dev)
        self.air = torch.zeros(self.n, 2, dtype=torch.long, device=dev)  # physics substeps since the last contact
        self._min_air = max(1, round(cfg.min_air_time / cfg.physics_dt))
        self.steps_n = z(G)
        self._min_swing = max(1, round(cfg.min_swing_time / cfg.physics_dt))
        self.swing_n, self.swing_air = z(G), z(G)  # swings and their summed air time (substeps)
        self.impact_sum, self.impact_n, self.impact_max = z(G), z(G), z(G)
        self._impact_edges = torch.arange(0.0, IMPACT_HIST_MAX + 1.0, IMPACT_HIST_BIN, device=dev)
        self.impact_hist = z(G, len(self._impact_edges) + 1)  # 0 under, then bins, last over
        self.inplace_n, self.inplace_air = z(G), z(G)  # substeps at a zero walk command, and those with a foot up
        self.slip_sum, self.slip_n, self.slip_max = z(G), z(G), z(G)
        self.stumble_steps, self.loaded_steps = z(G), z(G)
        # actions: [G, A, bins + 2] (index 0 underflow, bins + 1 overflow)
        A, nb = cfg.num_actions, cfg.action_bins
        lo, hi = cfg.action_range
        self._a_edges = torch.linspace(lo, hi, nb + 1, device=dev)
        self._joint = torch.arange(A, device=dev)
        self.hist = {k: z(G, A, nb + 2) for k in ("steady_walk", "all")}
        self.a_sum = {k: z(G, A) for k in self.hist}
        self.a_sq = {k: z(G, A) for k in self.hist}
        self.a_n = {k: z(G) for k in self.hist}
        # estimator trace of one world: cmd (4) | true v, h (4) | est v, h (4) | done (1)
        self.trace = torch.zeros(max(cfg.trace_steps, 0), 13, device=dev)
        if cfg.trace_env is not None and not 0 <= cfg.trace_env < self.n:
            raise ValueError(f"trace_env {cfg.trace_env} outside [0, {self.n})")
        self.steps = 0

    # ------------------------------------------------------------------ helpers
    def _gadd(self, target: torch.Tensor, values: torch.Tensor) -> None:
        """target[g] += sum of values over the worlds of group g (values: [N, ...])."""
        target.index_add_(0, self.groups, values.to(target.dtype))

    def _gmax(self, target: torch.Tensor, values: torch.Tensor) -> None:
        target.scatter_reduce_(0, self.groups, values.to(target.dtype), reduce="amax", include_self=True)

    # ------------------------------------------------------------------ update
    def update(self, s: StepSample) -> None:
        """Accumulate one policy step (no host sync)."""
        mode = s.mode.long().clamp(0, len(MODES) - 1)
        self._tracking(s, mode)
        self._survival(s, mode)
        self._estimator(s)
        self._contacts(s)
        self._actions(s)
        self._trace(s)
        self.steps += 1

    def _tracking(self, s: StepSample, m: torch.Tensor) -> None:
        herr = (s.height - s.command[:, 3]).abs()
        vxy = s.lin_vel[:, :2] - s.command[:, :2]
        werr = (s.yaw_rate - s.command[:, 2]).abs()
        self._gadd(self.n_track, torch.ones_like(herr))
        self._gadd(self.h_err, herr)
        self._gadd(self.v_err, vxy.norm(dim=1))
        self._gadd(self.vxy_err, vxy.abs())
        self._gadd(self.w_err, werr)
        idx = self.groups * len(MODES) + m
        self.mode_err.view(-1).index_add_(0, idx, herr.double())
        self.mode_n.view(-1).index_add_(0, idx, torch.ones_like(herr, dtype=torch.float64))
        self._directions(s, vxy.norm(dim=1), werr)
        b = torch.bucketize(s.command[:, 3].float().contiguous(), self._h_edges, right=True)  # clamped to the edge bins
        idx = self.groups * self._B + b
        self.bin_err.view(-1).index_add_(0, idx, herr.double())
        self.bin_n.view(-1).index_add_(0, idx, torch.ones_like(herr, dtype=torch.float64))

    def _directions(self, s: StepSample, verr: torch.Tensor, werr: torch.Tensor) -> None:
        """Tracking error and achieved / commanded velocity per command direction (:data:`DIRECTIONS`)."""
        c = s.command
        idx = self.groups * len(DIRECTIONS) + command_direction(c)
        cxy, wz = c[:, :2], c[:, 2]
        for target, v in ((self.dir_n, torch.ones_like(verr)), (self.dir_v_err, verr), (self.dir_w_err, werr),
                          (self.dir_vc, (s.lin_vel[:, :2] * cxy).sum(1)), (self.dir_cc, cxy.square().sum(1)),
                          (self.dir_wc, s.yaw_rate * wz), (self.dir_ww, wz.square())):
            target.view(-1).index_add_(0, idx, v.double())

    def _survival(self, s: StepSample, m: torch.Tensor) -> None:
        self.first_len += self.in_first.long()
        self.fell_any |= s.fell
        self.in_first &= ~s.done
        self._gadd(self.falls, s.fell.double())
        self.mode_falls.view(-1).index_add_(0, self.groups * len(MODES) + m, s.fell.double())
        if s.recent_push is not None:
            self._gadd(self.push_falls, (s.fell & s.recent_push).double())
        else:
            self.push_falls.fill_(float("nan"))  # unknown: reported as None
        self._factors(s)

    def _factors(self, s: StepSample) -> None:
        """World-steps and falls per bin of each factor (the value in effect when the step's action was taken)."""
        c = s.command
        vals = [c[:, :2].norm(dim=1), c[:, 2].abs(), c[:, 3]]
        F = len(self.cfg.factors)
        if s.factors is not None:
            nc = len(COMMAND_FACTORS)
            if s.factors.shape[1] != F - nc:
                raise ValueError(f"StepSample.factors has {s.factors.shape[1]} columns, MetricConfig.factors names {F - nc}")
            vals += list(s.factors.float().unbind(1))
        v = torch.stack(vals, dim=1).float()  # [N, F'] (F' = 3 without randomization factors)
        Fv, FB = v.shape[1], self.cfg.factor_bins
        b = ((v - self._f_lo[:Fv]) / self._f_width[:Fv]).floor().clamp(0, FB - 1).long()
        idx = ((self.groups[:, None] * F + self._f_col[None, :Fv]) * FB + b).reshape(-1)
        self.factor_steps.view(-1).index_add_(0, idx, torch.ones(idx.shape, dtype=torch.float64, device=idx.device))
        self.factor_falls.view(-1).index_add_(0, idx, s.fell.double()[:, None].expand(-1, Fv).reshape(-1))

    def _estimator(self, s: StepSample) -> None:
        self._gadd(self.est_se, (s.est[:, :4] - s.est_target[:, :4]).double().square())
        self._gadd(self.est_n, torch.ones(self.n, dtype=torch.float64, device=self.device))

    def _contacts(self, s: StepSample) -> None:
        cfg = self.cfg
        F, V = s.foot_force, s.foot_vel                     # [K, N, 2, 3]
        fz = F[..., 2]
        fxy = F[..., :2].norm(dim=-1)
        fn = F.norm(dim=-1)
        contact = fz > cfg.contact_threshold                  # [K, N, 2]
        valid = (s.episode_step >= cfg.settle_steps)[:, None]  # [N, 1]
        # slip: planar foot speed while in contact
        speed = V[..., :2].norm(dim=-1)
        m = contact & valid[None]
        self._gadd(self.slip_sum, (speed * m).sum(dim=(0, 2)))
        self._gadd(self.slip_n, m.sum(dim=(0, 2)))
        self._gmax(self.slip_max, torch.where(m, speed, torch.zeros_like(speed)).amax(dim=(0, 2)))
        # stumble: tangential force > ratio * normal force, per loaded foot-step
        loaded = fn > cfg.contact_threshold
        stumble = ((fxy > cfg.stumble_ratio * fz.abs()) & loaded).any(dim=0) & valid
        self._gadd(self.stumble_steps, stumble.sum(dim=1))
        self._gadd(self.loaded_steps, (loaded.any(dim=0) & valid).sum(dim=1))
        # impacts: peak F_z over `impact_window` substeps from each touch-down
        W = cfg.impact_window
        for k in range(F.shape[0]):
            c = contact[k]
            open_ = c & ~self.c_prev & (self.win == 0)
            self.wmax = torch.where(open_, torch.zeros_like(self.wmax), self.wmax)
            self.win = torch.where(open_, torch.full_like(self.win, W), self.win)
            self.wvalid = torch.where(open_, valid.expand_as(open_), self.wvalid)
            active = self.win > 0
            self.wmax = torch.where(active, torch.maximum(self.wmax, fz[k]), self.wmax)
            self.win = self.win - active.long()
            closed = active & (self.win == 0) & self.wvalid
            self._gadd(self.impact_sum, (self.wmax * closed).sum(dim=1))
            bins = torch.bucketize(self.wmax, self._impact_edges, right=True)  # [N, 2]
            flat = (self.groups[:, None] * self.impact_hist.shape[1] + bins).view(-1)
            self.impact_hist.view(-1).index_add_(0, flat, closed.view(-1).double())
            self._gadd(self.impact_n, closed.sum(dim=1))
            self._gmax(self.impact_max, torch.where(closed, self.wmax, torch.zeros_like(self.wmax)).amax(dim=1))
            # foot-steps: touch-downs that end at least min_air_time in the air; swings: at least min_swing_time
            landing = c & ~self.c_prev & valid
            step = landing & (self.air >= self._min_air)
            self._gadd(self.steps_n, step.sum(dim=1))
            swing = landing & (self.air >= self._min_swing)
            self._gadd(self.swing_n, swing.sum(dim=1))
            self._gadd(self.swing_air, (self.air * swing).sum(dim=1))
            self.air = torch.where(c, torch.zeros_like(self.air), self.air + 1)
            self.c_prev = c
        zero_walk = (s.mode == 0) & (s.command[:, :3].abs().sum(1) == 0) & valid[:, 0]  # [N]
        foot_up = (~contact).any(dim=2).double().sum(dim=0)  # [N] substeps of this step with a foot off the ground
        self._gadd(self.inplace_n, zero_walk.double() * F.shape[0])
        self._gadd(self.inplace_air, foot_up * zero_walk)
        d = s.done[:, None]                                   # reset worlds start a new episode
        self.win = torch.where(d, torch.zeros_like(self.win), self.win)
        self.air = torch.where(d, torch.zeros_like(self.air), self.air)
        self.c_prev = self.c_prev & ~d

    def _actions(self, s: StepSample) -> None:
        cfg = self.cfg
        a = s.actions.float()
        A, nb2 = cfg.num_actions, cfg.action_bins + 2
        idx = torch.bucketize(a.contiguous(), self._a_edges, right=True)  # 0 under, 1..nb bins, nb+1 over
        flat = ((self.groups[:, None] * A + self._joint[None, :]) * nb2 + idx).view(-1)
        steady = (s.mode == 0) & ~s.standing & (s.episode_step >= cfg.steady_steps)
        for key, mask in (("steady_walk", steady), ("all", torch.ones_like(steady))):
            w = mask.double()
            self.hist[key].view(-1).index_add_(0, flat, w[:, None].expand(-1, A).reshape(-1))
            self._gadd(self.a_sum[key], a.double() * w[:, None])
            self._gadd(self.a_sq[key], a.double().square() * w[:, None])
            self._gadd(self.a_n[key], w)

    def _trace(self, s: StepSample) -> None:
        e = self.cfg.trace_env
        if e is None or self.steps >= self.trace.shape[0]:
            return
        self.trace[self.steps] = torch.cat([s.command[e, :4].float(), s.est_target[e, :4].float(),
                                            s.est[e, :4].float(), s.done[e:e + 1].float()])

    # ------------------------------------------------------------------ results
    def results(self) -> list[dict[str, Any]]:
        """Per group: ``{"metrics": {name: float | None}, "height_bins": [...], "actions": {...}}``.

        A metric whose sample is empty (e.g. no touch-down happened) is ``None``.
        """
        c = {k: v.cpu() for k, v in vars(self).items() if isinstance(v, torch.Tensor)}  # the one host sync
        hist = {k: v.cpu() for k, v in self.hist.items()}
        a_sum = {k: v.cpu() for k, v in self.a_sum.items()}
        a_sq = {k: v.cpu() for k, v in self.a_sq.items()}
        a_n = {k: v.cpu() for k, v in self.a_n.items()}
        zeros = torch.zeros(self.G, dtype=torch.float64)
        survived = zeros.clone().index_add_(0, c["groups"], 1.0 - c["fell_any"].double())
        first_len = zeros.clone().index_add_(0, c["groups"], c["first_len"].double())
        nenv = c["envs_per_group"]
        edges, a_edges = list(self.cfg.height_edges), self._a_edges.cpu()

        def ratio(num: torch.Tensor, den: torch.Tensor) -> float | None:
            return float(num / den) if float(den) > 0 else None

        def if_any(value: torch.Tensor, count: torch.Tensor) -> float | None:
            return float(value) if float(count) > 0 else None

        out = []
        for g in range(self.G):
            n_track = c["n_track"][g]
            m: dict[str, float | None] = {"height_error": ratio(c["h_err"][g], n_track)}
            for i, mode in enumerate(MODES):
                m[f"height_error_{mode}"] = ratio(c["mode_err"][g, i], c["mode_n"][g, i])
            m.update({
                "lin_vel_error": ratio(c["v_err"][g], n_track),
                "lin_vel_error_x": ratio(c["vxy_err"][g, 0], n_track),
                "lin_vel_error_y": ratio(c["vxy_err"][g, 1], n_track),
                "yaw_rate_error": ratio(c["w_err"][g], n_track),
                **{f"lin_vel_error_{d}": ratio(c["dir_v_err"][g, i], c["dir_n"][g, i])
                   for i, d in enumerate(DIRECTIONS[:3])},
                "yaw_rate_error_turn": ratio(c["dir_w_err"][g, 3], c["dir_n"][g, 3]),
                **{f"speed_ratio_{d}": ratio(c["dir_vc"][g, i], c["dir_cc"][g, i]) for i, d in enumerate(DIRECTIONS[:3])},
                "yaw_ratio_turn": ratio(c["dir_wc"][g, 3], c["dir_ww"][g, 3]),
                "survival_rate": ratio(survived[g], nenv[g]),
                "falls": float(c["falls"][g]),
                "falls_per_env": ratio(c["falls"][g], nenv[g]),
                **{f"falls_{mode}": float(c["mode_falls"][g, i]) for i, mode in enumerate(MODES)},
                "falls_after_push": float(c["push_falls"][g]) if math.isfinite(float(c["push_falls"][g])) else None,
                "mean_episode_length": ratio(first_len[g] * self.cfg.policy_dt, nenv[g]),
            })
            for i, k in enumerate(("vx", "vy", "vz", "height")):
                m[f"est_mse_{k}"] = ratio(c["est_se"][g, i], c["est_n"][g])
            q = histogram_quantiles(self._impact_edges.cpu().double(), c["impact_hist"][g], (0.99,))
            p99 = q["q99"][0] if q else None
            m.update({
                "touchdowns": float(c["impact_n"][g]),
                "steps_per_s": ratio(c["steps_n"][g], n_track * self.cfg.policy_dt),
                "swings_per_s": ratio(c["swing_n"][g], n_track * self.cfg.policy_dt),
                "swing_time_mean": ratio(c["swing_air"][g] * self.cfg.physics_dt, c["swing_n"][g]),
                "impact_force_peak": if_any(c["impact_max"][g], c["impact_n"][g]),
                "impact_force_mean": ratio(c["impact_sum"][g], c["impact_n"][g]),
                "impact_force_p99": p99,
                "impact_force_p99_bw": (p99 / self.cfg.body_weight) if (p99 is not None and self.cfg.body_weight) else None,
                "in_place_swing_fraction": ratio(c["inplace_air"][g], c["inplace_n"][g]),
                "slip_speed_mean": ratio(c["slip_sum"][g], c["slip_n"][g]),
                "slip_speed_max": if_any(c["slip_max"][g], c["slip_n"][g]),
                "stumble_rate": ratio(c["stumble_steps"][g], c["loaded_steps"][g]),
                "env_steps": float(n_track),
            })
            bins = [{"lo": edges[i], "hi": edges[i + 1], "count": int(c["bin_n"][g, i]),
                     "height_error": ratio(c["bin_err"][g, i], c["bin_n"][g, i])} for i in range(self._B)]
            actions: dict[str, Any] = {"edges": a_edges.tolist()}
            for key in hist:
                n = float(a_n[key][g])
                mean = a_sum[key][g] / n if n > 0 else None
                std = (a_sq[key][g] / n - mean.square()).clamp(min=0).sqrt() if mean is not None else None
                actions[key] = {"samples": int(n), "counts": hist[key][g].round().long().tolist(),
                                "mean": mean.tolist() if mean is not None else None,
                                "std": std.tolist() if std is not None else None,
                                "quantiles": histogram_quantiles(a_edges, hist[key][g], (0.05, 0.25, 0.5, 0.75, 0.95))}
            out.append({"metrics": m, "height_bins": bins, "actions": actions, "envs": int(nenv[g]),
                        "fall_factors": self._factor_results(c, g)})
        return out

    def _factor_results(self, c: Mapping[str, torch.Tensor], g: int) -> list[dict[str, Any]]:
        """Per factor: bin edges, world-seconds and falls per bin, falls per world-minute (None: no sample)."""
        out = []
        FB, dt = self.cfg.factor_bins, self.cfg.policy_dt
        for i, (name, unit, lo, hi) in enumerate(self.cfg.factors):
            steps, falls = c["factor_steps"][g, i], c["factor_falls"][g, i]
            if float(steps.sum()) == 0:
                continue  # not recorded (no randomization factors in the samples)
            out.append({"name": name, "unit": unit,
                        "edges": [lo + k * (hi - lo) / FB for k in range(FB + 1)],
                        "world_s": (steps * dt).tolist(), "falls": falls.tolist(),
                        "falls_per_min": [float(f / (n * dt / 60.0)) if n > 0 else None
                                          for f, n in zip(falls.tolist(), steps.tolist())]})
        return out

    def trace_dict(self) -> dict[str, list[float]]:
        """The recorded trace of ``trace_env`` (empty if none)."""
        t = self.trace[: min(self.steps, self.trace.shape[0])].cpu()
        names = ("cmd_vx", "cmd_vy", "cmd_wz", "cmd_z", "true_vx", "true_vy", "true_vz", "true_h",
                 "est_vx", "est_vy", "est_vz", "est_h", "done")
        out = {"t": [i * self.cfg.policy_dt for i in range(t.shape[0])]}
        out.update({k: t[:, i].tolist() for i, k in enumerate(names)})
        return out


def histogram_quantiles(edges: torch.Tensor, counts: torch.Tensor, qs: Sequence[float]) -> dict[str, float] | None:
    """Quantiles of a histogram (``counts`` [A, bins + 2] with under/overflow) by linear interpolation in the bin.

    Under/overflow samples are placed at the range ends. Returns ``{"q05": [A values], ...}`` or None if empty.
    """
    counts = counts.double()
    if counts.ndim == 1:
        counts = counts[None]
    total = counts.sum(dim=1)
    if float(total.min()) <= 0:
        return None
    lo, hi = float(edges[0]), float(edges[-1])
    e = torch.cat([torch.tensor([lo]), edges.double().cpu(), torch.tensor([hi])])  # under/overflow: zero-width bins
    cdf = torch.cumsum(counts, dim=1) / total[:, None]
    out = {}
    for q in qs:
        vals = []
        for j in range(counts.shape[0]):
            i = int(torch.searchsorted(cdf[j], torch.tensor(q, dtype=torch.float64)).clamp(max=counts.shape[1] - 1))
            prev = float(cdf[j, i - 1]) if i > 0 else 0.0
            frac = (q - prev) / max(float(cdf[j, i]) - prev, 1e-12)
            vals.append(float(e[i] + min(max(frac, 0.0), 1.0) * (e[i + 1] - e[i])))
        out[f"q{int(round(q * 100)):02d}"] = vals
    return out


def metric_config_for_env(env: Any, *, trace_steps: int = 0, trace_env: int | None = 0, height_bin: float = 0.05,
                          settle_s: float = 0.1, steady_after_s: float = 2.0, **overrides: Any) -> MetricConfig:
    """A :class:`MetricConfig` with the env's rates and a height-bin grid over its commanded height range."""
    c = env.cfg.commands
    lo, hi = command_height_range(c)
    dt = float(env.dt)
    factors = command_factors(c) + tuple(env.randomizer.factor_spec())
    overrides.setdefault("factors", factors)
    overrides.setdefault("body_weight", env.robot.weight(env.sim.mjm))
    return MetricConfig(policy_dt=dt, physics_dt=float(env.sim.physics_dt),
                        height_edges=tuple(height_bin_edges(lo, hi, height_bin)),
                        settle_steps=int(round(settle_s / dt)), steady_steps=int(round(steady_after_s / dt)),
                        num_actions=int(env.num_actions), trace_env=trace_env, trace_steps=trace_steps, **overrides)


def sample_from_env(env: Any, obs: Mapping[str, torch.Tensor], est: torch.Tensor, est_target: torch.Tensor,
                    actions: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor, mode: torch.Tensor,
                    standing: torch.Tensor, episode_step: torch.Tensor,
                    recent_push: torch.Tensor | None = None, factors: torch.Tensor | None = None) -> StepSample:
    """:class:`StepSample` of the step that returned ``obs``.

    ``est``, ``est_target`` (of the observation the action was computed from), ``mode``, ``standing`` and
    ``episode_step`` are read before ``env.step``; the foot forces and velocities are the K physics
    substeps of the step (``sim.sensordata_substeps``).
    """
    succ, lay = obs["successor"], env.frames["successor"]  # columns by name (lalo.frames)
    sim = env.sim
    sub = sim.sensordata_substeps
    force_s = env.foot_force_sensors
    vel_s = env.foot_vel_sensors
    force = torch.stack([-sim.sensor(n, sub) for n in force_s], dim=2)  # the env's sign: +z pushes the foot up
    vel = torch.stack([sim.sensor(n, sub) for n in vel_s], dim=2)
    dones = dones.bool()
    return StepSample(
        command=succ[:, lay.slice("command")], lin_vel=succ[:, lay.slice("lin_vel")],
        yaw_rate=succ[:, lay.index("ang_vel", 2)], height=succ[:, lay.index("height")],
        mode=mode, standing=standing, episode_step=episode_step, est=est[:, :4], est_target=est_target[:, :4],
        actions=actions.clamp(-env.cfg.actions.clip, env.cfg.actions.clip), done=dones, fell=dones & ~time_outs.bool(),  # conservative: numerical-failure resets count as falls
        foot_force=force, foot_vel=vel, recent_push=recent_push, factors=factors,
    )


def rollout(env: Any, policy: Callable[[torch.Tensor], torch.Tensor], duration_s: float, *,
            cfg: MetricConfig | None = None, groups: torch.Tensor | None = None, num_groups: int = 1,
            progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Run ``policy`` (history -> actions, with ``policy.estimate(history)``) in ``env`` for ``duration_s``.

    The env is used as it is (commands sampled by the env, its randomization); call ``env.reset()``
    first for a fresh start. Returns ``{"groups": [per-group results], "trace": {...}, "steps", "wall_s",
    "numerical_failures"}``.
    """
    if not duration_s > 0:
        raise ValueError(f"duration must be > 0 s, got {duration_s}")
    steps = max(1, int(round(duration_s / env.dt)))
    cfg = cfg or metric_config_for_env(env, trace_steps=steps)
    acc = MetricAccumulator(env.num_envs, cfg, device=env.device, groups=groups, num_groups=num_groups)
    failures0 = (env.nonfinite_count + env.overflow_count).clone()
    obs = env.get_observations()
    t0 = time.time()
    every = max(1, steps // 10)
    with torch.no_grad():
        for t in range(steps):
            history = obs["history"]
            est = policy.estimate(history)[:, :4]
            est_target = obs["est_target"]
            mode = env.commands.mode.clone()
            standing = env.commands.standing.clone()
            episode_step = env.episode_length_buf.clone()
            recent_push = env.randomizer.pushed_within(cfg.push_window)
            factors = env.randomizer.factors() if len(cfg.factors) > len(COMMAND_FACTORS) else None
            actions = policy(history)
            obs, _, dones, extras = env.step(actions)
            acc.update(sample_from_env(env, obs, est, est_target, actions, dones, extras["time_outs"], mode, standing,
                                       episode_step, recent_push, factors))
            if progress is not None and ((t + 1) % every == 0 or t + 1 == steps):
                progress(t + 1, steps, time.time() - t0)
    res = acc.results()
    failures = int(env.nonfinite_count + env.overflow_count - failures0)
    for r in res:
        r["metrics"]["numerical_failures"] = float(failures)
    return {"groups": res, "trace": acc.trace_dict(), "steps": steps, "wall_s": time.time() - t0,
            "numerical_failures": failures, "config": dataclasses.asdict(cfg)}


def payload_sweep(env: Any, policy: Callable[[torch.Tensor], torch.Tensor], base_masses: Sequence[float],
                  box_masses: Sequence[float], duration_s: float, *, cfg: MetricConfig | None = None,
                  progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Extra base mass x carried box mass grid in one rollout: the worlds are dealt round-robin to the cells.

    The extra base mass is written with ``randomizer.set_param("base_mass_offset", ...)`` (added to the
    pelvis, replacing that row's draw), the box as ``set_param("box_mass", ...)``: ``box / 2`` on each paddle,
    on top of the Hand Mass Offset row's draw (the carried box of ``randomization.carried_box``). Every other
    randomization stays as configured. The env is reset afterwards.

    Returns ``{"base": [...], "box": [...], "envs_per_cell": [[...]], "survival_rate": [[...]],
    "height_error": [[...]], "lin_vel_error": [[...]], "falls": [[...]], "cells": [per-cell results]}``
    (rows: base masses, columns: box masses).
    """
    base, box = [float(b) for b in base_masses], [float(b) for b in box_masses]
    if not base or not box:
        raise ValueError("payload grid needs at least one base mass and one box mass")
    nb, nx = len(base), len(box)
    G, N = nb * nx, env.num_envs
    if N < G:
        raise ValueError(f"payload grid has {G} cells but only {N} worlds: use --num-envs >= {G}")
    rnd = env.randomizer
    m_base = float(getattr(rnd, "_m_base", 0.0))
    m_hand = float(min(getattr(rnd, "_m_hand", [0.0])))
    if m_base and min(base) <= -m_base:
        raise ValueError(f"extra base mass {min(base)} kg makes the base mass ({m_base} kg) non-positive")
    if m_hand and min(box) / 2 <= -m_hand:
        raise ValueError(f"box mass {min(box)} kg makes a hand mass ({m_hand} kg) non-positive")
    dev = env.device
    cell = torch.arange(N, device=dev) % G
    base_t = torch.tensor(base, device=dev)[cell // nx]
    box_t = torch.tensor(box, device=dev)[cell % nx]
    rnd.set_param("base_mass_offset", base_t)
    rnd.set_param("box_mass", box_t)
    env.reset()
    res = rollout(env, policy, duration_s, cfg=cfg, groups=cell, num_groups=G, progress=progress)
    cells = res["groups"]

    def grid(key: str) -> list[list[float | None]]:
        return [[cells[i * nx + j]["metrics"][key] for j in range(nx)] for i in range(nb)]

    return {"base": base, "box": box, "duration_s": duration_s,
            "envs_per_cell": [[cells[i * nx + j]["envs"] for j in range(nx)] for i in range(nb)],
            "survival_rate": grid("survival_rate"), "height_error": grid("height_error"),
            "lin_vel_error": grid("lin_vel_error"), "falls": grid("falls"),
            "numerical_failures": res["numerical_failures"], "wall_s": res["wall_s"],
            "cells": [{"base": base[i // nx], "box": box[i % nx], **c["metrics"]} for i, c in enumerate(cells)]}


LEVEL_SWEEP_KEYS = ("survival_rate", "falls_per_env", "lin_vel_error", "yaw_rate_error", "height_error",
                    "est_mse_vx", "est_mse_vy", "falls_after_push")


def level_sweep(env: Any, policy: Callable[[torch.Tensor], torch.Tensor], levels: Sequence[float],
                duration_s: float, *, cfg: MetricConfig | None = None,
                progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Robustness to the randomization strength in one rollout: the worlds are dealt round-robin to ``levels``
    (ℓ of the per-world curriculum: 0 nominal reset and push rows, 1 the full Table III; the ``startup`` rows
    are always full), held there (``Randomizer.set_levels``), and the env is reset.

    Returns ``{"levels": [...], "envs_per_level": [...], <key>: [...] for LEVEL_SWEEP_KEYS,
    "cells": [per-level metrics]}``.
    """
    lv = [float(v) for v in levels]
    if not lv:
        raise ValueError("level sweep needs at least one level")
    G, N = len(lv), env.num_envs
    if N < G:
        raise ValueError(f"level sweep has {G} levels but only {N} worlds: use --num-envs >= {G}")
    cell = torch.arange(N, device=env.device) % G
    env.randomizer.set_levels(torch.tensor(lv, device=env.device)[cell])  # checks the range
    env.reset()
    res = rollout(env, policy, duration_s, cfg=cfg, groups=cell, num_groups=G, progress=progress)
    cells = res["groups"]
    return {"levels": lv, "duration_s": duration_s, "envs_per_level": [c["envs"] for c in cells],
            **{k: [c["metrics"][k] for c in cells] for k in LEVEL_SWEEP_KEYS},
            "numerical_failures": res["numerical_failures"], "wall_s": res["wall_s"],
            "cells": [{"level": lv[i], **c["metrics"]} for i, c in enumerate(cells)]}


def aggregate(runs: Iterable[Mapping[str, Any]], keys: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single run) of each metric over runs.

    ``None`` and non-finite values are left out; ``n`` counts the values used (mean/std are None if 0).
    """
    runs = list(runs)
    if keys is None:
        keys = list(dict.fromkeys(k for r in runs for k in r))
    out: dict[str, dict[str, Any]] = {}
    for k in keys:
        vals = [float(r[k]) for r in runs if isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool)
                and math.isfinite(float(r[k]))]
        n = len(vals)
        if n == 0:
            out[k] = {"mean": None, "std": None, "n": 0}
            continue
        mean = sum(vals) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else 0.0
        out[k] = {"mean": mean, "std": std, "n": n}
    return out


def aggregate_grids(grids: Sequence[Sequence[Sequence[float | None]]]) -> dict[str, list[list[float | None]]]:
    """Cell-wise mean / sample std / count of equally shaped grids (lists of rows)."""
    if not grids:
        return {"mean": [], "std": [], "n": []}
    rows, cols = len(grids[0]), len(grids[0][0])
    out: dict[str, list[list[Any]]] = {k: [[None] * cols for _ in range(rows)] for k in ("mean", "std", "n")}
    for i in range(rows):
        for j in range(cols):
            a = aggregate([{"v": g[i][j]} for g in grids])["v"]
            for k in out:
                out[k][i][j] = a[k]
    return out
