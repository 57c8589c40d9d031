"""The arm trajectories of the batched phase machine (:mod:`lalo.task.batched_machine`) in tensors.

Each world's :class:`lalo.task.manipulation.JointTrajectory` is planned on the host at the machine's events; its
last :data:`SEGMENTS` minimum-jerk segments are mirrored here (start, duration, end points) with a table of the
gravity compensation (``UpperBodyIK.gravity_compensated_targets``) at :data:`COMP_NODES` points along each
(unloaded and for the world's box mass), so that the arm targets of every world are sampled in torch at the policy
rate: exact at the waypoints, within ~1e-4 rad between them.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from lalo.env.task_motions import minimum_jerk  # the torch form of JointTrajectory.minimum_jerk

__all__ = ["ArmSegments", "COMP_NODES", "SEGMENTS"]

SEGMENTS = 4        # arm segments mirrored per world (an event appends at most 3; older ones have ended)
COMP_NODES = 9      # gravity-compensation table nodes along a segment


class ArmSegments:
    """The mirrored segments of ``len(masses)`` worlds, all starting at the ``ready`` pose (float64 tensors)."""

    def __init__(self, ik, ready: np.ndarray, masses: np.ndarray, device: torch.device | str):
        self.ik, self.device = ik, device
        N, K = len(masses), SEGMENTS
        f64 = dict(dtype=torch.float64, device=device)
        q0 = torch.as_tensor(ready, **f64)
        self.t0 = torch.full((N, K), math.inf, **f64)
        self.T = torch.ones(N, K, **f64)
        self.qa = q0.repeat(N, K, 1)
        self.qb = q0.repeat(N, K, 1)
        comp0 = self.comp_table(ready, ready)                                       # [2, nodes, nq] (payload 0)
        self.comp = torch.as_tensor(comp0[0], **f64).repeat(N, K, 1, 1)            # payload 0
        self.comp_m = torch.stack([torch.as_tensor(self.comp_table(ready, ready, m)[1], **f64)
                                   for m in masses]).unsqueeze(1).repeat(1, K, 1, 1)  # payload = mass

    def comp_table(self, qa: np.ndarray, qb: np.ndarray, mass: float = 0.0) -> np.ndarray:
        """Gravity-compensation offsets ``tau_static / kp`` [2, nodes, 15] along qa -> qb (payload 0, ``mass``)."""
        u = np.linspace(0.0, 1.0, COMP_NODES)
        out = np.zeros((2, COMP_NODES, len(qa)))
        for j, s in enumerate(u):
            q = qa + (qb - qa) * s
            out[0, j] = self.ik.gravity_compensated_targets(q, 0.0) - q
            out[1, j] = self.ik.gravity_compensated_targets(q, mass) - q if mass > 0 else out[0, j]
        return out

    def mirror(self, i: int, traj, mass: float) -> None:
        """Copy world ``i``'s last :data:`SEGMENTS` segments of ``traj`` (and their compensation tables for
        ``mass`` kg) to the tensors."""
        segs = traj.segments[-SEGMENTS:]
        K = SEGMENTS
        t0 = np.full(K, math.inf)
        T = np.ones(K)
        qa = np.repeat(traj.q_end[None], K, 0)
        qb = qa.copy()
        comp = np.zeros((2, K, COMP_NODES, qa.shape[1]))
        for k, (s0, d, a, b) in enumerate(segs):
            t0[k], T[k], qa[k], qb[k] = s0, d, a, b
            comp[:, k] = self.comp_table(a, b, mass)
        for k in range(len(segs), K):
            comp[:, k] = comp[:, len(segs) - 1]
        f64 = dict(dtype=torch.float64, device=self.device)
        self.t0[i] = torch.as_tensor(t0, **f64)
        self.T[i] = torch.as_tensor(T, **f64)
        self.qa[i] = torch.as_tensor(qa, **f64)
        self.qb[i] = torch.as_tensor(qb, **f64)
        self.comp[i] = torch.as_tensor(comp[0], **f64)
        self.comp_m[i] = torch.as_tensor(comp[1], **f64)

    def targets(self, t: float, payload: torch.Tensor, compensated: bool = True) -> torch.Tensor:
        """[N, 15] ``JointTrajectory.sample(t)`` of every world, gravity-compensated for its ``payload`` [N] kg
        (the box-mass table where it is > 0) unless ``compensated`` is False."""
        N = self.t0.shape[0]
        started = self.t0 <= t                                                  # a prefix of the K slots
        idx = started.sum(1) - 1
        k = idx.clamp(min=0)
        ar = torch.arange(N, device=self.device)
        t0, T = self.t0[ar, k], self.T[ar, k]
        u = torch.where(idx >= 0, minimum_jerk((t - t0) / T), torch.zeros_like(t0))
        qa, qb = self.qa[ar, k], self.qb[ar, k]
        q = qa + (qb - qa) * u[:, None]
        if not compensated:
            return q
        x = u * (COMP_NODES - 1)
        j = x.floor().long().clamp(0, COMP_NODES - 2)
        w = (x - j)[:, None]
        table = torch.where((payload > 0)[:, None, None], self.comp_m[ar, k], self.comp[ar, k])
        comp = table[ar, j] * (1 - w) + table[ar, j + 1] * w
        return q + comp
