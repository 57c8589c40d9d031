"""The observation frames, each declared once: named fields (name, size, unit, source) in column order.

``policy`` is the actor's frame (Table I without the estimator outputs); ``critic`` is the privileged,
noise- and latency-free frame of the asymmetric critic; ``successor`` is the ``critic`` frame of the state a
step reached (before resets), the estimator's target-encoder input (§III-C); ``est_target`` holds the
estimator's regression labels, a contiguous span of the ``critic`` frame. :class:`lalo.env.env.LaloEnv`
assembles its groups from these declarations (``env.frames``), every consumer reads columns by name
(:meth:`FrameLayout.slice`, :meth:`FrameLayout.index`), and ``policy.json`` carries them (``frame_layouts``) so
an outside deployer builds the observation by name. Torch-free, like :mod:`lalo.policy_json`.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["EST_TARGET_LAYOUT", "POLICY_DIM", "POLICY_LAYOUT", "Field", "FrameLayout", "frame_layouts",
           "policy_layout", "privileged_layout"]


@dataclasses.dataclass(frozen=True)
class Field:
    """``size`` consecutive columns of a frame: what they are (``unit``) and where they come from (``source``).

    ``columns`` names the single columns where a name per column matters (the randomization parameters)."""

    name: str
    size: int
    unit: str
    source: str
    columns: tuple[str, ...] = ()
    prescaled: bool = False
    """Already in [-1, 1] by construction: the empirical normalizers of the critic and the estimator's target pass
    it through (``agent.critic.raw_prescaled_fields``; :mod:`lalo.learning.normalization`)."""

    def __post_init__(self) -> None:
        if self.size <= 0:
            raise ValueError(f"frame field {self.name!r}: size must be positive, got {self.size}")
        if self.columns and len(self.columns) != self.size:
            raise ValueError(f"frame field {self.name!r}: {len(self.columns)} column names for size {self.size}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "size": self.size, "unit": self.unit, "source": self.source}
        if self.columns:
            out["columns"] = list(self.columns)
        return out


@dataclasses.dataclass(frozen=True)
class FrameLayout:
    """A frame's fields in column order; column ranges are looked up by field name."""

    name: str
    fields: tuple[Field, ...]

    def __post_init__(self) -> None:
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"frame {self.name!r} lists a field twice: {names}")

    @property
    def dim(self) -> int:
        return sum(f.size for f in self.fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"frame {self.name!r} has no field {name!r}; its fields are {list(self.names)}")

    def slice(self, name: str) -> slice:
        """The columns of field ``name``."""
        start = 0
        for f in self.fields:
            if f.name == name:
                return slice(start, start + f.size)
            start += f.size
        raise KeyError(f"frame {self.name!r} has no field {name!r}; its fields are {list(self.names)}")

    def index(self, name: str, column: int = 0) -> int:
        """The column ``column`` (0-based, within the field) of field ``name``."""
        s = self.slice(name)
        if not 0 <= column < s.stop - s.start:
            raise IndexError(f"frame {self.name!r}: field {name!r} has {s.stop - s.start} columns, asked for {column}")
        return s.start + column

    def span(self, names: Sequence[str]) -> slice:
        """The one contiguous column range of the fields ``names``, which must be adjacent and in this order."""
        slices = [self.slice(n) for n in names]
        if any(a.stop != b.start for a, b in zip(slices, slices[1:])):
            raise ValueError(f"frame {self.name!r}: fields {list(names)} are not adjacent in this order")
        return slice(slices[0].start, slices[-1].stop)

    def ordered(self, parts: Mapping[str, Any]) -> list[Any]:
        """``parts`` (field name -> array [..., size]) in column order, for one concatenation along the last axis.

        Raises naming the missing / unknown fields, or the field whose width is wrong."""
        missing = [n for n in self.names if n not in parts]
        unknown = [n for n in parts if n not in self.names]
        if missing or unknown:
            raise KeyError(f"frame {self.name!r}: missing fields {missing}, unknown fields {unknown}")
        for f in self.fields:
            if parts[f.name].shape[-1] != f.size:
                raise ValueError(f"frame {self.name!r}: field {f.name!r} has {parts[f.name].shape[-1]} columns, "
                                 f"expected {f.size}")
        return [parts[n] for n in self.names]

    def to_json(self) -> list[dict[str, Any]]:
        return [f.to_json() for f in self.fields]


def policy_layout(num_joints: int = 27, num_actions: int = 12) -> FrameLayout:
    """The actor's frame (Table I without the estimator outputs; docs/environment.md). Noisy, with latency."""
    return FrameLayout("policy", (
        Field("phase", 2, "-", "(sin 2 pi phi, cos 2 pi phi) of the gait clock; (0, 0) in the stand modes"),
        Field("projected_gravity", 3, "-", "R_pelvis^T (0, 0, -1) from the pelvis orientation"),
        Field("ang_vel", 3, "rad/s", "pelvis angular velocity, pelvis frame"),
        Field("joint_pos", num_joints, "rad", "joint positions - default_joint_pos, joint_names order"),
        Field("joint_vel", num_joints, "rad/s", "joint velocities, joint_names order"),
        Field("command", 4, "m/s, m/s, rad/s, m", "command [v_x*, v_y*, w_z*, z_b*]"),
        Field("last_actions", num_actions, "-", "previous policy outputs, clipped to +-action_clip"),
    ))


_LIN_VEL = Field("lin_vel", 3, "m/s", "true pelvis linear velocity, pelvis frame")
_HEIGHT = Field("height", 1, "m", "true base height z_b: pelvis z minus the lowest sole (reset pose after a reset)")
EST_TARGET_LAYOUT = FrameLayout("est_target", (_LIN_VEL, _HEIGHT))
"""The estimator's labels [v_b (3), z_b (1)] (the ``est_target`` group): adjacent ``critic`` fields."""


def privileged_layout(policy: FrameLayout, randomization_columns: Sequence[str], name: str = "critic") -> FrameLayout:
    """The privileged frame: the policy frame without noise and latency, then the true state and the
    randomization parameters (``Randomizer.privileged_names``, normalized to the Table III ranges)."""
    clean = tuple(dataclasses.replace(f, source=f"{f.source} (no noise, no latency)") for f in policy.fields)
    return FrameLayout(name, (
        *clean,
        *EST_TARGET_LAYOUT.fields,
        Field("foot_contact", 2, "0/1", "foot contact flags F_z > 5 N, left and right (0 after a reset)"),
        Field("foot_force", 2, "500 N", "foot normal forces F_z / 500 N, left and right (0 after a reset)"),
        Field("randomization", len(randomization_columns), "-",
              "Table III parameters (v - c) / h, c and h the centre and half-width of the range",
              tuple(randomization_columns), prescaled=True),
        Field("rho", 1, "-", "upper-body curriculum intensity rho", prescaled=True),
    ))


def frame_layouts(num_joints: int, num_actions: int, randomization_columns: Sequence[str]) -> dict[str, FrameLayout]:
    """The env's frames by observation group: ``policy``, ``critic``, ``successor``, ``est_target``."""
    policy = policy_layout(num_joints, num_actions)
    critic = privileged_layout(policy, randomization_columns)
    return {"policy": policy, "critic": critic, "successor": dataclasses.replace(critic, name="successor"),
            "est_target": EST_TARGET_LAYOUT}


POLICY_LAYOUT = policy_layout()
"""The policy frame of the 27-DoF humanoid with 12 leg actions."""
POLICY_DIM = POLICY_LAYOUT.dim
