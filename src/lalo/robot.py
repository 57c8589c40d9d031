"""The robot description: ``robots/<name>/robot.yaml`` validated against its MJCF.

robot.yaml is the single source of truth for everything a controller needs (joint order,
groups, default pose, PD gains, effort/velocity limits, armature). ``Robot.compile()`` turns
the MJCF plus robot.yaml into an ``mujoco.MjModel`` with one position actuator per joint
(kp, kd, effort limit and armature from the YAML), so MuJoCo C, MuJoCo Warp, pinocchio and
pytorch-kinematics all see one model.
"""
from __future__ import annotations

import dataclasses
from functools import cached_property
from pathlib import Path
from typing import Mapping

import mujoco
import numpy as np
import yaml

ROBOTS_DIR = Path(__file__).resolve().parents[2] / "robots"
JOINT_FIELDS = ("default", "kp", "kd", "effort", "velocity", "armature")


class RobotConfigError(ValueError):
    """robot.yaml is inconsistent with itself or with its MJCF."""


def robots_dir() -> Path:
    """Folder holding the robot descriptions (``robots/`` of the checkout or the installed data)."""
    if ROBOTS_DIR.is_dir():
        return ROBOTS_DIR
    installed = Path(__file__).resolve().parent / "_robots"
    if installed.is_dir():
        return installed
    raise FileNotFoundError(f"robot descriptions not found in {ROBOTS_DIR} nor {installed}")


@dataclasses.dataclass(frozen=True)
class Robot:
    """A validated robot description. Arrays are in joint order (``joint_names``)."""

    name: str
    root: Path
    mjcf: Path
    scenes: dict[str, Path]
    joint_names: tuple[str, ...]
    groups: dict[str, tuple[int, ...]]
    default_pos: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    effort_limit: np.ndarray
    velocity_limit: np.ndarray
    armature: np.ndarray
    joint_range: np.ndarray  # [nj, 2] from the MJCF
    base_body: str
    imu_site: str
    foot_sites: tuple[str, str]
    foot_bodies: tuple[str, str]
    hand_sites: tuple[str, str]
    hand_bodies: tuple[str, str]
    poses: dict[str, dict[str, float]]

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def ids(self, group: str) -> np.ndarray:
        """Indices (into ``joint_names``) of a joint group, e.g. ``robot.ids("legs")``."""
        if group not in self.groups:
            raise KeyError(f"unknown joint group {group!r}; known: {sorted(self.groups)}")
        return np.asarray(self.groups[group], dtype=np.int64)

    def pose(self, name: str) -> np.ndarray:
        """A named pose from robot.yaml as a full joint vector (unlisted joints at default)."""
        if name == "default":
            return self.default_pos.copy()
        if name not in self.poses:
            raise KeyError(f"unknown pose {name!r}; known: {['default', *sorted(self.poses)]}")
        q = self.default_pos.copy()
        for j, v in self.poses[name].items():
            q[self.joint_names.index(j)] = v
        return q

    def spec(self, scene: str = "flat") -> mujoco.MjSpec:
        """The scene as an ``MjSpec`` with one position actuator per joint from robot.yaml."""
        if scene not in self.scenes:
            raise KeyError(f"unknown scene {scene!r}; known: {sorted(self.scenes)}")
        spec = mujoco.MjSpec.from_file(str(self.scenes[scene]))
        for i, name in enumerate(self.joint_names):
            joint = spec.joint(name)
            joint.armature = float(self.armature[i])
            act = spec.add_actuator()
            act.name = name
            act.target = name
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.set_to_position(kp=float(self.kp[i]), kv=float(self.kd[i]))
            act.forcelimited = True
            act.forcerange = [-float(self.effort_limit[i]), float(self.effort_limit[i])]
            act.ctrllimited = False
        model = spec.compile()
        qpos = model.qpos0.copy()
        qpos[self.qpos_adr(model)] = self.default_pos
        qpos[2] = self.default_base_height
        spec.add_key(name="default", qpos=qpos, ctrl=self.default_pos)
        return spec

    def compile(self, scene: str = "flat") -> mujoco.MjModel:
        """Compile ``scene`` into an MjModel; keyframe ``"default"`` stands at the default pose."""
        return self.spec(scene).compile()

    def qpos_adr(self, model: mujoco.MjModel) -> np.ndarray:
        return np.array([model.joint(n).qposadr[0] for n in self.joint_names])

    def dof_adr(self, model: mujoco.MjModel) -> np.ndarray:
        return np.array([model.joint(n).dofadr[0] for n in self.joint_names])

    @property
    def default_base_height(self) -> float:
        """Pelvis height (m) with the soles on the floor at the default pose (FK of the MJCF)."""
        return float(self._default_base_height)

    @cached_property
    def _default_base_height(self) -> float:
        m = mujoco.MjModel.from_xml_path(str(self.mjcf))
        d = mujoco.MjData(m)
        d.qpos[self.qpos_adr(m)] = self.default_pos
        mujoco.mj_kinematics(m, d)
        return float(d.qpos[2] - min(d.site(s).xpos[2] for s in self.foot_sites))

    @cached_property
    def total_mass(self) -> float:
        m = mujoco.MjModel.from_xml_path(str(self.mjcf))
        return float(m.body_mass.sum())


def _expand(groups: Mapping[str, list[str]], joint_names: list[str]) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {}

    def resolve(g: str, stack: tuple[str, ...]) -> list[int]:
        if g in stack:
            raise RobotConfigError(f"joint group {g!r} includes itself via {' -> '.join(stack + (g,))}")
        ids: list[int] = []
        for item in groups[g]:
            if item in groups:
                ids += resolve(item, stack + (g,))
            elif item in joint_names:
                ids.append(joint_names.index(item))
            else:
                raise RobotConfigError(f"group {g!r}: {item!r} is neither a joint nor a group")
        return ids

    for g in groups:
        ids = resolve(g, ())
        if len(set(ids)) != len(ids):
            raise RobotConfigError(f"group {g!r} lists a joint twice")
        out[g] = tuple(ids)
    return out


def load_robot(name_or_path: str | Path = "tiangong2pro") -> Robot:
    """Load and validate ``robots/<name>/robot.yaml`` (or a path to a robot.yaml / its folder).

    Raises ``RobotConfigError`` naming what is wrong: unknown or missing joint, missing group,
    bad field, limits out of order, default pose outside the joint range.
    """
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        yaml_path = p
    elif p.is_dir():
        yaml_path = p / "robot.yaml"
    else:
        yaml_path = robots_dir() / str(name_or_path) / "robot.yaml"
    if not yaml_path.is_file():
        known = sorted(d.name for d in robots_dir().iterdir() if (d / "robot.yaml").is_file())
        raise FileNotFoundError(f"no robot description at {yaml_path}; known robots: {known}")
    root = yaml_path.parent
    cfg = yaml.safe_load(yaml_path.read_text())
    where = str(yaml_path)
    for key in ("name", "mjcf", "joints", "groups", "base_body", "imu_site", "feet", "hands", "scenes"):
        if key not in cfg:
            raise RobotConfigError(f"{where}: missing key {key!r}")
    mjcf = root / cfg["mjcf"]
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    hinges = [model.joint(i).name for i in range(model.njnt) if model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE]
    joints: dict = cfg["joints"]
    names = list(joints)
    unknown = [n for n in names if n not in hinges]
    if unknown:
        raise RobotConfigError(f"{where}: joint(s) {unknown} not in {mjcf.name} (hinges there: {hinges})")
    missing = [n for n in hinges if n not in names]
    if missing:
        raise RobotConfigError(f"{where}: MJCF joint(s) {missing} have no entry under 'joints'")
    rows = {}
    for f in JOINT_FIELDS:
        vals = []
        for n in names:
            if f not in joints[n]:
                raise RobotConfigError(f"{where}: joint {n!r} lacks field {f!r}")
            v = float(joints[n][f])
            if not np.isfinite(v) or (f != "default" and v < 0):
                raise RobotConfigError(f"{where}: joint {n!r} field {f!r} = {v} must be finite and >= 0")
            vals.append(v)
        extra = set().union(*(set(joints[n]) - set(JOINT_FIELDS) for n in names))
        if extra:
            raise RobotConfigError(f"{where}: unknown joint field(s) {sorted(extra)}; allowed {JOINT_FIELDS}")
        rows[f] = np.array(vals)
    for n in names:
        if joints[n]["effort"] <= 0 or joints[n]["velocity"] <= 0:
            raise RobotConfigError(f"{where}: joint {n!r} needs effort > 0 and velocity > 0")
    rng = np.array([model.joint(n).range for n in names])
    bad = [n for n, (lo, hi) in zip(names, rng) if not lo < hi]
    if bad:
        raise RobotConfigError(f"{mjcf}: joint range out of order (lower >= upper) for {bad}")
    out = [n for n, q, (lo, hi) in zip(names, rows["default"], rng) if not lo <= q <= hi]
    if out:
        raise RobotConfigError(f"{where}: default pose outside the joint range for {out}")
    groups = _expand(cfg["groups"], names)
    for g in ("legs", "left_leg", "right_leg", "waist", "arms", "upper_body"):
        if g not in groups:
            raise RobotConfigError(f"{where}: missing joint group {g!r}")
    if len(groups["legs"]) != 12 or groups["legs"] != tuple(range(12)):
        raise RobotConfigError(f"{where}: group 'legs' must be the first 12 joints (left leg, right leg)")
    body_names = {model.body(i).name for i in range(model.nbody)}
    site_names = {model.site(i).name for i in range(model.nsite)}
    for b in [cfg["base_body"], *cfg["feet"]["bodies"], *cfg["hands"]["bodies"]]:
        if b not in body_names:
            raise RobotConfigError(f"{where}: body {b!r} not in {mjcf.name}")
    for s in [cfg["imu_site"], *cfg["feet"]["sites"], *cfg["hands"]["sites"]]:
        if s not in site_names:
            raise RobotConfigError(f"{where}: site {s!r} not in {mjcf.name}")
    poses = cfg.get("poses", {}) or {}
    for pname, pose in poses.items():
        for j, v in pose.items():
            if j not in names:
                raise RobotConfigError(f"{where}: pose {pname!r} names unknown joint {j!r}")
            lo, hi = rng[names.index(j)]
            if not lo <= v <= hi:
                raise RobotConfigError(f"{where}: pose {pname!r}: {j} = {v} outside [{lo}, {hi}]")
    scenes = {k: root / v for k, v in cfg["scenes"].items()}
    for k, v in scenes.items():
        if not v.is_file():
            raise RobotConfigError(f"{where}: scene {k!r} file {v} does not exist")
    return Robot(
        name=cfg["name"], root=root, mjcf=mjcf, scenes=scenes, joint_names=tuple(names), groups=groups,
        default_pos=rows["default"], kp=rows["kp"], kd=rows["kd"], effort_limit=rows["effort"],
        velocity_limit=rows["velocity"], armature=rows["armature"], joint_range=rng,
        base_body=cfg["base_body"], imu_site=cfg["imu_site"],
        foot_sites=tuple(cfg["feet"]["sites"]), foot_bodies=tuple(cfg["feet"]["bodies"]),
        hand_sites=tuple(cfg["hands"]["sites"]), hand_bodies=tuple(cfg["hands"]["bodies"]), poses=poses,
    )
