"""What a randomization row is: :class:`TableRow`, one declaration per Table III row (paper §III-C-3).

A row declares everything about itself in one place (like mjlab's ``EventTermCfg``, one object per term;
the sampling and writing as short functions, like MuJoCo Playground's randomize functions):

* ``name``, ``title`` and ``config``: its key in ``conf/randomization/*.yaml``, its Table III name and its
  default settings (:class:`Row`: range, unit, operator, when it is sampled), ``operators`` / ``timings``
  allowed and ``limits`` (physical checks of the configured range, named errors);
* ``state``: the per-world tensors it owns (:class:`State`, attributes of the ``Randomizer``, e.g.
  ``ground_friction [N]``), kept as *effective* physical values, updated in place;
* ``draw(d)``: new values for all worlds from the draw context :class:`Draw` (its uniform / integer
  samples, and ``d.at_level`` for how the value scales with the curriculum level ℓ);
* ``writes`` and ``write(w, rz)``: the model :data:`TARGETS` it edits (each rebuilt from the nominal model
  before the rows write, never compounded; a row may declare a new one in ``targets``); rows whose values
  are runtime buffers read by the env (joint offsets, latencies) write nothing; push rows ``kick`` the base
  velocity instead;
* ``privileged``: its critic columns (:class:`Columns`: names, value, normalization, position in the
  shipped layout), ``factors`` (:class:`Factor`, for lalo-eval's fall attribution) and ``log`` keys.

The generic sampler and writer that run the declarations are :class:`lalo.env.randomizer.Randomizer`; the
declarations of Table III are :mod:`lalo.env.randomization_table`.
"""
from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor

from lalo.config_checks import did_you_mean, is_number, yaml_float_hint

if TYPE_CHECKING:
    from lalo.env.randomizer import Randomizer

__all__ = ["Columns", "Draw", "Factor", "FactorRow", "RestitutionRow", "Row", "State", "TableRow", "Target",
           "TARGETS", "damping_ratio_from_restitution", "restitution_from_damping_ratio"]

OPERATORS = ("absolute", "additive", "scaling")
ABSOLUTE, ADDITIVE, SCALING = ("absolute",), ("additive",), ("scaling",)
STARTUP, STARTUP_OR_RESET, RESET_OR_STARTUP, INTERVAL = ("startup",), ("startup", "reset"), ("reset", "startup"), \
    ("interval",)


# ------------------------------------------------------------------------------------------ row settings
@dataclass
class Row:
    """One Table III row's settings: ``range: [lo, hi]`` of the sampled value, and how it is applied."""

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


# ------------------------------------------------------------------------------------------ parts of a row
@dataclass(frozen=True)
class State:
    """A per-world tensor of a row: shape ``[N, *shape]`` (entries ``"joints"``, ``"links"`` or ints), filled
    with ``init`` (a number, or a function of the randomizer giving the nominal values) before any draw."""

    shape: tuple[int | str, ...] = ()
    init: float | Callable[[Randomizer], Tensor] = 0.0
    dtype: torch.dtype = torch.float32
    settable: bool = True  # Randomizer.set_param may override it (evaluation sweeps)


@dataclass(frozen=True)
class Columns:
    """Critic (privileged) columns of a row. ``value(rz)`` gives [N, len(names)] in physical units; the critic
    sees ``(v - c) / h``. ``norm``: ``"range"`` (c, h = centre and half-width of the row's *Table III* range,
    whatever the config, so one critic fits every config), ``"magnitude"`` (c = 0, h = hi) or ``(c, h)``;
    both times ``unit_scale`` (1e-3: ms -> s). ``at``: the first column in the privileged vector (the
    shipped policies' layout, checked to be contiguous); ``None`` appends after the declared ones."""

    names: tuple[str, ...] | Callable[[Any], tuple[str, ...]]  # or a function of the robot
    value: Callable[[Randomizer], Tensor]
    at: int | None = None
    norm: str | tuple[float, float] = "range"
    unit_scale: float = 1.0


@dataclass(frozen=True)
class Factor:
    """A column of ``Randomizer.factors()`` (fall attribution): the mean (or ``"sum"``) of the privileged
    columns named ``columns`` (a name ending in ``_`` selects every column it prefixes)."""

    name: str
    unit: str
    columns: tuple[str, ...]
    how: str = "mean"


@dataclass(frozen=True)
class Target:
    """A model quantity rows write, rebuilt from the nominal model at every write (never compounded):
    ``start(rz)`` gives the working tensors the rows' ``write`` edit, ``finish(rz, w)`` the model fields they
    become. ``set_const``: derived fields (subtree mass, invweight) must be recomputed afterwards."""

    fields: tuple[str, ...]
    start: Callable[[Randomizer], dict[str, Tensor]]
    finish: Callable[[Randomizer, dict[str, Tensor]], dict[str, Tensor]]
    set_const: bool = False


def _nominal(*fields: str) -> Callable[[Randomizer], dict[str, Tensor]]:
    return lambda rz: {f: rz.nominal(f) for f in fields}


def _same(rz: Randomizer, w: dict[str, Tensor]) -> dict[str, Tensor]:
    return w


def _body_mass(rz: Randomizer, w: dict[str, Tensor]) -> dict[str, Tensor]:
    s = w["body_mass_scale"]  # inertia scales with the mass: same radius of gyration
    return {"body_mass": rz._nom["body_mass"] * s, "body_inertia": rz._nom["body_inertia"] * s[..., None]}


def _actuator_gains(rz: Randomizer, w: dict[str, Tensor]) -> dict[str, Tensor]:
    """MuJoCo position actuator: gainprm[0] = kp, biasprm[1] = -kp, biasprm[2] = -kd."""
    g, b = rz.nominal("actuator_gainprm"), rz.nominal("actuator_biasprm")
    g[:, rz._acts, 0] = w["kp"]
    b[:, rz._acts, 1] = -w["kp"]
    b[:, rz._acts, 2] = -w["kd"]
    return {"actuator_gainprm": g, "actuator_biasprm": b}


TARGETS: dict[str, Target] = {
    "geom_friction": Target(("geom_friction",), _nominal("geom_friction"), _same),
    "geom_solref": Target(("geom_solref",), _nominal("geom_solref"), _same),
    "body_mass": Target(("body_mass", "body_inertia"),
                        lambda rz: {"body_mass_scale": torch.ones(rz.num_worlds, rz.sim.mjm.nbody, device=rz.device)},
                        _body_mass, set_const=True),
    "body_ipos": Target(("body_ipos",), _nominal("body_ipos"), _same, set_const=True),
    "dof_frictionloss": Target(("dof_frictionloss",), _nominal("dof_frictionloss"), _same),
    "dof_armature": Target(("dof_armature",), _nominal("dof_armature"), _same, set_const=True),
    "actuator": Target(("actuator_gainprm", "actuator_biasprm"),
                       lambda rz: {"kp": rz._kp.expand(rz.num_worlds, -1).clone(),
                                   "kd": rz._kd.expand(rz.num_worlds, -1).clone()}, _actuator_gains),
}
"""The model quantities rows write, by name (a row's ``writes``)."""


# ------------------------------------------------------------------------------------------ the draw context
class Draw:
    """What a row's ``draw`` samples with: its settings ``row``, the randomizer ``rz`` (model, generator,
    levels) and ``n`` worlds. Every sample comes from ``rz.gen``, in the order the rows call these."""

    def __init__(self, rz: Randomizer, row: Any) -> None:
        self.rz, self.row, self.n = rz, row, rz.num_worlds

    def uniform(self, *shape: int, lo: float | None = None, hi: float | None = None) -> Tensor:
        """U[lo, hi] (default: the row's range) of shape ``[N, *shape]``."""
        lo, hi = (self.row.lo if lo is None else lo), (self.row.hi if hi is None else hi)
        return lo + (hi - lo) * torch.rand((self.n, *shape), generator=self.rz.gen, device=self.rz.device)

    def randint(self, lo: int, hi: int) -> Tensor:
        """Integers uniform in lo..hi (inclusive), [N]."""
        return torch.randint(lo, hi + 1, (self.n,), generator=self.rz.gen, device=self.rz.device)

    def randn(self, *shape: int) -> Tensor:
        return torch.randn((self.n, *shape), generator=self.rz.gen, device=self.rz.device)

    def at_level(self, v: Tensor, nominal: float) -> Tensor:
        """The curriculum blend ``nominal + ℓ_i (v - nominal)`` per world (:class:`LevelCurriculum`; ℓ = 1: v).
        Integer values (latency steps) are rounded to whole steps."""
        lv = self.rz.level.view(self.n, *([1] * (v.dim() - 1)))
        if not v.dtype.is_floating_point:
            return nominal + torch.round(lv * (v - nominal)).long()
        return lv * v if nominal == 0.0 else nominal + lv * (v - nominal)


# ------------------------------------------------------------------------------------------ the row
class TableRow(abc.ABC):
    """One randomization row, declared once (subclass it; see the module docstring). Instances are stateless:
    the per-world values live in the ``Randomizer`` (attributes named by ``state``)."""

    name: ClassVar[str]
    title: ClassVar[str]                       # the row's name in Table III ("(ours)" if not in the paper)
    config: ClassVar[Any]                      # default settings (a Row; copied per config)
    operators: ClassVar[tuple[str, ...]] = ABSOLUTE
    timings: ClassVar[tuple[str, ...]] = STARTUP
    state: ClassVar[Mapping[str, State]] = {}
    writes: ClassVar[tuple[str, ...]] = ()     # keys of TARGETS or of ``targets``
    targets: ClassVar[Mapping[str, Target]] = {}  # model quantities only this row writes (new fields)
    write_when_off: ClassVar[bool] = True      # False: an inactive row leaves the nominal model field as is
    privileged: ClassVar[tuple[Columns, ...]] = ()
    factors: ClassVar[tuple[Factor, ...]] = ()
    log: ClassVar[Mapping[str, Callable[[Randomizer], Tensor]]] = {}  # "randomization/<key>" -> scalar

    # -- settings ------------------------------------------------------------------------------------
    def default_config(self) -> Any:
        """A fresh copy of the default settings (Table III)."""
        return dataclasses.replace(self.config)

    def sampled(self, row: Any) -> str:
        """When the row is drawn under settings ``row``: startup, reset or interval."""
        return row.sampled

    def validate(self, row: Any, where: str, max_latency_ms: float) -> None:
        """Raise ``ValueError`` naming ``where`` for invalid settings; normalizes ``row.range``."""
        if not isinstance(row, type(self.config)):
            raise ValueError(f"{where}: expected a {type(self.config).__name__}, got {type(row).__name__}")
        lo, hi = parse_range(row.range, where)
        row.range = (lo, hi)
        if row.operator not in self.operators:
            raise ValueError(f"{where}: operator {row.operator!r} not supported; allowed: {list(self.operators)}")
        if row.sampled not in self.timings:
            raise ValueError(f"{where}: sampled {row.sampled!r} not supported; allowed: {list(self.timings)}")
        if row.unit != self.config.unit:
            raise ValueError(f"{where}: unit is {self.config.unit!r} (Table III), got {row.unit!r}")

        def need(cond: bool, what: str) -> None:
            if not cond:
                raise ValueError(f"{where}: range {[lo, hi]} {what}")

        self.limits(need, row, max_latency_ms)

    def limits(self, need: Callable[[bool, str], None], row: Any, max_latency_ms: float) -> None:
        """Physical checks of the configured range: ``need(condition, "what is wrong")``."""

    def check_model(self, rz: Randomizer, row: Any) -> None:
        """Checks that need the model (called when the row is on); raise ``ValueError`` naming the row."""

    # -- values --------------------------------------------------------------------------------------
    @abc.abstractmethod
    def draw(self, d: Draw) -> dict[str, Tensor]:
        """New effective values for all worlds: ``{state name: tensor}`` (every row declares it)."""

    def write(self, w: dict[str, Tensor], rz: Randomizer) -> None:
        """Edit the working tensors ``w`` of :data:`TARGETS` named in ``writes`` from the row's state."""

    def kick(self, rz: Randomizer, values: dict[str, Tensor], fire: Tensor) -> None:
        """Interval rows: apply the drawn ``values`` to the worlds where ``fire`` [N] bool (no host sync)."""

    def set_value(self, rz: Randomizer, name: str, value: Tensor) -> None:
        """``Randomizer.set_param``: store ``value`` (broadcast to the state's shape) into state ``name``."""
        getattr(rz, name).copy_(value)


# ------------------------------------------------------------------------------------------ restitution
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


# ------------------------------------------------------------------------------------------ config parsing
suggest = did_you_mean  # the one did-you-mean hint of lalo.config_checks


def parse_num(v: Any, where: str) -> float:
    if not is_number(v) or not math.isfinite(float(v)):
        raise ValueError(f"{where}: expected a finite number, got {v!r}{yaml_float_hint(v)}")
    return float(v)


def parse_bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"{where}: expected true/false, got {v!r}")
    return v


def parse_range(v: Any, where: str) -> tuple[float, float]:
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) or len(v) != 2:
        raise ValueError(f"{where}: range must be [lo, hi], got {v!r}")
    lo, hi = parse_num(v[0], f"{where}.range[0]"), parse_num(v[1], f"{where}.range[1]")
    if lo > hi:
        raise ValueError(f"{where}: range lo {lo} > hi {hi}")
    return lo, hi


def parse_dataclass(obj: Any, val: Any, where: str) -> Any:
    """Set the fields of dataclass ``obj`` from mapping ``val``, type-checked against the current values."""
    if not isinstance(val, Mapping):
        raise ValueError(f"{where}: expected a mapping of settings, got {val!r}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for k, v in val.items():
        k = str(k)
        if k not in fields:
            raise ValueError(f"{where}: unknown key {k!r}{suggest(k, list(fields))}; allowed: {list(fields)}")
        cur = getattr(obj, k)
        if isinstance(cur, bool):
            v = parse_bool(v, f"{where}.{k}")
        elif isinstance(cur, tuple):
            v = parse_range(v, f"{where}.{k}")
        elif isinstance(cur, float):
            v = parse_num(v, f"{where}.{k}")
        elif isinstance(cur, str):
            if not isinstance(v, str):
                raise ValueError(f"{where}.{k}: expected a string, got {v!r}")
            if k == "unit" and v == "--":
                v = "-"
        setattr(obj, k, v)
    return obj
