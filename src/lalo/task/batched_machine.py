"""The phase machine of :mod:`lalo.task.phases` for N worlds at once, in torch (batched MuJoCo Warp trials).

:class:`BatchedTaskMachine` runs the same phases, rules, gains and timeouts as
:class:`lalo.task.phases.BoxTaskMachine` (carry ``"waist"``: both scenarios, the pallet's highest box or the
rack's nearest) with the state of every world in tensors: a phase index per world, and each transition a
masked tensor update. Per control step there is no Python loop over worlds.

Only the arm planning runs in Python, once per world at the few events that need it (a pick planned after
the squat, the lift and carry segments on a closed grasp, a place planned before the swing and after the
squat, the retract after the release: about five per cycle, i.e. one every ~6 s of a world's time). These
solve the pinocchio IK of :class:`lalo.task.manipulation.ArmPlanner` exactly as the C path does (a damped
least-squares iteration per paddle pitch, no batched form) and append the waypoints to that world's
:class:`lalo.task.manipulation.JointTrajectory`; the segments are mirrored into tensors and sampled in torch at
the policy rate (:class:`lalo.task.batched_arms.ArmSegments`). The gravity compensation of the arm targets
(``UpperBodyIK.gravity_compensated_targets``) is tabulated along each new segment at those events and
interpolated in torch (exact at the waypoints, within ~1e-4 rad between them).

Transitions are logged like the C machine's (time, from, to, why @ pose); the texts of the reasons that
summaries count (``pick refused``, ``no grasp``, ``timeout``, ...) are the same.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from lalo.task.batched_arms import ArmSegments
from lalo.task.ik import UnreachableError
from lalo.task.manipulation import ArmPlanner, JointTrajectory, PickPlan, PlacePlan, box_axes
from lalo.task.phases import NAV_PHASES, MachineConfig, Phase, TaskGoal, place_candidates, place_refusal, \
    retract_waypoints, swing_reason

__all__ = ["BatchedTaskMachine", "PHASES"]

PHASES: tuple[Phase, ...] = tuple(Phase)
P = {ph: i for i, ph in enumerate(PHASES)}
_NAV = torch.tensor([P[p] for p in NAV_PHASES])
_DROP_CHECK = torch.tensor([P[p] for p in (Phase.LIFT, Phase.SWING) + NAV_PHASES + (Phase.PLACE_SQUAT, Phase.LOWER)])
_NEEDS_POSE = torch.tensor([P[p] for p in (Phase.SEEK, Phase.SQUAT) + NAV_PHASES])


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


class BatchedTaskMachine:
    """Phase machines of ``num_worlds`` robots (one goal layout, per-world box mass).

    Args:
        goal: the layout (source, place targets, cycles, pick rule); ``carry`` must be ``"waist"``.
        planner: the arm planner (shared: one box size).
        nominal_mass: [N] kg each world's arms are planned and compensated for.
        cfg: gains and timeouts (``cfg.nominal_mass`` is replaced by ``nominal_mass``).
        source_centers: [N, 3] each world's source centre (default: ``goal.source_center`` for all).
    """

    def __init__(self, goal: TaskGoal, planner: ArmPlanner, nominal_mass: Sequence[float],
                 cfg: MachineConfig | None = None, device: str | torch.device = "cpu",
                 source_centers: torch.Tensor | None = None):
        if goal.carry != "waist":
            raise ValueError(f"the batched machine runs carry='waist' only (got {goal.carry!r}): it has no walk carry "
                             "yet; use lalo-task trials without --batched")
        if goal.pick_rule not in ("nearest", "highest"):
            raise ValueError(f"pick_rule must be 'nearest' or 'highest', got {goal.pick_rule!r}")
        if goal.cycles < 1 or goal.cycles > len(goal.place_targets):
            raise ValueError(f"cycles must be 1..{len(goal.place_targets)} (one place target each), got {goal.cycles}")
        self.goal, self.planner, self.cfg = goal, planner, cfg or MachineConfig()
        self.device = dev = torch.device(device)
        self._cpu = dev.type == "cpu"
        f64 = dict(dtype=torch.float64, device=dev)
        self.mass = torch.as_tensor(np.asarray(nominal_mass, dtype=np.float64), **f64)
        N = self.num_worlds = len(self.mass)
        self.mass_np = self.mass.cpu().numpy()
        self.places = torch.as_tensor(np.stack(goal.place_targets), **f64)          # [S, 4, 4]
        S = len(goal.place_targets)
        z = lambda *s: torch.zeros(*s, **f64)
        src = goal.source_center if source_centers is None else source_centers
        self.source = torch.as_tensor(src, **f64).expand(N, 3).clone() if torch.as_tensor(src).dim() == 1 else \
            torch.as_tensor(src, **f64).clone()
        self.phase = torch.full((N,), P[Phase.SEEK], dtype=torch.long, device=dev)
        self.phase_start = z(N)
        self.cycle = torch.zeros(N, dtype=torch.long, device=dev)
        self.cycle_start = z(N)
        self.settled_since = torch.full((N,), math.nan, **f64)
        self.turn_heading = torch.full((N,), math.nan, **f64)
        self.tracked = torch.eye(4, **f64).repeat(N, 1, 1)
        self.has_tracked = torch.zeros(N, dtype=torch.bool, device=dev)
        self.tracked_at_pick = torch.eye(4, **f64).repeat(N, 1, 1)
        self.nav_xy, self.nav_yaw = z(N, 2), z(N)
        self.reapproaches = torch.zeros(N, dtype=torch.long, device=dev)
        self.realigns = torch.zeros(N, dtype=torch.long, device=dev)
        self.fine_align = torch.zeros(N, dtype=torch.bool, device=dev)     # NAV_ALIGN re-aligns before the squat
        self.fine_heading = z(N)                                            # ... to this (box) heading
        self.stop_heading = z(N, 2)            # sum of (cos, sin) of the box heading estimated in NAV_STOP
        self.place_T = torch.eye(4, **f64).repeat(N, 1, 1)                 # the target the place was planned for
        self.has_place_T = torch.zeros(N, dtype=torch.bool, device=dev)
        self.z_target = torch.full((N,), self.cfg.walk_height, **f64)
        self.payload = z(N)
        self.seek_missed_at = torch.full((N,), -math.inf, **f64)   # last SEEK frame without a box at the source
        self.seek_turned_at = torch.full((N,), -math.inf, **f64)   # last SEEK step turning toward the source
        self.seek_walked_at = torch.full((N,), -math.inf, **f64)   # last SEEK step walking toward the source
        self.rise_z0, self.rise_t0 = z(N), z(N)   # z* and time the stand-up with a box starts from (LIFT)
        self.has_pick = torch.zeros(N, dtype=torch.bool, device=dev)
        self.slot = torch.full((N,), -1, dtype=torch.long, device=dev)
        self.free = torch.ones(N, S, dtype=torch.bool, device=dev)
        self.took_estimate = torch.zeros(N, dtype=torch.bool, device=dev)   # tracked taken from this step's frame
        self.attach = torch.zeros(N, dtype=torch.bool, device=dev)
        self.release = torch.zeros(N, dtype=torch.bool, device=dev)
        self._odo_t: list[float] = []
        self._odo_xy: list[torch.Tensor] = []
        # host side, per world (event rate only)
        self.history: list[list[tuple[float, str, str, str]]] = [[] for _ in range(N)]
        self.reason = [""] * N
        self.cycle_times: list[list[float]] = [[] for _ in range(N)]
        self.placed: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(N)]
        self.picks: list[PickPlan | None] = [None] * N
        self.place_plans: list[PlacePlan | None] = [None] * N
        vmax = planner.robot.velocity_limit[planner.ik.upper_ids].copy()
        vmax[0] = self.cfg.waist_speed / self.cfg.arm_speed_fraction  # the waist swings the box: slow
        self.arms = [JointTrajectory(planner.ready, vmax, speed_fraction=self.cfg.arm_speed_fraction) for _ in range(N)]
        self.segments = ArmSegments(planner.ik, planner.ready, self.mass_np, dev)  # the arms in tensors
        self.t_end = z(N)
        self._pending: list[tuple[torch.Tensor, torch.Tensor, int, str, torch.Tensor | None]] = []

    # -- views -----------------------------------------------------------------------------------
    def phase_is(self, *phases: Phase) -> torch.Tensor:
        ids = torch.tensor([P[p] for p in phases], device=self.device)
        return torch.isin(self.phase, ids)

    @property
    def finished(self) -> torch.Tensor:
        return self.phase_is(Phase.DONE, Phase.FAILED)

    @property
    def needs_box_pose(self) -> torch.Tensor:
        """[N] bool: SEEK, the walk to the pick pose and SQUAT read detections (all navigation is to a pick here)."""
        return torch.isin(self.phase, _NEEDS_POSE.to(self.device))

    @property
    def place_index(self) -> torch.Tensor:
        """[N] the slot the held box goes to (the first free one until one is chosen)."""
        first = torch.argmax(self.free.to(torch.int8), dim=1)
        return torch.where(self.slot >= 0, self.slot, first)

    @property
    def place_target(self) -> torch.Tensor:
        """[N, 4, 4] ``BoxTaskMachine.place_target``: the planned (possibly shifted) target, else the slot's centre."""
        return torch.where(self.has_place_T[:, None, None], self.place_T, self.places[self.place_index])

    # -- bookkeeping -------------------------------------------------------------------------------
    def _none(self, mask: torch.Tensor) -> bool:
        """True if no world is in ``mask`` -- asked only on the CPU, where it costs no sync (a shortcut)."""
        return self._cpu and not bool(mask.any())

    def _go(self, t: float, mask: torch.Tensor, phase: Phase, why: str, val: torch.Tensor | None = None) -> None:
        """Masked transition; ``why`` is formatted per world with ``{v}`` = ``val`` at the end of the step."""
        if self._none(mask):
            return
        self._pending.append((mask.clone(), self.phase.clone(), P[phase], why, None if val is None else val.clone()))
        self.phase = torch.where(mask, P[phase], self.phase)
        self.phase_start = torch.where(mask, t, self.phase_start)
        self.settled_since = torch.where(mask, math.nan, self.settled_since)
        self.turn_heading = torch.where(mask, math.nan, self.turn_heading)
        self.fine_align = self.fine_align & ~mask
        self.stop_heading = torch.where(mask[:, None], 0.0, self.stop_heading)

    def _fail(self, t: float, mask: torch.Tensor, why: str, val: torch.Tensor | None = None) -> None:
        self._go(t, mask, Phase.FAILED, why, val)

    def fail(self, t: float, mask: torch.Tensor, why: str) -> None:
        """Fail the worlds of ``mask`` that are not finished (e.g. ``"robot fell"`` from the runner)."""
        self._fail(t, mask & ~self.finished, why)
        self._flush(t)

    def _flush(self, t: float) -> None:
        """Write the pending transitions to the host-side history (one sync; only worlds that moved)."""
        if not self._pending:
            return
        masks = torch.stack([p[0] for p in self._pending])
        if bool(masks.any()):
            xy, yaw = self._obs_xy.cpu().numpy(), self._obs_yaw.cpu().numpy()
            for mask, before, to, why, val in self._pending:
                ids = mask.nonzero().flatten().cpu().tolist()
                if not ids:
                    continue
                b = before.cpu().numpy()
                v = None if val is None else val.cpu().numpy()
                for i in ids:
                    text = why.format(v=None if v is None else v[i]) if "{" in why else why
                    where = f" @({xy[i, 0]:.2f}, {xy[i, 1]:.2f}, {math.degrees(yaw[i]):.0f} deg)"
                    self.history[i].append((round(t, 3), PHASES[b[i]].value, PHASES[to].value, text + where))
                    if to == P[Phase.FAILED]:
                        self.reason[i] = text
        self._pending.clear()

    # -- perception ------------------------------------------------------------------------------
    def _candidates(self, det_p: torch.Tensor, det_ok: torch.Tensor) -> torch.Tensor:
        """[N, B] detections at the source (within ``source_radius``) and not on a place slot."""
        near_src = torch.linalg.norm(det_p[..., :2] - self.source[:, None, :2], dim=-1) <= self.goal.source_radius
        d_slot = torch.linalg.norm(det_p[..., None, :2] - self.places[:, :2, 3], dim=-1)   # [N, B, S]
        on_slot = (d_slot < self.cfg.placed_radius).any(-1)
        return det_ok & near_src & ~on_slot

    def _select(self, det_p: torch.Tensor, cand: torch.Tensor, base_xy: torch.Tensor) -> torch.Tensor:
        """[N] index of the chosen candidate (the highest, or the nearest to the robot)."""
        if self.goal.pick_rule == "highest":
            key = torch.where(cand, det_p[..., 2], -math.inf)
        else:
            key = torch.where(cand, -torch.linalg.norm(det_p[..., :2] - base_xy[:, None], dim=-1), -math.inf)
        return torch.argmax(key, dim=1)

    def _retarget_higher(self, mask: torch.Tensor, det_T: torch.Tensor, det_ok: torch.Tensor) -> torch.Tensor:
        """[N] ``highest`` rule: a candidate more than ``higher_box_margin`` above the tracked box took the track of
        ``mask`` (``BoxTaskMachine._retarget_higher``)."""
        if self.goal.pick_rule != "highest":
            return torch.zeros_like(mask)
        p = det_T[..., :3, 3]
        higher = self._candidates(p, det_ok) & (p[..., 2] > self.tracked[:, None, 2, 3] + self.cfg.higher_box_margin)
        ok = mask & self.has_tracked & higher.any(1)
        k = torch.argmax(torch.where(higher, p[..., 2], -math.inf), dim=1)
        sel = det_T[torch.arange(self.num_worlds, device=self.device), k]
        self.tracked = torch.where(ok[:, None, None], sel, self.tracked)
        self.took_estimate |= ok
        return ok

    def _track(self, t: float, mask: torch.Tensor, det_T: torch.Tensor, det_ok: torch.Tensor) -> torch.Tensor:
        """Update the tracked box of ``mask`` from this step's detections (nearest within the association radius)."""
        dist = torch.linalg.norm(det_T[..., :3, 3] - self.tracked[:, None, :3, 3], dim=-1)
        dist = torch.where(det_ok, dist, math.inf)
        best = torch.argmin(dist, dim=1)
        ok = mask & self.has_tracked & (dist.gather(1, best[:, None])[:, 0] < self.cfg.association_radius)
        sel = det_T[torch.arange(self.num_worlds, device=self.device), best]
        self.tracked = torch.where(ok[:, None, None], sel, self.tracked)
        self.took_estimate |= ok
        return ok

    def _pick_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Stand pose facing the tracked box (``BoxTaskMachine._pick_pose``): ``standoff`` in front of it along its
        horizontal axis nearest the source heading."""
        R = self.tracked[:, :3, :3]
        a = torch.cat([R, -R], dim=2)[:, :, [0, 3, 1, 4, 2, 5]]             # [N, 3, 6]: +x, -x, +y, -y, +z, -z
        yaw = torch.atan2(a[:, 1], a[:, 0])
        c = torch.cos(_wrap(yaw - self.goal.source_yaw))
        c = torch.where(a[:, 2].abs() > 0.5, -math.inf, c)
        k = torch.argmax(c, dim=1)
        facing_box = torch.isfinite(c).any(1) & (self.cfg.pick_heading == "box")
        heading = torch.where(facing_box, yaw.gather(1, k[:, None])[:, 0], torch.full_like(yaw[:, 0], self.goal.source_yaw))
        u = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
        return self.tracked[:, :2, 3] - self.cfg.standoff * u, heading

    # -- navigation ------------------------------------------------------------------------------
    def _line_coords(self, base_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        d = self.nav_xy - base_xy
        u = torch.stack([torch.cos(self.nav_yaw), torch.sin(self.nav_yaw)], -1)
        along = (d * u).sum(-1)
        cross = u[:, 0] * d[:, 1] - u[:, 1] * d[:, 0]
        return along, cross, torch.linalg.norm(d, dim=-1)

    def _start_nav(self, t: float, mask: torch.Tensor, base_xy: torch.Tensor, base_yaw: torch.Tensor) -> None:
        c = self.cfg
        if self._none(mask):
            return
        self.reapproaches = torch.where(mask, 0, self.reapproaches)
        self.realigns = torch.where(mask, 0, self.realigns)
        xy, yaw = self._pick_pose()
        self.nav_xy = torch.where(mask[:, None], xy, self.nav_xy)
        self.nav_yaw = torch.where(mask, yaw, self.nav_yaw)
        along, cross, _ = self._line_coords(base_xy)
        head_err = _wrap(self.nav_yaw - base_yaw).abs()
        at = (along.abs() < c.at_goal_tolerance) & (cross.abs() < c.at_goal_tolerance)
        self._go(t, mask & at & (head_err < c.at_goal_heading_tolerance), Phase.NAV_STOP,
                 "already at the pick pose ({v[0]:+.2f} m, {v[1]:+.2f} m)", torch.stack([along, cross], -1))
        self._go(t, mask & at & (head_err >= c.at_goal_heading_tolerance), Phase.NAV_ALIGN,
                 "at the pick pose, heading {v:.0f} deg off", torch.rad2deg(head_err))
        line = (along > 0.0) & (cross.abs() < c.line_tolerance) & (head_err < 3 * c.heading_tolerance)
        self._go(t, mask & ~at & line, Phase.NAV_APPROACH, "on the final line to the pick pose")
        self._go(t, mask & ~at & ~line, Phase.NAV_TURN, "turn toward the pick approach waypoint")

    def _steer(self, wz: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        mag = wz.abs().clamp(min=c.min_turn_rate).clamp(max=c.turn_rate)
        return torch.where(wz.abs() < c.steer_deadband, 0.0, torch.copysign(mag, wz))

    def _stand(self, z: torch.Tensor) -> torch.Tensor:
        vx = torch.where(self.payload > 0, torch.where(self._heavy(), self.cfg.heavy_stand_vx,
                                                       self.cfg.loaded_stand_vx), 0.0)
        zero = torch.zeros_like(z)
        return torch.stack([vx, zero, zero, z], -1)

    def _heavy(self) -> torch.Tensor:
        """[N] ``BoxTaskMachine.heavy``: the held box is ``heavy_mass`` or more."""
        return self.payload >= self.cfg.heavy_mass

    def _rise(self, t: float, m: torch.Tensor) -> None:
        """``BoxTaskMachine._rise`` for the worlds of ``m``."""
        c = self.cfg
        z = torch.full_like(self.z_target, c.walk_height)
        if c.heavy_rise_rate > 0:
            rising = (self.rise_z0 + c.heavy_rise_rate * (t - self.rise_t0)).clamp(max=c.walk_height)
            z = torch.where(self._heavy(), rising, z)
        self.z_target = torch.where(m, z, self.z_target)

    def _squat_height(self, box_z: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        return (box_z - c.box_above_pelvis).clamp(c.min_height, c.max_height)

    def _settled(self, t: float, mask: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``BoxTaskMachine._settled`` for the worlds of ``mask`` (others keep their timer)."""
        reset = mask & ~cond
        start = mask & cond & torch.isnan(self.settled_since)
        self.settled_since = torch.where(reset, math.nan, torch.where(start, t, self.settled_since))
        return mask & cond & (t - self.settled_since >= self.cfg.settle_time)

    def _speed(self) -> torch.Tensor:
        t0, t1 = self._odo_t[0], self._odo_t[-1]
        if t1 <= t0:
            return torch.zeros(self.num_worlds, dtype=torch.float64, device=self.device)
        return torch.linalg.norm(self._odo_xy[-1] - self._odo_xy[0], dim=-1) / (t1 - t0)

    def _nav_step(self, t: float, m: torch.Tensor, base_xy, base_yaw, det_T, det_ok) -> torch.Tensor:
        """Commands [N, 4] of the navigation phases (rows outside ``m`` are unused)."""
        c = self.cfg
        z = self.z_target.clone()
        stand = self._stand(z)
        upd = self._retarget_higher(m, det_T, det_ok)
        upd = upd | self._track(t, m & ~upd, det_T, det_ok)
        xy, yaw = self._pick_pose()
        self.nav_xy = torch.where(upd[:, None], xy, self.nav_xy)
        self.nav_yaw = torch.where(upd, yaw, self.nav_yaw)
        ph = self.phase.clone()
        cmd = stand.clone()
        zero = torch.zeros_like(z)
        u_goal = torch.stack([torch.cos(self.nav_yaw), torch.sin(self.nav_yaw)], -1)
        wp = self.nav_xy - c.approach_distance * u_goal
        d = wp - base_xy
        dist_wp = torch.linalg.norm(d, dim=-1)
        # NAV_TURN
        mt = m & (ph == P[Phase.NAV_TURN])
        near = mt & (dist_wp < c.waypoint_tolerance)
        self._go(t, near, Phase.NAV_ALIGN, f"within {c.waypoint_tolerance:.2f} m of the waypoint")
        turn = mt & ~near
        self.turn_heading = torch.where(turn & torch.isnan(self.turn_heading), torch.atan2(d[:, 1], d[:, 0]),
                                        self.turn_heading)
        err = _wrap(self.turn_heading - base_yaw)
        self._go(t, turn & (err.abs() < c.heading_tolerance), Phase.NAV_WALK, "facing the waypoint")
        cmd = torch.where(turn[:, None], torch.stack([zero, zero, torch.copysign(torch.full_like(z, c.turn_rate), err),
                                                      z], -1), cmd)
        # NAV_WALK
        mw = m & (ph == P[Phase.NAV_WALK])
        err = _wrap(torch.atan2(d[:, 1], d[:, 0]) - base_yaw)
        ahead = (d * torch.stack([torch.cos(base_yaw), torch.sin(base_yaw)], -1)).sum(-1)
        reached = mw & ((dist_wp < c.waypoint_tolerance) | (ahead < 0))
        self._go(t, reached, Phase.NAV_ALIGN, "reached the waypoint ({v:.2f} m)", dist_wp)
        walk = mw & ~reached
        self._go(t, walk & (err.abs() > 4 * c.heading_tolerance), Phase.NAV_TURN, "heading off by {v:.0f} deg",
                 torch.rad2deg(err))
        cmd = torch.where(walk[:, None], torch.stack([torch.full_like(z, c.walk_speed), zero,
                                                      self._steer(c.heading_gain * err), z], -1), cmd)
        # NAV_ALIGN
        ma = m & (ph == P[Phase.NAV_ALIGN])
        err = _wrap(self.nav_yaw - base_yaw)
        fine = self.fine_align.clone()
        err = torch.where(fine, _wrap(self.fine_heading - base_yaw), err)
        tol = torch.where(fine, torch.full_like(z, c.squat_heading_tolerance), torch.full_like(z, c.heading_tolerance))
        rate = torch.where(fine, torch.full_like(z, c.fine_turn_rate), torch.full_like(z, c.turn_rate))
        self._go(t, ma & (err.abs() < tol), Phase.NAV_APPROACH, "facing the goal")
        cmd = torch.where(ma[:, None], torch.stack([zero, zero, torch.copysign(rate, err), z], -1), cmd)
        # NAV_APPROACH
        mp = m & (ph == P[Phase.NAV_APPROACH])
        along, cross, _ = self._line_coords(base_xy)
        missed = mp & (along < c.line_tolerance + 0.15) & (cross.abs() > c.max_final_offset)
        self.reapproaches = self.reapproaches + missed.long()
        over = missed & (self.reapproaches > c.max_reapproaches)
        self._fail(t, over, f"pick pose missed by {{v:.2f}} m sideways {c.max_reapproaches + 1} times", cross.abs())
        self._go(t, missed & ~over, Phase.NAV_TURN, "{v:.2f} m off the final line: approach again", cross.abs())
        stop = mp & ~missed & (along <= c.coast_distance)
        self._go(t, stop, Phase.NAV_STOP, "stop {v:.2f} m before the pick pose", along)
        go_on = mp & ~missed & ~stop
        wz = self._steer(c.heading_gain * err + c.cross_track_gain * cross)
        vy = (c.sidestep_gain * cross).clamp(-c.sidestep_speed, c.sidestep_speed) if c.sidestep == "on" else zero
        cmd = torch.where(go_on[:, None], torch.stack([torch.full_like(z, c.approach_speed), vy, wz, z], -1), cmd)
        # NAV_STOP
        ms = m & (ph == P[Phase.NAV_STOP])
        add = ms & upd
        self.stop_heading = self.stop_heading + add[:, None] * torch.stack([torch.cos(self.nav_yaw),
                                                                             torch.sin(self.nav_yaw)], -1)
        speed = self._speed()
        late = ms & (t - self.phase_start > c.stop_timeout)
        self._fail(t, late, "does not stop at the pick pose: walks on at {v:.2f} m/s "
                            f"{c.stop_timeout:.0f} s after the stop command", speed)
        ok = self._settled(t, ms & ~late, speed < c.still_speed)
        seen = (self.stop_heading != 0).any(-1)
        box_yaw = torch.where(seen, torch.atan2(self.stop_heading[:, 1], self.stop_heading[:, 0]), self.nav_yaw)
        err = _wrap(box_yaw - base_yaw)
        realign = ok & (err.abs() > c.squat_heading_tolerance) & (self.realigns < c.max_realigns)
        self.realigns = self.realigns + realign.long()
        self._go(t, realign, Phase.NAV_ALIGN, "heading {v[0]:+.0f} deg off the box before the squat: turn again "
                 "({v[1]:.0f}/" f"{c.max_realigns})", torch.stack([torch.rad2deg(err), self.realigns.double()], -1))
        self.fine_align = self.fine_align | realign
        self.fine_heading = torch.where(realign, box_yaw, self.fine_heading)
        ok = ok & ~realign
        self.z_target = torch.where(ok, self._squat_height(self.tracked[:, 2, 3]), self.z_target)
        self._go(t, ok, Phase.SQUAT, "at the pick pose ({v[0]:+.0f} deg); squat to {v[1]:.2f} m",
                 torch.stack([torch.rad2deg(err), self.z_target], -1))
        return cmd

    # -- the step --------------------------------------------------------------------------------
    def step(self, t: float, base_xy: torch.Tensor, base_yaw: torch.Tensor, base_height: torch.Tensor,
             T_world_pelvis: torch.Tensor, q_upper: torch.Tensor, det_T: torch.Tensor, det_ok: torch.Tensor,
             has_frame: torch.Tensor, contact: torch.Tensor, holding: torch.Tensor, active: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """Advance one policy step of the worlds in ``active``; returns the commands [N, 4] and the
        gravity-compensated upper-body targets [N, 15]. ``det_T`` [N, B, 4, 4] / ``det_ok`` [N, B]: this step's
        detections (``has_frame`` [N]: a frame was taken, even if empty); ``contact`` [N, 2]: the paddles touch the
        tracked box; ``holding`` [N]: the grasp holds it. :attr:`attach` / :attr:`release` / :attr:`took_estimate`
        say what the runner should do."""
        c = self.cfg
        self._obs_xy, self._obs_yaw = base_xy, base_yaw
        self.attach = torch.zeros_like(self.attach)
        self.release = torch.zeros_like(self.release)
        self.took_estimate = torch.zeros_like(self.took_estimate)
        self._odo_t.append(t)
        self._odo_xy.append(base_xy.clone())
        while t - self._odo_t[0] > 0.3:
            self._odo_t.pop(0)
            self._odo_xy.pop(0)
        live = active & ~self.finished
        self._fail(t, live & (t - self.phase_start > c.phase_timeout), f"timeout: {c.phase_timeout:.0f} s in phase "
                   "{v}", None)
        drop = active & torch.isin(self.phase, _DROP_CHECK.to(self.device)) & self.has_pick & ~holding
        self._fail(t, drop, "box dropped in phase {v}", None)
        cmd = self._stand(self.z_target)
        det_ok = det_ok & has_frame[:, None]
        ph = torch.where(active, self.phase, -1)
        # SEEK
        m = ph == P[Phase.SEEK]
        cand = self._candidates(det_T[..., :3, 3], det_ok)
        found = m & has_frame & cand.any(1)
        sel = det_T[torch.arange(self.num_worlds, device=self.device), self._select(det_T[..., :3, 3], cand, base_xy)]
        self.tracked = torch.where(found[:, None, None], sel, self.tracked)
        self.has_tracked |= found
        self.took_estimate |= found
        self._start_nav(t, found, base_xy, base_yaw)
        timeout = m & ~found & (t - torch.maximum(self.phase_start, self.seek_turned_at) > c.perception_timeout)
        self._fail(t, timeout, f"no box detected at the source for {c.perception_timeout:.0f} s")
        # a frame showed no box: turn in place toward the source centre (BoxTaskMachine._look_at_source)
        self.seek_missed_at = torch.where(m & has_frame & ~found, t, self.seek_missed_at)
        d = self.source[:, :2] - base_xy
        err = _wrap(torch.atan2(d[:, 1], d[:, 0]) - base_yaw)
        # ... then walk toward it while farther than seek_distance (turning in place again beyond 4 x the tolerance)
        far = torch.linalg.norm(d, dim=-1) > c.seek_distance
        walking = far & (self.seek_walked_at >= self.phase_start)
        tol = torch.where(walking, torch.full_like(err, 4 * c.heading_tolerance),
                          torch.full_like(err, c.heading_tolerance))
        missed = m & ~found & ~timeout & (self.seek_missed_at >= self.phase_start)
        look = missed & (err.abs() > tol)
        faced_miss = self.seek_missed_at > self.seek_turned_at   # a frame taken facing the source missed too
        walk = missed & ~look & far & (walking | faced_miss)
        self.seek_turned_at = torch.where(look | walk, t, self.seek_turned_at)
        self.seek_walked_at = torch.where(walk, t, self.seek_walked_at)
        cmd[:, 2] = torch.where(look, torch.copysign(torch.full_like(err, c.turn_rate), err), cmd[:, 2])
        cmd[:, 0] = torch.where(walk, c.walk_speed, cmd[:, 0])
        cmd[:, 2] = torch.where(walk, self._steer(c.heading_gain * err), cmd[:, 2])
        # navigation
        m = torch.isin(ph, _NAV.to(self.device))
        if not self._none(m):
            cmd = torch.where(m[:, None], self._nav_step(t, m, base_xy, base_yaw, det_T, det_ok), cmd)
        # SQUAT: plan the pick from a fresh frame once the height is reached (event)
        m = ph == P[Phase.SQUAT]
        up = self._retarget_higher(m, det_T, det_ok)   # a box on top of the one squatted for: squat for it instead
        self._track(t, m & ~up, det_T, det_ok)
        self.z_target = torch.where(up, self._squat_height(self.tracked[:, 2, 3]), self.z_target)
        self._go(t, up, Phase.SQUAT, "a higher box seen: squat to {v:.2f} m", self.z_target)
        plan = self._settled(t, m, (base_height - self.z_target).abs() < c.height_tolerance) & has_frame
        done = self.t_end <= t
        # REACH
        self._go(t, (ph == P[Phase.REACH]) & done, Phase.GRASP, "paddles pressed on the box faces")
        # GRASP
        m = ph == P[Phase.GRASP]
        self.attach = m.clone()
        held = m & holding
        self.payload = torch.where(held, self.mass, self.payload)
        self.rise_z0 = torch.where(held, self.z_target, self.rise_z0)
        self.rise_t0 = torch.where(held, t, self.rise_t0)
        self._rise(t, held)
        self._fail(t, m & ~holding & (t - self.phase_start > c.grasp_timeout),
                   "no grasp: paddle contact left/right = {v}", None)
        grasp_fail_contact = contact.clone()
        # LIFT (settled only counts once the arm is done, as in the C machine)
        self._rise(t, ph == P[Phase.LIFT])
        m = (ph == P[Phase.LIFT]) & done & (self.z_target == c.walk_height)
        swing = self._settled(t, m, (base_height - self.z_target).abs() < c.height_tolerance)
        # SWING
        m = (ph == P[Phase.SWING]) & done
        self.z_target = torch.where(m, self._squat_height(self.place_target[:, 2, 3]), self.z_target)
        self._go(t, m, Phase.PLACE_SQUAT, "box over the place target; z* {v:.2f} m", self.z_target)
        # PLACE_SQUAT
        m = ph == P[Phase.PLACE_SQUAT]
        place = self._settled(t, m, (base_height - self.z_target).abs() < c.height_tolerance)
        # LOWER
        self._go(t, (ph == P[Phase.LOWER]) & done, Phase.RELEASE, "box on the target")
        # RELEASE
        m = ph == P[Phase.RELEASE]
        self.release = m.clone()
        released = m & ~holding
        self.payload = torch.where(released, 0.0, self.payload)
        self.z_target = torch.where(released, c.walk_height, self.z_target)
        # RETRACT
        m = (ph == P[Phase.RETRACT]) & done & ((base_height - self.z_target).abs() < c.height_tolerance)
        self.cycle = self.cycle + m.long()
        last = m & (self.cycle >= self.goal.cycles)
        self._go(t, last, Phase.DONE, "{v} cycle(s) done", self.cycle)
        self.has_tracked &= ~(m & ~last)
        self._go(t, m & ~last, Phase.SEEK, "cycle {v}: next box", self.cycle + 1)
        # the events that plan arms (Python, per world, only where one happens)
        events = torch.stack([plan, held, swing, place, released, m])
        if bool(events.any()):
            self._events(t, plan, held, swing, place, released, m, T_world_pelvis, q_upper, base_height)
        self._flush_with_values(t, grasp_fail_contact)
        fin = self.finished
        cmd = torch.where(fin[:, None], self._stand(self.z_target), cmd)
        return cmd, self.arm_targets(t)

    def _flush_with_values(self, t: float, contact: torch.Tensor) -> None:
        """:meth:`_flush`, with the reasons whose value is a text: the phase name, the contact pair."""
        if self._pending:
            fixed = []
            for mask, before, to, why, val in self._pending:
                if why.endswith("phase {v}"):
                    names = [PHASES[int(b)].value for b in before.cpu().tolist()]
                    fixed.append((mask, before, to, why, _Labels(names)))
                elif why.startswith("no grasp"):
                    pairs = [f"({bool(a)}, {bool(b)})" for a, b in contact.cpu().tolist()]
                    fixed.append((mask, before, to, why, _Labels(pairs)))
                else:
                    fixed.append((mask, before, to, why, val))
            self._pending = fixed
        self._flush(t)

    # -- events: arm planning (Python, per world) ------------------------------------------------
    def _events(self, t: float, plan, held, swing, place, released, retracted, T_wp, q_upper, base_height) -> None:
        Twp = T_wp.detach().cpu().numpy()
        qn = q_upper.detach().cpu().numpy()
        h = base_height.detach().cpu().numpy()
        tracked = self.tracked.cpu().numpy()
        for i in plan.nonzero().flatten().cpu().tolist():
            T_pb = np.linalg.inv(Twp[i]) @ tracked[i]
            try:
                box_axes(T_pb, self.planner.box_size)
                pick = self.planner.plan_pick(T_pb, float(self.mass_np[i]), q_now=qn[i])
            except (UnreachableError, ValueError) as e:
                self._fail_one(t, i, f"pick refused: {e}")
                continue
            self.picks[i] = pick
            self.has_pick[i] = True
            self.tracked_at_pick[i] = self.tracked[i]
            if pick.approach is not None:
                self.arms[i].go_to(t, pick.approach)
            self.arms[i].go_to(t, pick.pregrasp)
            self.arms[i].go_to(t, pick.grasp)
            self._mirror(i)
            self._go_one(t, i, Phase.REACH, f"pick planned at paddle pitch {pick.pitch_deg:.0f} deg")
        for i in held.nonzero().flatten().cpu().tolist():
            self.arms[i].go_to(t, self.picks[i].lift)
            self.arms[i].go_to(t, self.picks[i].carry)
            self._mirror(i)
            self._go_one(t, i, Phase.LIFT, "both paddles in contact: box held")
        for i in swing.nonzero().flatten().cpu().tolist():
            plan_ = self._plan_place(t, i, Twp[i], qn[i], h[i], for_swing=True)
            if plan_ is None:
                continue
            for q in plan_.swing_waypoints():
                self.arms[i].go_to(t, q)
            self._mirror(i)
            self._go_one(t, i, Phase.SWING, swing_reason(plan_))
        for i in place.nonzero().flatten().cpu().tolist():
            plan_ = self._plan_place(t, i, Twp[i], qn[i], h[i], for_swing=False)
            if plan_ is None:
                continue
            self.place_plans[i] = plan_
            self.arms[i].go_to(t, plan_.preplace)
            self.arms[i].go_to(t, plan_.place)
            self._mirror(i)
            self._go_one(t, i, Phase.LOWER, "place planned")
        for i in released.nonzero().flatten().cpu().tolist():
            s = int(self.slot[i])
            self.placed[i].append((s, self.place_T[i].cpu().numpy().copy()))
            self.free[i, s] = False
            self.slot[i] = -1
            self.has_place_T[i] = False
            pp = self.place_plans[i]
            for q in retract_waypoints(pp, self.planner.ready, self.cfg):
                self.arms[i].go_to(t, q)
            self._mirror(i)
            self.picks[i] = None
            self.has_pick[i] = False
            self._go_one(t, i, Phase.RETRACT, "released")
        for i in retracted.nonzero().flatten().cpu().tolist():
            self.cycle_times[i].append(t - float(self.cycle_start[i]))
            self.cycle_start[i] = t

    def _plan_place(self, t: float, i: int, T_wp: np.ndarray, q_now: np.ndarray, h: float,
                    for_swing: bool) -> PlacePlan | None:
        """``BoxTaskMachine._plan_place`` of world ``i``: the chosen target, else the free slots in order, each
        at its centre and then shifted toward it (:func:`lalo.task.phases.place_candidates`)."""
        free = self.free[i].cpu().numpy()
        slot = int(self.slot[i])
        free_ids = [k for k in range(len(free)) if free[k]]
        chosen = [(slot, self.place_T[i].cpu().numpy().copy(), 0.0)] if bool(self.has_place_T[i]) else []
        errors = []
        c = self.cfg
        base_xy = self._obs_xy[i].cpu().numpy()
        for k, target, shift in chosen + place_candidates(self.goal.place_targets, free_ids, base_xy, c):
            T = np.array(T_wp, dtype=np.float64, copy=True)
            if for_swing:
                T[2, 3] += float(np.clip(target[2, 3] - c.box_above_pelvis, c.min_height, c.max_height)) - h
            try:
                plan = self.planner.plan_place(np.linalg.inv(T) @ target, self.picks[i], float(self.mass_np[i]),
                                               q_now=q_now, swing=for_swing)
            except (UnreachableError, ValueError) as e:
                errors.append((k, shift, str(e)))
                continue
            self.slot[i] = k
            self.place_T[i] = torch.as_tensor(target, dtype=torch.float64, device=self.device)
            self.has_place_T[i] = True
            return plan
        self._fail_one(t, i, place_refusal(errors))
        return None

    def _go_one(self, t: float, i: int, phase: Phase, why: str) -> None:
        mask = torch.zeros(self.num_worlds, dtype=torch.bool, device=self.device)
        mask[i] = True
        self._go(t, mask, phase, why.replace("{", "{{").replace("}", "}}"))

    def _fail_one(self, t: float, i: int, why: str) -> None:
        self._go_one(t, i, Phase.FAILED, why)

    # -- the arm trajectories in tensors -------------------------------------------------------------
    def _mirror(self, i: int) -> None:
        """Copy world ``i``'s trajectory (its last segments and their compensation tables) to the tensors."""
        self.segments.mirror(i, self.arms[i], float(self.mass_np[i]))
        self.t_end[i] = self.arms[i].t_end

    def arm_targets(self, t: float, compensated: bool = True) -> torch.Tensor:
        """[N, 15] ``JointTrajectory.sample(t)`` of every world, gravity-compensated for its payload
        (``UpperBodyIK.gravity_compensated_targets``) unless ``compensated`` is False."""
        return self.segments.targets(t, self.payload, compensated)


class _Labels:
    """Per-world text values for a transition reason (``why.format(v=labels[i])``)."""

    def __init__(self, labels: list[str]):
        self.labels = labels

    def cpu(self) -> "_Labels":
        return self

    def numpy(self) -> list[str]:
        return self.labels
