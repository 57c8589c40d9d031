"""Typed configuration of LaloEnv. Built from the Hydra config (``conf/env/*.yaml``) by
:func:`env_config_from_dict`, which rejects unknown keys and impossible ranges by name."""
from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any, Literal, Mapping

from lalo.sim import SimConfig


class EnvConfigError(ValueError):
    """A configuration value of the environment is unknown or impossible."""


Range = tuple[float, float]
WALK_KINDS = ("omni", "sagittal", "lateral", "turn", "in_place")
"""Walk-mode command kinds of ``commands.walk_mix``: which of (vx*, vy*, wz*) are drawn (the rest are 0)."""


@dataclasses.dataclass
class CommandConfig:
    """Command c = [vx*, vy*, wz*, z_b*] (§III-A) with walk / stand-still / squat modes."""

    resample_interval_s: Range = (4.0, 8.0)
    lin_vel_x: Range = (-0.6, 1.0)
    lin_vel_y: Range = (-0.4, 0.4)
    ang_vel_z: Range = (-0.8, 0.8)
    walk_height: Range = (0.80, 0.93)    # z_b* while walking
    squat_height: Range = (0.60, 0.93)   # z_b* in squat mode (zero velocity)
    stand_height: float = 0.891          # z_b* in stand-still mode (the default pose)
    mode_probs: dict[str, float] = dataclasses.field(default_factory=lambda: {"walk": 0.6, "stand": 0.15, "squat": 0.25})
    zero_threshold: float = 0.1          # |planar command| below this is set to zero
    # Walk-mode command kinds (ours): omni draws vx, vy, wz independently; sagittal keeps vx only, lateral
    # vy only, turn wz only; in_place is the zero walk command. Probabilities, normalised.
    walk_mix: dict[str, float] = dataclasses.field(default_factory=lambda: {"omni": 1.0})
    # True (ours): the walk mode keeps the gait clock and the stepping reference at every command, zero
    # included (stepping in place, as humanoid-gym / TienKung-Lab); stand and squat are the modes that stand,
    # and the policy tells them apart by the phase features, which are (0, 0) there. False (the paper's
    # setup, the 2026-12-14 policy): any zero-velocity command stands, and the phase always runs.
    step_in_place: bool = False
    # z_b* slews to a newly sampled height at this rate (m/s), like an operator's joystick; None = steps.
    # A step in z_b* is a step in q_off(z_b*): under plain PD a 0.1 m step up topples the robot, a
    # 0.5 s ramp of 0.24 m does not. Resets start at the commanded height (no slew).
    height_rate: float | None = 0.5


@dataclasses.dataclass
class ActionConfig:
    """12 leg residuals (§III-B): q_cmd = q_off + scale * a."""

    offset: Literal["ik", "fixed"] = "ik"  # "ik": q_off(z_b*) (ours); "fixed": default pose
    scale: float = 0.25
    clip: float = 10.0


@dataclasses.dataclass
class ObservationConfig:
    """Table I noise (uniform, +-scale) and the estimator history length."""

    noise: bool = True
    noise_projected_gravity: float = 0.05
    noise_ang_vel: float = 0.1
    noise_joint_pos: float = 0.02
    noise_joint_vel: float = 0.5
    history_length: int = 6


@dataclasses.dataclass
class TerminationConfig:
    """Falls (base height, tilt, undesired contacts) and time-outs."""

    episode_length_s: float = 20.0
    min_base_height: float = 0.40
    max_tilt: float = 0.8                # |projected gravity xy| above this (~53 deg) is a fall
    contact_sensors: tuple[str, ...] = ("undesired_pelvis", "undesired_torso")
    # Non-physical states: finite, but no robot reaches them (a blown-up solve, a bad push). Such a world
    # ends as a numerical failure before its values reach the observation normalisers; it is counted
    # in extras["log"]["Sim/nonphysical_resets_total"] (docs/environment.md, docs/reliability.md).
    max_base_speed: float = 10.0         # m/s, |pelvis linear velocity| (commands reach 1 m/s, pushes 0.5 m/s)
    max_base_ang_speed: float = 50.0     # rad/s, |pelvis angular velocity|
    max_base_height: float = 3.0         # m, pelvis z above the world origin (the floor)


TASK_CARRIES = ("waist", "walk")
"""Carry kinds of ``curriculum.task_motion.carries``: the box task's ``TrialConfig.carry`` (lalo.task.scene)."""


@dataclasses.dataclass
class TaskMotionConfig:
    """Task motions in the upper-body curriculum (ours, issue #18 item 5; :mod:`lalo.env.task_motions`): with
    ``probability`` per curriculum interval a world not in a motion plays one of the box task's pick-carry-place
    motions (its IK waypoints and trajectories, lalo.task) instead of random targets; the motion also commands the
    stops and squats (z_b*) and, in worlds with a ``randomization.carried_box``, puts the box on the hands while
    it holds it. Only in ``mode: curriculum``; ``probability: 0`` = off (the paper)."""

    probability: float = 0.0             # chance per curriculum interval (interval_s) that a free world starts one
    min_rho: float = 0.0                 # motions start only once the curriculum's rho has reached this
    carries: tuple[str, ...] = TASK_CARRIES  # "waist": swing the box onto a side table; "walk": carry it walking
    pick_heights: tuple[float, ...] = (0.55, 0.65, 0.85, 0.95, 1.05)  # m, box centres: pallet layers, rack shelves
    place_heights: tuple[float, ...] = (0.93, 0.80, 0.68)             # m, box centres on the place tables
    pick_offset: tuple[float, float, float] = (0.03, 0.05, 8.0)       # m, m, deg: stop errors at the pick (+, 0, -)
    side_offset: float = 0.56            # m, the waist carry's side tables beside the pelvis (lalo.task.scene)
    nominal_mass: float = 5.0            # kg the arm IK checks the joint torques for (the phase machine's)
    speed_scale: float = 1.0             # x the phase machine's arm and waist speeds (1 = the task's own)
    approach_s: float = 2.0              # s of sampled commands (walking to the box) before the pick
    carry_s: float = 6.0                 # s of sampled commands with the box held (carry="walk")
    blend_s: float = 1.0                 # s (at least) from the current targets into the motion
    load_ramp_s: float = 0.3             # s the box load takes to come onto / off the hands (lift / place)
    gravity_compensation: bool = True    # arm targets + static torque / kp, as the task's episode sends them

    def validate(self) -> None:
        where = "curriculum.task_motion"
        for name in ("probability", "min_rho"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise EnvConfigError(f"{where}.{name} must lie in [0, 1], got {v!r}")
        bad = [c for c in self.carries if c not in TASK_CARRIES]
        if bad or not self.carries:
            raise EnvConfigError(f"{where}.carries must be a non-empty subset of {list(TASK_CARRIES)}, got "
                                 f"{list(self.carries)}")
        for name in ("pick_heights", "place_heights"):
            v = getattr(self, name)
            if not v or any(not (isinstance(h, (int, float)) and 0.2 <= h <= 1.5) for h in v):
                raise EnvConfigError(f"{where}.{name} must be box-centre heights in [0.2, 1.5] m, got {list(v)}")
        if len(self.pick_offset) != 3 or any(not math.isfinite(float(x)) for x in self.pick_offset):
            raise EnvConfigError(f"{where}.pick_offset must be [dx m, dy m, yaw deg], got {list(self.pick_offset)}")
        for name in ("side_offset", "nominal_mass", "speed_scale", "approach_s", "blend_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise EnvConfigError(f"{where}.{name} must be > 0, got {v!r}")
        for name in ("carry_s", "load_ramp_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise EnvConfigError(f"{where}.{name} must be >= 0, got {v!r}")


@dataclasses.dataclass
class CurriculumConfig:
    """Upper-body curriculum (§III-C-2, HOMIE): random upper-body targets, intensity rho."""

    mode: Literal["curriculum", "external", "default"] = "curriculum"
    interval_s: float = 1.0
    rho_init: float = 0.0
    rho_step: float = 0.05
    success_ratio: float = 0.8           # rho rises when lin-vel tracking > ratio * its maximum
    update_interval_steps: int = 24      # rho is re-evaluated once per this many policy steps (one PPO rollout)
    task_motion: TaskMotionConfig = dataclasses.field(default_factory=TaskMotionConfig)  # the box task's motions


@dataclasses.dataclass
class ReferenceConfig:
    """Kinematic reference (§III-B), rewards only."""

    enabled: bool = True
    cycle_time: float = 0.64
    clearance: float = 0.08
    double_support: float = 0.1


@dataclasses.dataclass
class EnvConfig:
    robot: str = "tiangong2pro"
    scene: str = "flat"
    seed: int = 0
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    commands: CommandConfig = dataclasses.field(default_factory=CommandConfig)
    actions: ActionConfig = dataclasses.field(default_factory=ActionConfig)
    observations: ObservationConfig = dataclasses.field(default_factory=ObservationConfig)
    terminations: TerminationConfig = dataclasses.field(default_factory=TerminationConfig)
    curriculum: CurriculumConfig = dataclasses.field(default_factory=CurriculumConfig)
    reference: ReferenceConfig = dataclasses.field(default_factory=ReferenceConfig)
    reward: dict[str, Any] | None = None          # conf/reward (Table II); None = packaged default
    randomization: dict[str, Any] | None = None   # conf/randomization (Table III); None = packaged default

    def validate(self) -> None:
        self.sim.validate()
        c = self.commands
        for name in ("resample_interval_s", "lin_vel_x", "lin_vel_y", "ang_vel_z", "walk_height", "squat_height"):
            lo, hi = getattr(c, name)
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise EnvConfigError(f"commands.{name} = [{lo}, {hi}] is not a range (need lo <= hi)")
        if c.resample_interval_s[0] <= 0:
            raise EnvConfigError("commands.resample_interval_s must be > 0")
        unknown = set(c.mode_probs) - {"walk", "stand", "squat"}
        if unknown:
            raise EnvConfigError(f"commands.mode_probs: unknown mode(s) {sorted(unknown)}; known: walk, stand, squat")
        if any(p < 0 for p in c.mode_probs.values()) or sum(c.mode_probs.values()) <= 0:
            raise EnvConfigError(f"commands.mode_probs must be >= 0 and not all zero, got {c.mode_probs}")
        unknown = set(c.walk_mix) - set(WALK_KINDS)
        if unknown:
            raise EnvConfigError(f"commands.walk_mix: unknown kind(s) {sorted(unknown)}; known: {', '.join(WALK_KINDS)}")
        if any(not math.isfinite(p) or p < 0 for p in c.walk_mix.values()) or sum(c.walk_mix.values()) <= 0:
            raise EnvConfigError(f"commands.walk_mix must be finite, >= 0 and not all zero, got {c.walk_mix}")
        if c.height_rate is not None and not (isinstance(c.height_rate, (int, float)) and c.height_rate > 0):
            raise EnvConfigError(f"commands.height_rate must be > 0 m/s or null (steps), got {c.height_rate!r}")
        if self.actions.offset not in ("ik", "fixed"):
            raise EnvConfigError(f"actions.offset must be 'ik' or 'fixed', got {self.actions.offset!r}")
        if self.actions.scale <= 0:
            raise EnvConfigError(f"actions.scale must be > 0, got {self.actions.scale}")
        if self.observations.history_length < 1:
            raise EnvConfigError("observations.history_length must be >= 1")
        t = self.terminations
        if t.episode_length_s <= 0:
            raise EnvConfigError("terminations.episode_length_s must be > 0")
        for name in ("max_base_speed", "max_base_ang_speed", "max_base_height"):
            v = getattr(t, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise EnvConfigError(f"terminations.{name} must be a finite number > 0, got {v!r}")
        if t.max_base_height <= t.min_base_height:
            raise EnvConfigError(f"terminations.max_base_height ({t.max_base_height}) must be above "
                                 f"terminations.min_base_height ({t.min_base_height})")
        if self.curriculum.mode not in ("curriculum", "external", "default"):
            raise EnvConfigError(f"curriculum.mode must be curriculum|external|default, got {self.curriculum.mode!r}")
        if not 0.0 <= self.curriculum.rho_init <= 1.0:
            raise EnvConfigError(f"curriculum.rho_init must lie in [0, 1], got {self.curriculum.rho_init}")
        self.curriculum.task_motion.validate()
        if self.reference.cycle_time <= 0 or self.reference.clearance < 0:
            raise EnvConfigError("reference.cycle_time must be > 0 and reference.clearance >= 0")


def _build(cls, data: Mapping[str, Any], path: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {path}{close[0]!r}?)" if close else ""
            raise EnvConfigError(f"unknown config key {path}{key!r}{hint}; known: {sorted(fields)}")
        f = fields[key]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default  # type: ignore[misc]
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            kwargs[key] = _build(type(default), value, f"{path}{key}.")
        elif isinstance(default, tuple) and value is not None:
            kwargs[key] = tuple(value)
        elif isinstance(value, Mapping) and not isinstance(value, dict):
            kwargs[key] = dict(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def env_config_from_dict(data: Mapping[str, Any] | None = None, **overrides: Any) -> EnvConfig:
    """Build and validate an :class:`EnvConfig` from a (nested) mapping, e.g. Hydra's ``cfg.env``."""
    merged = dict(data or {})
    merged.update(overrides)
    cfg = _build(EnvConfig, merged, "env.")
    cfg.validate()
    return cfg
