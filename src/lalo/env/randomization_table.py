"""Table III of the LALO paper ("Overview of Domain Randomization", §III-C-3), one :class:`TableRow` per row in
the table's order, plus the carried box (ours). Interpretations: ``docs/randomization.md``.

Adding a row: declare it here (a subclass of :class:`TableRow`: settings, state, draw, write, critic columns,
log keys; see ``docs/randomization.md``), add it to :data:`TABLE_III` (or :data:`EXTRA_ROWS` for rows that are
not in the paper), give it a YAML entry in ``conf/randomization/lalo.yaml`` and ``none.yaml``, and a test.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from lalo.env.randomization_rows import (
    ABSOLUTE,
    ADDITIVE,
    INTERVAL,
    OPERATORS,
    RESET_OR_STARTUP,
    SCALING,
    STARTUP_OR_RESET,
    Columns,
    Draw,
    Factor,
    FactorRow,
    RestitutionRow,
    Row,
    State,
    TableRow,
    damping_ratio_from_restitution,
    parse_range,
    restitution_from_damping_ratio,
)

if TYPE_CHECKING:
    from lalo.env.randomizer import Randomizer

__all__ = ["EXTRA_ROWS", "PUSH_ACTIVE", "TABLE_III", "CarriedBox"]

LEGS = 12  # the critic sees the PD and torque factors of the 12 leg joints


def _legs(prefix: str):
    return lambda robot: tuple(f"{prefix}_{j}" for j in robot.joint_names[:LEGS])


def _mean(attr: str):
    return lambda rz: getattr(rz, attr).mean()


class GroundFriction(TableRow):
    """Slide friction μ of the floor *and* of every robot geom that can touch it: MuJoCo takes the max of a pair,
    so the contact friction is μ (``operator: scaling``: μ = the nominal contact friction × sample)."""

    name, title = "ground_friction", "Ground Friction"
    config = Row(range=(0.1, 3.0), unit="-", operator="absolute", sampled="startup")
    operators, timings = ABSOLUTE + SCALING, STARTUP_OR_RESET
    state = {"ground_friction": State(init=lambda rz: torch.tensor(rz._mu_nom))}
    writes, write_when_off = ("geom_friction",), False
    privileged = (Columns(("ground_friction",), lambda rz: rz.ground_friction[:, None], at=0),)
    factors = (Factor("ground_friction", "-", ("ground_friction",)),)
    log = {"ground_friction": _mean("ground_friction")}

    def limits(self, need, row, max_latency_ms):
        need(row.lo >= 0, "must be >= 0 (negative friction)")

    def draw(self, d: Draw) -> dict[str, Tensor]:
        v = d.uniform()
        return {"ground_friction": v * d.rz._mu_nom if d.row.operator == "scaling" else v}

    def write(self, w, rz):
        w["geom_friction"][:, rz._cg, 0] = rz.ground_friction[:, None]


class Restitution(TableRow):
    """Restitution e of the same contact geoms. MuJoCo contacts are soft: e sets the contact damping ratio
    ζ = -ln e / sqrt(π² + ln² e) (``geom_solref[..., 1]``), clamped to ``min_damping_ratio`` for stability at
    dt = 2 ms; ``restitution`` holds the effective (clamped) e, ``contact_damping_ratio`` ζ."""

    name, title = "restitution", "Restitution Coefficient"
    config = RestitutionRow(range=(0.0, 1.0), unit="-", operator="absolute", sampled="startup")
    operators, timings = ABSOLUTE, STARTUP_OR_RESET
    state = {"contact_damping_ratio": State(init=lambda rz: torch.tensor(rz._zeta_nom), settable=False),
             "restitution": State(init=lambda rz: restitution_from_damping_ratio(torch.tensor(rz._zeta_nom)))}
    writes, write_when_off = ("geom_solref",), False
    privileged = (Columns(("restitution",), lambda rz: rz.restitution[:, None], at=1),)
    factors = (Factor("restitution", "-", ("restitution",)),)
    log = {"restitution": _mean("restitution")}

    def limits(self, need, row, max_latency_ms):
        need(row.lo >= 0 and row.hi <= 1, "must lie in [0, 1]")
        z = row.min_damping_ratio
        if not (isinstance(z, (int, float)) and 0 < z <= 1):
            raise ValueError(f"randomization.{self.name}: min_damping_ratio must be in (0, 1], got {z!r}")

    def check_model(self, rz, row):
        if (rz.sim.mjm.geom_solref[rz._contact_geoms_np, 0] <= 0).any():
            raise ValueError("randomization.restitution: needs positive solref (time constant) on the contact geoms")

    def _from_e(self, rz: Randomizer, e: Tensor) -> dict[str, Tensor]:
        z = damping_ratio_from_restitution(e, rz.cfg.restitution.min_damping_ratio)
        return {"contact_damping_ratio": z, "restitution": restitution_from_damping_ratio(z)}

    def draw(self, d):
        return self._from_e(d.rz, d.uniform())

    def write(self, w, rz):
        w["geom_solref"][:, rz._cg, 1] = rz.contact_damping_ratio[:, None]

    def set_value(self, rz, name, value):  # set_param("restitution", e): mapped and clamped like a draw
        rz._assign(self._from_e(rz, value))


class PushLinVel(TableRow):
    """By the push timer: U[lo, hi] per axis added to the base's world-frame linear velocity (qvel[0:2])."""

    name, title = "push_lin_vel_xy", "External Push Velocity (XY)"
    config = Row(range=(-0.5, 0.5), unit="m/s", operator="additive", sampled="interval")
    operators, timings = ADDITIVE, INTERVAL
    state = {"push_lin_vel": State((2,), settable=False)}  # the last push, m/s
    privileged = (Columns(("push_lin_vel_x", "push_lin_vel_y"), lambda rz: rz.push_lin_vel * rz.push_on[:, None],
                          at=46, norm="magnitude"),)

    def draw(self, d):
        return {"push_lin_vel": d.at_level(d.uniform(2), 0.0)}

    def kick(self, rz, values, fire):
        a, q, f = rz._vadr, rz.sim.qvel, fire[:, None]
        q[:, a:a + 2].copy_(torch.where(f, q[:, a:a + 2] + values["push_lin_vel"], q[:, a:a + 2]))


class PushAngVel(TableRow):
    """By the push timer: magnitude U[lo, hi] about a uniformly random axis, added to the base's body-frame
    angular velocity (qvel[3:6])."""

    name, title = "push_ang_vel", "External Push Angular Velocity"
    config = Row(range=(0.0, 0.6), unit="rad/s", operator="additive", sampled="interval")
    operators, timings = ADDITIVE, INTERVAL
    state = {"push_ang_vel": State((3,), settable=False)}  # the last push, rad/s
    privileged = (Columns(tuple(f"push_ang_vel_{a}" for a in "xyz"), lambda rz: rz.push_ang_vel * rz.push_on[:, None],
                          at=48, norm="magnitude"),)

    def limits(self, need, row, max_latency_ms):
        need(row.lo >= 0, "is a magnitude and must be >= 0")

    def draw(self, d):
        axis = d.randn(3)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return {"push_ang_vel": axis * d.at_level(d.uniform(1), 0.0)}

    def kick(self, rz, values, fire):
        a, q, f = rz._vadr, rz.sim.qvel, fire[:, None]
        q[:, a + 3:a + 6].copy_(torch.where(f, q[:, a + 3:a + 6] + values["push_ang_vel"], q[:, a + 3:a + 6]))


class BaseMassOffset(TableRow):
    """Pelvis mass + sample (kg); its inertia scales with the mass (via the ``body_mass`` target)."""

    name, title = "base_mass_offset", "Base Mass Offset"
    config = Row(range=(-5.0, 10.0), unit="kg", operator="additive", sampled="startup")
    operators = ADDITIVE
    state = {"base_mass_offset": State()}
    writes = ("body_mass",)
    privileged = (Columns(("base_mass_offset",), lambda rz: rz.base_mass_offset[:, None], at=2),)
    factors = (Factor("base_mass_offset", "kg", ("base_mass_offset",)),)
    log = {"base_mass_offset_kg": _mean("base_mass_offset")}

    def check_model(self, rz, row):
        if rz._m_base + row.lo <= 0:
            raise ValueError(f"randomization.base_mass_offset: lo {row.lo} kg makes the base mass ({rz._m_base} kg) "
                             f"non-positive")

    def draw(self, d):
        return {"base_mass_offset": d.uniform()}

    def write(self, w, rz):
        w["body_mass_scale"][:, rz._base] = (rz._m_base + rz.base_mass_offset) / rz._m_base


def _box_on_hand(rz: Randomizer) -> Tensor:
    """[N, 1] kg of the carried box on each hand now: half its share ``box_load`` of ``box_mass``."""
    return 0.5 * (rz.box_mass * rz.box_load)[:, None]


def _hand_mass(rz: Randomizer) -> Tensor:
    """[N, 2] kg each paddle now: nominal + its Hand Mass Offset + its half of the box share held."""
    return rz._nom["body_mass"][rz._hands_t] + rz.hand_mass_offset + _box_on_hand(rz)


class HandMassOffset(TableRow):
    """Each paddle (hand) mass + its own sample (kg); the carried box (:class:`CarriedBoxRow`) hangs half on each
    hand on top (its share on the hands now), and the critic's hand columns hold the total extra mass on each hand."""

    name, title = "hand_mass_offset", "Hand Mass Offset"
    config = Row(range=(-0.1, 0.3), unit="kg", operator="additive", sampled="startup")
    operators = ADDITIVE
    state = {"hand_mass_offset": State((2,))}
    writes = ("body_mass",)
    privileged = (Columns(("hand_mass_offset_left", "hand_mass_offset_right"),
                          lambda rz: rz.hand_mass_offset + _box_on_hand(rz), at=6),)
    factors = (Factor("hand_mass_offset", "kg", ("hand_mass_offset_left", "hand_mass_offset_right"), "sum"),)
    log = {"hand_mass_offset_kg": _mean("hand_mass_offset")}

    def check_model(self, rz, row):
        if rz._m_hand.min() + row.lo <= 0:
            raise ValueError(f"randomization.hand_mass_offset: lo {row.lo} kg makes a hand mass "
                             f"({rz._m_hand.min()} kg) non-positive")

    def draw(self, d):
        return {"hand_mass_offset": d.uniform(2)}

    def write(self, w, rz):
        w["body_mass_scale"][:, rz._hands_t] = _hand_mass(rz) / rz._nom["body_mass"][rz._hands_t]


class BaseComOffset(TableRow):
    """Pelvis centre of mass (``body_ipos``) + U[lo, hi] per axis (m)."""

    name, title = "base_com_offset", "Base CoM Offset"
    config = Row(range=(-0.03, 0.03), unit="m", operator="additive", sampled="startup")
    operators = ADDITIVE
    state = {"base_com_offset": State((3,))}
    writes = ("body_ipos",)
    privileged = (Columns(tuple(f"base_com_offset_{a}" for a in "xyz"), lambda rz: rz.base_com_offset, at=3),)
    factors = (Factor("base_com_offset_x", "m", ("base_com_offset_x",)),)

    def draw(self, d):
        return {"base_com_offset": d.uniform(3)}

    def write(self, w, rz):
        w["body_ipos"][:, rz._base] += rz.base_com_offset


class LinkMassScaling(TableRow):
    """Every other robot body (not the pelvis or the paddles): mass × sample, one factor per link."""

    name, title = "link_mass_scaling", "Link Mass Scaling"
    config = Row(range=(0.8, 1.0), unit="-", operator="scaling", sampled="startup")
    operators = SCALING
    state = {"link_mass_scale": State(("links",), init=1.0)}
    writes = ("body_mass",)

    def limits(self, need, row, max_latency_ms):
        need(row.lo > 0, "must be > 0 (mass scaling)")

    def draw(self, d):
        return {"link_mass_scale": d.uniform(len(d.rz._links))}

    def write(self, w, rz):
        w["body_mass_scale"][:, rz._links_t] = rz.link_mass_scale


class JointPosOffset(TableRow):
    """Per-joint motor zero offset (rad), a runtime buffer: the env adds ``joint_pos_offset`` to the PD target."""

    name, title = "joint_pos_offset", "Joint Position Offset"
    config = Row(range=(-0.05, 0.05), unit="rad", operator="additive", sampled="reset")
    operators, timings = ADDITIVE, RESET_OR_STARTUP
    state = {"joint_pos_offset": State(("joints",))}

    def draw(self, d):
        return {"joint_pos_offset": d.at_level(d.uniform(d.rz.num_joints), 0.0)}


class _DofRow(TableRow):
    """A per-joint dof parameter of the 27 joints (Nm or kg m², Table III "-"): the sample is the value
    (``absolute``, replacing robot.yaml's), or the nominal + / × the sample."""

    field: str
    operators = OPERATORS

    def limits(self, need, row, max_latency_ms):
        if row.operator != "additive":
            need(row.lo >= 0, f"must be >= 0 ({self.name.replace('_', ' ')})")

    def check_model(self, rz, row):
        nom = getattr(rz.sim.mjm, self.field)[rz._dofs_np]
        if row.operator == "additive" and (nom + row.lo < 0).any():
            raise ValueError(f"randomization.{self.name}: additive lo {row.lo} makes a value negative")

    def draw(self, d):
        v, nom = d.uniform(d.rz.num_joints), d.rz._nom[self.field][d.rz._dofs]
        return {self.name: {"absolute": v, "additive": nom + v, "scaling": nom * v}[d.row.operator]}

    def write(self, w, rz):
        w[self.field][:, rz._dofs] = getattr(rz, self.name)


class JointFriction(_DofRow):
    """``dof_frictionloss`` (Nm) of the 27 joints, per joint."""

    name, title, field = "joint_friction", "Joint Friction", "dof_frictionloss"
    config = Row(range=(0.01, 1.15), unit="-", operator="absolute", sampled="startup")
    timings = STARTUP_OR_RESET
    state = {"joint_friction": State(("joints",), init=lambda rz: rz._nom["dof_frictionloss"][rz._dofs])}
    writes = ("dof_frictionloss",)


class JointArmature(_DofRow):
    """``dof_armature`` (kg m²) of the 27 joints, per joint (absolute: replaces robot.yaml's values)."""

    name, title, field = "joint_armature", "Joint Armature", "dof_armature"
    config = Row(range=(0.008, 0.06), unit="-", operator="absolute", sampled="startup")
    state = {"joint_armature": State(("joints",), init=lambda rz: rz._nom["dof_armature"][rz._dofs])}
    writes = ("dof_armature",)


class _ActuatorFactors(TableRow):
    """Multiplicative factors on the position actuators' gains, 1 + ℓ (u - 1) (``per_joint: false``: one
    factor per world): kp·fkp·ftau, kd·fkd·ftau; the effort limit is not scaled."""

    operators, timings, writes = SCALING, RESET_OR_STARTUP, ("actuator",)

    def limits(self, need, row, max_latency_ms):
        need(row.lo > 0, "must be > 0 (a gain factor)")

    def factor(self, d: Draw) -> Tensor:
        n, nj = d.n, d.rz.num_joints
        return d.at_level(d.uniform(nj if d.row.per_joint else 1), 1.0).expand(n, nj)


def _leg_columns(attr: str, at: int) -> Columns:
    """The critic columns ``<attr>_<joint>`` of a per-joint factor: its 12 leg joints."""
    return Columns(_legs(attr), lambda rz: getattr(rz, attr).index_select(1, rz._leg_ids), at=at)


class PDFactors(_ActuatorFactors):
    """kp and kd factors, drawn separately."""

    name, title = "pd_factors", "PD Factors"
    config = FactorRow(range=(0.9, 1.1), unit="-", operator="scaling", sampled="reset")
    state = {"kp_factor": State(("joints",), init=1.0), "kd_factor": State(("joints",), init=1.0)}
    privileged = (_leg_columns("kp_factor", at=8), _leg_columns("kd_factor", at=20))
    factors = (Factor("kp_factor", "-", ("kp_factor_",)), Factor("kd_factor", "-", ("kd_factor_",)))
    log = {"kp_factor": _mean("kp_factor"), "kd_factor": _mean("kd_factor")}

    def draw(self, d):
        return {"kp_factor": self.factor(d), "kd_factor": self.factor(d)}  # kp first, then kd

    def write(self, w, rz):
        w["kp"].mul_(rz.kp_factor)
        w["kd"].mul_(rz.kd_factor)


class TorqueScaling(_ActuatorFactors):
    """One factor on the whole PD torque (kp and kd)."""

    name, title = "torque_scaling", "Torque Output Scaling"
    config = FactorRow(range=(0.8, 1.2), unit="-", operator="scaling", sampled="reset")
    state = {"torque_factor": State(("joints",), init=1.0)}
    privileged = (_leg_columns("torque_factor", at=32),)
    factors = (Factor("torque_factor", "-", ("torque_factor_",)),)
    log = {"torque_factor": _mean("torque_factor")}

    def draw(self, d):
        return {"torque_factor": self.factor(d)}

    def write(self, w, rz):
        w["kp"].mul_(rz.torque_factor)
        w["kd"].mul_(rz.torque_factor)


class _Latency(TableRow):
    """A latency (ms) as whole physics steps, uniform over ceil(lo / dt) .. floor(hi / dt) (10-50 ms at 2 ms:
    5..25), at level ℓ lo + ℓ (u - lo); a runtime buffer of the env's delay lines. The critic sees seconds."""

    attr: str
    config = Row(range=(10.0, 50.0), unit="ms", operator="absolute", sampled="reset")
    timings = RESET_OR_STARTUP

    def limits(self, need, row, max_latency_ms):
        need(row.lo >= 0, "must be >= 0 ms (latency)")
        need(row.hi <= max_latency_ms, f"exceeds max_latency_ms = {max_latency_ms} (the delay buffer)")

    def draw(self, d):
        a, b = d.rz.delay_steps(d.row)
        return {self.attr: d.at_level(d.randint(a, b), a)}

    def set_value(self, rz, name, value):
        if int(value.min()) < 0 or int(value.max()) > rz.max_delay_steps:
            raise ValueError(f"randomization.{self.name}: delay must be in 0..{rz.max_delay_steps} physics steps")
        getattr(rz, name).copy_(value)


def _seconds(attr: str) -> Callable[[Randomizer], Tensor]:
    """A delay in physics steps as seconds, [N, 1] (the critic's latency column)."""
    return lambda rz: (getattr(rz, attr).to(torch.float32) * rz.physics_dt)[:, None]


def _ms(attr: str) -> Callable[[Randomizer], Tensor]:
    """The mean delay in ms (log)."""
    return lambda rz: getattr(rz, attr).to(torch.float32).mean() * (1e3 * rz.physics_dt)


class ActionLatency(_Latency):
    """Physics steps between the policy output and the PD target taking effect (``action_delay``)."""

    name, title, attr = "action_latency", "Action Latency", "action_delay"
    state = {"action_delay": State(dtype=torch.long)}
    privileged = (Columns(("action_latency",), _seconds("action_delay"), at=44, unit_scale=1e-3),)
    factors = (Factor("action_latency", "s", ("action_latency",)),)
    log = {"action_delay_ms": _ms("action_delay")}


class ObsLatency(_Latency):
    """Age in physics steps of the motor/IMU reading the policy sees (``obs_delay``)."""

    name, title, attr = "obs_latency", "Motor/IMU Observation Latency", "obs_delay"
    state = {"obs_delay": State(dtype=torch.long)}
    privileged = (Columns(("obs_latency",), _seconds("obs_delay"), at=45, unit_scale=1e-3),)
    factors = (Factor("obs_latency", "s", ("obs_latency",)),)
    log = {"obs_delay_ms": _ms("obs_delay")}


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


class CarriedBoxRow(TableRow):
    """The carried box as a row: ``box_mass [N]`` kg (0 = no box) and ``box_load [N]``, the share of it on the hands
    now (1 = always, the default; the task motions of the upper-body curriculum move it: :meth:`hold`), written
    with the hand masses (the Hand Mass Offset row's write and critic columns add box_load x box / 2 to each hand)."""

    name, title, config = "carried_box", "Carried Box (ours)", CarriedBox()
    state = {"box_mass": State(), "box_load": State(init=1.0, settable=False)}
    writes = ("body_mass",)
    log = {"box_mass_kg": _mean("box_mass")}

    @staticmethod
    def hold(rz: Randomizer, load: Tensor) -> None:
        """Put the share ``load`` [N] (0..1) of each world's box on its hands now: ``box_load``, and in place the
        hands' ``body_mass`` and ``body_inertia`` as the ``body_mass`` target writes them (from the nominal hand,
        inertia scaled with the mass) and ``body_subtreemass`` (the hands' change added to the subtrees holding
        them). Per policy step (:mod:`lalo.env.task_motions`): no host sync, no ``set_const``, fixed addresses
        (CUDA-graph safe); ``body_invweight0`` keeps its startup value, which only scales the contacts' softness
        (docs/task.md). Without per-world masses only ``box_load`` changes."""
        rz.box_load.copy_(load)
        mass, inertia = rz._fields["body_mass"], rz._fields["body_inertia"]
        if mass is None or inertia is None:
            return
        m_hand = rz._nom["body_mass"][rz._hands_t]
        m = _hand_mass(rz)
        if rz._subtreemass is not None:
            rz._subtreemass.add_(((m - mass[:, rz._hands_t]).unsqueeze(2) * rz._hand_subtrees).sum(1))
        mass[:, rz._hands_t] = m
        inertia[:, rz._hands_t] = rz._nom["body_inertia"][rz._hands_t] * (m / m_hand)[..., None]

    def sampled(self, row: Any) -> str:
        return "startup"

    def validate(self, row, where, max_latency_ms):
        lo, hi = parse_range(row.mass, f"{where}.mass")
        row.mass = (lo, hi)
        if lo < 0:
            raise ValueError(f"{where}.mass: range {[lo, hi]} must be >= 0 kg")
        if not (math.isfinite(row.fraction) and 0.0 <= row.fraction <= 1.0):
            raise ValueError(f"{where}.fraction must be in [0, 1], got {row.fraction}")

    def draw(self, d):
        carries = torch.rand(d.n, generator=d.rz.gen, device=d.rz.device) < d.row.fraction
        return {"box_mass": torch.where(carries, d.uniform(lo=d.row.mass[0], hi=d.row.mass[1]), 0.0)}


PUSH_ACTIVE = Columns(("push_active",), lambda rz: rz.push_on[:, None], at=51, norm=(0.0, 1.0))
"""The push timer's critic column: 1 for ``pushes.active_s`` after a push."""

TABLE_III: tuple[TableRow, ...] = (
    GroundFriction(), Restitution(), PushLinVel(), PushAngVel(), BaseMassOffset(), HandMassOffset(),
    BaseComOffset(), LinkMassScaling(), JointPosOffset(), JointFriction(), JointArmature(), PDFactors(),
    TorqueScaling(), ActionLatency(), ObsLatency(),
)
"""Table III, in the table's order (the config rows, ``ROW_NAMES``)."""
EXTRA_ROWS: tuple[TableRow, ...] = (CarriedBoxRow(),)
"""Rows that are not in the paper, drawn after the table's."""
