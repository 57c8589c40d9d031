"""The box task's motions in the upper-body curriculum (ours, issue #18 item 5; ``env.upper_body_curriculum.
task_motion``).

HOMIE's curriculum (:mod:`lalo.env.curriculum`, paper §III-C-2) moves the upper body to random targets. The box
task (:mod:`lalo.task`, §IV-D) moves it differently: a squat with the arms reaching for a box, a 2-10 kg load
arriving on the paddles at the lift, a stand-up with it, a quarter turn of the waist or a walk with it, a stop,
a squat to put it down and the load leaving. The shipped policy never met these and fails at them
(docs/task.md). This module puts them in the curriculum:

* :func:`build_motion_table`, **once at env construction**, plans the task's motions with the task's own
  code -- :class:`lalo.task.manipulation.ArmPlanner` (pinocchio IK of the pick and place waypoints, with its
  torque checks), :class:`lalo.task.manipulation.JointTrajectory` (minimum-jerk segments at the phase
  machine's joint speeds) and the timing rules of :class:`lalo.task.phases.BoxTaskMachine` (squat to
  ``box height - box_above_pelvis``, settle, reach, grasp, lift while standing up, carry, squat, lower,
  release, retract) -- for boxes at pallet and rack heights, both carries (``waist``: swing the box onto a side
  table; ``walk``: walk with it) and small stop errors. Each motion is a clip sampled at the policy rate: the
  15 upper-body targets, their static gravity torque / kp (arms, and per kg of box), the box load (0..1) and
  the command it overrides (zero velocity at a z_b* target) or not (free: the sampler's commands, e.g. the walk
  to the box and the walk with it). Clips the IK refuses are left out (logged).
* :class:`TaskMotions` plays them in the env's step, as tensors gathered from the table: no pinocchio, no
  Python loop over worlds, no host sync, fixed buffers (the CUDA-graph contract of :mod:`lalo.env.step_graph`).
  At an interval boundary of the curriculum a free world starts a clip with ``probability`` (once rho >=
  ``min_rho``), at its start or right after its lift (entries), blending from its current targets. In worlds
  with a carried box (``randomization.carried_box``) the box is on the hands only while the clip holds it
  (:meth:`lalo.env.randomizer.Randomizer.write_box_load`, the paddles' mass per step), so the policy feels
  the load arrive at the lift and leave at the place as in the task.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from lalo.env.config import EnvConfig, EnvConfigError, TaskMotionConfig

if TYPE_CHECKING:
    from lalo.env.commands import CommandSampler
    from lalo.env.randomizer import Randomizer
    from lalo.robot import Robot

log = logging.getLogger(__name__)

__all__ = ["MotionClip", "MotionTable", "TaskMotions", "build_motion_table", "minimum_jerk"]

SQUAT_MODE = 2
"""The command mode of an overriding clip step (lalo.env.commands.MODES): zero velocity at z_b*, feet down."""
BLEND_SPEED_FRACTION = 0.5
"""The blend into a clip moves no joint faster than this fraction of its velocity limit."""


def minimum_jerk(s: torch.Tensor) -> torch.Tensor:
    """10 s^3 - 15 s^4 + 6 s^5 on [0, 1] (:meth:`lalo.task.manipulation.JointTrajectory.minimum_jerk`), in torch."""
    s = s.clamp(0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


@dataclasses.dataclass
class MotionClip:
    """One task motion at the policy rate (host arrays, ``L`` steps)."""

    name: str
    q: np.ndarray          # [L, 15] upper-body joint targets (robot.ids("upper_body") order)
    gravity: np.ndarray    # [L, 15] static torque of the arms / kp (rad): the target lead that holds the pose
    gravity_kg: np.ndarray  # [L, 15] the same per kg of box on the paddles (half on each)
    load: np.ndarray       # [L] share of the box on the hands
    held: tuple[int, int]  # the box is on the hands (load > 0) at the steps held[0] <= k < held[1]: lift .. place
    z: np.ndarray          # [L] z_b* target while overriding (m)
    override: np.ndarray   # [L] bool: the clip commands zero velocity at z (else the sampler's command)
    entries: tuple[int, ...]  # steps a clip may start at: 0, and after the lift (holding the box)
    marks: dict[str, int]  # waypoint name -> step at which the targets reach it (pregrasp, grasp, ... ready)
    waypoints: dict[str, np.ndarray]  # waypoint name -> the planner's joint vector [15]
    pick_box: np.ndarray   # 4x4 box pose at the pick (pelvis frame at the squat)
    place_box: np.ndarray  # 4x4 target pose of the place (pelvis frame at the place squat)
    pick_height: float     # m, box centre above the floor at the pick
    place_height: float    # m, ... and at the place

    @property
    def length(self) -> int:
        return len(self.load)


@dataclasses.dataclass
class MotionTable:
    """The clips padded to one length, as tensors for :class:`TaskMotions` (``C`` clips, ``T`` steps)."""

    clips: list[MotionClip]
    refused: list[str]     # "clip name: reason" of the motions the IK refused
    q: torch.Tensor        # [C * T, 15]
    gravity: torch.Tensor  # [C * T, 15]
    gravity_kg: torch.Tensor  # [C * T, 15]
    load: torch.Tensor     # [C * T]
    z: torch.Tensor        # [C * T]
    override: torch.Tensor  # [C * T] bool
    length: torch.Tensor   # [C] long
    entries: torch.Tensor  # [C, E] long
    steps: int             # T

    @classmethod
    def from_clips(cls, clips: list[MotionClip], refused: list[str], device: torch.device | str) -> "MotionTable":
        T, E = max(c.length for c in clips), max(len(c.entries) for c in clips)

        def pad(a: np.ndarray) -> np.ndarray:  # hold the last step
            return np.concatenate([a, np.repeat(a[-1:], T - len(a), axis=0)], axis=0)

        def cat(name: str, dtype=torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.concatenate([pad(getattr(c, name)) for c in clips]), dtype=dtype, device=device)

        entries = [list(c.entries) + [c.entries[0]] * (E - len(c.entries)) for c in clips]
        return cls(clips, refused, cat("q"), cat("gravity"), cat("gravity_kg"), cat("load"), cat("z"),
                   cat("override", torch.bool), torch.tensor([c.length for c in clips], device=device),
                   torch.tensor(entries, device=device), T)


# ------------------------------------------------------------------------------------------------------------------
# building the clips from the task's planner (host, once)
# ------------------------------------------------------------------------------------------------------------------
class _Timeline:
    """A clip written step by step, with the phase machine's concurrency: the arms run on a
    :class:`~lalo.task.manipulation.JointTrajectory` while the z_b* target and the command override are held."""

    def __init__(self, traj, dt: float, height_rate: float | None, z0: float):
        self.traj, self.dt, self.rate = traj, dt, height_rate
        self.z_now = z0
        self.z: list[float] = []
        self.override: list[bool] = []
        self.marks: dict[str, int] = {}
        self.waypoints: dict[str, np.ndarray] = {}

    @property
    def k(self) -> int:
        return len(self.z)

    def steps(self, seconds: float) -> int:
        return int(math.ceil(seconds / self.dt - 1e-9))

    def height_steps(self, z: float) -> int:
        """Steps z_b* takes to slew from its target so far to ``z`` (the env's commands.height_rate)."""
        return 0 if self.rate is None else self.steps(abs(z - self.z_now) / self.rate)

    def hold(self, n: int, z: float, override: bool) -> None:
        self.z += [z] * n
        self.override += [override] * n
        self.z_now = z

    def move(self, *goals: tuple[str, np.ndarray]) -> int:
        """Arm segments from now (each at least the machine's speed-limited duration, in whole steps); the step at
        which the last one ends."""
        for name, q in goals:
            t0 = max(self.k * self.dt, self.traj.t_end)
            n = self.steps(self.traj.duration(self.traj.q_end, q))
            end = self.traj.go_to(t0, q, duration=n * self.dt)
            self.marks[name] = int(round(end / self.dt))
            self.waypoints[name] = np.asarray(q, dtype=np.float64).copy()
        return int(round(self.traj.t_end / self.dt))

    def until(self, step: int, z: float, override: bool) -> None:
        self.hold(max(0, step - self.k), z, override)


def _clip(name: str, planner, mc, cfg: TaskMotionConfig, dt: float, height_rate: float | None, carry: str,
          side: float, pick_h: float, place_h: float, offset: tuple[float, float, float]) -> MotionClip:
    """One pick-carry-place motion of the phase machine (lalo.task.phases), planned in the pelvis frame."""
    from lalo.task.boxes import pose_from_xyz_yaw as _pose
    from lalo.task.manipulation import JointTrajectory

    squat = lambda h: float(np.clip(h - mc.box_above_pelvis, mc.min_height, mc.max_height))  # noqa: E731  the machine's
    z_walk, settle = mc.walk_height, mc.settle_time
    E = _pose(offset[0], offset[1], 0.0, math.radians(offset[2]))  # where the robot stopped, off the nominal pose
    z_pick, z_place = squat(pick_h), squat(place_h)
    T_box = E @ _pose(mc.standoff, 0.0, pick_h - z_pick)
    if carry == "waist":  # a side table beside the pick pose, the box turned a quarter (lalo.task.scene)
        T_place = E @ _pose(0.0, side * cfg.side_offset, place_h - z_place, side * 0.5 * math.pi)
    else:                 # the station ahead of the place pose
        T_place = _pose(mc.standoff, 0.0, place_h - z_place)
    ready = planner.ready
    pick = planner.plan_pick(T_box, mc.nominal_mass, q_now=ready)
    place = planner.plan_place(T_place, pick, mc.nominal_mass, q_now=pick.carry)
    vmax = planner.robot.velocity_limit[planner.ik.upper_ids].copy()
    vmax[0] = mc.waist_speed / mc.arm_speed_fraction  # as BoxTaskMachine: the waist swings the box slowly
    tl = _Timeline(JointTrajectory(ready, vmax, speed_fraction=mc.arm_speed_fraction * cfg.speed_scale), dt,
                   height_rate, z_walk)
    # SEEK / NAV: walk to the box with the arms ready (the sampler's commands), NAV_STOP: stop and settle
    tl.hold(max(tl.steps(cfg.approach_s), tl.steps(cfg.blend_s)), z_walk, False)
    tl.hold(tl.steps(settle + 1.0), z_walk, True)
    # SQUAT to the box, settle; REACH: (over the box,) pre-grasp, grasp; GRASP: both paddles touch
    tl.hold(tl.height_steps(z_pick) + tl.steps(settle), z_pick, True)
    reach = [("approach", pick.approach)] if pick.approach is not None else []
    tl.until(tl.move(*reach, ("pregrasp", pick.pregrasp), ("grasp", pick.grasp)), z_pick, True)
    tl.hold(tl.steps(0.1), z_pick, True)
    lift_start = tl.k
    # LIFT: lift and bring the box to the chest while standing up; done when the arms are and the height settled
    arms = tl.move(("lift", pick.lift), ("carry", pick.carry))
    tl.until(max(arms, tl.k + tl.height_steps(z_walk) + tl.steps(settle)), z_walk, True)
    entry = tl.k  # holding the box at the carry pose, standing: a clip may start here
    if carry == "walk":  # NAV with the box (the sampler's commands), NAV_STOP with it
        tl.hold(tl.steps(cfg.carry_s), z_walk, False)
        tl.hold(tl.steps(settle + 1.0), z_walk, True)
    else:                # SWING: the waist turns the box over the side table at standing height
        tl.until(tl.move(("preplace", place.preplace)), z_walk, True)
    # PLACE_SQUAT, LOWER (pre-place, place), RELEASE
    tl.hold(tl.height_steps(z_place) + tl.steps(settle), z_place, True)
    lower = ([("preplace", place.preplace)] if carry == "walk" else []) + [("place", place.place)]
    place_end = tl.move(*lower)
    tl.until(place_end, z_place, True)
    tl.hold(tl.steps(0.1), z_place, True)
    # RETRACT: open, clear the box, back to the ready pose while standing up
    arms = tl.move(("release", place.release), ("clear", place.clear), ("ready", ready))
    tl.until(max(arms, tl.k + tl.height_steps(z_walk)), z_walk, True)
    tl.hold(tl.steps(0.1), z_walk, True)

    L = tl.k
    q = _sample(tl.traj, np.arange(L) * dt)
    r = tl.steps(cfg.load_ramp_s)
    ks = np.arange(L)
    up = np.clip((ks - lift_start + 1) / r, 0.0, 1.0) if r else (ks >= lift_start).astype(float)
    down = np.clip((place_end - ks) / r, 0.0, 1.0) if r else (ks < place_end).astype(float)
    load = np.minimum(JointTrajectory.minimum_jerk(up), JointTrajectory.minimum_jerk(down))
    gravity, gravity_kg = _gravity_leads(planner.ik, q)
    return MotionClip(name, q, gravity, gravity_kg, load, (lift_start, place_end), np.asarray(tl.z),
                      np.asarray(tl.override, dtype=bool), (0, entry), dict(tl.marks), dict(tl.waypoints), T_box,
                      T_place, pick_h, place_h)


def _sample(traj, t: np.ndarray) -> np.ndarray:
    """``traj.sample`` at every time of ``t`` [L] at once: [L, 15] (the segment that started last, minimum jerk)."""
    q = np.repeat(traj.segments[0][2][None], len(t), axis=0)
    for t0, T, qa, qb in traj.segments:
        on = t >= t0
        q[on] = qa + (qb - qa) * traj.minimum_jerk((t[on] - t0) / T)[:, None]
    return q


def _gravity_leads(ik, q: np.ndarray, stride: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Per step: ``UpperBodyIK.static_torque(q) / kp`` and its part per kg of box, the lead
    ``gravity_compensated_targets`` gives the targets (lalo.task.episode sends those; linear in the payload).
    Evaluated every ``stride`` steps (and at the last), linear in between (5x faster to build): within 3e-4 rad
    (+5e-5 rad per kg of box) of the exact lead at every step (measured on 6 motions, 2026-12-18)."""
    ks = np.unique(np.r_[np.arange(0, len(q), stride), len(q) - 1])
    g0 = np.stack([ik.static_torque(q[k], 0.0) / ik.kp for k in ks])
    g1 = np.stack([ik.static_torque(q[k], 1.0) / ik.kp for k in ks]) - g0
    steps = np.arange(len(q))
    lerp = lambda g: np.stack([np.interp(steps, ks, g[:, j]) for j in range(g.shape[1])], axis=1)  # noqa: E731
    return lerp(g0), lerp(g1)


def _catalogue(cfg: TaskMotionConfig) -> list[tuple[str, str, float, float, float, tuple[float, float, float]]]:
    """(name, carry, side, pick height, place height, stop offset) of every clip: each pick height with each carry
    (the waist's to the left and to the right table), place heights and stop offsets (0, +, -) in turn."""
    variants = [(c, s) for c in cfg.carries for s in ((1.0, -1.0) if c == "waist" else (1.0,))]
    dx, dy, yaw = (float(v) for v in cfg.pick_offset)
    offsets = [(0.0, 0.0, 0.0), (dx, dy, yaw), (-dx, -dy, -yaw)]
    out = []
    for i, h in enumerate(cfg.pick_heights):
        for j, (carry, side) in enumerate(variants):
            ph, off = cfg.place_heights[(i + j) % len(cfg.place_heights)], offsets[(2 * i + j) % 3]
            where = {"waist": "left" if side > 0 else "right", "walk": "ahead"}[carry]
            name = (f"pick {h:.2f} m, carry {carry} to the {where} table at {ph:.2f} m, stop off "
                    f"({off[0]:+.2f} m, {off[1]:+.2f} m, {off[2]:+.0f} deg)")
            out.append((name, carry, side, float(h), float(ph), off))
    return out


@functools.lru_cache(maxsize=4)
def _build_cached(robot_root: str, key: tuple, dt: float,
                  height_rate: float | None) -> tuple[list[MotionClip], list[str]]:
    from lalo.robot import load_robot
    from lalo.task.ik import UnreachableError
    from lalo.task.manipulation import ArmPlanner
    from lalo.task.phases import MachineConfig

    cfg = TaskMotionConfig(**dict(key))
    robot = load_robot(robot_root)
    planner = ArmPlanner(robot)
    mc = dataclasses.replace(MachineConfig(), nominal_mass=cfg.nominal_mass)
    clips, refused = [], []
    for name, carry, side, h, ph, off in _catalogue(cfg):
        try:
            clips.append(_clip(name, planner, mc, cfg, dt, height_rate, carry, side, h, ph, off))
        except (UnreachableError, ValueError) as e:
            refused.append(f"{name}: {e}")
    return clips, refused


def build_motion_table(robot: "Robot", cfg: TaskMotionConfig, dt: float, height_rate: float | None,
                       device: torch.device | str = "cpu") -> MotionTable:
    """The task motions of ``cfg`` for ``robot`` at the policy step ``dt`` (host planning, cached per process).
    Raises :class:`EnvConfigError` if the IK refuses every one."""
    key = tuple((f.name, tuple(v) if isinstance(v, list) else v) for f in dataclasses.fields(cfg)
                for v in [getattr(cfg, f.name)])
    clips, refused = _build_cached(str(robot.root), key, float(dt), height_rate)
    if refused:
        log.warning("upper_body_curriculum.task_motion: the arm IK refuses %d of %d motions, left out: %s",
                    len(refused), len(refused) + len(clips), " | ".join(refused))
    if not clips:
        raise EnvConfigError("upper_body_curriculum.task_motion: the arm IK refuses every motion (pick_heights, "
                             "place_heights, pick_offset, side_offset, nominal_mass): " + " | ".join(refused))
    return MotionTable.from_clips(clips, refused, device)


# ------------------------------------------------------------------------------------------------------------------
# playing them in the step (tensors only)
# ------------------------------------------------------------------------------------------------------------------
class TaskMotions:
    """Per-world task-motion state and its step-path methods (see the module docstring).

    State [N]: ``active`` (in a clip), ``clip``, ``step`` (the clip step of the coming policy step), ``entry``
    (where it started), ``blend_steps``, ``offset`` [N, 15] (start targets minus the clip's), ``load`` (share of
    the box on the hands now)."""

    def __init__(self, table: MotionTable, cfg: TaskMotionConfig, commands: "CommandSampler", randomizer: "Randomizer",
                 lower: torch.Tensor, upper: torch.Tensor, velocity_limit: torch.Tensor, dt: float,
                 generator: torch.Generator):
        self.table, self.cfg, self.commands, self.randomizer = table, cfg, commands, randomizer
        self.lower, self.upper, self.dt, self.gen = lower, upper, dt, generator
        self.device = dev = lower.device
        n = commands.n
        self.n = n
        self._blend_rate = BLEND_SPEED_FRACTION * velocity_limit * dt  # rad per step
        self._blend_min = max(1.0, cfg.blend_s / dt)
        self._gravity_on = 1.0 if cfg.gravity_compensation else 0.0
        self._write_load = randomizer.cfg.is_on("carried_box")
        self.active = torch.zeros(n, dtype=torch.bool, device=dev)
        self.clip = torch.zeros(n, dtype=torch.long, device=dev)
        self.step = torch.zeros(n, dtype=torch.long, device=dev)
        self.entry = torch.zeros(n, dtype=torch.long, device=dev)
        self.blend_steps = torch.ones(n, device=dev)
        self.offset = torch.zeros(n, lower.numel(), device=dev)
        self.load = torch.zeros(n, device=dev)
        self.overriding = torch.zeros(n, dtype=torch.bool, device=dev)
        self.randomizer.box_load.zero_()  # before startup: the hands are empty until a clip lifts the box

    @classmethod
    def create(cls, cfg: EnvConfig, robot: "Robot", commands: "CommandSampler", randomizer: "Randomizer", dt: float,
               generator: torch.Generator, height_range: tuple[float, float]) -> "TaskMotions | None":
        """The env's task motions, or None when off (``probability`` 0 or ``mode`` not ``curriculum``)."""
        tm = cfg.upper_body_curriculum.task_motion
        if cfg.upper_body_curriculum.mode != "curriculum" or tm.probability <= 0:
            return None
        dev = commands.device
        table = build_motion_table(robot, tm, dt, cfg.commands.height_rate, dev)
        lo, hi = height_range
        zs = table.z[table.override]
        if bool((zs < lo - 1e-6).any() or (zs > hi + 1e-6).any()):  # construction time
            raise EnvConfigError(f"upper_body_curriculum.task_motion: a motion commands z_b* in "
                                 f"[{float(zs.min()):.3f}, {float(zs.max()):.3f}] m, outside the feasible range "
                                 f"[{lo:.3f}, {hi:.3f}] m")
        ids = robot.ids("upper_body")
        f32 = dict(dtype=torch.float32, device=dev)
        rng = torch.as_tensor(robot.joint_range[ids], **f32)
        vel = torch.as_tensor(robot.velocity_limit[ids], **f32)
        return cls(table, tm, commands, randomizer, rng[:, 0], rng[:, 1], vel, dt, generator)

    def _index(self) -> torch.Tensor:
        return self.clip * self.table.steps + self.step.clamp(max=self.table.steps - 1)

    def _blend(self) -> torch.Tensor:
        """[N] 0 at the entry -> 1 after ``blend_steps`` (minimum jerk)."""
        return minimum_jerk((self.step - self.entry).to(torch.float32) / self.blend_steps)

    def _clip_targets(self, i: torch.Tensor, load: torch.Tensor) -> torch.Tensor:
        t = self.table
        mass = (self.randomizer.box_mass * load).unsqueeze(1)
        return t.q[i] + self._gravity_on * (t.gravity[i] + mass * t.gravity_kg[i])

    def targets(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(active [N], upper-body targets [N, 15]) of this policy step: the clip's, gravity-compensated for the
        load it holds, blended from the targets the world had when it started; within the joint limits."""
        q = self._clip_targets(self._index(), self.load) + (1.0 - self._blend()).unsqueeze(1) * self.offset
        return self.active, torch.maximum(torch.minimum(q, self.upper), self.lower)

    def advance(self, boundary: torch.Tensor, rho: torch.Tensor, current: torch.Tensor) -> None:
        """After the step's resets: move the clips on, end finished ones, start new ones at curriculum interval
        ``boundary`` (bool [N]) of free worlds, write the command of the coming step and put its box load on the
        hands. ``current`` [N, 15]: the upper-body targets the worlds have now (a clip blends from them)."""
        t, cfg, cmd, n, g = self.table, self.cfg, self.commands, self.n, self.gen
        self.step.add_(self.active.long())
        ended = self.active & (self.step >= t.length[self.clip])
        coin = torch.rand(n, device=self.device, generator=g) < cfg.probability
        start = ~self.active & ~ended & boundary & coin & (rho >= cfg.min_rho)
        clip = torch.randint(0, len(t.clips), (n,), device=self.device, generator=g)
        k0 = t.entries[clip, torch.randint(0, t.entries.shape[1], (n,), device=self.device, generator=g)]
        self.clip.copy_(torch.where(start, clip, self.clip))
        self.step.copy_(torch.where(start, k0, self.step))
        self.entry.copy_(torch.where(start, k0, self.entry))
        self.active.copy_((self.active & ~ended) | start)
        i = self._index()
        # the blend: from the current targets to the clip's (unloaded) entry targets, no joint above its share of
        # the velocity limit (minimum jerk peaks at 1.875 x the mean speed)
        offset = current - self._clip_targets(i, torch.zeros_like(self.load))
        steps = (1.875 * offset.abs() / self._blend_rate).amax(dim=1).clamp(min=self._blend_min)
        self.offset.copy_(torch.where(start.unsqueeze(1), offset, self.offset))
        self.blend_steps.copy_(torch.where(start, steps, self.blend_steps))
        # the command: overriding steps stand at z_b*; entering a free stretch or leaving the clip draws a new one
        over = self.active & t.override[i]
        cmd.resample(ended | (self.active & ~over & self.overriding))
        cmd.command[:, :3].copy_(torch.where(over.unsqueeze(1), 0.0, cmd.command[:, :3]))
        cmd.mode.copy_(torch.where(over, SQUAT_MODE, cmd.mode))
        cmd.height_target.copy_(torch.where(over, t.z[i], cmd.height_target))
        self.overriding.copy_(over)
        # the box on the hands (ramped in with the blend when the clip starts holding it)
        self.load.copy_(torch.where(self.active, t.load[i] * self._blend(), 0.0))
        if self._write_load:
            self.randomizer.write_box_load(self.load)

    def reset(self, mask: torch.Tensor) -> None:
        """Worlds in ``mask`` leave their clip (episode reset): empty hands."""
        self.active.copy_(self.active & ~mask)
        self.overriding.copy_(self.overriding & ~mask)
        self.load.copy_(torch.where(mask, 0.0, self.load))
        if self._write_load:
            self.randomizer.write_box_load(self.load)

    def log_stats(self) -> dict[str, torch.Tensor]:
        """``Curriculum/task_motion_fraction`` (worlds in a clip), ``Curriculum/box_held_fraction`` (worlds with a
        box that hold it now) and ``randomization/box_held_kg`` (the mean box mass on the hands). No host sync."""
        rz = self.randomizer
        has_box = rz.box_mass > 0
        held = (has_box & (self.load > 0)).float().sum() / has_box.float().sum().clamp(min=1.0)
        return {"Curriculum/task_motion_fraction": self.active.float().mean(), "Curriculum/box_held_fraction": held,
                "randomization/box_held_kg": (rz.box_mass * rz.box_load).mean()}
