"""Command sampling: c = [vx*, vy*, wz*, z_b*] (paper §III-A) in walk, stand-still and squat
modes, resampled per world on a random schedule. All batched; no host syncs."""
from __future__ import annotations

import torch

from lalo.env.config import MODES, WALK_KINDS, CommandConfig
DIRECTIONS = ("forward", "backward", "sideways", "turn", "still")
"""Command directions, for tracking by direction (lalo-eval, ``Metrics/speed_ratio_*``): forward c_vx >= t;
backward c_vx <= -t; sideways |c_vx| < t and |c_vy| >= t; turn |c_xy| < t and |c_wz| >= t; still: none of them."""
DIRECTION_THRESHOLD = 0.1
"""t (m/s, rad/s): the default ``commands.zero_threshold``, below which the sampler zeroes a command."""


def command_direction(command: torch.Tensor, threshold: float = DIRECTION_THRESHOLD) -> torch.Tensor:
    """[N] long index into :data:`DIRECTIONS` of commands ``[N, >=3]`` = [vx*, vy*, wz*, ...]."""
    vx, vy, wz = command[:, 0], command[:, 1], command[:, 2]
    t = threshold
    turn = torch.where((vy.abs() < t) & (wz.abs() >= t), 3, 4)
    return torch.where(vx >= t, 0, torch.where(vx <= -t, 1, torch.where(vy.abs() >= t, 2, turn)))


def _uniform(lo: float, hi: float, n: int, device, gen) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, device=device, generator=gen)


class CommandSampler:
    """Holds ``command [N,4]``, ``mode [N]`` (0 walk, 1 stand, 2 squat) and resample timers."""

    def __init__(self, cfg: CommandConfig, num_envs: int, dt: float, device: torch.device, generator: torch.Generator,
                 height_limits: tuple[float, float]):
        self.cfg, self.n, self.dt, self.device, self.gen = cfg, num_envs, dt, device, generator
        lo, hi = height_limits
        for name in ("walk_height", "squat_height"):
            a, b = getattr(cfg, name)
            if a < lo or b > hi:
                raise ValueError(f"commands.{name} = [{a}, {b}] leaves the feasible height range [{lo:.3f}, {hi:.3f}] of q_off(z)")
        if not lo <= cfg.stand_height <= hi:
            raise ValueError(f"commands.stand_height = {cfg.stand_height} outside the feasible range [{lo:.3f}, {hi:.3f}]")
        probs = torch.tensor([cfg.mode_probs.get(m, 0.0) for m in MODES], dtype=torch.float32)
        self.mode_probs = (probs / probs.sum()).to(device)
        self._mode_cdf = self.mode_probs.cumsum(0)  # inverse-CDF sampling: graph-safe, no multinomial
        kinds = torch.tensor([cfg.walk_mix.get(k, 0.0) for k in WALK_KINDS], dtype=torch.float32)
        self._kind_cdf = (kinds / kinds.sum()).cumsum(0).to(device)
        # which of (vx, vy, wz) each walk kind draws: omni, sagittal, lateral, turn, in_place
        self._kind_axes = torch.tensor([[1, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=torch.float32,
                                       device=device)
        self.command = torch.zeros(num_envs, 4, device=device)
        self.command[:, 3] = cfg.stand_height
        self.height_target = self.command[:, 3].clone()  # z_b* the command slews to (cfg.height_rate)
        self._max_dz = None if cfg.height_rate is None else float(cfg.height_rate) * dt
        self.mode = torch.ones(num_envs, dtype=torch.long, device=device)
        self.time_left = torch.zeros(num_envs, device=device)
        self.fixed = torch.zeros(num_envs, dtype=torch.bool, device=device)  # set externally via set()

    @property
    def standing(self) -> torch.Tensor:
        """[N] bool: the worlds that stand (both feet down, the stand pose): the stand and squat modes with
        ``step_in_place`` (a zero walk command steps in place), else every zero-velocity command."""
        if self.cfg.step_in_place:
            return self.mode != 0
        return self.command[:, :3].abs().sum(dim=1) == 0

    def resample(self, mask: torch.Tensor, snap: torch.Tensor | None = None) -> None:
        """Draw new commands for worlds in ``mask`` (bool [N]). Their velocities change at once; their
        height becomes the target that :meth:`tick` slews z_b* to, except in ``snap`` (bool [N]; e.g.
        the worlds being reset, which start at the commanded height) where z_b* jumps to it."""
        c, n, d, g = self.cfg, self.n, self.device, self.gen
        u = torch.rand(n, device=d, generator=g)
        mode = torch.searchsorted(self._mode_cdf, u, right=True).clamp(max=len(MODES) - 1)
        vx, vy, wz = _uniform(*c.lin_vel_x, n, d, g), _uniform(*c.lin_vel_y, n, d, g), _uniform(*c.ang_vel_z, n, d, g)
        walk = mode == 0
        kind = torch.searchsorted(self._kind_cdf, torch.rand(n, device=d, generator=g), right=True)
        axes = self._kind_axes[kind.clamp(max=len(WALK_KINDS) - 1)]
        vel = torch.stack([vx, vy, wz], dim=1) * axes * walk.unsqueeze(1)
        small = vel[:, :2].norm(dim=1) < c.zero_threshold
        vel[:, :2] = torch.where(small.unsqueeze(1), torch.zeros_like(vel[:, :2]), vel[:, :2])
        vel[:, 2] = torch.where(vel[:, 2].abs() < c.zero_threshold, torch.zeros_like(vel[:, 2]), vel[:, 2])
        height = torch.where(walk, _uniform(*c.walk_height, n, d, g),
                             torch.where(mode == 2, _uniform(*c.squat_height, n, d, g), torch.full((n,), c.stand_height, device=d)))
        m = mask & ~self.fixed
        self.height_target.copy_(torch.where(m, height, self.height_target))
        self.command[:, :3].copy_(torch.where(m.unsqueeze(1), vel, self.command[:, :3]))
        self._snap_heights(snap)
        self.mode.copy_(torch.where(m, mode, self.mode))
        self.time_left.copy_(torch.where(mask, _uniform(*c.resample_interval_s, n, d, g), self.time_left))

    def _snap_heights(self, snap: torch.Tensor | None) -> None:
        """z_b* = target in ``snap`` (everywhere without a height rate)."""
        if self._max_dz is None:
            self.command[:, 3].copy_(self.height_target)
        elif snap is not None:
            self.command[:, 3].copy_(torch.where(snap, self.height_target, self.command[:, 3]))

    def tick(self) -> torch.Tensor:
        """Advance one policy step: z_b* moves towards its target by at most ``height_rate * dt``;
        timers run down. Returns the worlds whose command is due (bool [N])."""
        if self._max_dz is not None:
            dz = (self.height_target - self.command[:, 3]).clamp(-self._max_dz, self._max_dz)
            self.command[:, 3].add_(dz)
        self.time_left -= self.dt
        return self.time_left <= 0

    def set(self, command: torch.Tensor, envs: torch.Tensor | None = None, mode: str | torch.Tensor | None = None) -> None:
        """Hold ``command`` ([N,4] or [4]) fixed for ``envs`` (bool [N]; all if None) until :meth:`release`.
        The velocities apply at once; z_b* slews to the new height at ``height_rate`` (a reset snaps it).
        ``mode``: one of :data:`MODES` or a long [N] tensor of mode indices; None = walk for a moving command,
        else squat (a zero command stands). A stand or squat mode needs a zero velocity command."""
        mask = torch.ones(self.n, dtype=torch.bool, device=self.device) if envs is None else envs.to(self.device)
        cmd = command.to(self.device, torch.float32).expand(self.n, 4)
        moving = cmd[:, :3].abs().sum(1) > 0
        if mode is None:
            m = torch.where(moving, 0, 2)
        elif isinstance(mode, str):
            if mode not in MODES:
                raise ValueError(f"unknown command mode {mode!r}; known: {list(MODES)}")
            m = torch.full((self.n,), MODES.index(mode), dtype=torch.long, device=self.device)
        else:
            m = mode.to(self.device, torch.long).expand(self.n)
        if mode is not None and bool(((m != 0) & moving & mask).any()):  # set() is not in the step path
            raise ValueError("the stand and squat modes need a zero velocity command [0, 0, 0, z]")
        self.height_target.copy_(torch.where(mask, cmd[:, 3], self.height_target))
        self.command[:, :3].copy_(torch.where(mask.unsqueeze(1), cmd[:, :3], self.command[:, :3]))
        self._snap_heights(None)  # with a height rate, z_b* slews to the new height as in training
        self.mode.copy_(torch.where(mask, m, self.mode))
        self.fixed |= mask

    def release(self) -> None:
        self.fixed.zero_()
