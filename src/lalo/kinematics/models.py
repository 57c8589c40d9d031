"""One MJCF, three kinematics back-ends: MuJoCo (reference), pinocchio and pytorch-kinematics.

All three load ``robot.mjcf`` (robots/<name>/robot.xml). Joint vectors in lalo are in the
contract's 27-joint order (``robot.joint_names``); each library orders its configuration
vector its own way, so every mapping below is built *by joint name* and checked, never
assumed.

Conventions
-----------
* Base pose: position ``[..., 3]`` and unit quaternion ``[..., 4]`` in MuJoCo's **wxyz**
  order (pinocchio stores xyzw internally; :func:`pin_q` converts).
* FK results are dicts ``name -> (pos [N, 3], rot [N, 3, 3])`` in the world frame.
  Frame names are MJCF body or site names; the defaults (:func:`fk_frames`) are the
  pelvis body, the two foot (sole) sites and the two hand sites.
* pytorch-kinematics builds its chain rooted at the pelvis (``body="pelvis"``) and ignores
  the free joint; :class:`PkModel` re-attaches the base pose in float64.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np
import pinocchio as pin
import pytorch_kinematics as pk
import torch
from torch import Tensor

from lalo.robot import Robot, load_robot

__all__ = [
    "PinModel",
    "PkModel",
    "fk_frames",
    "load_pinocchio",
    "load_pk",
    "mujoco_fk",
    "quat_wxyz_to_matrix",
]


def fk_frames(robot: Robot) -> tuple[str, ...]:
    """Default FK frames: pelvis (base body), left/right sole sites, left/right hand sites."""
    return (robot.base_body, *robot.foot_sites, *robot.hand_sites)


def quat_wxyz_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion(s) ``[..., 4]`` (w, x, y, z) -> rotation matrices ``[..., 3, 3]``."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(*q.shape[:-1], 3, 3)


# --------------------------------------------------------------------------------------------
# MuJoCo (ground truth for the tests)
# --------------------------------------------------------------------------------------------
def mujoco_fk(
    model: mujoco.MjModel,
    robot: Robot,
    q: np.ndarray,
    base_pos: np.ndarray | None = None,
    base_quat: np.ndarray | None = None,
    frames: Sequence[str] | None = None,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``mj_kinematics`` FK for a batch ``q [N, 27]`` (lalo order); base at identity if omitted.

    ``model`` is any model compiled from the robot's MJCF (e.g. ``robot.compile()``); the first
    free joint is taken as the base. Returns ``name -> (pos [N, 3], rot [N, 3, 3])`` (world).
    """
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    n = q.shape[0]
    frames = tuple(frames or fk_frames(robot))
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if not free:
        raise ValueError("model has no free joint (floating base)")
    adr0 = model.jnt_qposadr[free[0]]
    adr = robot.qpos_adr(model)
    bp = np.zeros((n, 3)) if base_pos is None else np.broadcast_to(base_pos, (n, 3))
    bq = np.tile([1.0, 0, 0, 0], (n, 1)) if base_quat is None else np.broadcast_to(base_quat, (n, 4))
    data = mujoco.MjData(model)
    out = {f: (np.empty((n, 3)), np.empty((n, 3, 3))) for f in frames}
    kinds = {}
    for f in frames:
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f) >= 0:
            kinds[f] = ("site", model.site(f).id)
        elif mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f) >= 0:
            kinds[f] = ("body", model.body(f).id)
        else:
            raise KeyError(f"{f!r} is neither a site nor a body of the model")
    for i in range(n):
        data.qpos[:] = model.qpos0
        data.qpos[adr0:adr0 + 3] = bp[i]
        data.qpos[adr0 + 3:adr0 + 7] = bq[i]
        data.qpos[adr] = q[i]
        mujoco.mj_kinematics(model, data)
        for f, (kind, idx) in kinds.items():
            if kind == "site":
                out[f][0][i] = data.site_xpos[idx]
                out[f][1][i] = data.site_xmat[idx].reshape(3, 3)
            else:
                out[f][0][i] = data.xpos[idx]
                out[f][1][i] = data.xmat[idx].reshape(3, 3)
    return out


# --------------------------------------------------------------------------------------------
# pinocchio
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class PinModel:
    """pinocchio model of the robot with a free-flyer root and lalo<->pinocchio index maps.

    ``q_index[i]`` / ``v_index[i]``: position / velocity index in pinocchio's ``q`` / ``v`` of
    lalo joint ``i`` (27 entries, built by name). pinocchio's ``q`` = [base xyz (3), base quat
    xyzw (4), joints]; ``v`` = [base twist (6, local frame), joints].
    """

    robot: Robot
    model: pin.Model
    data: pin.Data
    root_joint: str
    q_index: np.ndarray
    v_index: np.ndarray

    def frame_id(self, name: str) -> int:
        """Frame id of an MJCF body or site name (pinocchio keeps MJCF sites as OP_FRAMEs)."""
        if not self.model.existFrame(name):
            raise KeyError(f"pinocchio model has no frame {name!r}")
        return self.model.getFrameId(name)

    def pin_q(
        self, q: np.ndarray, base_pos: np.ndarray | None = None, base_quat: np.ndarray | None = None
    ) -> np.ndarray:
        """lalo joint vector(s) ``[..., 27]`` (+ base pose, quat **wxyz**) -> pinocchio ``q [..., nq]``."""
        q = np.asarray(q, dtype=np.float64)
        batch = q.shape[:-1]
        out = np.zeros((*batch, self.model.nq))
        out[..., 6] = 1.0
        if base_pos is not None:
            out[..., 0:3] = base_pos
        if base_quat is not None:
            bq = np.broadcast_to(np.asarray(base_quat, dtype=np.float64), (*batch, 4))
            out[..., 3:6] = bq[..., 1:4]
            out[..., 6] = bq[..., 0]
        out[..., self.q_index] = q
        return out

    def fk(
        self,
        q: np.ndarray,
        base_pos: np.ndarray | None = None,
        base_quat: np.ndarray | None = None,
        frames: Sequence[str] | None = None,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Batched FK (a loop over the batch: pinocchio has no batch axis). ``q [N, 27]``."""
        qp = np.atleast_2d(self.pin_q(q, base_pos, base_quat))
        frames = tuple(frames or fk_frames(self.robot))
        ids = [self.frame_id(f) for f in frames]
        n = qp.shape[0]
        out = {f: (np.empty((n, 3)), np.empty((n, 3, 3))) for f in frames}
        for i in range(n):
            pin.framesForwardKinematics(self.model, self.data, qp[i])
            for f, fid in zip(frames, ids):
                m = self.data.oMf[fid]
                out[f][0][i] = m.translation
                out[f][1][i] = m.rotation
        return out


def load_pinocchio(robot: Robot | None = None) -> PinModel:
    """Load ``robot.mjcf`` into pinocchio (``pin.buildModelFromMJCF``) with a free-flyer root.

    The MJCF's ``<freejoint name="root"/>`` is parsed as a ``JointModelFreeFlyer``; if the
    MJCF had none, one is added explicitly as the root joint.
    """
    robot = robot or load_robot()
    model = pin.buildModelFromMJCF(str(robot.mjcf))
    if model.njoints < 2 or model.joints[1].shortname() != "JointModelFreeFlyer":
        model = pin.buildModelFromMJCF(str(robot.mjcf), pin.JointModelFreeFlyer(), "root")
    root = model.names[1]
    q_index, v_index = [], []
    for name in robot.joint_names:
        if not model.existJointName(name):
            raise KeyError(f"pinocchio model of {robot.mjcf.name} lacks joint {name!r}")
        j = model.joints[model.getJointId(name)]
        if j.nq != 1 or j.nv != 1:
            raise ValueError(f"joint {name!r} is not a 1-DoF joint in pinocchio ({j.shortname()})")
        q_index.append(j.idx_q)
        v_index.append(j.idx_v)
    if model.nq != 7 + robot.num_joints:
        raise ValueError(f"pinocchio nq={model.nq}, expected 7 + {robot.num_joints}")
    return PinModel(robot, model, model.createData(), root, np.array(q_index), np.array(v_index))


# --------------------------------------------------------------------------------------------
# pytorch-kinematics
# --------------------------------------------------------------------------------------------
def _pk_mjcf_compat() -> None:
    """pytorch-kinematics 0.10 looks joint types up in a dict keyed by ``mujoco.mjtJoint``
    members; with MuJoCo 4 the lookup key is ``np.int32``, which compares unequal to the
    enum, so every MJCF fails with ``KeyError: np.int32(3)``. Re-key that dict by plain ints
    (which equal both the enum and numpy ints). Idempotent, only touches that lookup table."""
    table = pk.mjcf.JOINT_TYPE_MAP
    items = [(int(k), v) for k, v in table.items()]
    table.clear()
    table.update(items)


class PkModel:
    """pytorch-kinematics chain of the robot (rooted at the pelvis), batched torch FK.

    ``perm``: column ``j`` of the chain's joint vector is lalo joint ``perm[j]``; use
    :meth:`pk_q` to reorder a ``[N, 27]`` lalo joint tensor. The chain is cast to ``dtype``
    (default float64; note pytorch-kinematics builds its link offsets in float32, so the
    constant offsets carry up to ~4e-8 m of rounding at the hands, see tests/kinematics/test_fk.py).
    """

    def __init__(self, robot: Robot | None = None, dtype: torch.dtype = torch.float64, device="cpu"):
        self.robot = robot or load_robot()
        _pk_mjcf_compat()
        self.chain = pk.build_chain_from_mjcf(self.robot.mjcf.read_text(), body=self.robot.base_body)
        self.chain = self.chain.to(dtype=dtype, device=device)
        self.dtype, self.device = dtype, torch.device(device)
        names = self.chain.get_joint_parameter_names()
        if sorted(names) != sorted(self.robot.joint_names):
            raise ValueError(f"pk chain joints {names} differ from robot joints {self.robot.joint_names}")
        self.perm = torch.tensor([self.robot.joint_names.index(n) for n in names], device=self.device)
        # the root frame carries the pelvis body pose of the MJCF (pos 0 0 0.891): remove it
        allf = self.chain.forward_kinematics_tensor(torch.zeros(1, len(names), dtype=dtype, device=device))
        self._root_inv = torch.linalg.inv(allf[self.chain.frame_to_idx[self.robot.base_body], 0])

    def pk_q(self, q: Tensor) -> Tensor:
        """lalo-ordered ``[N, 27]`` -> chain-ordered ``[N, 27]``."""
        return q[..., self.perm.to(q.device)]

    def fk(
        self,
        q: Tensor,
        base_pos: Tensor | None = None,
        base_quat: Tensor | None = None,
        frames: Sequence[str] | None = None,
    ) -> dict[str, tuple[Tensor, Tensor]]:
        """Batched FK: ``q [N, 27]`` lalo order, base pose (quat wxyz) optional (identity)."""
        frames = tuple(frames or fk_frames(self.robot))
        q = torch.atleast_2d(torch.as_tensor(q, dtype=self.dtype, device=self.device))
        t = self.chain.forward_kinematics_tensor(self.pk_q(q))  # [F, N, 4, 4] in the chain root frame
        idx = [self.chain.frame_to_idx[f] for f in frames]
        tf = self._root_inv @ t[idx]  # [len(frames), N, 4, 4] in the pelvis frame
        pos, rot = tf[..., :3, 3], tf[..., :3, :3]
        if base_quat is not None:
            r0 = quat_wxyz_to_matrix(torch.as_tensor(base_quat, dtype=self.dtype, device=self.device))
            pos = (r0 @ pos.unsqueeze(-1)).squeeze(-1)
            rot = r0 @ rot
        if base_pos is not None:
            pos = pos + torch.as_tensor(base_pos, dtype=self.dtype, device=self.device)
        return {f: (pos[i], rot[i]) for i, f in enumerate(frames)}


def load_pk(robot: Robot | None = None, dtype: torch.dtype = torch.float64, device="cpu") -> PkModel:
    """Load ``robot.mjcf`` into pytorch-kinematics (``pk.build_chain_from_mjcf``), float64."""
    return PkModel(robot, dtype=dtype, device=device)
