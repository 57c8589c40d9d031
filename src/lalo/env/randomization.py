"""Domain randomization of Table III ("Overview of Domain Randomization", paper §III-C-3).

One config row per Table III parameter (:class:`RandomizationConfig`, YAML:
``conf/randomization/lalo.yaml``) and a :class:`Randomizer` that applies them to the N
MuJoCo Warp worlds of a :class:`lalo.sim.Simulator`:

=================  ==========================================================================
``startup()``      per-world *model* values, sampled once (friction, restitution, masses,
                   COM, joint friction/armature), then ``sim.set_const()``. Always rebuilt
                   from the nominal model (``sim.mjm``): repeating it does not compound.
``reset(mask)``    per-episode values of the masked worlds (PD/torque factors, joint offset,
                   action/observation latency) and their push timers.
``step(t)``        once per policy step: external velocity pushes when a world's timer fires.
``privileged()``   normalized parameters for the critic; ``log_stats()`` scalar tensors.
=================  ==========================================================================

Operators: ``absolute`` (Table III "--": the sample *is* the value), ``additive`` (nominal +
sample), ``scaling`` (nominal * sample). The values a row produces are stored as *effective*
physical quantities (e.g. the contact friction, the mass offset in kg) in per-world tensors
that are updated in place (safe to keep references to).

Interpretations (also in ``docs/randomization.md``):

* Ground friction mu: written to the slide friction of the ground geoms *and* of every robot
  geom that can touch them. MuJoCo uses the max of a geom pair, so the contact friction is mu.
* Restitution e: MuJoCo contacts are soft, so e sets the contact damping ratio
  ``zeta = -ln e / sqrt(pi^2 + ln^2 e)`` (e = 0 -> zeta = 1), written to ``geom_solref[..., 1]``
  of the same geoms (the pair mix is then exactly zeta). MuJoCo's contact stiffness grows as
  1/zeta^2, so zeta is clamped to ``min_damping_ratio`` (0.2: e <= 0.53) for stability at
  dt = 2 ms; ``restitution`` holds the effective, clamped e.
* Masses: body inertia is scaled with the body mass (same radius of gyration); link scaling
  is sampled per link for every robot body except the pelvis (base) and the paddles (hands).
* Joint friction / armature: absolute per joint (the table's values replace robot.yaml's).
* PD factors / torque scaling: actuator_gainprm[0] = kp fkp ftau, biasprm[1] = -kp fkp ftau,
  biasprm[2] = -kd fkd ftau (MuJoCo position actuator); the effort limit is not scaled.
* Latency: sampled as an integer number of physics steps, uniform over
  ``ceil(lo / dt) .. floor(hi / dt)`` (10-50 ms at 2 ms -> 5..25).
* Pushes: per world every U[8, 12] s (``pushes.interval_s``, counted in ``episode_step``):
  XY velocity U[lo, hi] per axis added to the world-frame linear velocity of the base
  (qvel[0:2] of the free joint); angular velocity of magnitude U[0, 0.6] about a uniformly
  random axis added to the body-frame angular velocity (qvel[3:6]).

* Curriculum (``curriculum.enabled``, not in the paper): a per-world level ℓ_i in [0, 1] blends the
  per-episode and push rows from nominal to the table, moved at each world's episode end
  (:class:`LevelCurriculum`); ℓ = 1 when off.

Nothing in ``reset``/``step``/``privileged``/``log_stats`` reads values back to the host.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch
from torch import Tensor

from lalo.paths import conf_dir

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "NOMINAL_CONFIG_PATH",
    "CarriedBox",
    "FactorRow",
    "PushConfig",
    "RandomizationConfig",
    "Randomizer",
    "RestitutionRow",
    "Row",
    "ROW_NAMES",
    "damping_ratio_from_restitution",
    "load_config",
    "restitution_from_damping_ratio",
]

DEFAULT_CONFIG_PATH = conf_dir() / "randomization" / "lalo.yaml"
"""Table III as YAML (``conf/randomization/lalo.yaml``)."""
NOMINAL_CONFIG_PATH = DEFAULT_CONFIG_PATH.with_name("none.yaml")
"""The nominal model, every row off (``conf/randomization/none.yaml``)."""

OPERATORS = ("absolute", "additive", "scaling")
TIMINGS = ("startup", "reset", "interval")


# ------------------------------------------------------------------------------------------
# config
# ------------------------------------------------------------------------------------------
@dataclass
class Row:
    """One Table III row: ``range: [lo, hi]`` of the sampled value, and how it is applied."""

    range: tuple[float, float]
    enabled: bool = True
    operator: str = "absolute"
    sampled: str = "startup"
    unit: str = "-"

    @property
    def lo(self) -> float:
        return float(self.range[0])

    @property
    def hi(self) -> float:
        return float(self.range[1])


@dataclass
class RestitutionRow(Row):
    """Restitution row; ``min_damping_ratio`` bounds the mapped contact damping ratio."""

    min_damping_ratio: float = 0.2


@dataclass
class FactorRow(Row):
    """A multiplicative actuator factor; ``per_joint`` samples one factor per joint."""

    per_joint: bool = True


@dataclass
class PushConfig:
    """When pushes happen: every U[interval_s] seconds per world; ``active_s`` after a push
    the world counts as ``push_active`` (its push velocity is shown to the critic)."""

    enabled: bool = True
    interval_s: tuple[float, float] = (8.0, 12.0)
    active_s: float = 1.0


@dataclass
class LevelCurriculum:
    """Randomization curriculum (not in the paper; ``enabled: false`` = the paper's fixed Table III).

    Each world has a level ℓ_i in [0, 1] that blends its per-episode and push rows from the nominal
    value to the Table III draw, v = nominal + ℓ_i (sample - nominal): joint offsets ℓ·u, PD/torque
    factors 1 + ℓ(u - 1), latencies lo + ℓ(u - lo) (ℓ = 0: the table's shortest latency), push
    velocities ℓ·u. ``sampled: startup`` rows (friction, masses, ...) always use the full table.
    As legged_gym's terrain levels, ℓ_i moves when world i's episode ends: up by ``level_step`` when
    it lasted the full episode while tracking lin-vel at ``success_ratio`` of the maximum on average
    (mean of exp(-4 e²) per step: a walker within 0.15 m/s scores 0.91, a robot that stands through
    every command ~0.66), down by ``level_step`` when it fell. So each world meets as much of the table
    as the policy copes with, and one lucky or unlucky batch cannot ratchet every world up at once.
    """

    enabled: bool = False
    level_init: float = 0.0
    level_step: float = 0.25
    success_ratio: float = 0.7


@dataclass
class CarriedBox:
    """Carried box (ours, not in Table III, whose hand mass offset is [-0.1, 0.3] kg): in a ``fraction`` of the
    worlds, drawn at startup like the mass rows, a box of U[``mass``] kg hangs between the hands, half on each
    paddle, on top of the Hand Mass Offset row. The paper's robot carries 5 kg boxes (§IV-D) with a policy
    trained on the table alone; this row trains on them. Evaluation turns it off (:func:`at_full_table`): the
    payload sweep sets the box per world instead."""

    enabled: bool = False
    fraction: float = 0.5
    mass: tuple[float, float] = (0.0, 6.0)


@dataclass(frozen=True)
class _Spec:
    title: str  # row name in Table III
    cls: type
    unit: str
    range: tuple[float, float]
    operator: str
    operators: tuple[str, ...]
    sampled: str
    timings: tuple[str, ...]


# Table III, in the table's order: title, row class, unit, default range, default operator,
# allowed operators, default timing, allowed timings.
_ABS, _ADD, _SCL = ("absolute",), ("additive",), ("scaling",)
_SR, _RS, _S, _I = ("startup", "reset"), ("reset", "startup"), ("startup",), ("interval",)
_SPECS: dict[str, _Spec] = {
    "ground_friction": _Spec("Ground Friction", Row, "-", (0.1, 3.0), "absolute", _ABS + _SCL, "startup", _SR),
    "restitution": _Spec("Restitution Coefficient", RestitutionRow, "-", (0.0, 1.0), "absolute", _ABS, "startup", _SR),
    "push_lin_vel_xy": _Spec("External Push Velocity (XY)", Row, "m/s", (-0.5, 0.5), "additive", _ADD, "interval", _I),
    "push_ang_vel": _Spec("External Push Angular Velocity", Row, "rad/s", (0.0, 0.6), "additive", _ADD, "interval", _I),
    "base_mass_offset": _Spec("Base Mass Offset", Row, "kg", (-5.0, 10.0), "additive", _ADD, "startup", _S),
    "hand_mass_offset": _Spec("Hand Mass Offset", Row, "kg", (-0.1, 0.3), "additive", _ADD, "startup", _S),
    "base_com_offset": _Spec("Base CoM Offset", Row, "m", (-0.03, 0.03), "additive", _ADD, "startup", _S),
    "link_mass_scaling": _Spec("Link Mass Scaling", Row, "-", (0.8, 1.0), "scaling", _SCL, "startup", _S),
    "joint_pos_offset": _Spec("Joint Position Offset", Row, "rad", (-0.05, 0.05), "additive", _ADD, "reset", _RS),
    "joint_friction": _Spec("Joint Friction", Row, "-", (0.01, 1.15), "absolute", OPERATORS, "startup", _SR),
    "joint_armature": _Spec("Joint Armature", Row, "-", (0.008, 0.06), "absolute", OPERATORS, "startup", _S),
    "pd_factors": _Spec("PD Factors", FactorRow, "-", (0.9, 1.1), "scaling", _SCL, "reset", _RS),
    "torque_scaling": _Spec("Torque Output Scaling", FactorRow, "-", (0.8, 1.2), "scaling", _SCL, "reset", _RS),
    "action_latency": _Spec("Action Latency", Row, "ms", (10.0, 50.0), "absolute", _ABS, "reset", _RS),
    "obs_latency": _Spec("Motor/IMU Observation Latency", Row, "ms", (10.0, 50.0), "absolute", _ABS, "reset", _RS),
}
ROW_NAMES: tuple[str, ...] = tuple(_SPECS)
"""Config rows in Table III order."""

_TOP_KEYS = ("enabled", "max_latency_ms", "curriculum", "pushes", "carried_box", *ROW_NAMES)


def _default_row(name: str) -> Row:
    s = _SPECS[name]
    return s.cls(range=s.range, operator=s.operator, sampled=s.sampled, unit=s.unit)


def _row_field(name: str) -> Any:
    return field(default_factory=lambda: _default_row(name))


@dataclass
class RandomizationConfig:
    """Table III as a config (defaults = the table). Build with :meth:`from_dict`.

    ``enabled: false`` turns every row and the pushes off. ``max_latency_ms`` is the longest
    latency the env's delay buffers hold (its steps: ``Randomizer.max_delay_steps``).
    """

    enabled: bool = True
    max_latency_ms: float = 50.0
    curriculum: LevelCurriculum = field(default_factory=LevelCurriculum)
    pushes: PushConfig = field(default_factory=PushConfig)
    carried_box: CarriedBox = field(default_factory=CarriedBox)
    ground_friction: Row = _row_field("ground_friction")
    restitution: RestitutionRow = _row_field("restitution")
    push_lin_vel_xy: Row = _row_field("push_lin_vel_xy")
    push_ang_vel: Row = _row_field("push_ang_vel")
    base_mass_offset: Row = _row_field("base_mass_offset")
    hand_mass_offset: Row = _row_field("hand_mass_offset")
    base_com_offset: Row = _row_field("base_com_offset")
    link_mass_scaling: Row = _row_field("link_mass_scaling")
    joint_pos_offset: Row = _row_field("joint_pos_offset")
    joint_friction: Row = _row_field("joint_friction")
    joint_armature: Row = _row_field("joint_armature")
    pd_factors: FactorRow = _row_field("pd_factors")
    torque_scaling: FactorRow = _row_field("torque_scaling")
    action_latency: Row = _row_field("action_latency")
    obs_latency: Row = _row_field("obs_latency")

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> RandomizationConfig:
        """Build and validate from the ``randomization`` YAML group (plain dict or DictConfig).

        Missing rows/keys keep the Table III defaults. Raises ``ValueError`` naming the row
        for an unknown row or key (with a close-match suggestion), a badly typed value,
        ``lo > hi`` or a physically invalid range.
        """
        d = _plain(d)
        if d is None:
            d = {}
        if not isinstance(d, Mapping):
            raise ValueError(f"randomization: config must be a mapping, got {type(d).__name__}")
        cfg = cls()
        for key, val in d.items():
            key = str(key)
            if key not in _TOP_KEYS:
                raise ValueError(
                    f"randomization: unknown row {key!r}{_suggest(key, _TOP_KEYS)}; rows: {', '.join(ROW_NAMES)}")
            if key == "enabled":
                cfg.enabled = _bool(val, "randomization.enabled")
            elif key == "max_latency_ms":
                cfg.max_latency_ms = _num(val, "randomization.max_latency_ms")
            elif key == "pushes":
                cfg.pushes = _parse_dataclass(PushConfig(), val, "randomization.pushes")
            elif key == "curriculum":
                cfg.curriculum = _parse_dataclass(LevelCurriculum(), val, "randomization.curriculum")
            elif key == "carried_box":
                cfg.carried_box = _parse_dataclass(CarriedBox(), val, "randomization.carried_box")
            else:
                setattr(cfg, key, _parse_dataclass(_default_row(key), val, f"randomization.{key}"))
        cfg.validate()
        return cfg

    @classmethod
    def from_yaml(cls, path: str | Path = DEFAULT_CONFIG_PATH) -> RandomizationConfig:
        return cls.from_dict(load_config(path))

    @classmethod
    def disabled(cls) -> RandomizationConfig:
        """Everything off: nominal model, factors 1, offsets 0, zero latency, no pushes."""
        cfg = cls()
        for name in ROW_NAMES:
            getattr(cfg, name).enabled = False
        cfg.pushes.enabled = False
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def rows(self) -> dict[str, Row]:
        return {n: getattr(self, n) for n in ROW_NAMES}

    def is_on(self, name: str) -> bool:
        """Whether row ``name`` (or ``"pushes"``) is active (master switch included)."""
        if not self.enabled:
            return False
        if name == "pushes":
            return self.pushes.enabled
        if name == "carried_box":
            return self.carried_box.enabled
        return getattr(self, name).enabled

    # -- validation -------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the row for any invalid setting."""
        if not math.isfinite(self.max_latency_ms) or self.max_latency_ms < 0:
            raise ValueError(f"randomization.max_latency_ms must be >= 0, got {self.max_latency_ms}")
        for name, row in self.rows().items():
            spec, where = _SPECS[name], f"randomization.{name}"
            if not isinstance(row, spec.cls):
                raise ValueError(f"{where}: expected a {spec.cls.__name__}, got {type(row).__name__}")
            lo, hi = _range(row.range, where)
            row.range = (lo, hi)
            if row.operator not in spec.operators:
                raise ValueError(f"{where}: operator {row.operator!r} not supported; allowed: {list(spec.operators)}")
            if row.sampled not in spec.timings:
                raise ValueError(f"{where}: sampled {row.sampled!r} not supported; allowed: {list(spec.timings)}")
            if row.unit != spec.unit:
                raise ValueError(f"{where}: unit is {spec.unit!r} (Table III), got {row.unit!r}")
            _check_physical(name, row, lo, hi, self.max_latency_ms, where)
        cur = self.curriculum
        for k in ("level_init", "level_step", "success_ratio"):
            v = getattr(cur, k)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"randomization.curriculum.{k} must be in [0, 1], got {v}")
        box = self.carried_box
        lo, hi = _range(box.mass, "randomization.carried_box.mass")
        box.mass = (lo, hi)
        if lo < 0:
            raise ValueError(f"randomization.carried_box.mass: range {[lo, hi]} must be >= 0 kg")
        if not (math.isfinite(box.fraction) and 0.0 <= box.fraction <= 1.0):
            raise ValueError(f"randomization.carried_box.fraction must be in [0, 1], got {box.fraction}")
        p = self.pushes
        lo, hi = _range(p.interval_s, "randomization.pushes.interval_s")
        p.interval_s = (lo, hi)
        if lo <= 0:
            raise ValueError(f"randomization.pushes.interval_s must be > 0 s, got {[lo, hi]}")
        if not math.isfinite(p.active_s) or p.active_s < 0:
            raise ValueError(f"randomization.pushes.active_s must be >= 0, got {p.active_s}")


def _check_physical(name: str, row: Row, lo: float, hi: float, max_latency_ms: float, where: str) -> None:
    def need(cond: bool, what: str) -> None:
        if not cond:
            raise ValueError(f"{where}: range {[lo, hi]} {what}")

    if name == "ground_friction":
        need(lo >= 0, "must be >= 0 (negative friction)")
    elif name == "restitution":
        need(lo >= 0 and hi <= 1, "must lie in [0, 1]")
        z = row.min_damping_ratio
        if not (isinstance(z, (int, float)) and 0 < z <= 1):
            raise ValueError(f"{where}: min_damping_ratio must be in (0, 1], got {z!r}")
    elif name == "push_ang_vel":
        need(lo >= 0, "is a magnitude and must be >= 0")
    elif name == "link_mass_scaling":
        need(lo > 0, "must be > 0 (mass scaling)")
    elif name in ("joint_friction", "joint_armature"):
        if row.operator != "additive":
            need(lo >= 0, f"must be >= 0 ({name.replace('_', ' ')})")
    elif name in ("pd_factors", "torque_scaling"):
        need(lo > 0, "must be > 0 (a gain factor)")
    elif name in ("action_latency", "obs_latency"):
        need(lo >= 0, "must be >= 0 ms (latency)")
        need(hi <= max_latency_ms, f"exceeds max_latency_ms = {max_latency_ms} (the delay buffer)")


def load_config(path: str | Path = DEFAULT_CONFIG_PATH) -> dict[str, Any]:
    """Read a randomization YAML (default ``conf/randomization/lalo.yaml``) as a plain dict."""
    import yaml

    with open(path) as f:
        return yaml.safe_load(f) or {}


def at_full_table(d: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A randomization config (default ``conf/randomization/lalo.yaml``) with its training curriculum off, so
    that every row is drawn from its full range (ℓ = 1): what evaluation and benchmarks run under."""
    d = load_config() if d is None else dict(_plain(d))
    return {**d, "curriculum": {**(d.get("curriculum") or {}), "enabled": False},
            "carried_box": {**(d.get("carried_box") or {}), "enabled": False}}


def at_level(d: Mapping[str, Any] | None, level: float) -> dict[str, Any]:
    """The config with every world held at randomization level ``level`` (the per-world curriculum's blend
    between nominal and the Table III draw, frozen: no level updates). ``level = 1`` is :func:`at_full_table`."""
    if not (math.isfinite(level) and 0.0 <= level <= 1.0):
        raise ValueError(f"randomization level must be in [0, 1], got {level}")
    d = at_full_table(d)
    if level == 1.0:
        return d
    return {**d, "curriculum": {**d["curriculum"], "enabled": True, "level_init": float(level), "level_step": 0.0}}


def _ancestors(parent: np.ndarray, body: int) -> list[int]:
    """Bodies above ``body`` in the kinematic tree, up to the world body 0."""
    out = []
    while body != 0:
        body = int(parent[body])
        out.append(body)
    return out


def _plain(d: Any) -> Any:
    try:  # OmegaConf DictConfig / ListConfig from Hydra
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(d, (DictConfig, ListConfig)):
            return OmegaConf.to_container(d, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return d


def _suggest(word: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        hint = " (YAML 1.1 reads '1e-3' as a string: write 1.0e-3)" if isinstance(v, str) else ""
        raise ValueError(f"{where}: expected a finite number, got {v!r}{hint}")
    return float(v)


def _bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"{where}: expected true/false, got {v!r}")
    return v


def _range(v: Any, where: str) -> tuple[float, float]:
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) or len(v) != 2:
        raise ValueError(f"{where}: range must be [lo, hi], got {v!r}")
    lo, hi = _num(v[0], f"{where}.range[0]"), _num(v[1], f"{where}.range[1]")
    if lo > hi:
        raise ValueError(f"{where}: range lo {lo} > hi {hi}")
    return lo, hi


def _parse_dataclass(obj: Any, val: Any, where: str) -> Any:
    if not isinstance(val, Mapping):
        raise ValueError(f"{where}: expected a mapping of settings, got {val!r}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for k, v in val.items():
        k = str(k)
        if k not in fields:
            raise ValueError(f"{where}: unknown key {k!r}{_suggest(k, list(fields))}; allowed: {list(fields)}")
        cur = getattr(obj, k)
        if isinstance(cur, bool):
            v = _bool(v, f"{where}.{k}")
        elif isinstance(cur, tuple):
            v = _range(v, f"{where}.{k}")
        elif isinstance(cur, float):
            v = _num(v, f"{where}.{k}")
        elif isinstance(cur, str):
            if not isinstance(v, str):
                raise ValueError(f"{where}.{k}: expected a string, got {v!r}")
            if k == "unit" and v == "--":
                v = "-"
        setattr(obj, k, v)
    return obj


# ------------------------------------------------------------------------------------------
# restitution <-> contact damping ratio
# ------------------------------------------------------------------------------------------
def damping_ratio_from_restitution(e: Tensor, min_ratio: float = 0.0) -> Tensor:
    """Damping ratio of a linear spring-damper contact that bounces with restitution e:
    zeta = -ln e / sqrt(pi^2 + ln^2 e); e = 0 -> 1, e = 1 -> 0; clamped to >= ``min_ratio``."""
    L = -torch.log(e.clamp(min=1e-30))
    z = L / torch.sqrt(math.pi**2 + L * L)
    z = torch.where(e <= 0, torch.ones_like(z), z)
    return z.clamp(min=min_ratio, max=1.0)


def restitution_from_damping_ratio(z: Tensor) -> Tensor:
    """Inverse mapping: e = exp(-pi zeta / sqrt(1 - zeta^2)) for zeta < 1, else 0."""
    zc = z.clamp(max=1.0 - 1e-7)
    e = torch.exp(-math.pi * zc / torch.sqrt(1.0 - zc * zc))
    return torch.where(z >= 1.0, torch.zeros_like(e), e)


# ------------------------------------------------------------------------------------------
# randomizer
# ------------------------------------------------------------------------------------------
_LEGS = 12
# privileged normalization: fixed Table III ranges (independent of the config in use, so a
# critic sees the same scale under lalo.yaml and none.yaml): value -> (v - center) / half.
_NORM = {n: ((s.range[0] + s.range[1]) / 2, (s.range[1] - s.range[0]) / 2) for n, s in _SPECS.items()}


class Randomizer:
    """Applies a :class:`RandomizationConfig` to ``sim`` (Table III).

    Args:
        cfg: the config (or a dict, passed to :meth:`RandomizationConfig.from_dict`).
        sim: the :class:`lalo.sim.Simulator`; needs the written fields batched (its defaults).
        robot: the :class:`lalo.robot.Robot` (joint order, base/hand bodies, kp/kd).
        generator: torch.Generator for every sample (one on ``sim.device`` is used as is;
            otherwise a device generator is seeded from it once).
        ground_geoms: names of the geoms that make the ground.

    Per-world state (tensors on ``sim.device``, updated in place; joint order = robot's):
    ``ground_friction [N]``, ``restitution [N]`` (effective e), ``contact_damping_ratio [N]``,
    ``base_mass_offset [N]`` kg, ``hand_mass_offset [N, 2]`` kg, ``base_com_offset [N, 3]`` m,
    ``link_mass_scale [N, L]``, ``joint_friction [N, 27]``, ``joint_armature [N, 27]``,
    ``kp_factor / kd_factor / torque_factor [N, 27]``, ``joint_pos_offset [N, 27]`` rad (the env
    adds it to the PD target), ``action_delay / obs_delay [N]`` long (physics steps),
    ``push_lin_vel [N, 2]``, ``push_ang_vel [N, 3]`` (last push), ``push_active [N]`` bool,
    ``time_since_push [N]`` s (since the last push or the episode start).
    """

    def __init__(self, cfg: RandomizationConfig | Mapping[str, Any], sim: Any, robot: Any,
                 generator: torch.Generator, ground_geoms: Sequence[str] = ("floor",)) -> None:
        if not isinstance(cfg, RandomizationConfig):
            cfg = RandomizationConfig.from_dict(cfg)
        cfg.validate()
        self.cfg, self.sim, self.robot = cfg, sim, robot
        self.num_worlds = n = sim.num_worlds
        self.device = dev = sim.device
        self.physics_dt = float(sim.physics_dt)
        self.policy_dt = float(sim.dt)
        gen_dev = torch.device(generator.device)
        if gen_dev.type == dev.type and (dev.type == "cpu" or gen_dev.index == dev.index):
            self.gen = generator
        else:
            seed = int(torch.randint(0, 2**62, (1,), generator=generator))
            self.gen = torch.Generator(device=dev).manual_seed(seed)
        mjm: mujoco.MjModel = sim.mjm
        nj = robot.num_joints
        self.num_joints = nj

        # -- indices ------------------------------------------------------------------------
        def body_id(name: str) -> int:
            i = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, name)
            if i < 0:
                raise ValueError(f"randomization: body {name!r} not in the model")
            return i

        self._base = body_id(robot.base_body)
        self._hands = [body_id(b) for b in robot.hand_bodies]
        robot_bodies = [i for i in range(1, mjm.nbody) if mjm.body_rootid[i] == self._base]
        self._links = [i for i in robot_bodies if i != self._base and i not in self._hands]
        ground = []
        for g in ground_geoms:
            i = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, g)
            if i < 0:
                raise ValueError(f"randomization.ground_friction: ground geom {g!r} not in the model")
            ground.append(i)
        rb = set(robot_bodies)
        touching = [
            i for i in range(mjm.ngeom) if mjm.geom_bodyid[i] in rb and any(
                (mjm.geom_contype[i] & mjm.geom_conaffinity[g]) or (mjm.geom_contype[g] & mjm.geom_conaffinity[i])
                for g in ground)
        ]
        self._contact_geoms_np = np.array(ground + touching, dtype=np.int64)
        self._dofs_np = robot.dof_adr(mjm).astype(np.int64)
        try:
            self._acts_np = np.array([mjm.actuator(name).id for name in robot.joint_names], dtype=np.int64)
        except KeyError as e:
            raise ValueError(f"randomization.pd_factors: no actuator named after joint ({e})") from None
        jnt = mjm.body_jntadr[self._base]
        if jnt < 0 or mjm.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"randomization.push_lin_vel_xy: base body {robot.base_body!r} has no free joint")
        self._vadr = int(mjm.jnt_dofadr[jnt])
        lt = lambda a: torch.as_tensor(np.asarray(a, dtype=np.int64), device=dev)  # noqa: E731
        self._cg, self._dofs, self._acts = lt(self._contact_geoms_np), lt(self._dofs_np), lt(self._acts_np)
        self._links_t, self._hands_t = lt(self._links), lt(self._hands)
        self._leg_ids = lt(np.arange(_LEGS))

        # -- nominal model (from the host MjModel: never from the randomized fields) ----------
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=dev)  # noqa: E731
        self._nom = {
            "geom_friction": f32(mjm.geom_friction), "geom_solref": f32(mjm.geom_solref),
            "body_mass": f32(mjm.body_mass), "body_inertia": f32(mjm.body_inertia),
            "body_ipos": f32(mjm.body_ipos), "dof_frictionloss": f32(mjm.dof_frictionloss),
            "dof_armature": f32(mjm.dof_armature), "actuator_gainprm": f32(mjm.actuator_gainprm),
            "actuator_biasprm": f32(mjm.actuator_biasprm),
        }
        self._kp, self._kd = f32(robot.kp), f32(robot.kd)
        self._m_base = float(mjm.body_mass[self._base])
        self._m_hand = np.asarray(mjm.body_mass[self._hands], dtype=np.float64)
        self._mu_nom = float(mjm.geom_friction[self._contact_geoms_np, 0].max())
        zeta_nom = float(np.mean(mjm.geom_solref[self._contact_geoms_np, 1]))
        if self._m_base <= 0 or (self._m_hand <= 0).any():
            raise ValueError("randomization.base_mass_offset: base/hand bodies need a positive nominal mass")

        # -- physical checks that need the model ----------------------------------------------
        c = cfg
        if c.is_on("base_mass_offset") and self._m_base + c.base_mass_offset.lo <= 0:
            raise ValueError(f"randomization.base_mass_offset: lo {c.base_mass_offset.lo} kg makes the base "
                             f"mass ({self._m_base} kg) non-positive")
        if c.is_on("hand_mass_offset") and self._m_hand.min() + c.hand_mass_offset.lo <= 0:
            raise ValueError(f"randomization.hand_mass_offset: lo {c.hand_mass_offset.lo} kg makes a hand "
                             f"mass ({self._m_hand.min()} kg) non-positive")
        for name, nom in (("joint_friction", mjm.dof_frictionloss), ("joint_armature", mjm.dof_armature)):
            row = getattr(c, name)
            if c.is_on(name) and row.operator == "additive" and (nom[self._dofs_np] + row.lo < 0).any():
                raise ValueError(f"randomization.{name}: additive lo {row.lo} makes a value negative")
        if c.is_on("restitution") and (mjm.geom_solref[self._contact_geoms_np, 0] <= 0).any():
            raise ValueError("randomization.restitution: needs positive solref (time constant) on the contact geoms")

        # -- which model fields are written ---------------------------------------------------
        self._writes = {
            "contact": ("geom_friction", "geom_solref"),
            "inertia": ("body_mass", "body_inertia", "body_ipos"),
            "frictionloss": ("dof_frictionloss",),
            "armature": ("dof_armature",),
            "actuator": ("actuator_gainprm", "actuator_biasprm"),
        }
        self._rows_of = {
            "contact": ("ground_friction", "restitution"),
            "inertia": ("base_mass_offset", "hand_mass_offset", "base_com_offset", "link_mass_scaling", "carried_box"),
            "frictionloss": ("joint_friction",), "armature": ("joint_armature",),
            "actuator": ("pd_factors", "torque_scaling"),
        }
        self._fields: dict[str, Tensor | None] = {}
        for group, names in self._writes.items():
            on = any(c.is_on(r) for r in self._rows_of[group])
            for f in names:
                t = sim.model_field(f)
                if t.shape[0] != n or t.dim() != self._nom[f].dim() + 1:
                    if on:
                        raise ValueError(
                            f"randomization.{self._rows_of[group][0]}: model field {f!r} is not batched per world; "
                            f"add it to SimConfig.batched_fields")
                    t = None
                self._fields[f] = t
        for f in ("body_subtreemass", "body_invweight0", "dof_invweight0"):
            if any(c.is_on(r) for r in (*self._rows_of["inertia"], "joint_armature")):
                if sim.model_field(f).shape[0] != n:
                    raise ValueError(
                        f"randomization: set_const output {f!r} must be batched (SimConfig.batched_fields)")
        self._active = {r: c.is_on(r) for r in ROW_NAMES}  # rows whose values are written to the model
        # rows resampled at reset, and the groups to rewrite then (none of them needs set_const)
        self._reset_rows = tuple(r for r in ROW_NAMES if c.is_on(r) and getattr(c, r).sampled == "reset")
        self._reset_groups = tuple(g for g, rows in self._rows_of.items() if any(r in self._reset_rows for r in rows))

        # -- latency in physics steps ---------------------------------------------------------
        self.max_delay_steps = int(math.floor(c.max_latency_ms * 1e-3 / self.physics_dt + 1e-6))
        """Longest delay (physics steps) any latency can take: size of the env's delay buffers."""
        self._delay_steps = {r: self._steps(getattr(c, r)) for r in ("action_latency", "obs_latency")}

        # -- randomization curriculum levels (per world: read inside CUDA graphs, updated in place) --
        self.level = torch.full((n,), float(c.curriculum.level_init) if c.curriculum.enabled else 1.0, device=dev)
        """ℓ_i [N] of :class:`LevelCurriculum` (1 = the full Table III; always 1 when the curriculum is off)."""

        # -- per-world state ------------------------------------------------------------------
        z, o = (lambda *s: torch.zeros(s, device=dev)), (lambda *s: torch.ones(s, device=dev))  # noqa: E731
        self.ground_friction = torch.full((n,), self._mu_nom, device=dev)
        self.contact_damping_ratio = torch.full((n,), zeta_nom, device=dev)
        self.restitution = restitution_from_damping_ratio(self.contact_damping_ratio)
        self.base_mass_offset, self.hand_mass_offset, self.base_com_offset = z(n), z(n, 2), z(n, 3)
        self.box_mass = z(n)
        """[N] kg of the carried box (:class:`CarriedBox`), half on each hand; 0 = no box."""
        self.box_load = o(n)
        """[N] share of ``box_mass`` on the hands now (1 = always; the task motions move it: :meth:`write_box_load`)."""
        # [2, nbody]: 1 where a body's subtree holds the hand (the hand and its ancestors), for body_subtreemass
        self._hand_subtrees = torch.tensor([[float(b == h or b in _ancestors(mjm.body_parentid, h))
                                             for b in range(mjm.nbody)] for h in self._hands], device=dev)
        sub = sim.model_field("body_subtreemass")
        self._subtreemass = sub if sub.shape[0] == n and sub.dim() == 2 else None
        self.link_mass_scale = o(n, len(self._links))
        self.joint_friction = self._nom["dof_frictionloss"][self._dofs].expand(n, nj).clone()
        self.joint_armature = self._nom["dof_armature"][self._dofs].expand(n, nj).clone()
        self.kp_factor, self.kd_factor, self.torque_factor = o(n, nj), o(n, nj), o(n, nj)
        self.joint_pos_offset = z(n, nj)
        self.action_delay = torch.zeros(n, dtype=torch.long, device=dev)
        self.obs_delay = torch.zeros(n, dtype=torch.long, device=dev)
        self.push_lin_vel, self.push_ang_vel = z(n, 2), z(n, 3)
        self.push_active = torch.zeros(n, dtype=torch.bool, device=dev)
        self.time_since_push = z(n)
        self.next_push_step = torch.zeros(n, dtype=torch.long, device=dev)
        self._last_push_step = torch.zeros(n, dtype=torch.long, device=dev)
        self._active_steps = round(c.pushes.active_s / self.policy_dt)
        self.num_pushes = torch.zeros((), device=dev)
        self._pushed = torch.zeros(n, dtype=torch.bool, device=dev)
        self._all = torch.ones(n, dtype=torch.bool, device=dev)
        lo, hi = c.pushes.interval_s
        self._push_steps = (max(1, round(lo / self.policy_dt)), max(1, round(hi / self.policy_dt)))
        self._reset_pushes(self._all)
        self._build_privileged_meta()

    # -- sampling helpers -------------------------------------------------------------------
    def _u(self, lo: float, hi: float, *shape: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(shape, generator=self.gen, device=self.device)

    def _steps(self, row: Row) -> tuple[int, int]:
        lo = math.ceil(row.lo * 1e-3 / self.physics_dt - 1e-6)
        hi = math.floor(row.hi * 1e-3 / self.physics_dt + 1e-6)
        if lo > hi:  # range narrower than one physics step
            lo = hi = round(0.5 * (row.lo + row.hi) * 1e-3 / self.physics_dt)
        return lo, hi

    def _sample(self, name: str) -> dict[str, Tensor]:
        """New effective values of row ``name`` for all worlds (``{attribute: tensor}``)."""
        row, n, nj = getattr(self.cfg, name), self.num_worlds, self.num_joints
        lo, hi = row.lo, row.hi
        if name == "ground_friction":
            v = self._u(lo, hi, n)
            return {"ground_friction": v * self._mu_nom if row.operator == "scaling" else v}
        if name == "restitution":
            z = damping_ratio_from_restitution(self._u(lo, hi, n), row.min_damping_ratio)
            return {"contact_damping_ratio": z, "restitution": restitution_from_damping_ratio(z)}
        if name == "base_mass_offset":
            return {name: self._u(lo, hi, n)}
        if name == "hand_mass_offset":
            return {name: self._u(lo, hi, n, 2)}
        if name == "base_com_offset":
            return {name: self._u(lo, hi, n, 3)}
        if name == "link_mass_scaling":
            return {"link_mass_scale": self._u(lo, hi, n, len(self._links))}
        if name in ("joint_friction", "joint_armature"):
            v = self._u(lo, hi, n, nj)
            nom = self._nom["dof_frictionloss" if name == "joint_friction" else "dof_armature"][self._dofs]
            v = {"absolute": v, "additive": nom + v, "scaling": nom * v}[row.operator]
            return {name: v}
        if name == "joint_pos_offset":
            return {name: self.level[:, None] * self._u(lo, hi, n, nj)}
        if name in ("pd_factors", "torque_scaling"):
            k = nj if row.per_joint else 1
            draw = lambda: (1.0 + self.level[:, None] * (self._u(lo, hi, n, k) - 1.0)).expand(n, nj)  # noqa: E731
            if name == "pd_factors":
                return {"kp_factor": draw(), "kd_factor": draw()}
            return {"torque_factor": draw()}
        if name in ("action_latency", "obs_latency"):
            a, b = self._delay_steps[name]
            v = torch.randint(a, b + 1, (n,), generator=self.gen, device=self.device)
            v = a + torch.round(self.level * (v - a)).long()
            return {"action_delay" if name == "action_latency" else "obs_delay": v}
        raise KeyError(name)  # pragma: no cover

    # -- writers (effective values -> model fields; full rebuild from the nominal model) -----
    def _write(self, group: str) -> None:
        n, F, nom = self.num_worlds, self._fields, self._nom
        if group == "contact" and F["geom_friction"] is not None:
            fr = nom["geom_friction"].expand(n, -1, -1).clone()
            sr = nom["geom_solref"].expand(n, -1, -1).clone()
            if self._active["ground_friction"]:
                fr[:, self._cg, 0] = self.ground_friction[:, None]
            if self._active["restitution"]:
                sr[:, self._cg, 1] = self.contact_damping_ratio[:, None]
            F["geom_friction"].copy_(fr)
            F["geom_solref"].copy_(sr)
        elif group == "inertia" and F["body_mass"] is not None:
            scale = torch.ones(n, nom["body_mass"].shape[0], device=self.device)
            scale[:, self._links_t] = self.link_mass_scale
            scale[:, self._base] = (self._m_base + self.base_mass_offset) / self._m_base
            m_hand = nom["body_mass"][self._hands_t]
            box = 0.5 * (self.box_mass * self.box_load)[:, None]
            scale[:, self._hands_t] = (m_hand + self.hand_mass_offset + box) / m_hand
            ipos = nom["body_ipos"].expand(n, -1, -1).clone()
            ipos[:, self._base] += self.base_com_offset
            F["body_mass"].copy_(nom["body_mass"] * scale)
            F["body_inertia"].copy_(nom["body_inertia"] * scale[..., None])
            F["body_ipos"].copy_(ipos)
        elif group in ("frictionloss", "armature"):
            f = "dof_frictionloss" if group == "frictionloss" else "dof_armature"
            if F[f] is not None:
                v = nom[f].expand(n, -1).clone()
                v[:, self._dofs] = self.joint_friction if group == "frictionloss" else self.joint_armature
                F[f].copy_(v)
        elif group == "actuator" and F["actuator_gainprm"] is not None:
            g = nom["actuator_gainprm"].expand(n, -1, -1).clone()
            b = nom["actuator_biasprm"].expand(n, -1, -1).clone()
            kp = self._kp * self.kp_factor * self.torque_factor
            kd = self._kd * self.kd_factor * self.torque_factor
            g[:, self._acts, 0] = kp
            b[:, self._acts, 1] = -kp
            b[:, self._acts, 2] = -kd
            F["actuator_gainprm"].copy_(g)
            F["actuator_biasprm"].copy_(b)

    def _assign(self, values: Mapping[str, Tensor], mask: Tensor | None = None) -> None:
        for attr, v in values.items():
            cur = getattr(self, attr)
            v = v.to(cur.dtype)
            if mask is not None:
                v = torch.where(mask.view(-1, *([1] * (cur.dim() - 1))), v, cur)
            cur.copy_(v)

    # -- public API ---------------------------------------------------------------------------
    def startup(self) -> None:
        """Sample the ``sampled: startup`` rows for all worlds (Table III), write the model
        fields from the nominal model, run ``sim.set_const()``, then :meth:`reset` all worlds
        (the ``sampled: reset`` rows). Repeatable: nothing compounds."""
        for name in ROW_NAMES:
            if self.cfg.is_on(name) and getattr(self.cfg, name).sampled == "startup":
                self._assign(self._sample(name))
        if self.cfg.is_on("carried_box"):
            box = self.cfg.carried_box
            carries = torch.rand(self.num_worlds, generator=self.gen, device=self.device) < box.fraction
            self.box_mass.copy_(torch.where(carries, self._u(*box.mass, self.num_worlds), 0.0))
        for group in self._writes:
            self._write(group)
        self.sim.set_const()
        self.reset(self._all)

    def reset(self, mask: Tensor | None = None) -> None:
        """Resample the per-episode rows (``sampled: reset``) and push timers of the worlds in
        ``mask`` (bool [N]; None = all). No host sync: samples all worlds, keeps via where."""
        mask = self._all if mask is None else mask.to(device=self.device, dtype=torch.bool)
        for name in self._reset_rows:
            self._assign(self._sample(name), mask)
        for group in self._reset_groups:
            self._write(group)
        self._reset_pushes(mask)

    def _reset_pushes(self, mask: Tensor) -> None:
        a, b = self._push_steps
        nxt = torch.randint(a, b + 1, (self.num_worlds,), generator=self.gen, device=self.device)
        self.next_push_step.copy_(torch.where(mask, nxt, self.next_push_step))
        for t in (self.push_lin_vel, self.push_ang_vel):
            t.copy_(torch.where(mask[:, None], torch.zeros_like(t), t))
        self._last_push_step.copy_(torch.where(mask, torch.zeros_like(self._last_push_step), self._last_push_step))
        self.time_since_push.copy_(torch.where(mask, torch.zeros_like(self.time_since_push), self.time_since_push))
        self._pushed.copy_(self._pushed & ~mask)
        self.push_active.copy_(self.push_active & ~mask)

    def pushed_within(self, seconds: float) -> Tensor:
        """[N] bool: world was pushed in this episode, at most ``seconds`` ago (eval's fall causes)."""
        return self._pushed & (self.time_since_push <= seconds)

    def step(self, episode_step: Tensor) -> None:
        """Once per policy step: push the worlds whose timer fired (``episode_step >=
        next_push_step``; the next one U[interval_s] later) by adding a random velocity to the
        base free joint (Table III push rows). ``episode_step``: long [N], 0 at reset."""
        n, dev = self.num_worlds, self.device
        ep = episode_step.to(device=dev, dtype=torch.long)
        if self.cfg.is_on("pushes"):
            fire = ep >= self.next_push_step
            lin, ang = torch.zeros(n, 2, device=dev), torch.zeros(n, 3, device=dev)
            if self.cfg.is_on("push_lin_vel_xy"):
                r = self.cfg.push_lin_vel_xy
                lin = self.level[:, None] * self._u(r.lo, r.hi, n, 2)
            if self.cfg.is_on("push_ang_vel"):
                r = self.cfg.push_ang_vel
                axis = torch.randn(n, 3, generator=self.gen, device=dev)
                axis = axis / axis.norm(dim=-1, keepdim=True).clamp(min=1e-6)
                ang = axis * (self.level[:, None] * self._u(r.lo, r.hi, n, 1))
            a, q, f = self._vadr, self.sim.qvel, fire[:, None]
            q[:, a:a + 2].copy_(torch.where(f, q[:, a:a + 2] + lin, q[:, a:a + 2]))
            q[:, a + 3:a + 6].copy_(torch.where(f, q[:, a + 3:a + 6] + ang, q[:, a + 3:a + 6]))
            self.push_lin_vel.copy_(torch.where(f, lin, self.push_lin_vel))
            self.push_ang_vel.copy_(torch.where(f, ang, self.push_ang_vel))
            self._last_push_step.copy_(torch.where(fire, ep, self._last_push_step))
            self._pushed.copy_(self._pushed | fire)
            lo, hi = self._push_steps
            nxt = ep + torch.randint(lo, hi + 1, (n,), generator=self.gen, device=dev)
            self.next_push_step.copy_(torch.where(fire, nxt, self.next_push_step))
            self.num_pushes.copy_(fire.sum())
        since = ep - self._last_push_step
        self.time_since_push.copy_(since.to(torch.float32) * self.policy_dt)
        self.push_active.copy_(self._pushed & (since < self._active_steps))

    def update_level(self, tracking: Tensor, timed_out: Tensor, fell: Tensor) -> None:
        """Per-world ℓ_i update at episode ends (:class:`LevelCurriculum`), before the reset draws the next
        episode: ``tracking`` [N] mean lin-vel tracking kernel of the ending episode, ``timed_out`` [N] it
        lasted the full episode, ``fell`` [N] it ended in a fall. In place, no host sync. Off: no-op."""
        cur = self.cfg.curriculum
        if not cur.enabled:
            return
        up = timed_out & (tracking >= cur.success_ratio)
        step = torch.where(up, cur.level_step, torch.where(fell, -cur.level_step, 0.0))
        self.level.copy_((self.level + step).clamp(0.0, 1.0))

    def set_levels(self, levels: Tensor | float) -> None:
        """Hold world i at level ``levels[i]`` (or all at one level) from the next reset draw on. Refused while a
        live curriculum would move them (``curriculum.enabled`` with ``level_step > 0``)."""
        cur = self.cfg.curriculum
        if cur.enabled and cur.level_step > 0:
            raise ValueError("set_levels: the randomization curriculum is live (level_step > 0) and would move the "
                             "levels; build the env with randomization.at_level(cfg, L) or curriculum.enabled=false")
        lv = torch.as_tensor(levels, dtype=self.level.dtype, device=self.device).expand(self.num_worlds)
        if not bool(((lv >= 0) & (lv <= 1)).all()):  # setup-time check
            raise ValueError("randomization levels must lie in [0, 1]")
        self.level.copy_(lv)

    def state_dict(self) -> dict:
        return {"level": float(self.level.mean()), "levels": self.level.detach().cpu().clone()}

    def load_state_dict(self, state: dict) -> None:
        """Per-world levels when the world count matches, else every world at the saved mean (also for
        checkpoints from before the per-world levels, which hold one ``level``)."""
        if not (self.cfg.curriculum.enabled and "level" in state):
            return
        levels = state.get("levels")
        if torch.is_tensor(levels) and levels.shape == self.level.shape:
            self.level.copy_(levels.to(self.level))
        else:
            why = (f"it holds {levels.shape[0]} worlds' levels, this env has {self.num_worlds}" if torch.is_tensor(levels)
                   else "it holds one global level")
            log.warning("randomization curriculum: %s, so every world starts at the saved mean level %.3f",
                        why, float(state["level"]))
            self.level.fill_(float(state["level"]))

    def write_box_load(self, load: Tensor) -> None:
        """Put the share ``load`` [N] (0..1) of each world's carried box on its hands now (``box_load``): the paddles'
        mass and inertia (scaled with the mass, as the mass rows do) and ``body_subtreemass``, in place, once per
        policy step by :mod:`lalo.env.task_motions`. No host sync and no ``set_const`` (CUDA-graph safe): the
        physics reads mass and inertia at every step; ``body_invweight0`` keeps its startup value (unloaded), which
        only scales the contacts' softness (docs/task.md). No-op without per-world masses."""
        self.box_load.copy_(load)
        mass, inertia = self._fields["body_mass"], self._fields["body_inertia"]
        if mass is None or inertia is None:
            return
        m_hand = self._nom["body_mass"][self._hands_t]
        m = m_hand + self.hand_mass_offset + 0.5 * (self.box_mass * self.box_load)[:, None]
        if self._subtreemass is not None:  # the hands' change, added to the subtrees holding them (exact sums)
            dm = m - mass[:, self._hands_t]
            self._subtreemass.add_((dm.unsqueeze(2) * self._hand_subtrees).sum(1))
        mass[:, self._hands_t] = m
        inertia[:, self._hands_t] = self._nom["body_inertia"][self._hands_t] * (m / m_hand)[..., None]

    _PARAM_GROUPS = {
        "ground_friction": ("contact", "ground_friction"), "restitution": ("contact", "restitution"),
        "base_mass_offset": ("inertia", "base_mass_offset"), "hand_mass_offset": ("inertia", "hand_mass_offset"),
        "box_mass": ("inertia", "carried_box"),
        "base_com_offset": ("inertia", "base_com_offset"), "link_mass_scale": ("inertia", "link_mass_scaling"),
        "joint_friction": ("frictionloss", "joint_friction"), "joint_armature": ("armature", "joint_armature"),
        "kp_factor": ("actuator", "pd_factors"), "kd_factor": ("actuator", "pd_factors"),
        "torque_factor": ("actuator", "torque_scaling"), "joint_pos_offset": (None, "joint_pos_offset"),
        "action_delay": (None, "action_latency"), "obs_delay": (None, "obs_latency"),
    }

    def set_param(self, name: str, value: Tensor | float | Sequence[float]) -> None:
        """Override per-world values (effective units, broadcast to the attribute's shape) and
        write them to the model, e.g. ``set_param("ground_friction", [0.1, 3.0, ...])`` for an
        evaluation sweep; the row is written from then on even if disabled. ``restitution``
        takes e (mapped and clamped). Host-side (may sync): not for the step loop."""
        if name not in self._PARAM_GROUPS:
            known = list(self._PARAM_GROUPS)
            raise KeyError(f"unknown randomization parameter {name!r}{_suggest(name, known)}; known: {known}")
        group, row = self._PARAM_GROUPS[name]
        cur = getattr(self, name)
        v = torch.as_tensor(value, device=self.device, dtype=cur.dtype)
        if v.dim() == 1 and cur.dim() > 1 and v.shape[0] == self.num_worlds:
            v = v[:, None]
        v = v.expand_as(cur)
        if name in ("action_delay", "obs_delay") and (int(v.min()) < 0 or int(v.max()) > self.max_delay_steps):
            raise ValueError(f"randomization.{row}: delay must be in 0..{self.max_delay_steps} physics steps")
        if name == "restitution":
            z = damping_ratio_from_restitution(v, self.cfg.restitution.min_damping_ratio)
            self._assign({"contact_damping_ratio": z, "restitution": restitution_from_damping_ratio(z)})
        else:
            cur.copy_(v)
        if group is not None and any(self._fields[f] is None for f in self._writes[group]):
            raise ValueError(f"randomization.{row}: model fields {self._writes[group]} are not batched per world")
        self._active[row] = True
        if group is not None:
            self._write(group)
            if group in ("inertia", "armature"):
                self.sim.set_const()

    # -- critic / logging -----------------------------------------------------------------
    def _build_privileged_meta(self) -> None:
        legs = self.robot.joint_names[:_LEGS]
        ms = 1e-3
        items: list[tuple[str, float, float]] = [
            ("ground_friction", *_NORM["ground_friction"]), ("restitution", *_NORM["restitution"]),
            ("base_mass_offset", *_NORM["base_mass_offset"]),
            *[(f"base_com_offset_{a}", *_NORM["base_com_offset"]) for a in "xyz"],
            *[(f"hand_mass_offset_{s}", *_NORM["hand_mass_offset"]) for s in ("left", "right")],
            *[(f"kp_factor_{j}", *_NORM["pd_factors"]) for j in legs],
            *[(f"kd_factor_{j}", *_NORM["pd_factors"]) for j in legs],
            *[(f"torque_factor_{j}", *_NORM["torque_scaling"]) for j in legs],
            ("action_latency", _NORM["action_latency"][0] * ms, _NORM["action_latency"][1] * ms),
            ("obs_latency", _NORM["obs_latency"][0] * ms, _NORM["obs_latency"][1] * ms),
            *[(f"push_lin_vel_{a}", 0.0, _SPECS["push_lin_vel_xy"].range[1]) for a in "xy"],
            *[(f"push_ang_vel_{a}", 0.0, _SPECS["push_ang_vel"].range[1]) for a in "xyz"],
            ("push_active", 0.0, 1.0),
        ]
        self.privileged_names: tuple[str, ...] = tuple(i[0] for i in items)
        """Names of the :meth:`privileged` columns."""
        self._p_center = torch.tensor([i[1] for i in items], device=self.device)
        self._p_scale = torch.tensor([i[2] for i in items], device=self.device)
        self._factor_index = [(torch.tensor(self._factor_cols(f[0]), device=self.device), f[3]) for f in self._FACTORS]

    @property
    def privileged_dim(self) -> int:
        """Width of :meth:`privileged` (52; independent of the config)."""
        return len(self.privileged_names)

    def privileged_raw(self) -> Tensor:
        """[N, P] privileged parameters in physical units (latencies in seconds)."""
        L = self._leg_ids
        act = self.push_active[:, None].to(torch.float32)
        return torch.cat([
            self.ground_friction[:, None], self.restitution[:, None], self.base_mass_offset[:, None],
            self.base_com_offset, self.hand_mass_offset + 0.5 * (self.box_mass * self.box_load)[:, None],  # kg per hand
            self.kp_factor.index_select(1, L), self.kd_factor.index_select(1, L), self.torque_factor.index_select(1, L),
            (self.action_delay.to(torch.float32) * self.physics_dt)[:, None],
            (self.obs_delay.to(torch.float32) * self.physics_dt)[:, None],
            self.push_lin_vel * act, self.push_ang_vel * act, act,
        ], dim=1)

    # fall attribution (lalo-eval): name -> privileged columns (mean, or sum for the two hands)
    _FACTORS = (("ground_friction", "-", ("ground_friction",), "mean"), ("restitution", "-", ("restitution",), "mean"),
                ("base_mass_offset", "kg", ("base_mass_offset",), "mean"),
                ("base_com_offset_x", "m", ("base_com_offset_x",), "mean"),
                ("hand_mass_offset", "kg", ("hand_mass_offset_left", "hand_mass_offset_right"), "sum"),
                ("kp_factor", "-", ("kp_factor_",), "mean"), ("kd_factor", "-", ("kd_factor_",), "mean"),
                ("torque_factor", "-", ("torque_factor_",), "mean"),
                ("action_latency", "s", ("action_latency",), "mean"), ("obs_latency", "s", ("obs_latency",), "mean"))

    def factor_spec(self) -> list[tuple[str, str, float, float]]:
        """``(name, unit, lo, hi)`` of each :meth:`factors` column; [lo, hi] is Table III's range (leg
        means of the per-joint PD/torque factors; both hands' mass offsets summed)."""
        out = []
        for name, unit, _, how in self._FACTORS:
            cols = self._factor_cols(name)
            c, h = float(self._p_center[cols[0]]), float(self._p_scale[cols[0]])
            k = len(cols) if how == "sum" else 1
            out.append((name, unit, k * (c - h), k * (c + h)))
        return out

    def _factor_cols(self, name: str) -> list[int]:
        _, _, keys, _ = next(f for f in self._FACTORS if f[0] == name)
        return [i for i, n in enumerate(self.privileged_names)
                if any(n == k or (k.endswith("_") and n.startswith(k)) for k in keys)]

    def factors(self) -> Tensor:
        """[N, F] each world's current randomization draws condensed to :meth:`factor_spec`'s columns
        (physical units), for attributing falls to table rows. No host sync."""
        raw = self.privileged_raw()
        return torch.stack([raw.index_select(1, i).sum(1) if how == "sum" else raw.index_select(1, i).mean(1)
                            for i, how in self._factor_index], dim=1)

    def privileged(self) -> Tensor:
        """[N, privileged_dim] normalized randomization parameters for the critic:
        (v - c) / h with c, h the centre and half-width of the Table III range (fixed, not the
        configured range); push velocities are those of the last push while ``push_active``."""
        return (self.privileged_raw() - self._p_center) / self._p_scale

    def log_stats(self) -> dict[str, Tensor]:
        """Scalar tensors for ``extras["log"]`` (no host sync)."""
        ms = 1e3 * self.physics_dt
        return {
            "randomization/ground_friction": self.ground_friction.mean(),
            "randomization/restitution": self.restitution.mean(),
            "randomization/base_mass_offset_kg": self.base_mass_offset.mean(),
            "randomization/hand_mass_offset_kg": self.hand_mass_offset.mean(),
            "randomization/box_mass_kg": self.box_mass.mean(),
            "randomization/box_held_kg": (self.box_mass * self.box_load).mean(),
            "randomization/kp_factor": self.kp_factor.mean(),
            "randomization/kd_factor": self.kd_factor.mean(),
            "randomization/torque_factor": self.torque_factor.mean(),
            "randomization/action_delay_ms": self.action_delay.to(torch.float32).mean() * ms,
            "randomization/obs_delay_ms": self.obs_delay.to(torch.float32).mean() * ms,
            "randomization/pushes": self.num_pushes.clone(),
            "randomization/push_active": self.push_active.to(torch.float32).mean(),
            "Curriculum/randomization_level": self.level.mean(),
            "Curriculum/randomization_full_fraction": (self.level >= 1.0).to(torch.float32).mean(),
        }
