"""Task scenes of the two scenarios (paper §IV-D) built on the robot's flat scene with ``mujoco.MjSpec``.

One layout, two sources, in the world frame (the robot starts at the origin facing +x):

* **source** ``source_x`` m ahead: scenario ``rack`` (a, no depalletizing): a shelf at
  ``rack_height`` with ``num_boxes`` boxes side by side along y; scenario ``pallet`` (b,
  depalletizing): a 0.15 m pallet with a static lower layer up to ``pallet_height`` and one column
  of ``num_boxes`` free boxes on it. The static layer stands for the stack's lower boxes: a robot
  squatting in front of a stack of free boxes down to the pallet hits the lower boxes with its
  knees (it has no waist pitch to lean over them, and its arms reach the box only from 0.45-0.50 m).
* **place station** (``carry="walk"``) ``place_x`` m behind the start: a platform of height
  ``place_height`` with one slot per box along y (scenario a: a low platform, the robot squats to
  place; b: a table).

With ``carry="waist"`` the place slots are tables beside the pick pose (``side_offset`` to its left,
then to its right, then one behind it): the robot turns its waist a quarter turn to put the box down
and never walks with it (see docs/task.md for why). Their tops (0.78 m) are below the paddles of the
walking robot's ready pose, which passes over them.

With ``carry="walk"`` the stations face each other on one line because the shipped policy walks forward and turns, but
cannot step back or sideways, and turning in place it drifts forward on an arc of about 0.26 m
radius: long straight approach lines let its line following remove the drift of the turns.

Boxes are free bodies (``box_0`` ... ``box_{n-1}`` in pick order: ``box_0`` tops the pallet column) with the trial's
mass, friction, position offset and yaw. Furniture collides only with boxes and paddles (collision
bit 2, like ``scene_warehouse.xml``: the legs pass through it). Each box has two weld equalities to
the paddles (``grasp_<box>_left`` / ``_right``), inactive until the grasp model activates them.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from lalo.robot import Robot
from lalo.task.camera import HeadCameraConfig, add_head_camera

__all__ = ["RACK_LAYOUTS", "SCENARIOS", "TaskLayout", "TrialConfig", "build_task_model"]

SCENARIOS = ("rack", "pallet")
RACK_LAYOUTS = ("deep", "row")


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """One randomized trial of a scenario: everything that varies between trials (issue #18 item 4)."""

    scenario: str = "pallet"               # "rack" (a, no depalletizing) or "pallet" (b, depalletizing)
    num_boxes: int = 2                     # boxes at the source = cycles of the episode
    box_size: tuple[float, float, float] = (0.30, 0.40, 0.30)  # m, x (depth) / y (width, squeezed) / z
    box_mass: float = 5.0                  # kg
    box_friction: float = 1.0
    box_offset: tuple[float, float] = (0.0, 0.0)   # m, every source box shifted in x / y
    box_yaw_deg: float = 0.0               # every source box turned about z
    rack_height: float = 0.80              # m, shelf top (scenario a)
    rack_layout: str = "deep"              # scenario a: "deep": the boxes one behind the other on a deep shelf (the
                                           # next pick pose 0.30 m straight ahead: the shipped policy walks forward,
                                           # but re-positioning 0.6 m sideways it turns in place for 20 s and drifts);
                                           # "row": side by side, 0.6 m apart
    pallet_height: float = 0.45            # m, top of the static part of the stack (pallet + lower layer), scenario b
    place_height: float | None = None      # m, place platform top; None: 0.50 (a, carry="waist") / 0.40 (a,
                                           # carry="walk") / 0.75 (b) / 0.78 (b, carry="waist"). (a) with the waist
                                           # carry: the box centre 0.05 m above the pelvis at the lowest trained squat
                                           # (0.60 m), the lowest the paddles place 0.56 m to the side (docs/task.md)
    carry: str = "waist"                   # "waist": place on slots beside the pick pose, turning the waist (no
                                           # walking with the box); "walk": carry it to a station behind the start
    perception_pos_std: float = 0.0        # m, noise of the estimated box position (ground-truth estimator)
    perception_yaw_std_deg: float = 0.0    # deg, noise of the estimated box yaw
    seed: int = 0

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.carry not in ("walk", "waist"):
            raise ValueError(f"carry must be 'walk' or 'waist', got {self.carry!r}")
        if self.rack_layout not in RACK_LAYOUTS:
            raise ValueError(f"rack_layout must be one of {RACK_LAYOUTS}, got {self.rack_layout!r}")
        if not 1 <= self.num_boxes <= 3:
            raise ValueError(f"num_boxes must be 1..3, got {self.num_boxes}")
        if not self.box_mass > 0:
            raise ValueError(f"box_mass must be > 0 kg, got {self.box_mass}")
        if len(self.box_size) != 3 or min(self.box_size) <= 0:
            raise ValueError(f"box_size must be 3 positive lengths, got {self.box_size}")
        if not self.box_friction > 0:
            raise ValueError(f"box_friction must be > 0, got {self.box_friction}")
        for name in ("rack_height", "pallet_height"):
            if not 0.05 <= getattr(self, name) <= 1.2:
                raise ValueError(f"{name} must be in [0.05, 1.2] m, got {getattr(self, name)}")

    @property
    def place_top(self) -> float:
        if self.place_height is not None:
            return float(self.place_height)
        if self.scenario == "rack":
            return 0.50 if self.carry == "waist" else 0.40
        return 0.78 if self.carry == "waist" else 0.75

    @classmethod
    def sample(cls, scenario: str, rng: np.random.Generator, mass: tuple[float, float] = (2.0, 10.0),
               **fixed) -> "TrialConfig":
        """A randomized trial: box position ±5 cm, yaw ±10°, mass U[mass], friction U[0.6, 1.0], rack shelf
        U[0.70, 0.90] m, pallet stack U[0.40, 0.50] m, perception noise U[0, 1.5] cm and U[0, 3]°."""
        kw = dict(scenario=scenario, box_mass=float(rng.uniform(*mass)), box_friction=float(rng.uniform(0.6, 1.0)),
                  box_offset=tuple(float(v) for v in rng.uniform(-0.05, 0.05, 2)),
                  box_yaw_deg=float(rng.uniform(-10.0, 10.0)), rack_height=float(rng.uniform(0.70, 0.90)),
                  pallet_height=float(rng.uniform(0.40, 0.50)), perception_pos_std=float(rng.uniform(0.0, 0.015)),
                  perception_yaw_std_deg=float(rng.uniform(0.0, 3.0)), seed=int(rng.integers(2 ** 31)))
        kw.update(fixed)
        return cls(**kw)


@dataclasses.dataclass(frozen=True)
class TaskLayout:
    """Where things are (world frame) in a built task scene."""

    box_names: tuple[str, ...]         # in pick order (the top of a pallet column first)
    box_size: np.ndarray
    source_center: np.ndarray          # [3] the rack shelf / pallet top centre
    place_targets: tuple[np.ndarray, ...]  # 4x4 box poses on the place platform, one per cycle
    place_yaw: float                   # heading the robot faces when placing
    source_yaw: float                  # heading the robot faces when picking
    weld_names: dict[str, tuple[str, str]]   # box -> (left weld, right weld)


def _box_geom(body: mujoco.MjsBody, name: str, half: np.ndarray, pos=(0.0, 0.0, 0.0), rgba=(0.4, 0.4, 0.45, 1)):
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), rgba=list(rgba))
    g.contype, g.conaffinity = 2, 2
    return g


VIEW_CAMERA = "task_view"   # the videos' camera: fixed, to the robot's left and ahead, looking down at the workspace


def _add_view_camera(spec: mujoco.MjSpec, target: np.ndarray, offset: tuple[float, float, float] = (1.6, 2.4, 2.1)
                     ) -> None:
    """A fixed camera ``offset`` m from ``target`` (world), looking at it (:data:`VIEW_CAMERA`)."""
    pos = target + np.asarray(offset)
    f = (target - pos) / np.linalg.norm(target - pos)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    spec.worldbody.add_camera(name=VIEW_CAMERA, pos=list(pos), xyaxes=[*x, *y])


def build_task_model(robot: Robot, trial: TrialConfig, source_x: float = 2.0, place_x: float | None = None,
                     slot_spacing: float = 0.6, standoff: float = 0.44, side_offset: float = 0.56,
                     camera: HeadCameraConfig | None = None) -> tuple[mujoco.MjModel, TaskLayout]:
    """Compile the scene of ``trial`` (robot actuators from robot.yaml) and describe its layout. ``place_x``
    None: -1.6 m (``carry="walk"``) or ``standoff`` behind the pick pose (``carry="waist"``). ``camera``: add
    the head depth camera (:func:`lalo.task.camera.add_head_camera`) for image-based perception."""
    waist = trial.carry == "waist"
    if place_x is None:
        place_x = -1.6 if not waist else source_x - standoff - 0.38
    spec = robot.spec("flat")
    size = np.asarray(trial.box_size, dtype=np.float64)
    half = 0.5 * size
    n = trial.num_boxes
    world = spec.worldbody
    yaw = math.radians(trial.box_yaw_deg)
    off = np.array([trial.box_offset[0], trial.box_offset[1], 0.0])
    deep = trial.scenario == "rack" and trial.rack_layout == "deep"
    if trial.scenario == "rack":
        top = trial.rack_height
        rack = world.add_body(name="rack", pos=[source_x, 0.0, 0.0])
        if deep:  # one column of boxes, front to back: the shelf is n box depths deep
            depth, width = 0.5 * n * size[0] + 0.05, half[1] + 0.05
            xs = (np.arange(n) - 0.5 * (n - 1)) * size[0]
        else:
            depth, width = 0.3, 0.5 * n * slot_spacing + 0.1
        _box_geom(rack, "rack_shelf", np.array([depth, width, 0.02]), (0.0, 0.0, top - 0.02))
        for sx in (-depth + 0.02, depth - 0.02):
            for sy in (-width + 0.02, width - 0.02):
                g = rack.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.5 * (top - 0.04)],
                                  pos=[sx, sy, 0.5 * (top - 0.04)], rgba=[0.4, 0.4, 0.45, 1])
                g.contype = g.conaffinity = 0
        if deep:
            centers = [np.array([source_x + x, 0.0, top + half[2]]) + off for x in xs]   # front first
        else:
            ys = (np.arange(n) - 0.5 * (n - 1)) * slot_spacing
            centers = [np.array([source_x, y, top + half[2]]) + off for y in ys]
    else:
        top = trial.pallet_height
        pallet = world.add_body(name="pallet", pos=[source_x, 0.0, 0.0])
        wood = min(0.15, top)
        _box_geom(pallet, "pallet", np.array([0.4, 0.6, 0.5 * wood]), (0.0, 0.0, 0.5 * wood), (0.55, 0.4, 0.25, 1))
        if top > wood:  # the stack's lower layer: static, like the pallet boxes of scene_warehouse.xml
            _box_geom(pallet, "pallet_layer", np.array([half[0], half[1], 0.5 * (top - wood)]),
                      (0.0, 0.0, 0.5 * (top + wood)), (0.66, 0.52, 0.36, 1))
        # pick order: top of the column first
        centers = [np.array([source_x, 0.0, top + half[2] + k * size[2]]) + off for k in reversed(range(n))]
    place_top = trial.place_top
    places = []
    if waist and deep:
        # one slot beside each pick pose (the next box is 0.30 m further in, so is its pick pose): left, right, left
        slots = [(source_x + x - standoff, (1 - 2 * (k % 2)) * side_offset, (1 - 2 * (k % 2)) * 0.5 * math.pi)
                 for k, x in enumerate(xs)]
        place_yaw = 0.0
    elif waist:
        # slots beside the pick poses, left then right (a quarter turn of the waist), then behind it: on the pallet
        # beside its one column, at the rack beside its outermost boxes (each is reached from the pick pose of the
        # box next to it; 8 cm back, so a box moved toward the robot, MachineConfig.place_shift_max, clears the shelf)
        px = source_x - standoff - (0.0 if trial.scenario == "pallet" else 0.08)
        reach_y = 0.0 if trial.scenario == "pallet" else float(np.max(np.abs(ys)))
        slots = [(px, reach_y + side_offset, 0.5 * math.pi), (px, -reach_y - side_offset, -0.5 * math.pi),
                 (place_x, 0.0, 0.0)][:n]
        place_yaw = 0.0
    else:
        ys = (np.arange(n) - 0.5 * (n - 1)) * slot_spacing
        slots = [(place_x, y, 0.0) for y in ys]
        place_yaw = math.pi  # the robot faces -x at the place station
    for i, (x, y, a) in enumerate(slots):
        T = np.eye(4)  # the box's y (its squeezed width) along the lateral axis of the torso turned toward it
        c, s_ = math.cos(a), math.sin(a)
        T[:3, :3] = [[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = [x, y, place_top + half[2]]
        places.append(T)
        table = world.add_body(name=f"place_station_{i}", pos=[x, y, 0.0])
        foot = np.abs(T[:2, :2]) @ half[:2] + 0.05  # the box's footprint + 5 cm
        _box_geom(table, f"place_top_{i}", np.array([foot[0], foot[1], 0.5 * place_top]), (0.0, 0.0, 0.5 * place_top),
                  (0.3, 0.45, 0.35, 1))
    names, welds = [], {}
    inertia = trial.box_mass / 12.0 * np.array([size[1] ** 2 + size[2] ** 2, size[0] ** 2 + size[2] ** 2,
                                                 size[0] ** 2 + size[1] ** 2])
    for i, c in enumerate(centers):
        name = f"box_{i}"
        b = world.add_body(name=name, pos=list(c), quat=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        b.add_freejoint(name=f"{name}_root")
        b.mass = trial.box_mass
        b.inertia = list(inertia)
        b.ipos = [0.0, 0.0, 0.0]
        b.iquat = [1.0, 0.0, 0.0, 0.0]
        b.explicitinertial = True
        g = b.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), rgba=[0.76, 0.6, 0.42, 1])
        g.contype = g.conaffinity = 3
        g.condim = 4
        g.friction = [trial.box_friction, 0.005, 0.0001]
        pair = []
        for side, paddle in zip(("left", "right"), robot.hand_bodies):
            wname = f"grasp_{name}_{side}"
            spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name=wname, name1=paddle, name2=name,
                              objtype=mujoco.mjtObj.mjOBJ_BODY, active=False)
            pair.append(wname)
        welds[name] = tuple(pair)
        names.append(name)
    _add_view_camera(spec, target=np.array([source_x - 0.5 * standoff, 0.0, 0.75]))
    if camera is not None:
        add_head_camera(spec, camera)
    model = spec.compile()
    src = np.array([source_x, 0.0, top]) + off
    layout = TaskLayout(tuple(names), size, src, tuple(places), place_yaw, 0.0, welds)
    return model, layout
