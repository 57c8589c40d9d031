"""Typed configuration of LaloEnv: one set of dataclasses that is both Hydra's schema of the ``env`` config group
(``conf/env/*.yaml``, :mod:`lalo.learning.schemas`: Hydra rejects a wrong type or an unknown key when it composes)
and the env's runtime config. :func:`env_config_from_dict` builds it from a mapping through the same schema, then
:meth:`EnvConfig.validate` checks the domains (ranges lo <= hi, positive rates, known modes) by name."""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from lalo.config_checks import check_choice, check_in, check_number, check_positive_int, check_range, did_you_mean
from lalo.sim import SimConfig


class EnvConfigError(ValueError):
    """A configuration value of the environment is unknown or impossible."""


Range = tuple[float, float]
ACTION_OFFSETS = ("ik", "fixed")
UPPER_BODY_MODES = ("curriculum", "external", "default")
MODES = ("walk", "stand", "squat")
"""Command modes, keys of ``commands.mode_probs`` (:mod:`lalo.env.commands` samples them)."""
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

    offset: str = "ik"  # "ik": q_off(z_b*) (ours); "fixed": default pose (ACTION_OFFSETS)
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
"""Carry kinds of ``upper_body_curriculum.task_motion.carries``: the box task's ``TrialConfig.carry``
(lalo.task.scene)."""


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

    def validate(self, where: str = "upper_body_curriculum.task_motion") -> None:
        """Domain checks (the types are the schema's), each error naming its key under ``where``."""
        E = EnvConfigError
        for name in ("probability", "min_rho"):
            check_in(getattr(self, name), f"{where}.{name}", 0.0, 1.0, E)
        if not self.carries:
            raise E(f"{where}.carries must name at least one of {list(TASK_CARRIES)}")
        for i, carry in enumerate(self.carries):
            check_choice(carry, f"{where}.carries[{i}]", TASK_CARRIES, E)
        for name in ("pick_heights", "place_heights"):
            if not getattr(self, name):
                raise E(f"{where}.{name} must hold at least one box-centre height (m)")
            for i, h in enumerate(getattr(self, name)):
                check_in(h, f"{where}.{name}[{i}] (a box-centre height, m)", 0.2, 1.5, E)
        if len(self.pick_offset) != 3:
            raise E(f"{where}.pick_offset must be [dx m, dy m, yaw deg], got {list(self.pick_offset)}")
        for i, v in enumerate(self.pick_offset):
            check_number(v, f"{where}.pick_offset[{i}]", E)
        for name in ("side_offset", "nominal_mass", "speed_scale", "approach_s", "blend_s"):
            check_number(getattr(self, name), f"{where}.{name}", E, positive=True)
        for name in ("carry_s", "load_ramp_s"):
            check_number(getattr(self, name), f"{where}.{name}", E, nonnegative=True)


@dataclasses.dataclass
class UpperBodyCurriculumConfig:
    """Upper-body curriculum (§III-C-2, HOMIE): random upper-body targets, intensity rho (``env.upper_body_curriculum``;
    not the randomization's per-world level curriculum, ``randomization.curriculum``)."""

    mode: str = "curriculum"             # curriculum (training) | external (manipulation controller) | default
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
    clearance: float = 0.08              # peak swing clearance H of the sole above the ground (m)
    double_support: float = 0.1
    turn_with_hip_yaw: bool = False      # ours: the soles keep their world heading in stance while the pelvis
                                         # turns (hip yaw in q_ref); False: §III-B's hip yaw 0


@dataclasses.dataclass
class EnvSettings:
    """The ``env`` config group (conf/env/lalo.yaml); Hydra's schema for it."""

    robot: str = "tiangong2pro"
    scene: str = "flat"
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    commands: CommandConfig = dataclasses.field(default_factory=CommandConfig)
    actions: ActionConfig = dataclasses.field(default_factory=ActionConfig)
    observations: ObservationConfig = dataclasses.field(default_factory=ObservationConfig)
    terminations: TerminationConfig = dataclasses.field(default_factory=TerminationConfig)
    upper_body_curriculum: UpperBodyCurriculumConfig = dataclasses.field(default_factory=UpperBodyCurriculumConfig)
    reference: ReferenceConfig = dataclasses.field(default_factory=ReferenceConfig)


@dataclasses.dataclass
class EnvConfig(EnvSettings):
    """What a :class:`~lalo.env.env.LaloEnv` is built from: the ``env`` group, the seed, and the ``reward`` and
    ``randomization`` groups (checked by their own classes)."""

    seed: int = 0
    reward: dict[str, Any] | None = None          # conf/reward (Table II); None = packaged default
    randomization: dict[str, Any] | None = None   # conf/randomization (Table III); None = packaged default

    def validate(self) -> None:
        """Domain checks, each error naming its key (the types are the schema's: :func:`env_config_from_dict`)."""
        E = EnvConfigError
        self.sim.validate()
        c = self.commands
        for name in ("resample_interval_s", "lin_vel_x", "lin_vel_y", "ang_vel_z", "walk_height", "squat_height"):
            check_range(getattr(c, name), f"commands.{name}", E)
        if c.resample_interval_s[0] <= 0:
            raise E("commands.resample_interval_s must be > 0")
        for key, probs, known in (("mode_probs", c.mode_probs, MODES), ("walk_mix", c.walk_mix, WALK_KINDS)):
            for k in probs:
                check_choice(k, f"a key of commands.{key}", known, E)
            for k, p in probs.items():
                check_number(p, f"commands.{key}.{k}", E, nonnegative=True)
            if sum(probs.values()) <= 0:
                raise E(f"commands.{key} must not be all zero, got {probs}")
        if c.height_rate is not None:
            check_number(c.height_rate, "commands.height_rate (m/s, or null for steps)", E, positive=True)
        check_choice(self.actions.offset, "actions.offset", ACTION_OFFSETS, E)
        check_number(self.actions.scale, "actions.scale", E, positive=True)
        check_positive_int(self.observations.history_length, "observations.history_length", E)
        t = self.terminations
        check_number(t.episode_length_s, "terminations.episode_length_s", E, positive=True)
        for name in ("max_base_speed", "max_base_ang_speed", "max_base_height"):
            check_number(getattr(t, name), f"terminations.{name}", E, positive=True)
        if t.max_base_height <= t.min_base_height:
            raise E(f"terminations.max_base_height ({t.max_base_height}) must be above "
                    f"terminations.min_base_height ({t.min_base_height})")
        u = self.upper_body_curriculum
        check_choice(u.mode, "upper_body_curriculum.mode", UPPER_BODY_MODES, E)
        check_in(u.rho_init, "upper_body_curriculum.rho_init", 0.0, 1.0, E)
        check_positive_int(u.update_interval_steps, "upper_body_curriculum.update_interval_steps", E)
        u.task_motion.validate()
        check_number(self.reference.cycle_time, "reference.cycle_time", E, positive=True)
        check_number(self.reference.clearance, "reference.clearance", E, nonnegative=True)


RENAMED_KEYS = {"curriculum": "upper_body_curriculum"}
"""Env keys renamed since earlier runs (old name -> new name): :func:`upgrade_renamed_keys` reads the config.yaml
of a run saved before the rename; anywhere else the old name is an error that names the new one."""


def upgrade_renamed_keys(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` (an env config saved by an earlier lalo-train) with its renamed keys under their new names."""
    out = dict(data)
    for old, new in RENAMED_KEYS.items():
        if old in out:
            out[new] = {**(out.pop(old) or {}), **(out.get(new) or {})}
    return out


def env_config_from_dict(data: Mapping[str, Any] | None = None, **overrides: Any) -> EnvConfig:
    """Build and validate an :class:`EnvConfig` from a (nested) mapping, e.g. Hydra's ``cfg.env``: merged into the
    dataclasses' schema as Hydra does (a wrong type or an unknown key is an :class:`EnvConfigError` naming it,
    with a did-you-mean hint), then :meth:`EnvConfig.validate`."""
    merged = dict(data or {})
    merged.update(overrides)
    groups = {k: merged.pop(k) for k in ("reward", "randomization") if k in merged}  # checked by their own classes
    for old, new in RENAMED_KEYS.items():
        if old in merged:
            raise EnvConfigError(f"env.{old} was renamed env.{new}")
    if isinstance(merged.get("sim"), SimConfig):
        merged["sim"] = dataclasses.asdict(merged["sim"])
    try:
        node = OmegaConf.merge(OmegaConf.structured(EnvConfig), merged)
        plain = OmegaConf.to_container(node, resolve=True)
    except ConfigKeyError as exc:
        raise EnvConfigError(_unknown_key_message(exc)) from None
    except OmegaConfBaseException as exc:
        raise EnvConfigError(f"env.{exc.full_key}: {str(exc.msg).splitlines()[0]}") from None
    cfg = _instantiate(EnvConfig, {**plain, **groups})
    cfg.validate()
    return cfg


def _unknown_key_message(exc: ConfigKeyError) -> str:
    """``unknown config key env.<path>'<key>' (did you mean ...?); known: [...]`` for an OmegaConf key error."""
    path = [p for p in str(exc.full_key).split(".") if p]
    cls: Any = EnvConfig
    for part in path[:-1]:
        cls = {f.name: f for f in dataclasses.fields(cls)}[part].default_factory  # type: ignore[misc]
    known = [f.name for f in dataclasses.fields(cls)]
    prefix = "env." + "".join(f"{p}." for p in path[:-1])
    return f"unknown config key {prefix}{path[-1]!r}{did_you_mean(path[-1], known, prefix)}; known: {sorted(known)}"


def _instantiate(cls: type, data: Mapping[str, Any]) -> Any:
    """The dataclass ``cls`` from schema-checked plain data (tuples where the dataclass holds tuples)."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default  # type: ignore[misc]
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            value = _instantiate(type(default), value)
        elif isinstance(default, tuple) and value is not None:
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
