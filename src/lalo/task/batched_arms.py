"""The arm trajectories of N worlds in tensors, for :class:`lalo.task.batched_machine.BatchedTaskMachine`.

Each world keeps its :class:`lalo.task.manipulation.JointTrajectory` on the host (waypoints are appended at the
machine's few events); :meth:`BatchedArmTrajectories.mirror` copies its last :data:`SEGMENTS` segments and their
gravity-compensation tables into tensors, and :meth:`BatchedArmTrajectories.targets` samples every world at the
policy rate in torch: minimum-jerk segments as ``JointTrajectory.sample``, plus ``tau_static / kp`` of
``UpperBodyIK.gravity_compensated_targets`` interpolated over :data:`COMP_NODES` nodes per segment (exact at
the nodes, within ~1e-4 rad between them).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from lalo.task.manipulation import ArmPlanner, JointTrajectory
from lalo.task.phases import MachineConfig

__all__ = ["BatchedArmTrajectories", "COMP_NODES", "SEGMENTS", "minimum_jerk"]

SEGMENTS = 4        # arm segments mirrored per world (an event appends at most 3; older ones have ended)
COMP_NODES = 9      # gravity-compensation table nodes along a segment


def minimum_jerk(s: torch.Tensor) -> torch.Tensor:
    """The minimum-jerk profile 10 s³ - 15 s⁴ + 6 s⁵ of ``JointTrajectory`` (s clamped to [0, 1])."""
    s = s.clamp(0.0, 1.0)
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)


class BatchedArmTrajectories:
    """Per-world arm trajectories (host) mirrored into [N, SEGMENTS, ...] tensors (device).

    Args:
        planner: the shared arm planner (its ``ready`` pose starts every trajectory).
        mass: [N] kg each world's arms are compensated for while it holds the box.
        cfg: the machine's speeds (``waist_speed``, ``arm_speed_fraction``).
    """

    def __init__(self, planner: ArmPlanner, mass: np.ndarray, cfg: MachineConfig, device: torch.device):
        self.planner, self.mass_np, self.device = planner, np.asarray(mass, dtype=np.float64), device
        N, K = len(self.mass_np), SEGMENTS
        f64 = dict(dtype=torch.float64, device=device)
        vmax = planner.robot.velocity_limit[planner.ik.upper_ids].copy()
        vmax[0] = cfg.waist_speed / cfg.arm_speed_fraction  # the waist swings the box: slow
        self.host = [JointTrajectory(planner.ready, vmax, speed_fraction=cfg.arm_speed_fraction) for _ in range(N)]
        ready = torch.as_tensor(planner.ready, **f64)
        self.seg_t0 = torch.full((N, K), math.inf, **f64)
        self.seg_T = torch.ones(N, K, **f64)
        self.seg_qa = ready.repeat(N, K, 1)
        self.seg_qb = ready.repeat(N, K, 1)
        comp0 = self._comp_table(planner.ready, planner.ready)                          # [2, nodes, nq] (payload 0)
        self.seg_comp = torch.as_tensor(comp0[0], **f64).repeat(N, K, 1, 1)             # payload 0
        self.seg_comp_m = torch.stack([torch.as_tensor(self._comp_table(planner.ready, planner.ready, m)[1], **f64)
                                       for m in self.mass_np]).unsqueeze(1).repeat(1, K, 1, 1)  # payload = mass
        self.t_end = torch.zeros(N, **f64)

    def __getitem__(self, i: int) -> JointTrajectory:
        """World ``i``'s host trajectory (append waypoints with ``go_to``, then :meth:`mirror`)."""
        return self.host[i]

    def _comp_table(self, qa: np.ndarray, qb: np.ndarray, mass: float = 0.0) -> np.ndarray:
        """Gravity-compensation offsets ``tau_static / kp`` [2, nodes, 15] along qa -> qb (payload 0, ``mass``)."""
        ik = self.planner.ik
        u = np.linspace(0.0, 1.0, COMP_NODES)
        out = np.zeros((2, COMP_NODES, len(qa)))
        for j, s in enumerate(u):
            q = qa + (qb - qa) * s
            out[0, j] = ik.gravity_compensated_targets(q, 0.0) - q
            out[1, j] = ik.gravity_compensated_targets(q, mass) - q if mass > 0 else out[0, j]
        return out

    def mirror(self, i: int) -> None:
        """Copy world ``i``'s last :data:`SEGMENTS` trajectory segments (and their compensation tables) to tensors."""
        segs = self.host[i].segments[-SEGMENTS:]
        K = SEGMENTS
        t0 = np.full(K, math.inf)
        T = np.ones(K)
        qa = np.repeat(self.host[i].q_end[None], K, 0)
        qb = qa.copy()
        comp = np.zeros((2, K, COMP_NODES, qa.shape[1]))
        for k, (s0, d, a, b) in enumerate(segs):
            t0[k], T[k], qa[k], qb[k] = s0, d, a, b
            comp[:, k] = self._comp_table(a, b, float(self.mass_np[i]))
        for k in range(len(segs), K):
            comp[:, k] = comp[:, len(segs) - 1]
        f64 = dict(dtype=torch.float64, device=self.device)
        self.seg_t0[i] = torch.as_tensor(t0, **f64)
        self.seg_T[i] = torch.as_tensor(T, **f64)
        self.seg_qa[i] = torch.as_tensor(qa, **f64)
        self.seg_qb[i] = torch.as_tensor(qb, **f64)
        self.seg_comp[i] = torch.as_tensor(comp[0], **f64)
        self.seg_comp_m[i] = torch.as_tensor(comp[1], **f64)
        self.t_end[i] = self.host[i].t_end

    def targets(self, t: float, payload: torch.Tensor, compensated: bool = True) -> torch.Tensor:
        """[N, 15] ``JointTrajectory.sample(t)`` of every world, gravity-compensated for its ``payload`` [N] kg
        (``UpperBodyIK.gravity_compensated_targets``; > 0: the world's box mass) unless ``compensated`` is False."""
        N = len(self.host)
        started = self.seg_t0 <= t                                              # a prefix of the K slots
        idx = started.sum(1) - 1
        k = idx.clamp(min=0)
        ar = torch.arange(N, device=self.device)
        t0, T = self.seg_t0[ar, k], self.seg_T[ar, k]
        u = torch.where(idx >= 0, minimum_jerk((t - t0) / T), torch.zeros_like(t0))
        qa, qb = self.seg_qa[ar, k], self.seg_qb[ar, k]
        q = qa + (qb - qa) * u[:, None]
        if not compensated:
            return q
        x = u * (COMP_NODES - 1)
        j = x.floor().long().clamp(0, COMP_NODES - 2)
        w = (x - j)[:, None]
        table = torch.where((payload > 0)[:, None, None], self.seg_comp_m[ar, k], self.seg_comp[ar, k])
        comp = table[ar, j] * (1 - w) + table[ar, j + 1] * w
        return q + comp
