"""The box-handling phase machine of the paper's two scenarios (§II, §IV-D), in plain Python.

:class:`BoxTaskMachine` is one state machine. Every policy step (10 ms) it takes a
:class:`TaskObservation` (the robot's planar pose and pelvis height, its upper-body joints, the newest
box detections of a :class:`lalo.task.perception.BoxPoseEstimator`, the grasp's contact / holding
state) and returns a :class:`TaskAction`: the locomotion command ``[vx, vy, wz, z_b*]`` and the 15
upper-body joint targets (waist + arms). A cycle:

    SEEK -> (NAV_TURN -> NAV_WALK -> NAV_ALIGN ->) NAV_APPROACH -> NAV_STOP        walk to the box
    -> SQUAT -> REACH -> GRASP -> LIFT                                               squat, grasp, lift
    -> (BACK_OFF ->) (NAV_TURN -> NAV_WALK -> NAV_ALIGN ->) NAV_APPROACH -> NAV_STOP   carry to the place
       | SWING  (carry="waist": turn the box over a place target behind the robot with the waist)
    -> PLACE_SQUAT -> LOWER -> RELEASE -> RETRACT                                    squat, put down
    -> SEEK (next box) | DONE (all cycles) ; any phase -> FAILED (with a reason)

Navigation only walks forward and turns (the shipped policy stands for backward and sideways
commands; for a policy with a stand mode the final stretch also steps sideways, and with ``carry="walk"`` the
robot backs off from the source after the lift): to reach a pose it turns toward a waypoint
``approach_distance`` behind the goal, walks there, turns to the goal heading and walks the last straight
stretch with a line-following steering law, stopping ``coast_distance`` early (the gait coasts that far).
The box target comes from the estimator only; the arms are planned from the estimate re-taken after the
squat. Standing at the pick pose, the robot turns in place again when it is more than ``squat_heading_tolerance`` off the box heading
(averaged over the stop's frames) before it squats. A place is planned for the free slots in turn, each at
its centre and then moved toward where the robot stands (:func:`place_candidates`), so the arms' reach
from the actual stance decides it. Every transition is in :attr:`BoxTaskMachine.history` (time, from, to, why).
"""
from __future__ import annotations

import dataclasses
import enum
import math
from typing import Literal, Sequence

import numpy as np

from lalo.task.ik import UnreachableError
from lalo.task.manipulation import ArmPlanner, JointTrajectory, PickPlan, PlacePlan, box_axes
from lalo.task.perception import BoxDetection

__all__ = ["BoxTaskMachine", "MachineConfig", "Phase", "TaskAction", "TaskObservation", "TaskGoal", "place_candidates",
           "place_refusal", "retract_waypoints", "swing_reason"]


class Phase(str, enum.Enum):
    SEEK = "seek"
    NAV_TURN = "nav_turn"
    NAV_WALK = "nav_walk"
    NAV_ALIGN = "nav_align"
    NAV_APPROACH = "nav_approach"
    NAV_STOP = "nav_stop"
    SQUAT = "squat"
    REACH = "reach"
    GRASP = "grasp"
    LIFT = "lift"
    BACK_OFF = "back_off"
    SWING = "swing"
    PLACE_SQUAT = "place_squat"
    LOWER = "lower"
    RELEASE = "release"
    RETRACT = "retract"
    DONE = "done"
    FAILED = "failed"


NAV_PHASES = (Phase.NAV_TURN, Phase.NAV_WALK, Phase.NAV_ALIGN, Phase.NAV_APPROACH, Phase.NAV_STOP)


@dataclasses.dataclass(frozen=True)
class MachineConfig:
    """Gains, speeds, heights and timeouts of the phase machine (SI units, angles in rad)."""

    walk_height: float = 0.85          # z_b* while walking (inside the trained walk range 0.80-0.93)
    min_height: float = 0.60           # lowest squat (the trained standing-squat range starts at 0.60)
    max_height: float = 0.85
    box_above_pelvis: float = 0.08     # squat so the box centre is this far above the pelvis (if it can)
    walk_speed: float = 0.35           # m/s forward (the gait switches on at 0.15-0.18 m/s with the arms down,
                                       # later with them raised: at 0.25 m/s the ready pose stands)
    approach_speed: float = 0.35
    turn_rate: float = 0.80            # rad/s commanded (the policy turns at about half of it)
    heading_gain: float = 1.5          # wz per rad of heading error while walking
    steer_deadband: float = 0.1        # rad/s: smaller steering requests are not sent
    min_turn_rate: float = 0.6         # rad/s: smaller ones the policy ignores
    cross_track_gain: float = 2.0      # wz per m of lateral error on the final line
    sidestep: Literal["auto", "on", "off"] = "auto"
    """On the final line, also step sideways toward it: vy = ``sidestep_gain`` x the lateral offset, at most
    ``sidestep_speed``. For a policy that walks sideways; the shipped one stands for sideways commands. "auto"
    (:func:`resolve_for_policy`): on for a policy with a stand mode (``phase.in_stand_modes: zero``, the omni
    recipes), off otherwise. Iteration 890 of 2026-12-25, which turns at a third of the commanded rate, missed the
    final line by 0.27-0.28 m three times in 2 of 10 pallet trials with steering alone."""
    loaded_approach: Literal["auto", "on", "off"] = "auto"
    """With a box in the hands (``--carry walk``), walk the final line to the place pose at ``loaded_approach_speed``
    instead of ``approach_speed``. "auto" (:func:`resolve_for_policy`): on for a policy with a stand mode, off
    otherwise. With a box this policy walks faster than commanded (0.3 m/s at 0.2). Iteration 514 of 2026-12-25
    (H200 run) ran `lalo-task trials pallet -n 10 --seed 17 --carry walk`, 5 kg, depth camera, MuJoCo C. Approaching
    at 0.35 m/s it succeeded in 0/10: every robot fell within 2 s of the stop command, 0.7 m past the place pose. At
    0.2 m/s: 7/10 (3 such falls). At 0.1 m/s: 9/10, no fall. The shipped policy stands at 0.2 m/s with the arms
    raised (40 s in NAV_APPROACH, then FAILED). Stepping in place through the stop (the walk mode's zero command)
    did not help: no fall, but it never came to rest within ``stop_timeout``."""
    loaded_approach_speed: float = 0.1  # m/s
    back_off: Literal["auto", "on", "off"] = "auto"
    """``carry="walk"``: after the lift, walk backward ``back_off_distance`` before turning away from the source
    (BACK_OFF). Turning in place at the pick pose, the robot drifts forward (0.2 m in trial 4 of `lalo-task trials
    pallet -n 100 --seed 17 --carry walk`), and the held box, 0.42 m ahead of the pelvis, swept the box under it off
    the pallet. That happened in 3 of the first 40 of those trials (5 kg, depth camera, MuJoCo C), each then failing
    in cycle 2 (iteration 514 of 2026-12-25); with the back-off 38/40 succeeded, against 36/40. "auto"
    (:func:`resolve_for_policy`): on for a policy with a stand mode (it walks backward), off otherwise (the shipped
    policy stands at backward commands)."""
    back_off_distance: float = 0.5     # m: the held box's front (0.57 m ahead of the pelvis) behind the source's front
    back_off_speed: float = 0.2        # m/s backward
    sidestep_gain: float = 1.0         # m/s per m of lateral offset
    sidestep_speed: float = 0.2        # m/s at most (the trained lateral range is +-0.4 m/s)
    standoff: float = 0.44             # m, pelvis to box centre along the heading when grasping
    pick_heading: Literal["box", "source"] = "source"
    """the heading of the pick stand pose, ``standoff`` from the box centre either way: ``"source"``, the source's
    heading (the rack's or pallet's front; the waist and arms take the box's yaw, +-10 deg in the trials), or
    ``"box"``, along the box's horizontal axis nearest the source heading (the robot faces the box's face). Facing a
    box turned 9 deg put the robot 7 cm to the side and turned 9 deg (more with the policy's stop), and the place
    slots, which stand square to the source, beyond the arms' reach: the held-out rack trials went from 94/100
    ("box") to 100/100 ("source"), 2026-12-18 (docs/task.md)."""
    approach_distance: float = 0.9     # m, length of the final straight line
    coast_distance: float = 0.06       # m the robot walks on after a stop command
    waypoint_tolerance: float = 0.35   # m (the robot drifts ~0.1 m/s forward while it turns in place)
    heading_tolerance: float = math.radians(8.0)
    line_tolerance: float = 0.15       # m: closer than this to the final line, skip the waypoint
    max_final_offset: float = 0.12     # m sideways from the goal near its end: approach again (the waist
                                       # and arms absorb less)
    at_goal_tolerance: float = 0.08    # m: this close to a goal pose (along and across), no walking ...
    at_goal_heading_tolerance: float = math.radians(10.0)  # ... and this close in heading, else turn in place
    max_reapproaches: int = 2
    stop_timeout: float = 4.0          # s after a stop command the base must be still, else FAILED
    still_speed: float = 0.05          # m/s counted as standing still
    settle_time: float = 0.8           # s standing still before squatting / after the stop
    height_tolerance: float = 0.025    # m, |h - z*| to count a squat as reached
    association_radius: float = 0.15
    """m: a detection within this of the tracked box is the same box (the nearest one wins). Below half the centre
    spacing of neighbouring boxes (0.30 m in a pallet stack), so a frame that misses the tracked box does not hand the
    track to its neighbour: at 0.35 m, after the squat for the top box, the track took the lower one and the pick was
    planned 0.30 m too low (fresh pallet trial 13, seed 11, 2026-12-18). The estimates of a resting box move by 1-2 cm
    between frames (docs/task.md, *Perception*)."""
    placed_radius: float = 0.35        # m: a detection this close (xy) to a place slot is a placed box, never picked
    higher_box_margin: float = 0.10
    """m: with the ``highest`` pick rule (the pallet), a candidate this far above the tracked box takes the track
    until the pick is planned, and the squat is re-aimed at it: the depth estimator missed the top box in the first
    four frames (2 m away) and the machine walked to, squatted for and pulled out the box under it (fresh pallet
    trial 34, seed 13, 2026-12-18)."""
    perception_timeout: float = 3.0
    """s without a usable detection in SEEK -> FAILED, counted from the phase start or from the last step of the turn
    toward the source or of the walk toward it (``_look_at_source``, ``seek_distance``), whichever is later: the
    robot fails only after it has looked at the source for that long. Counted from the phase start alone, a robot
    left 24 deg off by its last place failed while still turning (held-out rack trial 35, 2026-12-18: 5 deg turned in
    3 s)."""
    seek_distance: float = 1.8
    """m: in SEEK, a robot that faces the source (within ``heading_tolerance``), sees no box there in a frame taken
    facing it and stands farther than this from the source centre walks toward it (``walk_speed``, steering; it turns
    in place again only beyond 4 x ``heading_tolerance``); the perception timeout counts from the last step of that
    walk. From 2.5 m and more the depth estimator can miss the lower box of the pallet column: its top face, seen at
    grazing incidence, is too thin in the image for normals, and its front face joins the riser's (``pallet_layer``)
    in one planar segment when they are set back by less than the plane tolerance (4 cm at 3.3 m), 0.55 m tall on the
    lowest pallets (0.40-0.41 m), which tiles no box face (2 x 0.30 m, 4 cm tolerance). Trials 5 and 9 of `lalo-task
    trials pallet -n 100 --seed 17 --carry walk` turned toward the source 3.4-3.5 m away after cycle 1's place and
    failed there; from 2.0 m the top face was segmented and the box found (rendered frames, docs/task.md)."""
    grasp_timeout: float = 1.5         # s waiting for both paddles to touch
    phase_timeout: float = 40.0        # s in any one phase -> FAILED
    nominal_mass: float = 5.0          # kg the arm planner checks torques for
    arm_speed_fraction: float = 0.25   # arm joints peak at this fraction of their velocity limit
    waist_speed: float = 0.3           # rad/s peak of the waist (its reaction on the base makes the robot step)
    loaded_stand_vx: float = -0.2      # m/s commanded to stand still with a box (see BoxTaskMachine._stand)
    stand_correction: Literal["auto", "on", "off"] = "auto"
    """Whether ``loaded_stand_vx`` / ``heavy_stand_vx`` apply: they correct a policy that stands at any zero command
    (the shipped one drifts forward with a box at 0 and stands at -0.2 m/s, as it does not walk backward). A policy
    with an explicit stand mode (``policy.json`` ``phase.in_stand_modes: zero``) walks backward at them: iteration
    890 of 2026-12-25 placed 0 of 10 pallet trials with them, moving 0.7-1.4 m while its waist turned the box. "auto"
    (:func:`resolve_for_policy`): on for the former, off (0 m/s) for the latter."""
    heavy_mass: float = 6.0
    """kg: from this box mass on, the heavy-box rules below replace ``loaded_stand_vx`` and the stand-up at once
    (the shipped policy holds a 5 kg box with them off; docs/task.md, *Heavy boxes*)."""
    heavy_stand_vx: float = -0.6
    """m/s commanded to stand still with a box of ``heavy_mass`` or more (the end of the trained range, -0.6..1.0 m/s,
    conf/env/lalo.yaml): at -0.2 m/s the robot walked 1.3-1.7 m forward with a 10 kg box while standing up from the
    squat and fell (6 of 10 trials); with -0.6 m/s and ``heavy_rise_rate`` 7 kg boxes went from 0/10 to 10/10 trials
    done (-1.0 m/s, outside the trained range: 8/10; 2026-12-18, docs/task.md)."""
    heavy_rise_rate: float = 0.1
    """m/s: with a box of ``heavy_mass`` or more, z_b* rises from the grasp height to ``walk_height`` at this rate
    after the grasp (else at once, slewed at the trained 0.5 m/s): standing up fast with 10 kg the robot stepped
    forward and fell even at -1.0 m/s (3 of 9 picks); at 0.1 m/s none walked off (0.02-0.04 m)."""
    squat_heading_tolerance: float = math.radians(4.0)
    """rad: standing at the pick pose, the heading error to the (re-estimated) box beyond which the robot turns in
    place again before it squats: a robot 5-12 deg off the box (the waist swings of the last cycle turn it on its
    feet) swayed sideways while squatting to the lower box and fell reaching for it (docs/task.md)."""
    fine_turn_rate: float = 0.8
    """rad/s commanded for that re-alignment (at 0.6 rad/s the shipped policy did not turn: the heading stayed 5-13 deg
    off through three re-alignments in the 2026-12-18 trials)."""
    max_realigns: int = 0
    """re-alignments before a squat at most; then it squats with the heading it has (the transition says so). Off (0)
    by default: with the shipped policy a re-alignment did not reduce the heading error (it does not make turns of a
    few degrees; the robot swings back while it settles), and 10 trials per scenario gave 9/10 (pallet) and 7/10 (rack)
    with 3 against 10/10 and 7/10 without, each re-alignment costing ~1 s (docs/task.md, 2026-12-18)."""
    place_shift_max: float = 0.10
    """m: a place target may move this far toward the robot on its table when the arms do not reach the slot's
    centre from where the robot stands (a box offset of 5 cm puts the robot up to 10 cm sideways of the nominal pick
    pose). The tables are the box footprint + 5 cm, so the box's centre stays >= 10 cm inside the table edge;
    placement error is measured against the shifted target."""
    place_shift_step: float = 0.025
    """m between the shifts tried (0, step, 2 step, ... place_shift_max)."""
    retract_waist_first: bool = True
    """after a release, turn the waist back to the front with the arms still in the clear pose (paddles above the
    placed box's top) before lowering them to the ready pose: the direct clear -> ready segment lowers the paddles
    while the waist turns back, and they dragged the placed box 13-48 cm off its table (2026-12-18 trials)."""

    def __post_init__(self):
        if self.pick_heading not in ("box", "source"):
            raise ValueError(f"MachineConfig.pick_heading must be 'box' or 'source', got {self.pick_heading!r}")
        for key in ("stand_correction", "sidestep", "loaded_approach", "back_off"):
            if getattr(self, key) not in ("auto", "on", "off"):
                raise ValueError(f"MachineConfig.{key} must be 'auto', 'on' or 'off', got {getattr(self, key)!r}")
        if not (self.sidestep_gain >= 0 and 0 <= self.sidestep_speed <= 0.4):
            raise ValueError(f"MachineConfig.sidestep_gain must be >= 0 and sidestep_speed in [0, 0.4] m/s, got "
                             f"{self.sidestep_gain}, {self.sidestep_speed}")
        if not 0 < self.loaded_approach_speed <= 1.0:  # NaN too; the trained forward range ends at 1.0 m/s
            raise ValueError(f"MachineConfig.loaded_approach_speed must be in (0, 1] m/s, got "
                             f"{self.loaded_approach_speed!r}")
        if not (self.back_off_distance > 0 and 0 < self.back_off_speed <= 0.6):  # the trained backward range: 0.6 m/s
            raise ValueError(f"MachineConfig.back_off_distance must be > 0 m and back_off_speed in (0, 0.6] m/s, got "
                             f"{self.back_off_distance!r}, {self.back_off_speed!r}")
        for name in ("association_radius", "placed_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MachineConfig.{name} must be > 0 m, got {getattr(self, name)!r}")
        if not self.seek_distance > 0:   # NaN too
            raise ValueError(f"MachineConfig.seek_distance must be > 0 m, got {self.seek_distance!r}")
        if not self.higher_box_margin >= 0:   # NaN too
            raise ValueError(f"MachineConfig.higher_box_margin must be >= 0 m, got {self.higher_box_margin!r}")


def carry_for_policy(stand_phase: str) -> str:
    """``lalo-task --carry auto``: the paper's carry (``"walk"``, 3 m with the box) for a policy with a stand mode
    (``stand_phase`` "zero", the omni recipes), the waist swing (``"waist"``) otherwise. Iteration 1796 of 2026-12-25
    (a stand mode) did 38/40 seed-17 pallet trials walking (the other two: the seek failure that ``seek_distance``
    fixes) and dropped a box in 1 of 10 waist trials, walking off during the swing; iteration 2125 (the phase clock
    while standing) did 99/100 with the waist and cannot stop after walking with a box."""
    return "walk" if stand_phase == "zero" else "waist"


def resolve_for_policy(cfg: MachineConfig, stand_phase: str) -> MachineConfig:
    """``cfg`` for a policy whose phase features while standing are ``stand_phase``
    (:class:`lalo.eval.deployment.DeploymentSpec`; "zero": a policy with an explicit stand mode, trained by the omni
    recipes): the stand-with-a-box speeds 0 where ``stand_correction`` is "off", or "auto" with a stand mode;
    ``sidestep``, ``loaded_approach`` and ``back_off`` "auto" resolved to "on" with a stand mode, else "off"."""
    stand_mode = stand_phase == "zero"
    if cfg.stand_correction == "off" or (cfg.stand_correction == "auto" and stand_mode):
        cfg = dataclasses.replace(cfg, loaded_stand_vx=0.0, heavy_stand_vx=0.0)
    for key in ("sidestep", "loaded_approach", "back_off"):
        if getattr(cfg, key) == "auto":
            cfg = dataclasses.replace(cfg, **{key: "on" if stand_mode else "off"})
    return cfg


def machine_config(overrides: Sequence[str] = (), base: MachineConfig | None = None) -> MachineConfig:
    """``base`` (default :class:`MachineConfig`) with ``KEY=VALUE`` overrides of its fields, each value parsed as the
    field's type (``lalo-task --machine pick_heading=box``). Unknown keys, values of the wrong type and
    ``nominal_mass`` (the runners plan for the trial's box mass) are refused with a :class:`ValueError` naming them."""
    import difflib
    import typing

    types = typing.get_type_hints(MachineConfig)
    changes: dict[str, object] = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key or not text:
            raise ValueError(f"machine override {item!r} is not KEY=VALUE")
        if key not in types:
            near = difflib.get_close_matches(key, types, n=3)
            raise ValueError(f"MachineConfig has no field {key!r}" + (f" (did you mean {', '.join(near)}?)" if near
                                                                         else f"; fields: {', '.join(types)}"))
        if key == "nominal_mass":
            raise ValueError("nominal_mass is not an override: the machine plans for the trial's box mass")
        kind = types[key]
        try:
            if typing.get_origin(kind) is Literal:
                if text not in typing.get_args(kind):
                    raise ValueError(f"one of {', '.join(map(repr, typing.get_args(kind)))}")
                value: object = text
            elif kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError("true or false")
                value = text.lower() in ("true", "1")
            elif kind is int:
                value = int(text)
            else:
                value = float(text)
        except ValueError as e:
            raise ValueError(f"machine override {key}={text!r}: expected {getattr(kind, '__name__', kind)}"
                             f" ({e})") from None
        changes[key] = value
    return dataclasses.replace(base or MachineConfig(), **changes)   # __post_init__ checks the values


@dataclasses.dataclass(frozen=True)
class TaskGoal:
    """What the machine is asked to do: where the boxes come from and where they go."""

    source_center: np.ndarray               # [3] world: the rack shelf / pallet top centre
    source_yaw: float                       # heading the robot faces when picking
    place_targets: Sequence[np.ndarray]     # 4x4 world box poses, one per cycle
    place_yaw: float
    cycles: int
    pick_rule: str = "nearest"              # "nearest" (rack) or "highest" (top of a pallet column)
    carry: str = "walk"                     # "walk" to the place pose, or "waist": place from the pick pose
    source_radius: float = 0.8              # m, detections farther than this (xy) from source_center are ignored


@dataclasses.dataclass
class TaskObservation:
    time: float
    base_xy: np.ndarray                 # [2] world
    base_yaw: float
    base_height: float                  # pelvis above the lower sole
    T_world_pelvis: np.ndarray          # 4x4
    q_upper: np.ndarray                 # [15] measured
    detections: list[BoxDetection] | None = None   # None: no new frame this step
    contact: tuple[bool, bool] = (False, False)    # left / right paddle touches the tracked box
    holding: bool = False               # the grasp holds the box


@dataclasses.dataclass
class TaskAction:
    command: np.ndarray                 # [vx, vy, wz, z_b*]
    q_upper: np.ndarray                 # [15] joint targets (before gravity compensation)
    payload_kg: float                   # mass the arms should compensate
    attach: bool = False                # ask the grasp to close on the tracked box
    release: bool = False               # ask the grasp to let go
    phase: Phase = Phase.SEEK


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def place_candidates(place_targets: Sequence[np.ndarray], free_slots: Sequence[int], base_xy: np.ndarray,
                     cfg: MachineConfig) -> list[tuple[int, np.ndarray, float]]:
    """(slot, world target, shift) to try for a place, in order: the free slots in the goal's order (slot i is
    cycle i's: on the deep rack it stands beside cycle i's pick pose), each at its centre and then moved
    0 < shift <= ``cfg.place_shift_max`` toward the robot (same height and yaw): the arms' reach from where the robot
    actually stands decides where on its table the box goes."""
    xy = np.asarray(base_xy, dtype=np.float64)
    order = sorted(free_slots)
    n = int(round(cfg.place_shift_max / cfg.place_shift_step)) if cfg.place_shift_step > 0 else 0
    out = []
    for i in order:
        T0 = np.asarray(place_targets[i], dtype=np.float64)
        d = xy - T0[:2, 3]
        u = d / max(float(np.linalg.norm(d)), 1e-9)
        for k in range(n + 1):
            shift = min(k * cfg.place_shift_step, cfg.place_shift_max)
            T = T0.copy()
            T[:2, 3] += shift * u
            out.append((i, T, shift))
    return out


def retract_waypoints(plan, ready: np.ndarray, cfg: MachineConfig) -> list[np.ndarray]:
    """Arm waypoints after a release (:class:`lalo.task.manipulation.PlacePlan` ``plan``): open, clear (paddles above
    the box), [the clear pose with the waist of the ready pose], ready."""
    out = [plan.release, plan.clear]
    if cfg.retract_waist_first:
        q = np.array(plan.clear, dtype=np.float64, copy=True)
        q[0] = ready[0]   # the waist (index 0 of the upper-body vector) only: the arms keep their pose in the torso
        out.append(q)
    return out + [ready]


def swing_reason(plan: PlacePlan) -> str:
    """The SWING transition's reason: the waist angle of the pre-place, and whether the box swings at its carry height
    (``PlacePlan.transfer``) before it comes down over the target."""
    how = " at the carry height" if plan.transfer is not None else ""
    return f"turn the box over the place target with the waist{how} ({plan.preplace[0]:+.2f} rad)"


def place_refusal(errors: Sequence[tuple[int, float, str]]) -> str:
    """The reason of a refused place: per slot, the arms' error at its centre and at the largest shift tried."""
    parts = []
    for i in dict.fromkeys(e[0] for e in errors):
        tried = [e for e in errors if e[0] == i]
        text = f"slot {i}: {tried[0][2]}"
        if len(tried) > 1:
            text += f"; moved {tried[-1][1]:.3f} m toward the robot: {tried[-1][2]}"
        parts.append(text)
    return "place refused: " + " | ".join(parts)


class BoxTaskMachine:
    """Phase machine of one robot; see the module docstring for the phases."""

    def __init__(self, goal: TaskGoal, planner: ArmPlanner, cfg: MachineConfig | None = None):
        if goal.cycles < 1 or goal.cycles > len(goal.place_targets):
            raise ValueError(f"cycles must be 1..{len(goal.place_targets)} (one place target each), got {goal.cycles}")
        if goal.carry not in ("walk", "waist"):
            raise ValueError(f"carry must be 'walk' or 'waist', got {goal.carry!r}")
        if goal.pick_rule not in ("nearest", "highest"):
            raise ValueError(f"pick_rule must be 'nearest' or 'highest', got {goal.pick_rule!r}")
        self.goal, self.planner, self.cfg = goal, planner, cfg or MachineConfig()
        self.phase = Phase.SEEK
        self.phase_start = 0.0
        self.cycle = 0
        self.reason = ""
        self.history: list[tuple[float, str, str, str]] = []
        self.cycle_times: list[float] = []
        self.free_slots = list(range(len(goal.place_targets)))
        self.slot: int | None = None
        self.placed: list[tuple[int, np.ndarray]] = []   # (slot, world target) of every released box
        self._cycle_start = 0.0
        vmax = planner.robot.velocity_limit[planner.ik.upper_ids].copy()
        vmax[0] = self.cfg.waist_speed / self.cfg.arm_speed_fraction  # the waist swings the box: slow
        self.arm = JointTrajectory(planner.ready, vmax, speed_fraction=self.cfg.arm_speed_fraction)
        self.z_target = self.cfg.walk_height
        self.tracked: np.ndarray | None = None      # 4x4 world pose of the box being handled (estimate)
        self.tracked_at_pick: np.ndarray | None = None
        self.nav_goal: tuple[np.ndarray, float] | None = None   # (xy, yaw)
        self.nav_kind = "pick"
        self.pick: PickPlan | None = None
        self.payload = 0.0
        self._rise_from = (self.z_target, 0.0)   # (z*, t) the stand-up with a box starts from
        self._back_off_from = (np.zeros(2), 0.0)  # (base xy, yaw) where BACK_OFF started
        self._last_seen = 0.0
        self._settled_since: float | None = None
        self._attach = False
        self._release = False
        self._obs: TaskObservation | None = None
        self._odometry: list[tuple[float, np.ndarray]] = []   # (t, xy) of the last 0.3 s
        self._turn_heading: float | None = None
        self.reapproaches = 0
        self.realigns = 0
        self._fine_align = False                    # NAV_ALIGN is a re-alignment before the squat
        self._fine_heading = 0.0                    # ... to this heading (the box's, averaged while standing)
        self._stop_heading = np.zeros(2)            # sum of (cos, sin) of the box heading estimated in NAV_STOP
        self._place_T: np.ndarray | None = None     # the (possibly shifted) target the place was planned for
        self._seek_missed_at = -math.inf            # time of the last SEEK frame without a box at the source
        self._seek_turned_at = -math.inf            # time of the last SEEK step that turned toward the source
        self._seek_walked_at = -math.inf            # time of the last SEEK step that walked toward the source

    # -- bookkeeping -------------------------------------------------------------------------------
    def _go(self, t: float, phase: Phase, why: str) -> None:
        o = self._obs
        where = "" if o is None else f" @({o.base_xy[0]:.2f}, {o.base_xy[1]:.2f}, {math.degrees(o.base_yaw):.0f} deg)"
        self.history.append((round(t, 3), self.phase.value, phase.value, why + where))
        self.phase, self.phase_start = phase, t
        self._settled_since = None
        self._turn_heading = None
        self._fine_align = False
        self._stop_heading = np.zeros(2)

    def fail(self, t: float, reason: str) -> None:
        self.reason = reason
        self._go(t, Phase.FAILED, reason)

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAILED)

    @property
    def needs_box_pose(self) -> bool:
        """Whether this phase reads detections: SEEK, the walk to the pick pose (re-estimated on the way) and
        SQUAT (the pick is planned from a fresh frame). The episode renders the camera only then."""
        return self.phase in (Phase.SEEK, Phase.SQUAT) or (self.phase in NAV_PHASES and self.nav_kind == "pick")

    # -- perception ------------------------------------------------------------------------------
    def _candidates(self, dets: list[BoxDetection]) -> list[np.ndarray]:
        src = np.asarray(self.goal.source_center, dtype=np.float64)
        out = []
        slots = [T[:2, 3] for T in self.goal.place_targets]
        for d in dets:
            p = d.T_world_box[:3, 3]
            if np.linalg.norm(p[:2] - src[:2]) > self.goal.source_radius:
                continue
            if any(np.linalg.norm(p[:2] - s) < self.cfg.placed_radius for s in slots):
                continue  # a box on a place slot (already handled)
            out.append(np.asarray(d.T_world_box, dtype=np.float64))
        return out

    def _select(self, obs: TaskObservation, cands: list[np.ndarray]) -> np.ndarray | None:
        if not cands:
            return None
        if self.goal.pick_rule == "highest":
            return max(cands, key=lambda T: T[2, 3])
        return min(cands, key=lambda T: float(np.linalg.norm(T[:2, 3] - obs.base_xy)))

    def _retarget_higher(self, obs: TaskObservation) -> bool:
        """``highest`` rule: a candidate more than ``higher_box_margin`` above the tracked box takes the track (the
        highest of them). Whether it did."""
        if self.goal.pick_rule != "highest" or obs.detections is None or self.tracked is None:
            return False
        z = self.tracked[2, 3] + self.cfg.higher_box_margin
        higher = [T for T in self._candidates(obs.detections) if T[2, 3] > z]
        if not higher:
            return False
        self.tracked = max(higher, key=lambda T: T[2, 3])
        self._last_seen = obs.time
        return True

    def _track(self, obs: TaskObservation) -> bool:
        """Update the tracked box from this step's detections (nearest within the association radius)."""
        if obs.detections is None or self.tracked is None:
            return False
        best, dist = None, self.cfg.association_radius
        for d in obs.detections:
            e = float(np.linalg.norm(d.T_world_box[:3, 3] - self.tracked[:3, 3]))
            if e < dist:
                best, dist = d, e
        if best is None:
            return False
        self.tracked = np.asarray(best.T_world_box, dtype=np.float64)
        self._last_seen = obs.time
        return True

    def _pick_pose(self) -> tuple[np.ndarray, float]:
        """Stand pose facing the tracked box: ``standoff`` in front of it along the box axis nearest the
        source heading (the robot squeezes the box's other horizontal axis), or along the source heading
        (``MachineConfig.pick_heading``)."""
        T = self.tracked
        R = T[:3, :3]
        best, heading = -2.0, self.goal.source_yaw
        if self.cfg.pick_heading == "source":
            xy = T[:2, 3] - self.cfg.standoff * np.array([math.cos(heading), math.sin(heading)])
            return xy, heading
        for k in range(3):
            a = R[:, k]
            if abs(a[2]) > 0.5:
                continue
            for s in (1.0, -1.0):
                yaw = math.atan2(s * a[1], s * a[0])
                c = math.cos(_wrap(yaw - self.goal.source_yaw))
                if c > best:
                    best, heading = c, yaw
        xy = T[:2, 3] - self.cfg.standoff * np.array([math.cos(heading), math.sin(heading)])
        return xy, heading

    def _place_pose(self) -> tuple[np.ndarray, float]:
        self.slot = self.free_slots[0]
        T = self.place_target
        yaw = self.goal.place_yaw
        return T[:2, 3] - self.cfg.standoff * np.array([math.cos(yaw), math.sin(yaw)]), yaw

    # -- navigation ------------------------------------------------------------------------------
    def _start_nav(self, t: float, obs: TaskObservation, kind: str, prefix: str = "") -> None:
        """Navigate to the ``kind`` ("pick" | "place") pose; ``prefix`` goes before the transition's reason."""
        cfg = self.cfg
        self.nav_kind = kind
        self.reapproaches = 0
        self.realigns = 0
        self.nav_goal = self._pick_pose() if kind == "pick" else self._place_pose()
        xy, yaw = self.nav_goal
        along, cross, _ = self._line_coords(obs, xy, yaw)
        head_err = abs(_wrap(yaw - obs.base_yaw))
        if abs(along) < cfg.at_goal_tolerance and abs(cross) < cfg.at_goal_tolerance:
            if head_err < cfg.at_goal_heading_tolerance:
                self._go(t, Phase.NAV_STOP, prefix + f"already at the {kind} pose ({along:+.2f} m, {cross:+.2f} m)")
            else:
                self._go(t, Phase.NAV_ALIGN,
                         prefix + f"at the {kind} pose, heading {math.degrees(head_err):.0f} deg off")
            return
        if along > 0.0 and abs(cross) < cfg.line_tolerance and head_err < 3 * cfg.heading_tolerance:
            self._go(t, Phase.NAV_APPROACH, prefix + f"on the final line to the {kind} pose")
        else:
            self._go(t, Phase.NAV_TURN, prefix + f"turn toward the {kind} approach waypoint")

    def _line_coords(self, obs: TaskObservation, xy: np.ndarray, yaw: float) -> tuple[float, float, float]:
        """Distance still to go along the goal heading, signed lateral offset (left +), distance."""
        d = np.asarray(xy) - obs.base_xy
        u = np.array([math.cos(yaw), math.sin(yaw)])
        along = float(d @ u)
        cross = float(u[0] * d[1] - u[1] * d[0])  # goal line left of the robot: +
        return along, cross, float(np.linalg.norm(d))

    def _waypoint(self) -> np.ndarray:
        xy, yaw = self.nav_goal
        return xy - self.cfg.approach_distance * np.array([math.cos(yaw), math.sin(yaw)])

    def _nav_step(self, t: float, obs: TaskObservation) -> np.ndarray:
        cfg = self.cfg
        z = self.z_target
        tracked_now = self.nav_kind == "pick" and (self._retarget_higher(obs) or self._track(obs))
        if tracked_now:
            self.nav_goal = self._pick_pose()  # re-estimated while walking up to it
        xy, yaw = self.nav_goal
        if self.phase == Phase.NAV_TURN:
            d = self._waypoint() - obs.base_xy
            if np.linalg.norm(d) < cfg.waypoint_tolerance:
                self._go(t, Phase.NAV_ALIGN, f"within {cfg.waypoint_tolerance:.2f} m of the waypoint")
                return self._stand(z)
            if self._turn_heading is None:  # fixed when the turn starts: the robot drifts while it turns
                self._turn_heading = math.atan2(d[1], d[0])
            err = _wrap(self._turn_heading - obs.base_yaw)
            if abs(err) < cfg.heading_tolerance:
                self._go(t, Phase.NAV_WALK, "facing the waypoint")
            return np.array([0.0, 0.0, math.copysign(cfg.turn_rate, err), z])
        if self.phase == Phase.NAV_WALK:
            wp = self._waypoint()
            d = wp - obs.base_xy
            err = _wrap(math.atan2(d[1], d[0]) - obs.base_yaw)
            dist = float(np.linalg.norm(d))
            if dist < cfg.waypoint_tolerance or (d @ np.array([math.cos(obs.base_yaw), math.sin(obs.base_yaw)]) < 0):
                self._go(t, Phase.NAV_ALIGN, f"reached the waypoint ({dist:.2f} m)")
                return self._stand(z)
            if abs(err) > 4 * cfg.heading_tolerance:
                self._go(t, Phase.NAV_TURN, f"heading off by {math.degrees(err):.0f} deg")
            wz = self._steer(cfg.heading_gain * err)
            return np.array([cfg.walk_speed, 0.0, wz, z])
        if self.phase == Phase.NAV_ALIGN:
            err = _wrap(yaw - obs.base_yaw)
            fine = self._fine_align
            if fine:
                err = _wrap(self._fine_heading - obs.base_yaw)
            if abs(err) < (cfg.squat_heading_tolerance if fine else cfg.heading_tolerance):
                self._go(t, Phase.NAV_APPROACH, "facing the goal")
            return np.array([0.0, 0.0, math.copysign(cfg.fine_turn_rate if fine else cfg.turn_rate, err), z])
        if self.phase == Phase.NAV_APPROACH:
            along, cross, _ = self._line_coords(obs, xy, yaw)
            if along < cfg.line_tolerance + 0.15 and abs(cross) > cfg.max_final_offset:
                # missed the line: it cannot step sideways or back, so it walks a loop and comes again
                self.reapproaches += 1
                if self.reapproaches > cfg.max_reapproaches:
                    self.fail(t, f"{self.nav_kind} pose missed by {abs(cross):.2f} m sideways "
                                 f"{cfg.max_reapproaches + 1} times")
                    return self._stand(z)
                self._go(t, Phase.NAV_TURN, f"{abs(cross):.2f} m off the final line: approach again")
                return self._stand(z)
            if along <= cfg.coast_distance:
                self._go(t, Phase.NAV_STOP, f"stop {along:.2f} m before the {self.nav_kind} pose")
                return self._stand(z)
            err = _wrap(yaw - obs.base_yaw)
            wz = self._steer(cfg.heading_gain * err + cfg.cross_track_gain * cross)
            vy = float(np.clip(cfg.sidestep_gain * cross, -cfg.sidestep_speed, cfg.sidestep_speed)) \
                if cfg.sidestep == "on" else 0.0
            return np.array([self._approach_speed(), vy, wz, z])
        # NAV_STOP: stand until the base is still for settle_time
        if tracked_now:
            self._stop_heading += [math.cos(yaw), math.sin(yaw)]
        speed = self._speed(obs)
        if t - self.phase_start > cfg.stop_timeout:
            self.fail(t, f"does not stop at the {self.nav_kind} pose: walks on at {speed:.2f} m/s "
                         f"{cfg.stop_timeout:.0f} s after the stop command" + (" with the box" if self.payload else ""))
            return self._stand(z)
        if self._settled(t, speed < cfg.still_speed):
            if self.nav_kind == "pick":
                # the box's heading averaged over the frames of this stop (one frame's estimate is noisy)
                box_yaw = math.atan2(self._stop_heading[1], self._stop_heading[0]) if self._stop_heading.any() else yaw
                err = _wrap(box_yaw - obs.base_yaw)
                if abs(err) > cfg.squat_heading_tolerance and self.realigns < cfg.max_realigns:
                    self.realigns += 1
                    self._go(t, Phase.NAV_ALIGN, f"heading {math.degrees(err):+.0f} deg off the box before the squat: "
                                                 f"turn again ({self.realigns}/{cfg.max_realigns})")
                    self._fine_align, self._fine_heading = True, box_yaw
                    return self._stand(z)
                self.z_target = self._squat_height(self.tracked[2, 3])
                self._go(t, Phase.SQUAT, f"at the pick pose ({math.degrees(err):+.0f} deg); squat to "
                                         f"{self.z_target:.2f} m")
            else:
                self.z_target = self._squat_height(self.place_target[2, 3])
                self._go(t, Phase.PLACE_SQUAT, f"at the place pose; squat to {self.z_target:.2f} m")
        return self._stand(z)

    def _approach_speed(self) -> float:
        """v_x on the final line: ``loaded_approach_speed`` with a box in the hands where ``loaded_approach`` is on."""
        c = self.cfg
        return c.loaded_approach_speed if c.loaded_approach == "on" and self.payload > 0 else c.approach_speed

    def _steer(self, wz: float) -> float:
        """Yaw-rate command while walking: the policy ignores small ones (it stands for turns below ~0.5 rad/s),
        so a request above ``steer_deadband`` is raised to at least ``min_turn_rate``."""
        c = self.cfg
        if abs(wz) < c.steer_deadband:
            return 0.0
        return float(math.copysign(min(max(abs(wz), c.min_turn_rate), c.turn_rate), wz))

    def _speed(self, obs: TaskObservation) -> float:
        """Planar base speed (m/s) over the last 0.3 s of odometry."""
        (t0, p0), (t1, p1) = self._odometry[0], self._odometry[-1]
        return float(np.linalg.norm(p1 - p0) / (t1 - t0)) if t1 > t0 else 0.0

    def _stand(self, z: float) -> np.ndarray:
        """Standing command; with a box in the hands a backward speed the policy answers by standing (it does
        not walk backward) instead of 0, at which the front load makes it walk on."""
        vx = 0.0 if self.payload <= 0 else (self.cfg.heavy_stand_vx if self.heavy else self.cfg.loaded_stand_vx)
        return np.array([vx, 0.0, 0.0, z])

    @property
    def heavy(self) -> bool:
        """Whether the held box is heavy (``MachineConfig.heavy_mass`` or more): the heavy-box rules apply."""
        return self.payload >= self.cfg.heavy_mass

    def _rise(self, t: float) -> None:
        """z_b* of the stand-up with the box (LIFT): at once, or with a heavy box from the grasp height at
        ``heavy_rise_rate``."""
        c = self.cfg
        z0, t0 = self._rise_from
        if self.heavy and c.heavy_rise_rate > 0:
            self.z_target = float(min(c.walk_height, z0 + c.heavy_rise_rate * (t - t0)))
        else:
            self.z_target = c.walk_height

    def _squat_height(self, box_z: float) -> float:
        c = self.cfg
        return float(np.clip(box_z - c.box_above_pelvis, c.min_height, c.max_height))

    def _settled(self, t: float, cond: bool) -> bool:
        if not cond:
            self._settled_since = None
            return False
        if self._settled_since is None:
            self._settled_since = t
        return t - self._settled_since >= self.cfg.settle_time

    # -- the step --------------------------------------------------------------------------------
    def step(self, obs: TaskObservation) -> TaskAction:
        """Advance one policy step."""
        t, cfg = obs.time, self.cfg
        self._obs = obs
        self._attach = self._release = False
        self._odometry.append((t, np.array(obs.base_xy, dtype=np.float64)))
        while t - self._odometry[0][0] > 0.3:
            self._odometry.pop(0)
        if not self.finished and t - self.phase_start > cfg.phase_timeout:
            self.fail(t, f"timeout: {cfg.phase_timeout:.0f} s in phase {self.phase.value}")
        if self.phase in (Phase.LIFT, Phase.BACK_OFF, Phase.SWING) + NAV_PHASES + (Phase.PLACE_SQUAT, Phase.LOWER) \
                and self.pick is not None \
                and not obs.holding:
            self.fail(t, f"box dropped in phase {self.phase.value}")
        cmd = self._stand(self.z_target)
        ph = self.phase
        if ph == Phase.SEEK:
            cmd = self._seek(t, obs)
        elif ph in NAV_PHASES:
            cmd = self._nav_step(t, obs)
        elif ph == Phase.SQUAT:
            self._squat(t, obs)
        elif ph == Phase.REACH:
            if self.arm.done(t):
                self._go(t, Phase.GRASP, "paddles pressed on the box faces")
        elif ph == Phase.GRASP:
            self._attach = True
            if obs.holding:
                self.payload = cfg.nominal_mass
                self.arm.go_to(t, self.pick.lift)
                self.arm.go_to(t, self.pick.carry)
                self._rise_from = (self.z_target, t)
                self._rise(t)
                self._go(t, Phase.LIFT, "both paddles in contact: box held")
            elif t - self.phase_start > cfg.grasp_timeout:
                self.fail(t, f"no grasp: paddle contact left/right = {obs.contact}")
        elif ph == Phase.LIFT:
            self._rise(t)
            up = self.z_target == cfg.walk_height
            if self.arm.done(t) and up and self._settled(t, abs(obs.base_height - self.z_target) < cfg.height_tolerance):
                if self.goal.carry == "waist":
                    self._swing(t, obs)
                elif cfg.back_off == "on":
                    self._back_off_from = (np.array(obs.base_xy, dtype=np.float64), obs.base_yaw)
                    self._go(t, Phase.BACK_OFF, f"walk {cfg.back_off_distance:.2f} m back from the source")
                else:
                    self._start_nav(t, obs, "place")
        elif ph == Phase.BACK_OFF:
            xy0, yaw0 = self._back_off_from
            back = -float((np.asarray(obs.base_xy) - xy0) @ np.array([math.cos(yaw0), math.sin(yaw0)]))
            late = t - self.phase_start > 3.0 * cfg.back_off_distance / cfg.back_off_speed
            if back >= cfg.back_off_distance or late:
                short = "" if back >= cfg.back_off_distance else \
                    f" in {t - self.phase_start:.0f} s, short of {cfg.back_off_distance:.2f} m"
                self._start_nav(t, obs, "place", prefix=f"backed off {back:.2f} m{short}; ")
            else:
                cmd = np.array([-cfg.back_off_speed, 0.0, 0.0, self.z_target])
        elif ph == Phase.SWING:
            if self.arm.done(t):
                self.z_target = self._squat_height(self.place_target[2, 3])
                self._go(t, Phase.PLACE_SQUAT, f"box over the place target; z* {self.z_target:.2f} m")
        elif ph == Phase.PLACE_SQUAT:
            self._place_squat(t, obs)
        elif ph == Phase.LOWER:
            if self.arm.done(t):
                self._go(t, Phase.RELEASE, "box on the target")
        elif ph == Phase.RELEASE:
            self._release = True
            if not obs.holding:
                self.payload = 0.0
                self.placed.append((self.slot, self.place_target))
                self.free_slots.remove(self.slot)
                self.slot = None
                self._place_T = None
                for q in retract_waypoints(self._place_plan, self.planner.ready, cfg):
                    self.arm.go_to(t, q)
                self.z_target = cfg.walk_height
                self.pick = None
                self._go(t, Phase.RETRACT, "released")
        elif ph == Phase.RETRACT:
            if self.arm.done(t) and abs(obs.base_height - self.z_target) < cfg.height_tolerance:
                self.cycle += 1
                self.cycle_times.append(t - self._cycle_start)
                self._cycle_start = t
                if self.cycle >= self.goal.cycles:
                    self._go(t, Phase.DONE, f"{self.cycle} cycle(s) done")
                else:
                    self.tracked = None
                    self._go(t, Phase.SEEK, f"cycle {self.cycle + 1}: next box")
        if self.finished:
            cmd = self._stand(self.z_target)
        return TaskAction(command=cmd, q_upper=self.arm.sample(t), payload_kg=self.payload, attach=self._attach,
                          release=self._release, phase=self.phase)

    def _seek(self, t: float, obs: TaskObservation) -> np.ndarray:
        if obs.detections is not None:
            target = self._select(obs, self._candidates(obs.detections))
            if target is not None:
                self.tracked = target
                self._last_seen = t
                self._start_nav(t, obs, "pick")
                return self._stand(self.z_target)
            self._seek_missed_at = t
        if t - max(self.phase_start, self._seek_turned_at) > self.cfg.perception_timeout:
            self.fail(t, f"no box detected at the source for {self.cfg.perception_timeout:.0f} s")
            return self._stand(self.z_target)
        return self._look_at_source(t, obs)

    def _look_at_source(self, t: float, obs: TaskObservation) -> np.ndarray:
        """A frame of this SEEK showed no box: turn in place toward the source centre while it is more than
        ``heading_tolerance`` off the heading (the head camera sees +-30 deg sideways; after a cycle on the deep rack
        the waist swings leave the robot 10-12 deg off, and the next box, 0.8 m ahead, is cut by the image border),
        then, once a frame taken facing it also missed, walk toward it while farther than ``seek_distance`` (steering;
        turning in place again only when more than 4 x ``heading_tolerance`` off), else stand."""
        cfg = self.cfg
        d = np.asarray(self.goal.source_center[:2], dtype=np.float64) - obs.base_xy
        err = _wrap(math.atan2(d[1], d[0]) - obs.base_yaw)
        far = float(np.linalg.norm(d)) > cfg.seek_distance
        walking = far and self._seek_walked_at >= self.phase_start
        cmd = self._stand(self.z_target)
        if self._seek_missed_at < self.phase_start:
            return cmd
        if abs(err) > (4 * cfg.heading_tolerance if walking else cfg.heading_tolerance):
            cmd[2] = math.copysign(cfg.turn_rate, err)
            self._seek_turned_at = t
        elif far and (walking or self._seek_missed_at > self._seek_turned_at):   # a frame facing it missed too
            cmd[0] = cfg.walk_speed
            cmd[2] = self._steer(cfg.heading_gain * err)
            self._seek_walked_at = self._seek_turned_at = t
        return cmd

    def _squat(self, t: float, obs: TaskObservation) -> None:
        if self._retarget_higher(obs):   # a box on top of the one squatted for: squat for it instead
            self.z_target = self._squat_height(self.tracked[2, 3])
            self._go(t, Phase.SQUAT, f"a higher box seen: squat to {self.z_target:.2f} m")
        else:
            self._track(obs)
        if not self._settled(t, abs(obs.base_height - self.z_target) < self.cfg.height_tolerance):
            return
        if obs.detections is None:  # plan from a fresh frame
            return
        T_pb = np.linalg.inv(obs.T_world_pelvis) @ self.tracked
        try:
            box_axes(T_pb, self.planner.box_size)
            self.pick = self.planner.plan_pick(T_pb, self.cfg.nominal_mass, q_now=obs.q_upper)
        except (UnreachableError, ValueError) as e:
            self.fail(t, f"pick refused: {e}")
            return
        self.tracked_at_pick = self.tracked.copy()
        if self.pick.approach is not None:
            self.arm.go_to(t, self.pick.approach)
        self.arm.go_to(t, self.pick.pregrasp)
        self.arm.go_to(t, self.pick.grasp)
        self._go(t, Phase.REACH, f"pick planned at paddle pitch {self.pick.pitch_deg:.0f} deg")

    @property
    def place_target(self) -> np.ndarray:
        """World pose the held box goes to: the target its place was planned for (a slot's centre, or shifted toward
        the robot, ``MachineConfig.place_shift_max``), the first free slot's centre until one is chosen."""
        if self._place_T is not None:
            return self._place_T
        return self.goal.place_targets[self.free_slots[0] if self.slot is None else self.slot]

    def _swing(self, t: float, obs: TaskObservation) -> None:
        """Carry by the waist: turn the box over a free place slot at the current height (the squat comes after:
        swinging a box while squatting made the robot fall), planned for the pelvis the squat will give; the
        first free slot the arms can reach is taken."""
        plan = self._plan_place(t, obs, for_swing=True)
        if plan is None:
            return
        for q in plan.swing_waypoints():
            self.arm.go_to(t, q)
        self._go(t, Phase.SWING, swing_reason(plan))

    def _plan_place(self, t: float, obs: TaskObservation, for_swing: bool):
        """Place plan for the chosen target, else for the free slots in order, each at its centre and then shifted
        toward the robot (:func:`place_candidates`; pelvis at the squat height it will have if
        ``for_swing``, which also plans the transfer at the carry height: ``ArmPlanner.plan_place``); None (and FAILED,
        naming every slot's reason) if the arms reach none."""
        chosen = [] if self._place_T is None else [(self.slot, self._place_T, 0.0)]
        errors = []
        for i, target, shift in chosen + place_candidates(self.goal.place_targets, self.free_slots, obs.base_xy,
                                                          self.cfg):
            T_wp = np.array(obs.T_world_pelvis, dtype=np.float64, copy=True)
            if for_swing:
                T_wp[2, 3] += self._squat_height(target[2, 3]) - obs.base_height
            try:
                plan = self.planner.plan_place(np.linalg.inv(T_wp) @ target, self.pick, self.cfg.nominal_mass,
                                               q_now=obs.q_upper, swing=for_swing)
            except (UnreachableError, ValueError) as e:  # ValueError: the target is tilted in the pelvis frame
                errors.append((i, shift, str(e)))
                continue
            self.slot, self._place_T = i, target
            return plan
        self.fail(t, place_refusal(errors))
        return None

    def _place_squat(self, t: float, obs: TaskObservation) -> None:
        if not self._settled(t, abs(obs.base_height - self.z_target) < self.cfg.height_tolerance):
            return
        plan = self._plan_place(t, obs, for_swing=False)
        if plan is None:
            return
        self._place_plan = plan
        self.arm.go_to(t, self._place_plan.preplace)
        self.arm.go_to(t, self._place_plan.place)
        self._go(t, Phase.LOWER, "place planned")
