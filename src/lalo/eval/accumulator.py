"""The vectorised accumulators of lalo-eval's metrics (§IV-B; definitions: :data:`lalo.eval.metric_config.METRICS`).

:class:`StepSample` is what one policy step gives the metrics; :class:`MetricAccumulator` keeps sums, counts and
maxima per group of worlds in torch tensors on the env's device (no Python loop over worlds, no host read per step)
and turns them into plain dicts in :meth:`MetricAccumulator.results`.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from lalo.env.commands import DIRECTIONS, MODES, command_direction
from lalo.eval.metric_config import COMMAND_FACTORS, IMPACT_HIST_BIN, IMPACT_HIST_MAX, MetricConfig

__all__ = ["MetricAccumulator", "StepSample", "histogram_quantiles"]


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
