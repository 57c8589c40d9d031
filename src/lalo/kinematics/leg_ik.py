"""Analytic, batched leg IK / FK in torch for the hip_roll-pitch-yaw / knee / ankle_pitch-roll leg.

Used for the height-conditioned offset q_off(z_b*) (paper §III-B, Eq. q_leg^off = IK(z_b*))
and the kinematic reference q_leg^ref (foot-end trajectories -> IK). Everything works on any
device and dtype, on arbitrary leading batch shapes, without Python loops over the batch and
without host syncs.

Leg model (left leg, pelvis frame; the right leg mirrors y), read from the MJCF and checked
by :meth:`LegGeometry.from_robot`::

    pelvis --(0, a, -b)--> hip_roll (x) --(0, c, -e)--> hip_pitch (y) --(0,0,-t1)--> hip_yaw (z)
           --(0,0,-t2)--> knee (y) --(0,0,-L2)--> ankle_pitch (y) = ankle_roll (x) --(0,0,-s)--> sole

Tiangong 2.0 Pro: a=0.028, b=0.0857, c=0.122, e=0.046, thigh L1=t1+t2=0.4, shank L2=0.4,
sole s=0.057. Joint order per leg: hip_roll, hip_pitch, hip_yaw, knee, ankle_pitch, ankle_roll;
both legs: [left (6), right (6)] = lalo leg indices 0..11.

IK target: the sole position ``p`` in the pelvis frame with the sole *flat* (parallel to the
pelvis xy-plane) and a given hip_yaw (default 0). Because the sole is flat, the ankle point is
``p + (0, 0, s)``; the position problem decouples from the orientation problem:

1. hip_roll from the lateral (y-z) geometry: in the rolled frame the ankle must lie in the
   hip-pitch plane at lateral offset ``c`` (minus the yaw-induced lateral knee offset),
   ``r = atan2(d_y, -d_z) - asin(c_eff / rho)``.
2. knee from the hip-pitch-to-ankle distance (law of cosines, half-angle form for accuracy),
   hip_pitch from the sagittal angles; the -e hip-pitch offset is applied in the rolled frame.
3. ankle from flatness: ``R_x(r) R_y(p) R_z(y) R_y(k + a) R_x(ar)`` must keep e_z, giving
   ``ankle_pitch = -(hip_pitch + knee)`` and ``ankle_roll = -hip_roll`` when hip_yaw = 0
   (the general formula below covers hip_yaw != 0).

With hip_yaw != 0 steps 1-2 couple (the knee moves laterally); they are solved by a short
fixed-point iteration (``yaw_iters``), exact in one pass for hip_yaw = 0.

Unreachable targets are clamped to the workspace (leg fully stretched / folded, knee range)
and every joint is clamped to its range; ``reachable`` reports, per leg, whether the
*unclamped* solution existed and respected the joint limits.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:  # pragma: no cover
    from lalo.robot import Robot

__all__ = ["LegGeometry", "LegIKResult", "LegKinematics", "rot_x", "rot_y", "rot_z"]

LEG_JOINTS = ("hip_roll", "hip_pitch", "hip_yaw", "knee_pitch", "ankle_pitch", "ankle_roll")
LEG_AXES = ((1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 1, 0), (0, 1, 0), (1, 0, 0))
# Mirror left -> right (reflection y -> -y): rotations about x and z flip sign, about y keep it.
MIRROR = (-1.0, 1.0, -1.0, 1.0, 1.0, -1.0)


def rot_x(a: Tensor) -> Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(*a.shape, 3, 3)


def rot_y(a: Tensor) -> Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(*a.shape, 3, 3)


def rot_z(a: Tensor) -> Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*a.shape, 3, 3)


@dataclasses.dataclass(frozen=True)
class LegGeometry:
    """Leg dimensions (m) of the *left* leg and the joint limits of both legs (rad)."""

    hip_roll_pos: tuple[float, float, float]  # pelvis -> hip_roll (0, a, -b)
    hip_pitch_pos: tuple[float, float, float]  # hip_roll -> hip_pitch (0, c, -e)
    thigh: float  # hip_pitch -> knee, L1 = t1 + t2 (the hip_yaw axis lies on it)
    thigh_upper: float  # hip_pitch -> hip_yaw, t1
    shank: float  # knee -> ankle, L2
    sole: float  # ankle axes -> sole site, s
    limits: tuple[tuple[float, float], ...]  # [12] (lo, hi), lalo leg order

    @property
    def foot_y(self) -> float:
        """Lateral position of the hip-pitch axis (= sole y with the leg straight down), 0.150."""
        return self.hip_roll_pos[1] + self.hip_pitch_pos[1]

    @property
    def hip_pitch_z(self) -> float:
        """Height of the hip-pitch axis in the pelvis frame (-0.1317)."""
        return self.hip_roll_pos[2] + self.hip_pitch_pos[2]

    @property
    def max_height(self) -> float:
        """Pelvis height above the soles with straight legs under the hips (0.9887 m)."""
        return -self.hip_pitch_z + self.thigh + self.shank + self.sole

    def height_at_knee(self, knee: float) -> float:
        """Pelvis height with flat soles directly under the hip-pitch axes at a knee angle."""
        l1, l2 = self.thigh, self.shank
        return -self.hip_pitch_z + self.sole + float(np.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * np.cos(knee)))

    @classmethod
    def from_robot(cls, robot: Robot | None = None) -> "LegGeometry":
        """Read the leg from the MJCF and check it has the structure the analytic IK assumes."""
        import mujoco

        from lalo.robot import load_robot

        robot = robot or load_robot()
        m = mujoco.MjModel.from_xml_path(str(robot.mjcf))
        legs = [robot.joint_names[i] for i in robot.ids("legs")]
        exp = [f"{side}_{j}" for side in ("left", "right") for j in LEG_JOINTS]
        if legs != exp:
            raise ValueError(f"leg joints {legs} are not in the order {exp}")

        def chain(side: str, sign: float) -> list[np.ndarray]:
            offs = []
            for j, axis in zip(LEG_JOINTS, LEG_AXES):
                jid = m.joint(f"{side}_{j}").id
                b = m.jnt_bodyid[jid]
                if not np.allclose(m.jnt_axis[jid], axis) or not np.allclose(m.jnt_pos[jid], 0):
                    raise ValueError(f"{side}_{j}: axis {m.jnt_axis[jid]} / pos {m.jnt_pos[jid]} unsupported")
                if not np.allclose(m.body_quat[b], [1, 0, 0, 0]):
                    raise ValueError(f"body {m.body(b).name} is rotated; the analytic leg IK needs aligned frames")
                offs.append(m.body_pos[b] * [1, sign, 1])
            site = m.site(robot.foot_sites[0 if side == "left" else 1])
            if site.bodyid[0] != m.jnt_bodyid[m.joint(f"{side}_ankle_roll").id]:
                raise ValueError(f"foot site {site.name} is not on the {side} ankle-roll body")
            offs.append(site.pos * [1, sign, 1])
            return offs

        left, right = chain("left", 1.0), chain("right", -1.0)
        if not all(np.allclose(a, b, atol=1e-9) for a, b in zip(left, right)):
            raise ValueError("right leg does not mirror the left leg in y")
        hr, hp, yw, kn, an, ar, so = left
        ok = (
            hr[0] == 0 and hp[0] == 0 and np.allclose(yw[:2], 0) and np.allclose(kn[:2], 0)
            and np.allclose(an[:2], 0) and np.allclose(ar, 0) and np.allclose(so[:2], 0)
            and yw[2] < 0 and kn[2] < 0 and an[2] < 0 and so[2] < 0
        )
        if not ok:
            raise ValueError(f"leg offsets {left} do not fit the analytic IK (sagittal chain along -z)")
        lim = tuple((float(lo), float(hi)) for lo, hi in robot.joint_range[robot.ids("legs")])
        return cls(
            hip_roll_pos=tuple(float(x) for x in hr), hip_pitch_pos=tuple(float(x) for x in hp),
            thigh=float(-(yw[2] + kn[2])), thigh_upper=float(-yw[2]), shank=float(-an[2]),
            sole=float(-so[2]), limits=lim,
        )


class LegIKResult(NamedTuple):
    q: Tensor  # [..., 12] leg joints (left 6, right 6), clamped to the joint limits
    reachable: Tensor  # [..., 2] bool per leg: exact solution within workspace and joint limits


class LegKinematics:
    """Analytic batched IK and FK of both legs (see the module docstring for the model)."""

    def __init__(self, geometry: LegGeometry | None = None, robot: Robot | None = None, yaw_iters: int = 8):
        self.geom = geometry or LegGeometry.from_robot(robot)
        self.yaw_iters = int(yaw_iters)
        self._cache: dict[tuple, dict[str, Tensor]] = {}

    def _consts(self, like: Tensor) -> dict[str, Tensor]:
        """Constant tensors on ``like``'s device/dtype, made once (no per-call host->device copies)."""
        key = (like.device, like.dtype)
        if key not in self._cache:
            g = self.geom
            mk = functools.partial(torch.tensor, dtype=like.dtype, device=like.device)
            lim = mk(g.limits)
            mirror_y = mk([[1.0, 1.0, 1.0], [1.0, -1.0, 1.0]])  # (left, right) x (x, y, z)
            self._cache[key] = {
                "lo": lim[:, 0], "hi": lim[:, 1],
                "mirror_q": mk([[1.0] * 6, list(MIRROR)]),  # [2, 6]
                "mirror_y": mirror_y, "sign_y": mk([1.0, -1.0]),
                "ankle_off": mk([-g.hip_roll_pos[0], -g.hip_roll_pos[1], g.sole - g.hip_roll_pos[2]]),
                "p_hr": mk(g.hip_roll_pos) * mirror_y, "p_hp": mk(g.hip_pitch_pos) * mirror_y,
                "p_yw": mk([0.0, 0.0, -g.thigh_upper]).expand(2, 3),
                "p_kn": mk([0.0, 0.0, -(g.thigh - g.thigh_upper)]).expand(2, 3),
                "p_an": mk([0.0, 0.0, -g.shank]).expand(2, 3),
                "p_so": mk([0.0, 0.0, -g.sole]).expand(2, 3),
            }
        return self._cache[key]

    # ------------------------------------------------------------------------------------
    def ik(self, sole_pos: Tensor, hip_yaw: Tensor | None = None) -> LegIKResult:
        """Flat-sole leg IK. ``sole_pos [..., 2, 3]`` (left, right) in the pelvis frame;
        ``hip_yaw [..., 2]`` or None (= 0). Returns ``(q [..., 12], reachable [..., 2])``."""
        if sole_pos.shape[-2:] != (2, 3):
            raise ValueError(f"sole_pos must be [..., 2, 3], got {tuple(sole_pos.shape)}")
        c = self._consts(sole_pos)
        # mirror the right leg onto the left one: (x, y, z) -> (x, -y, z), yaw -> -yaw
        p = sole_pos * c["mirror_y"]
        yaw = None if hip_yaw is None else hip_yaw * c["sign_y"]
        q6, ok = self._ik_left(p + c["ankle_off"], yaw)  # [..., 2, 6], [..., 2]
        q = (q6 * c["mirror_q"]).flatten(-2)  # un-mirror the right leg
        lo, hi = c["lo"], c["hi"]
        within = ((q >= lo - 1e-9) & (q <= hi + 1e-9)).unflatten(-1, (2, 6)).all(-1)
        return LegIKResult(torch.clamp(q, lo, hi), ok & within)

    def _ik_left(self, d: Tensor, yaw: Tensor | None) -> tuple[Tensor, Tensor]:
        """Left-leg IK for ``d`` = hip_roll origin -> ankle point (flat sole: ankle = sole + s e_z)."""
        g = self.geom
        l1, l2 = g.thigh, g.shank
        ly, lz = g.hip_pitch_pos[1], -g.hip_pitch_pos[2]
        dx, dy, dz = d.unbind(-1)
        rho2 = dy * dy + dz * dz
        rho = torch.sqrt(rho2)
        gamma = torch.atan2(dy, -dz)
        kmax = g.limits[3][1]
        # workspace |w|^2 in [w_min^2, (L1 + L2)^2]; w_min from the knee limit
        w_min2 = l1 * l1 + l2 * l2 + 2 * l1 * l2 * float(np.cos(kmax))
        w_max2 = (l1 + l2) ** 2
        tol = 1e-9 if d.dtype == torch.float64 else 1e-5  # relative, on |w|^2

        def roll_and_w(lat: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
            """hip_roll putting the ankle at lateral offset ``lat`` of the hip-pitch plane, and
            w = hip-pitch point -> ankle in the rolled frame."""
            ratio = lat / rho
            r = gamma - torch.asin(ratio.clamp(-1.0, 1.0))
            cr, sr = torch.cos(r), torch.sin(r)
            wy = dy * cr + dz * sr - ly
            wz = -dy * sr + dz * cr + lz
            return r, ratio, wy, wz, dx * dx + wy * wy + wz * wz

        def knee(w2: Tensor) -> Tensor:
            """Law of cosines in half-angle form (accurate near the straight leg)."""
            w2c = w2.clamp(w_min2, w_max2)
            s_half = torch.sqrt((w_max2 - w2c).clamp_min(0.0))
            c_half = torch.sqrt((w2c - (l1 - l2) ** 2).clamp_min(0.0))
            return 2.0 * torch.atan2(s_half, c_half)

        r, ratio, wy, wz, w2 = roll_and_w(torch.full_like(dx, ly))
        k = knee(w2)
        if yaw is None:
            ok = (ratio.abs() <= 1.0) & (w2 <= w_max2 * (1 + tol)) & (w2 >= w_min2 * (1 - tol))
            ux, uz = -l2 * torch.sin(k), -(l1 + l2 * torch.cos(k))
        else:
            # hip_yaw moves the knee out of the hip-pitch plane: u_y = -L2 sin(k) sin(yaw) couples
            # roll and knee. Newton on k for G(k) = |w(r(k))|^2 - |u(k)|^2 = 0.
            sy, cy = torch.sin(yaw), torch.cos(yaw)
            for _ in range(self.yaw_iters):
                sk, ck = torch.sin(k), torch.cos(k)
                lat = ly - l2 * sk * sy
                r, ratio, wy, wz, w2 = roll_and_w(lat)
                res = w2 - (l1 * l1 + l2 * l2 + 2 * l1 * l2 * ck)
                dr_dk = l2 * ck * sy / torch.sqrt((rho2 - lat * lat).clamp_min(1e-12))
                dw2_dr = -2.0 * (ly * (wz - lz) + lz * (wy + ly))
                dres = dw2_dr * dr_dk + 2 * l1 * l2 * sk
                dres = torch.where(dres.abs() < 1e-9, torch.full_like(dres, 1e-9), dres)
                k = (k - res / dres).clamp(0.0, kmax)
            sk, ck = torch.sin(k), torch.cos(k)
            r, ratio, wy, wz, w2 = roll_and_w(ly - l2 * sk * sy)
            res = w2 - (l1 * l1 + l2 * l2 + 2 * l1 * l2 * ck)
            ok = (ratio.abs() <= 1.0) & (res.abs() <= 10 * tol * w_max2)
            ux, uz = -l2 * sk * cy, -(l1 + l2 * ck)
        # sagittal angles theta(v) = atan2(v_x, -v_z); R_y(hp) u = w  =>  hp = theta(u) - theta(w)
        hp = torch.atan2(ux, -uz) - torch.atan2(dx, -wz)
        # flat sole: v = R_z(-y) R_y(-hp) R_x(-r) e_z must equal R_y(b) R_x(ar) e_z, b = k + ap
        cr, sr = torch.cos(r), torch.sin(r)
        cp, sp = torch.cos(hp), torch.sin(hp)
        vx, vy, vz = -cr * sp, sr, cr * cp
        if yaw is not None:
            vx, vy = cy * vx + sy * vy, -sy * vx + cy * vy
        ar = torch.asin((-vy).clamp(-1.0, 1.0))
        ap = torch.atan2(vx, vz) - k
        hy = torch.zeros_like(k) if yaw is None else yaw
        return torch.stack([r, hp, hy, k, ap, ar], -1), ok

    # ------------------------------------------------------------------------------------
    def fk(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Leg FK: ``q [..., 12]`` -> sole positions ``[..., 2, 3]`` and rotations
        ``[..., 2, 3, 3]`` in the pelvis frame (for tests and the reference)."""
        c = self._consts(q)
        q6 = q.unflatten(-1, (2, 6))
        p_hr, p_hp, p_yw, p_kn, p_an, p_so = (c[k] for k in ("p_hr", "p_hp", "p_yw", "p_kn", "p_an", "p_so"))
        r, hp, y, k, ap, ar = q6.unbind(-1)
        R = rot_x(r)
        pos = p_hr + (R @ p_hp.unsqueeze(-1)).squeeze(-1)
        R = R @ rot_y(hp)
        pos = pos + (R @ p_yw.unsqueeze(-1)).squeeze(-1)
        R = R @ rot_z(y)
        pos = pos + (R @ p_kn.unsqueeze(-1)).squeeze(-1)
        R = R @ rot_y(k)
        pos = pos + (R @ p_an.unsqueeze(-1)).squeeze(-1)
        R = R @ rot_y(ap) @ rot_x(ar)
        pos = pos + (R @ p_so.unsqueeze(-1)).squeeze(-1)
        return pos, R
