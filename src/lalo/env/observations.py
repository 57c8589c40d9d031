"""Observation helpers (Table I) and the physics-step-resolution observation latency.

The frames' layouts (policy, critic, successor, est_target) are declared in :mod:`lalo.frames`.
"""
from __future__ import annotations

import torch

from lalo.frames import POLICY_DIM, POLICY_LAYOUT  # noqa: F401  (re-exported)


def quat_rotate_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate world vectors ``v`` [N,3] into the frame of quaternions ``q`` [N,4] (w, x, y, z)."""
    w, xyz = q[:, :1], q[:, 1:]
    t = 2.0 * torch.cross(xyz, v, dim=1)
    return v - w * t + torch.cross(xyz, t, dim=1)


def projected_gravity(quat: torch.Tensor) -> torch.Tensor:
    g = torch.zeros_like(quat[:, 1:])
    g[:, 2] = -1.0
    return quat_rotate_inverse(quat, g)


class ProprioceptionDelay:
    """Ring buffer of proprioceptive samples at physics-step resolution (motor/IMU latency).

    A sample is ``[pelvis quat (4), base ang vel (3), joint pos (nj), joint vel (nj)]``.
    ``push(samples [K,N,D])`` appends the K physics substeps of one policy step; ``read(delay)``
    returns, per world, the sample ``delay[i]`` physics steps before the newest.
    """

    def __init__(self, num_envs: int, dim: int, max_delay: int, device: torch.device):
        self.size = max_delay + 1
        self.buf = torch.zeros(self.size, num_envs, dim, device=device)
        self.head = torch.zeros((), dtype=torch.long, device=device)  # index of the newest sample
        self.envs = torch.arange(num_envs, device=device)

    def push(self, samples: torch.Tensor) -> None:
        k = samples.shape[0]
        idx = (self.head + 1 + torch.arange(k, device=samples.device)) % self.size
        self.buf.index_copy_(0, idx, samples)
        self.head.copy_(idx[-1])

    def fill(self, mask: torch.Tensor, sample: torch.Tensor) -> None:
        """Overwrite the whole history of worlds in ``mask`` with ``sample`` [N,D] (after a reset)."""
        self.buf.copy_(torch.where(mask.view(1, -1, 1), sample.unsqueeze(0), self.buf))

    def read(self, delay: torch.Tensor) -> torch.Tensor:
        idx = (self.head - delay.clamp(0, self.size - 1)) % self.size
        return self.buf[idx, self.envs]


class ActionDelay:
    """Joint targets issued at policy steps, applied ``delay`` physics steps later.

    For substep k of the current policy step (physics time 5t+k) the applied target is the
    newest one issued at or before 5t+k-delay: resolved for all K substeps at once into
    ``ctrl [K,N,nu]`` so the captured physics loop only copies it.
    """

    def __init__(self, num_envs: int, nu: int, decimation: int, max_delay: int, device: torch.device):
        self.k = decimation
        self.size = max_delay // decimation + 2
        self.buf = torch.zeros(self.size, num_envs, nu, device=device)
        self.head = torch.zeros((), dtype=torch.long, device=device)
        self.envs = torch.arange(num_envs, device=device)
        self.sub = torch.arange(decimation, device=device).view(-1, 1)

    def push(self, target: torch.Tensor) -> None:
        self.head.copy_((self.head + 1) % self.size)
        self.buf.index_copy_(0, self.head.view(1), target.unsqueeze(0))

    def fill(self, mask: torch.Tensor, target: torch.Tensor) -> None:
        self.buf.copy_(torch.where(mask.view(1, -1, 1), target.unsqueeze(0), self.buf))

    def substep_targets(self, delay: torch.Tensor) -> torch.Tensor:
        # steps back from the newest issued target: ceil((delay - k) / K) for substep k
        back = torch.div(delay.view(1, -1) - self.sub + self.k - 1, self.k, rounding_mode="floor").clamp(0, self.size - 1)
        idx = (self.head - back) % self.size
        return self.buf[idx, self.envs.view(1, -1)]
