"""Scenes with N identical boxes on a rack shelf or a pallet stack (paper §IV-D), plus box geometry.

Building a scene::

    from lalo.task.boxes import BoxConfig, RackConfig, PalletConfig, rack_row, pallet_stack, build_box_scene

    box = BoxConfig()                                   # 0.30 x 0.40 x 0.30 m, 5 kg (the warehouse box)
    rack = RackConfig(pos=(1.2, 0.0), shelf_height=0.8)
    poses = rack_row(rack, box, n=3, spacing=0.12)      # list of 4x4 T_world_box, resting on the shelf
    spec = build_box_scene(poses, box=box, racks=[rack])  # MjSpec: robot + floor + rack + boxes + head camera
    model = spec.compile(); data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("default").id); mujoco.mj_forward(model, data)
    truth = box_poses(model, data)                      # T_world_box of box_0 .. box_{N-1}

``build_box_scene(box_poses, *, box=BoxConfig(), racks=(), pallets=(), robot="tiangong2pro",
base_scene="flat", camera=HeadCameraConfig(), robot_pose=(0, 0, 0)) -> mujoco.MjSpec``

* ``box_poses``: one entry per box, a 4x4 ``T_world_box`` or ``(x, y, z, yaw)``; box ``i`` is body
  ``box_i`` with free joint ``box_i_root``, geom ``box_i`` and site ``box_i_center``.
* ``racks`` / ``pallets``: static supports (:class:`RackConfig`, :class:`PalletConfig`);
  :func:`rack_row` and :func:`pallet_stack` give box poses resting on them.
* ``camera``: the head camera (:mod:`lalo.task.camera`) added to ``torso_link``; ``None`` for none.
* ``robot_pose``: ``(x, y, yaw)`` of the robot's base in the ``"default"`` keyframe (standing pose).

Collision bits follow ``scene_warehouse.xml``: boxes 3/3 (floor, robot paddles, supports), supports 2/2.
The box frame is at its centre with axes along its edges (``size`` = full edge lengths along x, y, z).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Sequence

import mujoco
import numpy as np

__all__ = ["BOX_SIZE", "BoxConfig", "RackConfig", "PalletConfig", "build_box_scene", "rack_row", "pallet_stack",
           "box_poses", "box_names", "pose_from_xyz_yaw", "box_symmetries", "canonical_box_pose"]

BOX_SIZE = (0.30, 0.40, 0.30)  # scene_warehouse.xml's box; the carry pose (robot.yaml) grips its 0.40 m sides


@dataclasses.dataclass(frozen=True)
class BoxConfig:
    size: tuple[float, float, float] = BOX_SIZE   # full edge lengths (m) along the box's x, y, z
    mass: float = 5.0
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.76, 0.6, 0.42, 1.0)  # cardboard

    def __post_init__(self) -> None:
        if len(self.size) != 3 or min(self.size) <= 0:
            raise ValueError(f"box size must be 3 positive edge lengths, got {self.size}")
        if self.mass <= 0:
            raise ValueError(f"box mass must be > 0, got {self.mass}")


@dataclasses.dataclass(frozen=True)
class RackConfig:
    """A one-shelf rack: shelf top at ``shelf_height``, centred at ``pos`` (x, y), ``yaw`` (rad)."""

    pos: tuple[float, float] = (1.2, 0.0)
    yaw: float = 0.0
    shelf_height: float = 0.8
    depth: float = 0.5       # along the rack's x (the robot faces it along +x at yaw 0)
    width: float = 1.6       # along the rack's y
    thickness: float = 0.04
    name: str = "rack"
    rgba: tuple[float, float, float, float] = (0.4, 0.4, 0.45, 1.0)

    def __post_init__(self) -> None:
        if self.shelf_height <= self.thickness:
            raise ValueError(f"shelf_height {self.shelf_height} must exceed the shelf thickness {self.thickness}")


@dataclasses.dataclass(frozen=True)
class PalletConfig:
    """A pallet (EUR 1.2 x 0.8 m, 0.144 m high by default) centred at ``pos``, ``yaw`` (rad)."""

    pos: tuple[float, float] = (1.2, 0.0)
    yaw: float = 0.0
    height: float = 0.144
    depth: float = 0.8       # along the pallet's x
    width: float = 1.2       # along the pallet's y
    name: str = "pallet"
    rgba: tuple[float, float, float, float] = (0.55, 0.4, 0.25, 1.0)


def pose_from_xyz_yaw(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (x, y, z)
    return T


def _as_pose(p) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.shape == (4, 4):
        R = a[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("box pose: the 4x4's rotation block is not a rotation")
        return a
    if a.shape == (4,):
        return pose_from_xyz_yaw(*a)
    raise ValueError(f"box pose must be a 4x4 T_world_box or (x, y, z, yaw), got shape {a.shape}")


def _support_frame(pos: tuple[float, float], yaw: float, z: float) -> np.ndarray:
    return pose_from_xyz_yaw(pos[0], pos[1], z, yaw)


def rack_row(rack: RackConfig, box: BoxConfig = BoxConfig(), n: int = 3, spacing: float = 0.1,
             x_offset: float = 0.0, yaws: Sequence[float] | None = None) -> list[np.ndarray]:
    """``n`` boxes in a row along the shelf (the rack's y), ``spacing`` m between neighbours, resting on it.

    ``x_offset`` moves the row towards (-) or away from (+) the rack's front; ``yaws`` adds a yaw per box
    (relative to the rack). Raises if the row does not fit on the shelf."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    sx, sy, sz = box.size
    length = n * sy + (n - 1) * spacing
    if length > rack.width + 1e-9 or sx / 2 + abs(x_offset) > rack.depth / 2 + 1e-9:
        raise ValueError(f"{n} boxes ({length:.2f} m with spacing {spacing}) do not fit on a "
                         f"{rack.depth} x {rack.width} m shelf")
    yaws = [0.0] * n if yaws is None else list(yaws)
    if len(yaws) != n:
        raise ValueError(f"yaws has {len(yaws)} entries for {n} boxes")
    F = _support_frame(rack.pos, rack.yaw, rack.shelf_height + sz / 2)
    ys = (np.arange(n) - (n - 1) / 2) * (sy + spacing)
    return [F @ pose_from_xyz_yaw(x_offset, y, 0.0, yw) for y, yw in zip(ys, yaws)]


def pallet_stack(pallet: PalletConfig, box: BoxConfig = BoxConfig(), rows: int = 2, cols: int = 2,
                 layers: int = 2, gap: float = 0.0) -> list[np.ndarray]:
    """A ``rows`` (pallet x) x ``cols`` (pallet y) x ``layers`` stack of boxes on the pallet, bottom layer first.

    ``gap`` (m) between neighbouring boxes in a layer (0 = touching, as on a real pallet)."""
    if min(rows, cols, layers) < 1:
        raise ValueError(f"rows, cols, layers must be >= 1, got {rows}, {cols}, {layers}")
    sx, sy, sz = box.size
    if rows * sx + (rows - 1) * gap > pallet.depth + 1e-9 or cols * sy + (cols - 1) * gap > pallet.width + 1e-9:
        raise ValueError(f"a {rows} x {cols} layer of {sx} x {sy} m boxes does not fit on the "
                         f"{pallet.depth} x {pallet.width} m pallet")
    F = _support_frame(pallet.pos, pallet.yaw, pallet.height + sz / 2)
    xs = (np.arange(rows) - (rows - 1) / 2) * (sx + gap)
    ys = (np.arange(cols) - (cols - 1) / 2) * (sy + gap)
    return [F @ pose_from_xyz_yaw(x, y, k * sz) for k in range(layers) for x in xs for y in ys]


def _quat(R: np.ndarray) -> list[float]:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    return q.tolist()


def build_box_scene(box_poses: Sequence, *, box: BoxConfig = BoxConfig(), racks: Sequence[RackConfig] = (),
                    pallets: Sequence[PalletConfig] = (), robot: str = "tiangong2pro", base_scene: str = "flat",
                    camera=None, with_camera: bool = True,
                    robot_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> mujoco.MjSpec:
    """The robot's ``base_scene`` plus supports, ``len(box_poses)`` identical free boxes and the head camera.

    ``camera``: a :class:`~lalo.task.camera.HeadCameraConfig` (default one when ``None`` and
    ``with_camera``). The ``"default"`` keyframe stands the robot at ``robot_pose`` with the boxes at
    ``box_poses``."""
    from lalo.robot import load_robot
    from lalo.task.camera import HeadCameraConfig, add_head_camera

    poses = [_as_pose(p) for p in box_poses]
    rob = load_robot(robot)
    spec = rob.spec(base_scene)
    for k in list(spec.keys):
        spec.delete(k)
    world = spec.worldbody
    taken = {b.name for b in spec.bodies}
    for name in [x.name for x in (*racks, *pallets)] + [f"box_{i}" for i in range(len(poses))]:
        if name in taken:
            raise ValueError(f"body name {name!r} is already in scene {base_scene!r} (or used twice); "
                             "give the rack/pallet another name=")
        taken.add(name)
    for r in racks:
        body = world.add_body(name=r.name, pos=[*r.pos, 0.0], quat=_quat(pose_from_xyz_yaw(0, 0, 0, r.yaw)[:3, :3]))
        body.add_geom(name=f"{r.name}_shelf", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[r.depth / 2, r.width / 2, r.thickness / 2], pos=[0, 0, r.shelf_height - r.thickness / 2],
                      contype=2, conaffinity=2, rgba=list(r.rgba))
        post_h = (r.shelf_height - r.thickness) / 2
        for i, (sx, sy) in enumerate(itertools.product((1, -1), (1, -1))):
            body.add_geom(name=f"{r.name}_post_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, post_h],
                          pos=[sx * (r.depth / 2 - 0.02), sy * (r.width / 2 - 0.02), post_h],
                          contype=0, conaffinity=0, rgba=list(r.rgba))
    for p in pallets:
        body = world.add_body(name=p.name, pos=[*p.pos, 0.0], quat=_quat(pose_from_xyz_yaw(0, 0, 0, p.yaw)[:3, :3]))
        body.add_geom(name=p.name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[p.depth / 2, p.width / 2, p.height / 2],
                      pos=[0, 0, p.height / 2], contype=2, conaffinity=2, rgba=list(p.rgba))
    sx, sy, sz = box.size
    for i, T in enumerate(poses):
        b = world.add_body(name=f"box_{i}", pos=T[:3, 3].tolist(), quat=_quat(T[:3, :3]))
        b.add_freejoint(name=f"box_{i}_root")
        b.add_geom(name=f"box_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, sz / 2],
                   mass=box.mass, contype=3, conaffinity=3, condim=4, friction=[box.friction, 0.005, 0.0001],
                   rgba=list(box.rgba))  # geom mass: inertia m/12 (b^2 + c^2), ...
        b.add_site(name=f"box_{i}_center", size=[0.01, 0.01, 0.01])
    if with_camera:
        add_head_camera(spec, camera if camera is not None else HeadCameraConfig())
    model = spec.compile()
    qpos = model.qpos0.copy()
    qpos[rob.qpos_adr(model)] = rob.default_pos
    x, y, yaw = robot_pose
    qpos[0:3] = (x, y, rob.default_base_height)
    qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    for i, T in enumerate(poses):
        adr = model.joint(f"box_{i}_root").qposadr[0]
        qpos[adr:adr + 3] = T[:3, 3]
        qpos[adr + 3:adr + 7] = _quat(T[:3, :3])
    spec.add_key(name="default", qpos=qpos, ctrl=rob.default_pos)
    return spec


def box_names(model: mujoco.MjModel) -> list[str]:
    """Bodies ``box_0``, ``box_1``, ... of a :func:`build_box_scene` model, in index order."""
    names = []
    while mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"box_{len(names)}") >= 0:
        names.append(f"box_{len(names)}")
    return names


def box_poses(model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str] | None = None) -> list[np.ndarray]:
    """T_world_box (4x4) of each box body (default: all of :func:`box_names`) at the state of ``data``."""
    out = []
    for n in names if names is not None else box_names(model):
        b = data.body(n)
        T = np.eye(4)
        T[:3, :3] = b.xmat.reshape(3, 3)
        T[:3, 3] = b.xpos
        out.append(T)
    return out


def _signed_permutations() -> np.ndarray:
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            P = np.zeros((3, 3))
            P[list(perm), range(3)] = signs
            if np.linalg.det(P) > 0:
                mats.append(P)
    return np.array(mats)  # [24, 3, 3]: the rotation group of the cube


_CUBE_GROUP = _signed_permutations()


def box_symmetries(size: Sequence[float], tol: float = 1e-3) -> np.ndarray:
    """Rotations S (box frame) that map the box onto itself: T_world_box @ S is the same box. [k, 3, 3]."""
    s = np.asarray(size, dtype=float)
    keep = [P for P in _CUBE_GROUP if np.allclose(np.abs(P.T) @ s, s, atol=tol)]
    return np.array(keep)


def canonical_box_pose(T: np.ndarray, size: Sequence[float], view_from: np.ndarray | None = None,
                       tol: float = 1e-3) -> tuple[np.ndarray, tuple[float, float, float]]:
    """One frame for a box among its 24 axis relabellings: z up; the nominal ``size`` order kept if the box
    allows it (x stays the box's x edge); x pointing away from ``view_from`` (e.g. the camera) in the horizontal.

    Returns the relabelled pose and the edge lengths along its new axes."""
    s = np.asarray(size, dtype=float)
    away = np.zeros(3) if view_from is None else T[:3, 3] - np.asarray(view_from, dtype=float)
    away[2] = 0.0
    Rn = T[:3, :3] @ _CUBE_GROUP                                   # [24, 3, 3] all relabellings
    sn = np.abs(np.transpose(_CUBE_GROUP, (0, 2, 1))) @ s          # [24, 3] edge lengths along the new axes
    up = np.round(Rn[:, 2, 2], 2)
    keeps_order = np.all(np.abs(sn - s) < tol, axis=1)
    ahead = Rn[:, :, 0] @ away
    left = Rn[:, :, 1] @ np.array([-away[1], away[0], 0.0])
    i = np.lexsort((left, ahead, keeps_order, up))[-1]             # last key is the primary one
    out = T.copy()
    out[:3, :3] = Rn[i]
    return out, tuple(float(v) for v in sn[i])
