"""Domain randomization of Table III ("Overview of Domain Randomization", paper §III-C-3): the config.

One :class:`~lalo.env.randomization_rows.TableRow` declaration per Table III row
(:mod:`lalo.env.randomization_table`: what it samples, how it scales with the curriculum level, which model
field or runtime buffer it writes, its critic columns and log keys), one generic sampler and writer over them
(:class:`~lalo.env.randomizer.Randomizer`), and here the config: :class:`RandomizationConfig`, whose row
fields come from the declarations (YAML: ``conf/randomization/lalo.yaml``, ``none.yaml``).

Operators: ``absolute`` (Table III "--": the sample *is* the value), ``additive`` (nominal + sample),
``scaling`` (nominal * sample). Model fields are always rebuilt from the nominal model (never compounding).
The curriculum (``curriculum.enabled``, not in the paper): a per-world level ℓ_i in [0, 1] blends the
per-episode and push rows from nominal to the table (:class:`LevelCurriculum`); ℓ = 1 when off.
Interpretations: ``docs/randomization.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from lalo.env.randomization_rows import (
    FactorRow,
    RestitutionRow,
    Row,
    TableRow,
    damping_ratio_from_restitution,
    parse_bool,
    parse_dataclass,
    parse_num,
    parse_range,
    restitution_from_damping_ratio,
    suggest,
)
from lalo.env.randomization_table import EXTRA_ROWS, TABLE_III, CarriedBox
from lalo.paths import conf_dir

if TYPE_CHECKING:
    from lalo.env.randomizer import Randomizer

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "NOMINAL_CONFIG_PATH",
    "CarriedBox",
    "FactorRow",
    "LevelCurriculum",
    "PushConfig",
    "RandomizationConfig",
    "Randomizer",
    "RestitutionRow",
    "Row",
    "ROW_NAMES",
    "TableRow",
    "at_full_table",
    "at_level",
    "damping_ratio_from_restitution",
    "load_config",
    "restitution_from_damping_ratio",
]

DEFAULT_CONFIG_PATH = conf_dir() / "randomization" / "lalo.yaml"
"""Table III as YAML (``conf/randomization/lalo.yaml``)."""
NOMINAL_CONFIG_PATH = DEFAULT_CONFIG_PATH.with_name("none.yaml")
"""The nominal model, every row off (``conf/randomization/none.yaml``)."""

ROW_NAMES: tuple[str, ...] = tuple(r.name for r in TABLE_III)
"""Config rows in Table III order."""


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
class _Settings:
    """The settings that are not rows; :func:`config_class` adds one field per row declaration."""

    TABLE: ClassVar[tuple[TableRow, ...]] = ()
    """The row declarations of this config class, in drawing order."""

    enabled: bool = True
    max_latency_ms: float = 50.0
    curriculum: LevelCurriculum = field(default_factory=LevelCurriculum)
    pushes: PushConfig = field(default_factory=PushConfig)

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> Any:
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
        rows = {r.name: r for r in cls.TABLE}
        top = ("enabled", "max_latency_ms", "curriculum", "pushes", *rows)
        for key, val in d.items():
            key = str(key)
            if key not in top:
                names = ", ".join(r for r in rows if r in ROW_NAMES)
                raise ValueError(f"randomization: unknown row {key!r}{suggest(key, top)}; rows: {names}")
            if key == "enabled":
                cfg.enabled = parse_bool(val, "randomization.enabled")
            elif key == "max_latency_ms":
                cfg.max_latency_ms = parse_num(val, "randomization.max_latency_ms")
            elif key == "pushes":
                cfg.pushes = parse_dataclass(PushConfig(), val, "randomization.pushes")
            elif key == "curriculum":
                cfg.curriculum = parse_dataclass(LevelCurriculum(), val, "randomization.curriculum")
            else:
                setattr(cfg, key, parse_dataclass(rows[key].default_config(), val, f"randomization.{key}"))
        cfg.validate()
        return cfg

    @classmethod
    def from_yaml(cls, path: str | Path = DEFAULT_CONFIG_PATH) -> Any:
        return cls.from_dict(load_config(path))

    @classmethod
    def disabled(cls) -> Any:
        """Everything off: nominal model, factors 1, offsets 0, zero latency, no pushes."""
        cfg = cls()
        for row in cls.TABLE:
            getattr(cfg, row.name).enabled = False
        cfg.pushes.enabled = False
        return cfg

    @classmethod
    def with_rows(cls, *rows: TableRow) -> type:
        """A config class with ``rows`` declared after this class's rows (e.g. a test-local row); the global
        Table III is untouched. ``Randomizer`` runs the rows of its config's class."""
        return config_class((*cls.TABLE, *rows), base=cls, name="_".join((cls.__name__, *(r.name for r in rows))))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def rows(self) -> dict[str, Any]:
        """The Table III rows' settings by name (``ROW_NAMES`` order)."""
        return {r.name: getattr(self, r.name) for r in self.TABLE if r.name in ROW_NAMES}

    def is_on(self, name: str) -> bool:
        """Whether row ``name`` (or ``"pushes"``) is active (master switch included)."""
        if not self.enabled:
            return False
        if name == "pushes":
            return self.pushes.enabled
        return getattr(self, name).enabled

    # -- validation -------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the row for any invalid setting."""
        if not math.isfinite(self.max_latency_ms) or self.max_latency_ms < 0:
            raise ValueError(f"randomization.max_latency_ms must be >= 0, got {self.max_latency_ms}")
        for row in self.TABLE:
            row.validate(getattr(self, row.name), f"randomization.{row.name}", self.max_latency_ms)
        cur = self.curriculum
        for k in ("level_init", "level_step", "success_ratio"):
            v = getattr(cur, k)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"randomization.curriculum.{k} must be in [0, 1], got {v}")
        p = self.pushes
        lo, hi = parse_range(p.interval_s, "randomization.pushes.interval_s")
        p.interval_s = (lo, hi)
        if lo <= 0:
            raise ValueError(f"randomization.pushes.interval_s must be > 0 s, got {[lo, hi]}")
        if not math.isfinite(p.active_s) or p.active_s < 0:
            raise ValueError(f"randomization.pushes.active_s must be >= 0, got {p.active_s}")


def config_class(table: Sequence[TableRow], base: type = _Settings, name: str = "RandomizationConfig") -> type:
    """A config dataclass with one field per row of ``table`` (its default: the row's ``config``)."""
    names = [r.name for r in table]
    if len(set(names)) != len(names):
        raise ValueError(f"randomization: row names repeat: {names}")
    have = {f.name for f in dataclasses.fields(base)}
    fields = [(r.name, type(r.config), field(default_factory=r.default_config)) for r in table if r.name not in have]
    doc = ("Table III as a config (defaults = the table): the settings of every row declaration, plus the master "
           "``enabled``, ``max_latency_ms`` (the env's delay buffers: ``Randomizer.max_delay_steps``), "
           "``curriculum`` and ``pushes``. Build with :meth:`from_dict`.")
    cls = dataclasses.make_dataclass(name, fields, bases=(base,), namespace={"TABLE": tuple(table), "__doc__": doc})
    cls.__module__ = __name__
    return cls


RandomizationConfig = config_class((*TABLE_III, *EXTRA_ROWS))
"""Table III as a config (:func:`config_class` of the row declarations; defaults = the table)."""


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


def _plain(d: Any) -> Any:
    try:  # OmegaConf DictConfig / ListConfig from Hydra
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(d, (DictConfig, ListConfig)):
            return OmegaConf.to_container(d, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return d


def __getattr__(name: str) -> Any:  # the Randomizer imports this module: import it on first use
    if name == "Randomizer":
        from lalo.env.randomizer import Randomizer

        return Randomizer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
