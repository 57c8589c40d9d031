"""Height-conditioned nominal leg pose q_off(z_b*) (paper §III-B, Eq. q_leg^off(t) = IK(z_b*)).

For a commanded base height z (pelvis above the soles) the offset is the 12-joint leg pose with
both soles flat, directly under the hip-pitch axes (sole at (0, ±foot_y, -z) in the pelvis
frame, foot_y = 0.150 for Tiangong 2.0 Pro) and hip_yaw = 0. It depends on z only, never on
the velocity command.

The table is computed once per robot with pinocchio full-chain IK (damped least squares on the
two sole frames, 6-D pose error, starting from the default pose at its height and continuing
node by node in z), cross-checked against the analytic leg IK (:mod:`lalo.kinematics.leg_ik`;
agreement ~1e-12 rad, a mismatch > 1e-6 rad raises), and evaluated in torch by cubic Hermite
interpolation between nodes (1 mm spacing by default, node slopes dq/dz from the sole
Jacobians; interpolation error < 1e-8 rad even near the straight-leg end, where linear
interpolation would give 4e-5 rad). The flat-sole constraints ankle_pitch = -(hip_pitch +
knee), ankle_roll = -hip_roll are linear, so interpolated poses keep the soles exactly flat.
Building takes ~0.1-0.3 s, so it is computed on first use and memoised per process (keyed by
a hash of the MJCF); there is no file cache.

Walking envelope of the reference built on these poses (hip_yaw 0, T_c 0.64 s, band 0.1): the
rear stance foot hits the ankle-pitch limit (-1.222 rad) below ~0.7 m -- |v_x*| <= ~0.25 m/s
is reachable at 0.60 m, ~0.5 m/s at 0.65 m, 1.0 m/s from 0.70 m; see lalo.env.reference.

Feasible range (Tiangong 2.0 Pro): kinematically z in [0.482, 0.989] m -- the knee limit
2.391 rad folds the leg to 0.482 m, straight legs reach 0.989 m (a singularity: dz/dknee -> 0).
The table covers ``[z_min, z_max] = [0.55, 0.97]`` by default: 0.55 m keeps 0.19 rad of knee
(2.20 of 2.391) and 0.12 rad of ankle-pitch (-1.10 of -1.222) margin for the residual actions
and the swing leg; 0.97 m keeps the knee at 0.43 rad, away from the straight-leg singularity
(default pose: 0.891 m, knee 1.0).

Out-of-range policy: heights are **clamped** to ``[z_min, z_max]`` (no error, no host sync);
use :meth:`HeightOffsetTable.contains` to test or mask commands.
"""
from __future__ import annotations

import functools
import hashlib
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from lalo.kinematics.leg_ik import LegGeometry, LegKinematics
from lalo.robot import Robot, load_robot

__all__ = ["HeightOffsetTable", "Z_MAX", "Z_MIN", "solve_stand_pose_pinocchio"]

Z_MIN = 0.55
Z_MAX = 0.97
SPACING = 1e-3


def solve_stand_pose_pinocchio(
    robot: Robot,
    heights: np.ndarray,
    foot_y: float | None = None,
    q_init: np.ndarray | None = None,
    tol: float = 1e-12,
    max_iter: int = 100,
    damping: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Full-chain pinocchio IK for flat soles at (0, ±foot_y, -z), pelvis at the origin.

    Damped least squares on the 6-D log error of both sole frames (12 leg joints), solved for
    ``heights`` in the given order with continuation (each solve starts from the previous
    solution; the first from ``q_init``, default the robot's default pose). Returns
    ``q [len(heights), 12]`` (lalo leg order), ``dq/dz [len(heights), 12]`` (from the sole
    Jacobians at the solution: the soles move by -e_z per unit of z, orientation fixed) and
    the final 6-D error norm per height.
    """
    import pinocchio as pin  # lazy: only needed to build the table

    from lalo.kinematics.models import load_pinocchio

    pm = load_pinocchio(robot)
    model, data = pm.model, pm.data
    geom = LegGeometry.from_robot(robot)
    fy = geom.foot_y if foot_y is None else foot_y
    legs = robot.ids("legs")
    qi, vi = pm.q_index[legs], pm.v_index[legs]
    fids = [pm.frame_id(s) for s in robot.foot_sites]
    q = pm.pin_q(robot.default_pos)
    if q_init is not None:
        q[qi] = q_init
    out = np.empty((len(heights), len(legs)))
    dout = np.empty((len(heights), len(legs)))
    err_out = np.empty(len(heights))
    for n, z in enumerate(heights):
        targets = [pin.SE3(np.eye(3), np.array([0.0, s * fy, -z])) for s in (1.0, -1.0)]
        for _ in range(max_iter):
            pin.forwardKinematics(model, data, q)
            pin.updateFramePlacements(model, data)
            errs, jacs = [], []
            for fid, target in zip(fids, targets):
                i_m_d = data.oMf[fid].actInv(target)
                errs.append(pin.log6(i_m_d).vector)
                j = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)[:, vi]
                jacs.append(-pin.Jlog6(i_m_d.inverse()) @ j)
            e, jac = np.concatenate(errs), np.concatenate(jacs)
            if np.linalg.norm(e) < tol:
                break
            dq = -jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(12), e)
            q[qi] += dq
        out[n] = q[qi]
        err_out[n] = np.linalg.norm(e)
        # dq/dz: J_local dq = (R^T (0, 0, -1), 0) for each sole (LOCAL-frame Jacobians)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        jac = np.concatenate([pin.computeFrameJacobian(model, data, q, f, pin.LOCAL)[:, vi] for f in fids])
        rhs = np.concatenate([np.r_[data.oMf[f].rotation.T @ [0.0, 0.0, -1.0], 0, 0, 0] for f in fids])
        dout[n] = np.linalg.solve(jac, rhs)
    return out, dout, err_out


@dataclass
class HeightOffsetTable:
    """q_off(z): ``table(z [...]) -> [..., 12]`` leg joints (lalo order), any device/dtype.

    Attributes: ``z_min``/``z_max`` (table range, heights are clamped to it), ``spacing``,
    ``z_nodes [M]``/``q_nodes [M, 12]``/``dq_nodes [M, 12]`` (float64 numpy: node values and
    slopes dq/dz), ``foot_y``,
    ``z_kin_min``/``z_kin_max`` (kinematic limits: knee at its limit / straight legs),
    ``info`` (build time, IK residual, pinocchio-vs-analytic difference).
    """

    z_min: float
    z_max: float
    spacing: float
    q_nodes: np.ndarray
    dq_nodes: np.ndarray
    foot_y: float
    z_kin_min: float
    z_kin_max: float
    info: dict = field(default_factory=dict)
    device: torch.device = torch.device("cpu")
    dtype: torch.dtype = torch.float32
    _tensors: dict = field(default_factory=dict, repr=False)

    @property
    def z_nodes(self) -> np.ndarray:
        return np.linspace(self.z_min, self.z_max, len(self.q_nodes))

    @classmethod
    def from_robot(
        cls,
        robot: Robot | None = None,
        z_min: float = Z_MIN,
        z_max: float = Z_MAX,
        spacing: float = SPACING,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> "HeightOffsetTable":
        """Build (or fetch the memoised) table for ``robot`` over ``[z_min, z_max]``."""
        robot = robot or load_robot()
        digest = hashlib.sha256(robot.mjcf.read_bytes()).hexdigest()
        base = _build(str(robot.mjcf), digest, robot.root.as_posix(), float(z_min), float(z_max), float(spacing))
        return base.to(device, dtype)

    @classmethod
    def for_robot(cls, robot: Robot | None = None, **kwargs) -> "HeightOffsetTable":
        """Alias of :meth:`from_robot` (used by lalo.eval.stand and lalo.cli.showcase)."""
        return cls.from_robot(robot, **kwargs)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "HeightOffsetTable":
        """A table whose default device/dtype (for :meth:`nodes`) is ``device``/``dtype``.
        The nodes are shared; tensors are materialised per (device, dtype) on first use."""
        return HeightOffsetTable(
            self.z_min, self.z_max, self.spacing, self.q_nodes, self.dq_nodes, self.foot_y,
            self.z_kin_min, self.z_kin_max,
            self.info, torch.device(device) if device is not None else self.device,
            dtype if dtype is not None else self.dtype, self._tensors,
        )

    def nodes(self, device=None, dtype=None) -> Tensor:
        """Node values ``[M, 12]`` as a tensor (cached per device/dtype)."""
        return self._node_tensors(device, dtype)[0]

    def _node_tensors(self, device=None, dtype=None) -> tuple[Tensor, Tensor]:
        key = (torch.device(device or self.device), dtype or self.dtype)
        if key not in self._tensors:
            self._tensors[key] = (
                torch.as_tensor(self.q_nodes, dtype=key[1], device=key[0]),
                torch.as_tensor(self.dq_nodes * self.spacing, dtype=key[1], device=key[0]),
            )
        return self._tensors[key]

    def contains(self, z: Tensor) -> Tensor:
        """Bool mask: heights inside ``[z_min, z_max]`` (no clamping needed)."""
        return (z >= self.z_min) & (z <= self.z_max)

    def clamp(self, z: Tensor) -> Tensor:
        return z.clamp(self.z_min, self.z_max)

    def __call__(self, z: Tensor) -> Tensor:
        """q_off(z): ``z [...]`` (any device, floating dtype) -> ``[..., 12]`` on z's device/dtype.
        Cubic Hermite interpolation between nodes (values and exact dq/dz); heights outside the
        range are clamped."""
        z = torch.as_tensor(z)
        if not z.is_floating_point():
            z = z.to(self.dtype)
        qn, dn = self._node_tensors(z.device, z.dtype)
        u = (z.clamp(self.z_min, self.z_max) - self.z_min) / self.spacing
        i = u.floor().clamp(0, len(self.q_nodes) - 2)
        t = (u - i).unsqueeze(-1)
        i = i.long()
        t2, t3 = t * t, t * t * t
        h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + t, 3 * t2 - 2 * t3, t3 - t2
        return h00 * qn[i] + h10 * dn[i] + h01 * qn[i + 1] + h11 * dn[i + 1]


@functools.lru_cache(maxsize=8)
def _build(mjcf: str, digest: str, root: str, z_min: float, z_max: float, spacing: float) -> HeightOffsetTable:
    robot = load_robot(root)
    if str(robot.mjcf) != mjcf:
        raise RuntimeError(f"robot at {root} uses {robot.mjcf}, expected {mjcf}")
    t0 = time.perf_counter()
    geom = LegGeometry.from_robot(robot)
    z_kin_max = geom.max_height
    z_kin_min = geom.height_at_knee(geom.limits[3][1])
    if not z_kin_min < z_min < z_max < z_kin_max:
        raise ValueError(
            f"height range [{z_min}, {z_max}] must lie inside the kinematic range ({z_kin_min:.4f}, {z_kin_max:.4f})"
        )
    m = int(round((z_max - z_min) / spacing))
    if m < 1 or abs(m * spacing - (z_max - z_min)) > 1e-9:
        raise ValueError(f"(z_max - z_min) = {z_max - z_min} is not a multiple of spacing {spacing}")
    z = np.linspace(z_min, z_max, m + 1)
    # continuation from the default pose: from the node nearest the default height up, then down
    i0 = int(np.clip(np.round((robot.default_base_height - z_min) / spacing), 0, m))
    q, dq, err = np.empty((m + 1, 12)), np.empty((m + 1, 12)), np.empty(m + 1)
    up, d_up, e_up = solve_stand_pose_pinocchio(robot, z[i0:], geom.foot_y, robot.default_pos[robot.ids("legs")])
    down, d_dn, e_dn = solve_stand_pose_pinocchio(robot, z[:i0 + 1][::-1], geom.foot_y, up[0])
    q[i0:], dq[i0:], err[i0:] = up, d_up, e_up
    q[:i0 + 1], dq[:i0 + 1], err[:i0 + 1] = down[::-1], d_dn[::-1], e_dn[::-1]
    t_pin = time.perf_counter() - t0
    # cross-check with the analytic leg IK: values, and slopes by central differences
    lk = LegKinematics(geom)

    def analytic(zz: np.ndarray):
        zt = torch.as_tensor(zz, dtype=torch.float64)
        sole = torch.stack(
            [torch.stack([torch.zeros_like(zt), s * geom.foot_y * torch.ones_like(zt), -zt], -1) for s in (1, -1)], -2
        )
        return lk.ik(sole)

    ana = analytic(z)
    diff = float(np.abs(ana.q.numpy() - q).max())
    h = 1e-6
    d_ana = (analytic(z + h).q.numpy() - analytic(z - h).q.numpy()) / (2 * h)
    ddiff = float(np.abs(d_ana - dq).max())
    if diff > 1e-6 or ddiff > 1e-4 or not bool(ana.reachable.all()) or err.max() > 1e-9:
        raise RuntimeError(
            f"height offset table: pinocchio IK and analytic IK disagree (max {diff:.2e} rad, slopes "
            f"{ddiff:.2e} rad/m, residual {err.max():.2e}, analytic reachable {bool(ana.reachable.all())})"
        )
    info = {"build_s": time.perf_counter() - t0, "pinocchio_s": t_pin, "ik_residual": float(err.max()),
            "pin_vs_analytic_rad": diff,
            "pin_vs_analytic_slope": ddiff, "mjcf_sha256": digest}
    return HeightOffsetTable(z_min, z_max, spacing, q, dq, geom.foot_y, z_kin_min, z_kin_max, info)
