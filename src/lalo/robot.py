"""The robot description: ``robots/<name>/robot.yaml`` validated against its MJCF.

robot.yaml is the single source of truth for everything a controller needs (joint order,
groups, default pose, PD gains, effort/velocity limits, armature). The MJCF is a complete
MuJoCo model generated from it (``robots/<name>/build_mjcf.py``): one position actuator per
joint (kp, kv = kd, forcerange = +-effort) and the joint armature, so MuJoCo C, MuJoCo Warp,
MuJoCo's ``simulate``, pinocchio and pytorch-kinematics all see one plant. ``load_robot``
checks that the MJCF's actuation equals robot.yaml's (run the build script after editing).
"""
from __future__ import annotations

import dataclasses
from functools import cached_property
from pathlib import Path
from typing import Mapping

import mujoco
import numpy as np
import yaml

from lalo.paths import robots_dir

JOINT_FIELDS = ("default", "kp", "kd", "effort", "velocity", "armature")
RESET_CLEARANCE = 0.003
"""m: the soles start this far above the floor after a reset (``LaloEnv`` and the MuJoCo C loop)."""


class RobotConfigError(ValueError):
    """robot.yaml is inconsistent with itself or with its MJCF."""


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

    def weight(self, model: mujoco.MjModel) -> float:
        """The robot's weight (N) in a compiled scene: the mass below its base body times |g|."""
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.base_body)
        return float(model.body_subtreemass[base]) * float(-model.opt.gravity[2])

    def spec(self, scene: str = "flat") -> mujoco.MjSpec:
        """The scene as an ``MjSpec`` (actuators and armature from the MJCF, checked against robot.yaml
        at load) plus the keyframe ``"default"``."""
        if scene not in self.scenes:
            raise KeyError(f"unknown scene {scene!r}; known: {sorted(self.scenes)}")
        spec = mujoco.MjSpec.from_file(str(self.scenes[scene]))
        model = spec.compile()
        check_actuation(model, self, str(self.scenes[scene]))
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

    def actuation_metadata(self) -> dict:
        """The PD convention and armature for ``policy.json``: what a deployer must reproduce."""
        return {
            "pd_convention": "MuJoCo position actuators with implicit damping: tau = clip(kp (q_target - q) - kd dq, "
                             "+-effort_limit), kd as the actuator's kv (integrated implicitly with the joint "
                             "armature); robot.xml carries these actuators",
            "armature": self.armature.tolist(),
        }


def check_actuation(model: mujoco.MjModel, robot: Robot, where: str) -> None:
    """Raise ``RobotConfigError`` unless ``model`` has exactly robot.yaml's actuation: one position actuator per
    joint in joint order (kp, kv = kd, forcerange = +-effort, no ctrl limits) and the joint armature."""
    _check_actuation(model, robot.joint_names, dict(kp=robot.kp, kd=robot.kd, effort=robot.effort_limit,
                                                    armature=robot.armature), where)


def _check_actuation(model: mujoco.MjModel, names, rows: Mapping[str, np.ndarray], where: str) -> None:
    hint = "; regenerate it from robot.yaml (python robots/<name>/build_mjcf.py)"
    acts = [model.actuator(i).name for i in range(model.nu)]
    if acts != list(names):
        raise RobotConfigError(f"{where}: actuators {acts} are not one per joint in robot.yaml order "
                               f"{list(names)}{hint}")
    jnt = [model.joint(n).id for n in names]
    if np.any(model.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT) or list(model.actuator_trnid[:, 0]) != jnt:
        raise RobotConfigError(f"{where}: each actuator must drive the joint of its name{hint}")
    kp, kd, effort = rows["kp"], rows["kd"], rows["effort"]
    position = np.zeros((len(names), 3))
    position[:, 1], position[:, 2] = -kp, -kd
    got = {
        "kp": (model.actuator_gainprm[:, 0], kp),
        "kd (kv)": (-model.actuator_biasprm[:, 2], kd),
        "position bias (0, -kp, -kv)": (model.actuator_biasprm[:, :3], position),
        "forcerange": (model.actuator_forcerange, np.stack([-effort, effort], axis=1)),
        "forcelimited": (model.actuator_forcelimited, np.ones(len(names))),
        "ctrllimited": (model.actuator_ctrllimited, np.zeros(len(names))),
        "armature": (model.dof_armature[[model.joint(n).dofadr[0] for n in names]], rows["armature"]),
    }
    for field, (have, want) in got.items():
        bad = np.flatnonzero(np.any(np.asarray(have, float).reshape(len(names), -1)
                                    != np.asarray(want, float).reshape(len(names), -1), axis=1))
        if bad.size:
            i = int(bad[0])
            raise RobotConfigError(f"{where}: {field} of {names[i]} is {np.asarray(have)[i]} in the MJCF but "
                                   f"{np.asarray(want)[i]} in robot.yaml{hint}")
    plain = ((model.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED)
             & (model.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
             & (model.actuator_dyntype == mujoco.mjtDyn.mjDYN_NONE))
    if not plain.all():
        raise RobotConfigError(f"{where}: actuators must be plain position actuators (fixed gain, affine bias, "
                               f"no dynamics){hint}")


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
    _check_actuation(model, names, rows, str(mjcf))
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
