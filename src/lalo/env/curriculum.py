"""Upper-body curriculum (paper §III-C-2, following HOMIE): random bounded upper-body joint
targets, linearly interpolated over an interval, with an intensity rho in [0, 1] that rises as
locomotion becomes stable. In ``external`` mode the targets come from
:meth:`UpperBodyTargets.set_targets` (the manipulation controller's interface) and in
``default`` mode the upper body holds the default pose (deployment without a task). With task motions
(:mod:`lalo.env.task_motions`, ``task_motion.probability > 0``) some worlds play the box task's motions instead of
random targets."""
from __future__ import annotations

import torch

from lalo.env.config import UpperBodyCurriculumConfig
from lalo.env.task_motions import TaskMotions


def tracking_success_ratio(mean_episode_sum: torch.Tensor, max_episode_steps: int, step_max: float) -> torch.Tensor:
    """HOMIE's curriculum statistic: the mean lin-vel tracking sum of the finished episodes as a
    fraction of the sum a *full-length* episode of perfect tracking collects (``max_episode_steps``
    x the per-step maximum ``step_max``). Normalising by the full length, as HOMIE's legged_gym code
    does, means early falls count against rho: a policy that tracks well for a second and falls
    must not raise the curriculum."""
    return mean_episode_sum / (max_episode_steps * step_max)


class UpperBodyTargets:
    """Upper-body joint targets [N, n_upper] for the waist and both arms."""

    def __init__(self, cfg: UpperBodyCurriculumConfig, default: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                 num_envs: int, dt: float, generator: torch.Generator):
        self.cfg, self.n, self.dt, self.gen = cfg, num_envs, dt, generator
        self.device = default.device
        self.default, self.lower, self.upper = default, lower, upper
        self.rho = torch.tensor(float(cfg.rho_init), device=self.device)
        shape = (num_envs, default.numel())
        self.start = default.expand(shape).clone()
        self.goal = default.expand(shape).clone()
        self.targets = default.expand(shape).clone()
        self.external = default.expand(shape).clone()
        self.steps_per_interval = max(1, round(cfg.interval_s / dt))
        self.phase = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.motions: TaskMotions | None = None

    def use_task_motions(self, motions: TaskMotions | None) -> None:
        """Play the box task's motions in the curriculum mode (:mod:`lalo.env.task_motions`); None: random only."""
        self.motions = motions

    def _sample_goal(self) -> torch.Tensor:
        """HOMIE's sampler: x ~ truncated exponential with rate 20(1-0.99 rho) on [0,1];
        goal = q0 + x * U(0,1) * (limit - q0) towards a random limit."""
        n, k, g, d = self.n, self.default.numel(), self.gen, self.device
        lam = 20.0 * (1.0 - 0.99 * self.rho)
        u = torch.rand(n, k, device=d, generator=g)
        x = -torch.log(1.0 - u + u * torch.exp(-lam)) / lam
        toward_upper = torch.rand(n, k, device=d, generator=g) < 0.5
        limit = torch.where(toward_upper, self.upper.expand(n, k), self.lower.expand(n, k))
        return self.default + x * torch.rand(n, k, device=d, generator=g) * (limit - self.default)

    def reset(self, mask: torch.Tensor) -> None:
        m = mask.unsqueeze(1)
        for buf in (self.start, self.goal, self.targets):
            buf.copy_(torch.where(m, self.default.expand_as(buf), buf))
        self.phase.copy_(torch.where(mask, 0, self.phase))
        if self.motions is not None:
            self.motions.reset(mask)

    def step(self) -> torch.Tensor:
        """Advance one policy step and return the upper-body targets [N, n_upper]."""
        if self.cfg.mode == "default":
            return self.default.expand(self.n, -1)
        if self.cfg.mode == "external":
            return self.external
        new = self.phase == 0
        goal = self._sample_goal()
        self.start.copy_(torch.where(new.unsqueeze(1), self.targets, self.start))
        self.goal.copy_(torch.where(new.unsqueeze(1), goal, self.goal))
        self.phase.add_(1)
        alpha = (self.phase.float() / self.steps_per_interval).unsqueeze(1)
        self.targets.copy_(self.start + alpha * (self.goal - self.start))
        self.phase.remainder_(self.steps_per_interval)
        if self.motions is not None:  # worlds in a task motion follow it; the random targets resume from its end
            active, q = self.motions.targets()
            self.targets.copy_(torch.where(active.unsqueeze(1), q, self.targets))
            self.phase.copy_(torch.where(active, 0, self.phase))
        return self.targets

    def advance_task_motions(self) -> None:
        """After a step's resets (curriculum mode with task motions): start, move on and end the worlds' task motions,
        which also set the coming step's command and box load (:meth:`TaskMotions.advance`)."""
        if self.motions is not None and self.cfg.mode == "curriculum":
            self.motions.advance(self.phase == 0, self.rho, self.targets)

    def set_targets(self, q: torch.Tensor, envs: torch.Tensor | None = None) -> None:
        """External target interface (``mode=external``): upper-body joint targets [N, n_upper]."""
        q = q.to(self.device, torch.float32).expand_as(self.external)
        q = torch.maximum(torch.minimum(q, self.upper), self.lower)
        if envs is None:
            self.external.copy_(q)
        else:
            self.external.copy_(torch.where(envs.to(self.device).unsqueeze(1), q, self.external))

    def update_rho(self, tracking_ratio: torch.Tensor, any_finished: torch.Tensor) -> None:
        """rho += step (capped at 1) when finished episodes tracked velocity above ``success_ratio``
        of the maximum (HOMIE). Tensors in, tensor out: no host sync."""
        up = any_finished & (tracking_ratio > self.cfg.success_ratio)
        self.rho.copy_(torch.where(up, (self.rho + self.cfg.rho_step).clamp(max=1.0), self.rho))

    def state_dict(self) -> dict:
        return {"rho": float(self.rho)}

    def load_state_dict(self, state: dict) -> None:
        self.rho.fill_(float(state["rho"]))
