"""Reward terms of Table II ("Reward terms and weights"); :mod:`lalo.env.rewards` holds the manager that sums them.

Each table row is one small pure function ``term(s: RewardState, **params) -> Tensor[N]``
returning the *unweighted* term r_i; the paper's constants are the keyword defaults. The
:class:`RewardManager` multiplies each term by its weight mu_i (times the policy dt when
``scale_by_dt``, as legged_gym / humanoid-gym do) and sums them: r_t = sum_i mu_i dt r_i.
The total is not clipped.

Where a row is ambiguous or inconsistent as printed, the docstring says how it is read
("Interpretation:"); ``conf/reward/lalo.yaml`` and ``docs/rewards.md`` repeat it.

All terms are vectorised over the N worlds, allocate only small temporaries, and never read
a value back to the host (no ``.item()``, no data-dependent Python branching).

Adding a term: write ``@reward_term def my_term(s: RewardState, k: float = 1.0) -> Tensor``
here and add a ``my_term: {weight: ..., enabled: true, k: 1.0}`` row to the YAML. The function is the term's
one declaration: Hydra's schema of ``reward.terms.my_term`` (:func:`lalo.env.rewards.reward_schema`) is made
from its signature.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import Tensor

from lalo.env.reward_state import RewardState

__all__ = ["REFERENCE_TERMS", "REGISTRY", "Joints", "RewardFn", "reward_term"]

RewardFn = Callable[..., Tensor]
REGISTRY: dict[str, RewardFn] = {}
"""Every reward term by name, in definition order (= Table II order)."""

REFERENCE_TERMS = ("feet_contact_consistency", "joint_imitation", "foot_height_tracking")
"""The terms that read the kinematic reference of §III-B (``leg_ref``, ``stance_mask``, ``foot_height_ref``):
off in the variant without a reference (§IV-B baseline; ``conf/variant/fixed_offset_no_ref.yaml``)."""

Joints = Literal["legs", "all"]
"""Joint set of a regulariser: the 12 leg joints the policy drives, or all 27."""


def reward_term(fn: RewardFn | None = None, *, name: str | None = None) -> Any:
    """Register a reward term under ``name`` (default: the function's name).

    Usable as ``@reward_term`` or ``@reward_term(name="...")``.
    """

    def register(f: RewardFn) -> RewardFn:
        key = name or f.__name__
        if key in REGISTRY:
            raise ValueError(f"reward term {key!r} is already registered")
        REGISTRY[key] = f
        return f

    return register(fn) if fn is not None else register


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def _f(x: Tensor, like: Tensor) -> Tensor:
    """Bool/int tensor -> float tensor of ``like``'s dtype."""
    return x.to(like.dtype)


def _leg_pos(s: RewardState) -> Tensor:
    """[N, 12] leg joint positions."""
    return s.joint_pos.index_select(1, s.leg_ids)


def _sel(s: RewardState, x: Tensor, joints: Joints) -> Tensor:
    """Columns of a [N, 27] joint tensor for the joint set."""
    return x.index_select(1, s.leg_ids) if joints == "legs" else x


def _sel_limit(s: RewardState, lim: Tensor, joints: Joints) -> Tensor:
    """Rows of a [27, ...] per-joint constant for the joint set."""
    return lim.index_select(0, s.leg_ids) if joints == "legs" else lim


def _fz(s: RewardState) -> Tensor:
    """[N, 2] vertical contact force on each foot (world z)."""
    return s.foot_force[..., 2]


# ------------------------------------------------------------------------------------------
# task: command tracking
# ------------------------------------------------------------------------------------------
@reward_term
def lin_vel_tracking(s: RewardState, sigma: float = 4.0) -> Tensor:
    """Linear velocity tracking: exp(-4 ||[v_x, v_y] - [v_x*, v_y*]||^2). Weight 1.2.

    Base-frame planar velocity against the command. Range (0, 1].
    """
    err = (s.base_lin_vel[:, :2] - s.command[:, :2]).square().sum(-1)
    return torch.exp(-sigma * err)


@reward_term
def ang_vel_tracking(s: RewardState, sigma: float = 4.0) -> Tensor:
    """Angular velocity tracking: exp(-4 (w_z - w_z*)^2). Weight 1.1. Range (0, 1]."""
    err = (s.base_ang_vel[:, 2] - s.command[:, 2]).square()
    return torch.exp(-sigma * err)


@reward_term
def base_height_tracking(s: RewardState, sigma: float = 50.0) -> Tensor:
    """Base height tracking: exp(-50 |h_b,rel - h_b,rel*|). Weight 2.0. Range (0, 1].

    h_b,rel is the pelvis height above the supporting feet; h* is the command's z_b*.
    """
    return torch.exp(-sigma * (s.base_height - s.command[:, 3]).abs())


_LS_TOO_SLOW, _LS_TOO_FAST, _LS_ON_TARGET, _LS_WRONG_SIGN = -1.0, 0.0, 1.2, -2.0


@reward_term
def low_speed_consistency(
    s: RewardState,
    slow_ratio: float = 0.5,
    fast_ratio: float = 1.2,
    command_threshold: float = 0.1,
) -> Tensor:
    """Low-speed consistency: r_ls(v_x, v_x*) * I(|v_x*| > 0.1). Weight 0.2.

    Interpretation: r_ls as in humanoid-gym (the paper does not define it): with
    |v_x| < 0.5|v_x*| -> -1 (too slow), |v_x| > 1.2|v_x*| -> 0 (too fast), otherwise +1.2;
    sign(v_x) != sign(v_x*) -> -2 overrides. Zero when |v_x*| <= 0.1. Range [-2, 1.2].
    """
    v, c = s.base_lin_vel[:, 0], s.command[:, 0]
    speed, cmd = v.abs(), c.abs()
    r = torch.full_like(v, _LS_ON_TARGET)
    r = torch.where(speed > fast_ratio * cmd, torch.full_like(v, _LS_TOO_FAST), r)
    r = torch.where(speed < slow_ratio * cmd, torch.full_like(v, _LS_TOO_SLOW), r)
    r = torch.where(torch.sign(v) != torch.sign(c), torch.full_like(v, _LS_WRONG_SIGN), r)
    return r * _f(cmd > command_threshold, v)


# ------------------------------------------------------------------------------------------
# base stability
# ------------------------------------------------------------------------------------------
@reward_term
def orientation(s: RewardState, sigma: float = 10.0) -> Tensor:
    """Orientation stabilization: exp(-10 ||g_proj,xy||). Weight 1.0. Range (0, 1]."""
    return torch.exp(-sigma * s.projected_gravity[:, :2].norm(dim=-1))


@reward_term
def velocity_mismatch(s: RewardState, lin_sigma: float = 10.0, ang_sigma: float = 5.0) -> Tensor:
    """Velocity mismatch: 0.5 (exp(-10 v_z^2) + exp(-5 ||w_xy||)). Weight 0.5. Range (0, 1].

    Base-frame vertical velocity and roll/pitch rates.
    """
    vz = s.base_lin_vel[:, 2].square()
    wxy = s.base_ang_vel[:, :2].norm(dim=-1)
    return 0.5 * (torch.exp(-lin_sigma * vz) + torch.exp(-ang_sigma * wxy))


@reward_term
def base_acceleration(s: RewardState, sigma: float = 1.0) -> Tensor:
    """Base acceleration: exp(-||dv_root||). Weight 0.2. Range (0, 1].

    dv_root = change of the world root linear velocity over one policy step (not / dt).
    """
    return torch.exp(-sigma * s.root_vel_delta.norm(dim=-1))


# ------------------------------------------------------------------------------------------
# contact and reference gait
# ------------------------------------------------------------------------------------------
@reward_term
def feet_contact_consistency(s: RewardState, force_threshold: float = 5.0) -> Tensor:
    """Feet contact consistency: 0.5 sum_f (I[c_f = s_f] - 0.5 I[c_f != s_f]). Weight 1.2.

    Contact c_f = F_z,f > 5 N; s_f = reference stance. Range [-0.5, 1] (per foot +0.5 on
    match, -0.25 on mismatch).
    """
    contact = _fz(s) > force_threshold
    match = _f(contact == s.stance_mask, s.foot_force)
    return 0.5 * (match - 0.5 * (1.0 - match)).sum(-1)


@reward_term
def joint_imitation(s: RewardState, sigma: float = 2.0) -> Tensor:
    """Joint imitation: exp(-2 ||q_leg - q_leg^ref||). Weight 1.0. Range (0, 1].

    q_ref is the absolute kinematic reference (the height offset included), L2 over 12 legs.
    """
    return torch.exp(-sigma * (_leg_pos(s) - s.leg_ref).norm(dim=-1))


@reward_term
def foot_height_tracking(s: RewardState, tolerance: float = 0.008) -> Tensor:
    """Foot height tracking: sum_f I(h_f^ref - h_f < 0.008). Weight 1.0. Range {0, 1, 2}.

    Interpretation: as printed, any foot above its reference scores, so a foot lifted high (or
    a stance foot) would always count. We count swing feet (not ``stance_mask``) whose sole
    height is within the tolerance of the reference: sum_f I(|h_f^ref - h_f| < tol) I(swing_f).
    """
    close = (s.foot_height_ref - s.foot_height).abs() < tolerance
    return _f(close & ~s.stance_mask, s.foot_height).sum(-1)


@reward_term
def foot_slip(s: RewardState, force_threshold: float = 1.0) -> Tensor:
    """Foot slip: sum_f ||v_foot,f^xy|| I[F_z,f > 1]. Weight -0.25. Range [0, inf) (m/s)."""
    in_contact = _f(_fz(s) > force_threshold, s.foot_vel)
    return (s.foot_vel[..., :2].norm(dim=-1) * in_contact).sum(-1)


@reward_term
def foot_stumble(s: RewardState, ratio: float = 3.0) -> Tensor:
    """Foot stumble: I(exists f: ||F_xy,f|| > 3 |F_z,f|). Weight -1.5. Range {0, 1}."""
    stumble = s.foot_force[..., :2].norm(dim=-1) > ratio * _fz(s).abs()
    return _f(stumble.any(dim=-1), s.foot_force)


@reward_term
def contact_force(s: RewardState, max_force: float = 1100.0) -> Tensor:
    """Contact force: sum_f (||F_f|| - F_max)_+. Weight -0.005. Range [0, inf) (N).

    Interpretation: the paper gives no F_max; 1100 N ~ 1.5 x the weight of the 74 kg robot
    (726 N), 1.26 x with the +15 kg of payload the paper tests. A foot in single support carries
    the whole weight, so an F_max below it (this was 550 N) taxes every step a walker takes and
    none a stander takes. Unclipped, as printed.
    """
    return (s.foot_force.norm(dim=-1) - max_force).clamp(min=0.0).sum(-1)


@reward_term
def contact_momentum(s: RewardState, force_threshold: float = 50.0) -> Tensor:
    """Contact momentum: sum_f |min(v_z,f, 0)| max(F_z,f - 50, 0). Weight -0.005. Range [0, inf).

    Interpretation: printed without the absolute value the product is <= 0, so the negative
    weight would *reward* hard landings; we use its magnitude (downward foot speed times
    vertical force above 50 N), which the negative weight penalises.
    """
    down = (-s.foot_vel[..., 2]).clamp(min=0.0)
    return (down * (_fz(s) - force_threshold).clamp(min=0.0)).sum(-1)


# ------------------------------------------------------------------------------------------
# posture and regularisation
# ------------------------------------------------------------------------------------------
@reward_term
def hip_deviation(
    s: RewardState, sigma: float = 50.0, deadband: float = 0.1, norm_coef: float = 0.01,
    yaw_from_reference: bool = False,
) -> Tensor:
    """Hip-joint deviation: exp(-50 delta_hip) - 0.01 ||q_leg - q_leg^0||. Weight 0.5.

    Interpretation: delta_hip = sum over hip roll and yaw of both legs of
    clip(|q_j - q_j^0| - 0.1, 0, inf) (a 0.1 rad dead band per joint; humanoid-gym applies
    it once to the sum of per-leg norms). q^0 = ``leg_nominal``, the height-conditioned offset
    the actions are added to. ``yaw_from_reference`` (ours): the hip-yaw entries of q^0 are the
    reference's (``leg_ref``), so a turn made with the hip yaw that ``reference.turn_with_hip_yaw``
    asks for is not charged (±0.10 rad at 0.6 rad/s, the whole dead band); without a reference
    ``leg_ref`` is ``leg_nominal``. Range (-inf, 1].
    """
    nominal = s.leg_nominal
    if yaw_from_reference:
        yaw_ids = s.hip_ids[1::2]  # hip_ids: (left roll, left yaw, right roll, right yaw)
        nominal = nominal.index_copy(1, yaw_ids, s.leg_ref.index_select(1, yaw_ids))
    dq = _leg_pos(s) - nominal
    delta = (dq.index_select(1, s.hip_ids).abs() - deadband).clamp(min=0.0).sum(-1)
    return torch.exp(-sigma * delta) - norm_coef * dq.norm(dim=-1)


@reward_term
def action_smoothness(s: RewardState) -> Tensor:
    """Action smoothness: ||a_t - a_{t-1}||^2 + ||a_t + a_{t-2} - 2 a_{t-1}||^2. Weight -0.02.

    On raw policy actions. Range [0, inf).
    """
    a, a1, a2 = s.actions, s.last_actions, s.last_last_actions
    return (a - a1).square().sum(-1) + (a + a2 - 2.0 * a1).square().sum(-1)


@reward_term
def torque(s: RewardState, joints: Joints = "legs") -> Tensor:
    """Torque penalty: ||tau||^2. Weight -1e-5. Range [0, inf) (N^2 m^2)."""
    return _sel(s, s.joint_torque, joints).square().sum(-1)


@reward_term
def joint_vel(s: RewardState, joints: Joints = "legs") -> Tensor:
    """Joint velocity: ||qdot||^2. Weight -1e-4. Range [0, inf)."""
    return _sel(s, s.joint_vel, joints).square().sum(-1)


@reward_term
def joint_acc(s: RewardState, joints: Joints = "legs") -> Tensor:
    """Joint acceleration: ||(qdot_t - qdot_{t-1}) / dt||^2. Weight -1e-7. Range [0, inf).

    dt = the policy step ``s.dt`` (velocities are sampled once per policy step).
    """
    dqd = _sel(s, s.joint_vel, joints) - _sel(s, s.joint_vel_prev, joints)
    return (dqd / s.dt).square().sum(-1)


@reward_term
def joint_vel_limit(s: RewardState, soft_ratio: float = 0.9, joints: Joints = "legs") -> Tensor:
    """Velocity limit penalty: sum_j (|qdot_j| - k_v qdot_j^max)_+. Weight -0.1.

    Interpretation: k_v is not given; 0.9 as in humanoid-gym. Unclipped. Range [0, inf).
    """
    excess = _sel(s, s.joint_vel, joints).abs() - soft_ratio * _sel_limit(
        s, s.joint_vel_limits, joints
    )
    return excess.clamp(min=0.0).sum(-1)


@reward_term
def torque_limit(s: RewardState, soft_ratio: float = 0.9, joints: Joints = "legs") -> Tensor:
    """Torque limit penalty: sum_j (|tau_j| - k_tau tau_j^max)_+. Weight -0.1.

    Interpretation: k_tau is not given; 0.9 as in humanoid-gym. Range [0, inf).
    """
    excess = _sel(s, s.joint_torque, joints).abs() - soft_ratio * _sel_limit(
        s, s.joint_torque_limits, joints
    )
    return excess.clamp(min=0.0).sum(-1)


@reward_term
def joint_pos_limit(s: RewardState, soft_ratio: float = 1.0, joints: Joints = "legs") -> Tensor:
    """Position limit penalty: sum_j ((q_j - q_j^max)_+ + (q_j^min - q_j)_+). Weight -2.0.

    ``soft_ratio`` < 1 shrinks each range about its midpoint (legged_gym's soft limits);
    1.0 = the hard limits, as printed. Range [0, inf) (rad).
    """
    q = _sel(s, s.joint_pos, joints)
    lim = _sel_limit(s, s.joint_pos_limits, joints)
    mid = 0.5 * (lim[:, 0] + lim[:, 1])
    half = 0.5 * soft_ratio * (lim[:, 1] - lim[:, 0])
    upper = (q - (mid + half)).clamp(min=0.0)
    lower = ((mid - half) - q).clamp(min=0.0)
    return (upper + lower).sum(-1)


@reward_term
def stand_still(s: RewardState, height_tolerance: float | None = 0.01) -> Tensor:
    """Stand-still: sum_j |q_j - q_j^stand| + I(|z - h^cmd| < 0.01). Weight -3.0.

    Interpretation: as printed, the indicator would be *added* and, with the negative weight,
    penalise good height tracking. We read it as a gate:
        r = I[stand-still mode] * I(|h_b,rel - z_b*| < tol) * sum_legs |q_j - q_j^stand|,
    with q^stand = ``leg_stand``: the variant's q_off (IK(z*) for the commanded height; the
    default pose in the fixed-offset variants of §IV-B). In stand-still mode
    the robot may first move to the commanded height unpenalised; once there it is pulled to
    the stand pose and kept still. ``height_tolerance=None`` drops the height gate (penalty
    whenever the command is stand-still). Range [0, inf) (rad).
    """
    dev = (_leg_pos(s) - s.leg_stand).abs().sum(-1)
    active = s.stand_still
    if height_tolerance is not None:
        active = active & ((s.base_height - s.command[:, 3]).abs() < height_tolerance)
    return dev * _f(active, dev)


@reward_term
def collision(s: RewardState) -> Tensor:
    """Collision penalty: sum I[undesired contact]. Weight -1. Range {0, 1, 2, ...}.

    Count of non-foot bodies in contact (``undesired_contacts``, filled by the env).
    """
    return s.undesired_contacts.to(s.base_lin_vel.dtype)


# ------------------------------------------------------------------------------------------
# ours: beyond Table II (off in conf/reward/lalo.yaml; the omnidirectional recipe turns them on)
# ------------------------------------------------------------------------------------------
@reward_term
def vel_tracking_hard(s: RewardState, sigma: float = 10.0, linear: float = 0.2) -> Tensor:
    """Sharp velocity tracking (humanoid-gym's ``track_vel_hard``), not in Table II:
    ½ (exp(-σ ||e_xy||) + exp(-σ |e_wz|)) - linear (||e_xy|| + |e_wz|), e = achieved - commanded.

    Table II's kernels exp(-4 e²) are flat near zero error: a robot that stands under a 0.15 m/s command
    keeps 91 % of the lin-vel term. This one pays for the last few cm/s and charges a slope for any error.
    Range (-inf, 1]."""
    e_xy = (s.base_lin_vel[:, :2] - s.command[:, :2]).norm(dim=-1)
    e_wz = (s.base_ang_vel[:, 2] - s.command[:, 2]).abs()
    return 0.5 * (torch.exp(-sigma * e_xy) + torch.exp(-sigma * e_wz)) - linear * (e_xy + e_wz)

__all__ += list(REGISTRY)  # the term functions: `from lalo.env.rewards import foot_slip` keeps working
