"""Two-paddle upper-body IK with pinocchio (waist yaw + both 7-DoF arms, 15 joints; paper §III-E).

The robot's hands are flat paddles (``robot.yaml`` ``hands``: sites on the inner faces). A paddle
target is a frame at the face centre, oriented as the paddle body: for both paddles the y axis points
to the robot's left (out of the left paddle's face, into the right paddle's face: both paddles'
y axes are the box's lateral axis in a grasp), the z axis runs along the paddle from the tip to the
wrist. The IK works in the **pelvis frame** (the legs do not move the hands relative to
it) and solves both paddles at once with damped least squares in the paddles' local frames, with

* the face normal's direction and the face-centre position as hard goals (accepted within
  ``pos_tol`` = 5 mm and ``normal_tol``),
* the rotation about the face normal (the paddle's pitch in the box face) as a soft goal
  (``twist_weight``), so a reach the paddle cannot make at the requested pitch still succeeds flat
  on the face,
* joint limits (with a margin) by projection after every step and a posture bias toward
  ``q_rest`` in the null space,
* static torque limits while holding a box (:meth:`UpperBodyIK.holding_statics`): the paddle faces are
  flat contact patches, so the box acts on each paddle with a contact *wrench*, not a force at the face
  centre. The wrench is a sum of forces at the patch corners, each inside MuJoCo's pyramidal friction
  cone (the scene's ``cone="pyramidal"``, the paddle's friction), with each paddle's normal force at
  least the squeeze ``squeeze_n`` (the friction it takes to hold the box, with the planner's safety
  factor) and the two wrenches balancing the box's weight at its centre of mass. Among those, a linear
  program (scipy's HiGHS) takes the one with the smallest largest ``|tau_j| / effort_j`` of
  ``tau = g(q) - sum_h J_h^T w_h``; it must stay within ``torque_margin``. The corners are pulled in to
  ``cop_fraction`` of the patch, so the centre of pressure keeps a margin from the paddle's edges.
  (A force at the face centre, :meth:`UpperBodyIK.static_torque`, puts the whole squeeze 0.14 m from the
  wrist-roll axis: 8.6 Nm for a 10 kg box, where a flat paddle pressed on a flat face shifts its centre of
  pressure toward the wrist and needs about 5 Nm.)

A target that fails any check is **refused**: :meth:`UpperBodyIK.solve` returns an
:class:`IKResult` with ``ok=False`` and ``reason`` naming what failed, and
:meth:`UpperBodyIK.solve_or_raise` raises :class:`UnreachableError`; a caller never gets a joint
vector for a pose the arms cannot hold.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pinocchio as pin
from scipy.optimize import linprog

from lalo.robot import Robot, load_robot

__all__ = ["GraspStatics", "IKConfig", "IKResult", "UnreachableError", "UpperBodyIK", "GRAVITY"]

GRAVITY = 9.81


class UnreachableError(ValueError):
    """A manipulation target the upper body cannot reach or hold; ``result.reason`` says why."""

    def __init__(self, what: str, result: "IKResult"):
        super().__init__(f"{what}: {result.reason}")
        self.result = result


@dataclasses.dataclass(frozen=True)
class IKConfig:
    pos_tol: float = 0.005            # m, accepted face-centre error (the 5 mm)
    normal_tol_deg: float = 3.0       # accepted angle between achieved and wanted face normals
    twist_weight: float = 0.05        # weight of the rotation about the face normal (soft)
    max_iters: int = 300
    damping: float = 1e-3             # DLS damping (lambda^2)
    step_limit: float = 0.2           # rad, largest joint step per iteration
    limit_margin: float = 0.02        # rad kept from the joint limits
    posture_gain: float = 0.05        # null-space pull toward q_rest per iteration
    torque_margin: float = 0.9        # static torque must stay below this fraction of the effort limit
    cop_fraction: float = 0.7         # the centre of pressure stays within this fraction of the paddle's half-sizes


@dataclasses.dataclass
class IKResult:
    """The outcome of one IK solve. ``q`` [15] is the upper-body joint vector (``robot.ids("upper_body")``
    order); when ``ok`` is False, ``reason`` says what failed and ``q`` must not be commanded."""

    ok: bool
    q: np.ndarray
    reason: str
    pos_err: np.ndarray        # [2] m, face-centre error of the left / right paddle
    normal_err_deg: np.ndarray  # [2]
    twist_err_deg: np.ndarray   # [2] rotation about the face normal left from the requested pitch
    torque: np.ndarray          # [15] static torque at q with the payload (Nm)
    torque_ratio: float         # max |torque| / effort limit over the upper body
    iterations: int


@dataclasses.dataclass
class GraspStatics:
    """Static torques holding a box between the paddles (:meth:`UpperBodyIK.holding_statics`).

    ``wrench`` [2, 6]: force and moment (about the face centre, pelvis axes) of the box on the left / right
    paddle; ``normal`` [2]: their normal (squeeze) forces (N); ``cop`` [2, 2]: centre of pressure in each
    face (m, along the paddle's x and z from the face centre); ``torque`` [15] (Nm); ``ratio``: largest
    ``|torque| / effort``."""

    torque: np.ndarray
    ratio: float
    wrench: np.ndarray
    normal: np.ndarray
    cop: np.ndarray


class UpperBodyIK:
    """IK of the waist and both arms to two paddle-face targets given in the pelvis frame.

    Example::

        ik = UpperBodyIK()
        res = ik.solve(T_left, T_right, payload_kg=5.0, squeeze_n=40.0)   # 4x4 each, pelvis frame
        if not res.ok: print(res.reason)
    """

    def __init__(self, robot: Robot | None = None, cfg: IKConfig | None = None):
        from lalo.kinematics.models import load_pinocchio

        self.robot = robot or load_robot()
        self.cfg = cfg or IKConfig()
        self.pm = load_pinocchio(self.robot)
        self.model, self.data = self.pm.model, self.pm.data
        self.upper_ids = self.robot.ids("upper_body")
        self.names = tuple(self.robot.joint_names[i] for i in self.upper_ids)
        self.q_idx = self.pm.q_index[self.upper_ids]
        self.v_idx = self.pm.v_index[self.upper_ids]
        rng = self.robot.joint_range[self.upper_ids]
        m = self.cfg.limit_margin
        self.lower, self.upper = rng[:, 0] + m, rng[:, 1] - m
        self.effort = self.robot.effort_limit[self.upper_ids]
        self.kp = self.robot.kp[self.upper_ids]
        self.frames = tuple(self.pm.frame_id(s) for s in self.robot.hand_sites)  # left, right
        self.q_default = self.robot.default_pos[self.upper_ids].copy()
        self._q_full = self.robot.default_pos.copy()
        # the paddle faces (MuJoCo geoms of the hand bodies): half-sizes along the paddle's x and z, friction
        mj = mujoco.MjModel.from_xml_path(str(self.robot.mjcf))
        geoms = [g for g in range(mj.ngeom) if mj.geom_bodyid[g] == mj.body(self.robot.hand_bodies[0]).id
                 and mj.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
        if not geoms:
            raise ValueError(f"{self.robot.mjcf.name}: hand body {self.robot.hand_bodies[0]!r} has no box geom (paddle)")
        self.face_half = mj.geom_size[geoms[0]][[0, 2]].copy()   # [x, z] half-sizes of the face (m)
        self.face_friction = float(mj.geom_friction[geoms[0], 0])  # MuJoCo takes the larger of the two geoms'

    # -- kinematics ------------------------------------------------------------------------------
    def _pin_q(self, q_upper: np.ndarray) -> np.ndarray:
        q = self._q_full.copy()
        q[self.upper_ids] = q_upper
        return self.pm.pin_q(q)

    def fk(self, q_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left and right paddle-face frames (4x4, pelvis frame) at upper-body joints ``q_upper`` [15]."""
        pin.framesForwardKinematics(self.model, self.data, self._pin_q(q_upper))
        return tuple(self.data.oMf[f].homogeneous.copy() for f in self.frames)

    def static_torque(self, q_upper: np.ndarray, payload_kg: float = 0.0, squeeze_n: float = 0.0) -> np.ndarray:
        """Static upper-body torques [15] (Nm) holding the arms and a box: gravity of the links, each paddle
        carrying half the payload's weight and pressing ``squeeze_n`` on the box (the box pushes back
        along each paddle's face normal)."""
        qp = self._pin_q(q_upper)
        tau = pin.computeGeneralizedGravity(self.model, self.data, qp)[self.v_idx].copy()
        pin.computeJointJacobians(self.model, self.data, qp)
        pin.updateFramePlacements(self.model, self.data)
        for fid, side in zip(self.frames, (1.0, -1.0)):
            J = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED)[:3, self.v_idx]
            normal = side * self.data.oMf[fid].rotation[:, 1]  # away from the box: +y of the left paddle, -y of the right
            # force of the box on the paddle: its weight share (down) and the reaction of the squeeze (outward)
            f = np.array([0.0, 0.0, -0.5 * payload_kg * GRAVITY]) + squeeze_n * normal
            tau -= J.T @ f  # generalized gravity is the torque the motors must supply; external forces reduce it
        return tau

    def holding_statics(self, q_upper: np.ndarray, payload_kg: float, squeeze_n: float = 0.0,
                        box_com: np.ndarray | None = None) -> GraspStatics:
        """The least-loading static torques [15] holding a box of ``payload_kg`` between the paddle faces at
        ``q_upper``: a linear program over the contact wrenches of the two face patches (module docstring).
        ``box_com`` [3] (pelvis frame): the box's centre of mass; None: midway between the face centres.
        ``squeeze_n``: the least normal force per paddle."""
        if not (np.isfinite(payload_kg) and payload_kg >= 0 and np.isfinite(squeeze_n) and squeeze_n >= 0):
            raise ValueError(f"payload {payload_kg} kg / squeeze {squeeze_n} N must be finite and >= 0")
        cfg = self.cfg
        qp = self._pin_q(q_upper)
        g = pin.computeGeneralizedGravity(self.model, self.data, qp)[self.v_idx].copy()
        pin.computeJointJacobians(self.model, self.data, qp)
        pin.updateFramePlacements(self.model, self.data)
        mu = self.face_friction
        hx, hz = cfg.cop_fraction * self.face_half
        origins, cols, A, cop_rows = [], [], [], []
        for fid, side in zip(self.frames, (1.0, -1.0)):
            M = self.data.oMf[fid]
            o, R = M.translation.copy(), M.rotation
            n, tx, tz = side * R[:, 1], R[:, 0], R[:, 2]  # force of the box on the paddle pushes it outward
            J = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED)[:, self.v_idx]
            origins.append(o)
            for a in (-hx, hx):
                for b in (-hz, hz):
                    r = a * tx + b * tz
                    for t_dir in (tx, -tx, tz, -tz):  # the edges of MuJoCo's pyramidal friction cone
                        d = n + mu * t_dir
                        w = np.concatenate([d, np.cross(r, d)])
                        cols.append((len(origins) - 1, o + r, d))
                        A.append(-J.T @ w)
                        cop_rows.append((a, b))
        A = np.array(A).T                                  # [15, K]: tau = g + A lam
        K = A.shape[1]
        c = np.mean(origins, axis=0) if box_com is None else np.asarray(box_com, dtype=np.float64)
        # the box in equilibrium: the paddles carry its weight, no net moment about its centre of mass
        Aeq = np.zeros((6, K))
        for k, (_, p, d) in enumerate(cols):
            Aeq[:3, k], Aeq[3:, k] = d, np.cross(p - c, d)
        beq = np.array([0.0, 0.0, -payload_kg * GRAVITY, 0.0, 0.0, 0.0])
        side_of = np.array([h for h, _, _ in cols])
        # variables [lam (K), s]: minimise s with |g + A lam| <= s effort, normal force per paddle >= squeeze_n
        e = self.effort
        Aub = np.block([[A, -e[:, None]], [-A, -e[:, None]],
                        [-(side_of == 0)[None, :].astype(float), np.zeros((1, 1))],
                        [-(side_of == 1)[None, :].astype(float), np.zeros((1, 1))]])
        bub = np.concatenate([-g, g, [-squeeze_n, -squeeze_n]])
        cost = np.concatenate([np.full(K, 1e-6), [1.0]])   # a tie-break toward the smallest squeeze
        res = linprog(cost, A_ub=Aub, b_ub=bub, A_eq=np.hstack([Aeq, np.zeros((6, 1))]), b_eq=beq,
                      bounds=[(0, None)] * (K + 1), method="highs")
        if res.status != 0:
            nan = np.full(len(g), np.nan)
            return GraspStatics(nan, float("inf"), np.full((2, 6), np.nan), np.full(2, np.nan), np.full((2, 2), np.nan))
        lam = res.x[:K]
        tau = g + A @ lam
        wrench, normal, cop = np.zeros((2, 6)), np.zeros(2), np.zeros((2, 2))
        for k, (h, p, d) in enumerate(cols):
            wrench[h, :3] += lam[k] * d
            wrench[h, 3:] += lam[k] * np.cross(p - origins[h], d)
            normal[h] += lam[k]
            cop[h] += lam[k] * np.array(cop_rows[k])
        cop /= np.maximum(normal, 1e-9)[:, None]
        return GraspStatics(tau, float(np.max(np.abs(tau) / e)), wrench, normal, cop)

    # -- solve -----------------------------------------------------------------------------------
    def solve(self, T_left: np.ndarray, T_right: np.ndarray, q_seed: np.ndarray | None = None,
              q_rest: np.ndarray | None = None, payload_kg: float = 0.0, squeeze_n: float = 0.0,
              box_com: np.ndarray | None = None) -> IKResult:
        """Joint vector [15] putting the paddle faces on ``T_left`` / ``T_right`` (4x4, pelvis frame); with a
        payload, held between the faces with at least ``squeeze_n`` per paddle, its centre of mass at
        ``box_com`` [3] (None: midway between the targets)."""
        cfg = self.cfg
        targets = [np.asarray(T, dtype=np.float64) for T in (T_left, T_right)]
        for side, T in zip(("left", "right"), targets):
            if T.shape != (4, 4) or not np.isfinite(T).all():
                return self._refused(f"{side} paddle target is not a finite 4x4 transform", q_seed)
            R = T[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
                return self._refused(f"{side} paddle target rotation is not a rotation matrix", q_seed)
        if not (np.isfinite(payload_kg) and payload_kg >= 0 and np.isfinite(squeeze_n) and squeeze_n >= 0):
            return self._refused(f"payload {payload_kg} kg / squeeze {squeeze_n} N must be finite and >= 0", q_seed)
        goals = [pin.SE3(T[:3, :3], T[:3, 3]) for T in targets]
        q = np.clip(self.q_default if q_seed is None else np.asarray(q_seed, dtype=np.float64), self.lower, self.upper)
        rest = self.q_default if q_rest is None else np.asarray(q_rest, dtype=np.float64)
        w = np.sqrt(np.array([1.0, 1.0, 1.0, 1.0, cfg.twist_weight, 1.0]))  # rotation about local y is soft
        W = np.concatenate([w, w])
        it = 0
        for it in range(1, cfg.max_iters + 1):
            qp = self._pin_q(q)
            pin.computeJointJacobians(self.model, self.data, qp)
            pin.updateFramePlacements(self.model, self.data)
            errs, jacs = [], []
            for fid, goal in zip(self.frames, goals):
                iMd = self.data.oMf[fid].actInv(goal)  # goal seen from the current paddle frame
                J = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL)[:, self.v_idx]
                errs.append(pin.log6(iMd).vector)    # twist to the goal, local frame (pinocchio's IK example)
                jacs.append(pin.Jlog6(iMd.inverse()) @ J)
            if self._converged(goals):
                break
            e = np.concatenate(errs) * W
            J = np.concatenate(jacs) * W[:, None]
            JJt = J @ J.T + cfg.damping * np.eye(12)
            dq = J.T @ np.linalg.solve(JJt, e)
            N = np.eye(len(q)) - J.T @ np.linalg.solve(JJt, J)
            dq += N @ (cfg.posture_gain * (rest - q))
            step = np.max(np.abs(dq))
            if step > cfg.step_limit:
                dq *= cfg.step_limit / step
            q = np.clip(q + dq, self.lower, self.upper)
        return self._check(q, goals, it, payload_kg, squeeze_n, box_com)

    def solve_or_raise(self, what: str, T_left: np.ndarray, T_right: np.ndarray, **kw) -> IKResult:
        res = self.solve(T_left, T_right, **kw)
        if not res.ok:
            raise UnreachableError(what, res)
        return res

    # -- checks ----------------------------------------------------------------------------------
    def _errors(self, q: np.ndarray | None, goals: list[pin.SE3]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Face-centre error (m), face-normal and twist angles (deg) of both paddles; ``q`` None: the frames
        placed last."""
        if q is not None:
            pin.framesForwardKinematics(self.model, self.data, self._pin_q(q))
        pos, nrm, twist = np.zeros(2), np.zeros(2), np.zeros(2)
        for i, (fid, goal) in enumerate(zip(self.frames, goals)):
            cur = self.data.oMf[fid]
            pos[i] = np.linalg.norm(cur.translation - goal.translation)
            nrm[i] = np.degrees(np.arccos(np.clip(cur.rotation[:, 1] @ goal.rotation[:, 1], -1.0, 1.0)))
            twist[i] = np.degrees(np.arccos(np.clip(cur.rotation[:, 2] @ goal.rotation[:, 2], -1.0, 1.0)))
        return pos, nrm, twist

    def _converged(self, goals: list[pin.SE3]) -> bool:
        pos, nrm, twist = self._errors(None, goals)
        return bool(pos.max() < 0.2 * self.cfg.pos_tol and nrm.max() < 0.2 * self.cfg.normal_tol_deg
                    and twist.max() < 0.5)

    def _check(self, q: np.ndarray, goals: list[pin.SE3], iters: int, payload_kg: float, squeeze_n: float,
               box_com: np.ndarray | None = None) -> IKResult:
        cfg = self.cfg
        pos, nrm, twist = self._errors(q, goals)
        if payload_kg > 0.0:
            if box_com is None:
                box_com = 0.5 * (goals[0].translation + goals[1].translation)
            tau = self.holding_statics(q, payload_kg, squeeze_n, box_com).torque
        else:
            tau = self.static_torque(q, 0.0, squeeze_n)
        ratio_j = np.abs(tau) / self.effort
        reasons = []
        at_limit = [self.names[i] for i in range(len(q)) if q[i] <= self.lower[i] + 1e-6 or q[i] >= self.upper[i] - 1e-6]
        for i, side in enumerate(("left", "right")):
            if pos[i] > cfg.pos_tol:
                reasons.append(f"{side} paddle {1e3 * pos[i]:.0f} mm from its target (tolerance {1e3 * cfg.pos_tol:.0f} mm)")
            elif nrm[i] > cfg.normal_tol_deg:
                reasons.append(f"{side} paddle face tilted {nrm[i]:.1f} deg from the target face "
                               f"(tolerance {cfg.normal_tol_deg:.1f} deg)")
        if reasons and at_limit:
            reasons.append("joint(s) at their limit: " + ", ".join(at_limit))
        if not reasons and not np.isfinite(tau).all():
            reasons.append(f"no contact wrench of the paddle faces holds {payload_kg:.1f} kg here")
        elif not reasons and ratio_j.max() > cfg.torque_margin:
            j = int(np.argmax(ratio_j))
            reasons.append(f"{self.names[j]} needs {abs(tau[j]):.1f} Nm to hold {payload_kg:.1f} kg "
                           f"(limit {self.effort[j]:.1f} Nm x margin {cfg.torque_margin})")
        return IKResult(ok=not reasons, q=q, reason="; ".join(reasons) if reasons else "ok", pos_err=pos,
                        normal_err_deg=nrm, twist_err_deg=twist, torque=tau, torque_ratio=float(ratio_j.max()),
                        iterations=iters)

    def _refused(self, reason: str, q_seed: np.ndarray | None) -> IKResult:
        q = self.q_default.copy() if q_seed is None else np.asarray(q_seed, dtype=np.float64).copy()
        nan2 = np.full(2, np.nan)
        return IKResult(False, q, reason, nan2, nan2, nan2, np.full(len(q), np.nan), float("nan"), 0)

    def gravity_compensated_targets(self, q_upper: np.ndarray, payload_kg: float = 0.0,
                                    squeeze_n: float = 0.0) -> np.ndarray:
        """PD targets that hold ``q_upper`` under load: ``q + tau_static / kp`` (position actuators only
        produce torque from a tracking error, so the target leads the pose by the sag the load would cause)."""
        return q_upper + self.static_torque(q_upper, payload_kg, squeeze_n) / self.kp
