"""The episode statistics a LaloEnv logs in ``extras["log"]`` (rsl-rl's logger writes them to TensorBoard): per-term
reward means of finished episodes, terminations, numerical-failure counters, tracking metrics, speed ratios by
command direction, the randomization's log keys and, when on, the task motions'. Tensors only (no host syncs): part
of the step graphs."""
from __future__ import annotations

import torch

from lalo.env.commands import DIRECTIONS, command_direction
from lalo.env.curriculum import tracking_success_ratio
from lalo.env.reward_state import RewardState


class EpisodeLog:
    """The logging part of :class:`~lalo.env.env.LaloEnv` (its buffers are made in ``LaloEnv.__init__``)."""

    def _episode_log(self, dones: torch.Tensor, state: RewardState, with_log: bool) -> dict[str, torch.Tensor]:
        """extras['log']: per-term episode means of finished worlds (per second), curriculum, randomization.

        Computed every ``LOG_INTERVAL_STEPS`` policy steps (the episodes finishing on those steps are
        the logged sample); on the other steps the finished worlds' sums are only zeroed. The
        curriculum statistic goes to ``_rho_ratio``/``_rho_any``; :meth:`_finish_step` applies it.
        """
        if not with_log:
            self.rewards.zero_episode_sums(dones)
            return {}
        out: dict[str, torch.Tensor] = {}
        finished = dones.float().sum()
        any_done = finished > 0
        sums = self.rewards.reset_episode_sum_means(dones)  # [n_terms], None before the first compute
        if sums is not None:
            # hold the latest finished-episode means so steps without a finished episode don't log zeros
            self._ep_held.copy_(torch.where(any_done, sums / self.cfg.terminations.episode_length_s, self._ep_held))
            snapshot = self._ep_held.clone()
            for i, k in enumerate(self.rewards.weights):
                out[f"Episode_Reward/{k}"] = snapshot[i]
        # curriculum: lin-vel tracking of finished episodes vs a full-length episode at the maximum (weight * dt per step)
        if self._rho_update_on:
            w = self.rewards.weights["lin_vel_tracking"]
            # held mean of the latest finished episodes (per second) -> episode sum, vs a full episode at the maximum
            mean_sum = out["Episode_Reward/lin_vel_tracking"] * self.cfg.terminations.episode_length_s
            self._rho_ratio.copy_(tracking_success_ratio(mean_sum, self.max_episode_length, w))
            self._rho_any.copy_(any_done)
        out["Episode/terminations"] = (dones & (self.episode_length_buf < self.max_episode_length)).float().sum()
        out["Sim/nonfinite_resets_total"] = self.nonfinite_count.float()
        out["Sim/overflow_resets_total"] = self.overflow_count.float()
        out["Sim/nonphysical_resets_total"] = self.nonphysical_count.float()
        ok = ~self._failed  # the metrics leave out worlds whose state was garbage this step
        n_ok = ok.float().sum().clamp(min=1.0)
        height_err = (state.base_height - state.command[:, 3]).abs()
        vel_err = (state.base_lin_vel[:, :2] - state.command[:, :2]).norm(dim=1)
        out["Metrics/base_height_error"] = torch.where(ok, height_err, 0.0).sum() / n_ok
        out["Metrics/lin_vel_error"] = torch.where(ok, vel_err, 0.0).sum() / n_ok
        out.update(self._direction_ratios(state))
        for k, v in self.randomizer.log_stats().items():
            out[k if "/" in k else f"Randomization/{k}"] = v
        if self.task_motions is not None:
            out.update(self.task_motions.log_stats())
        return out

    def _direction_ratios(self, state: RewardState) -> dict[str, torch.Tensor]:
        """Achieved / commanded velocity by command direction (lalo.env.commands.DIRECTIONS), as lalo-eval's
        speed_ratio_* and yaw_ratio_turn: 1 goes as told, 0 stands. A direction no world has this step keeps
        its last value."""
        c = state.command
        onehot = (command_direction(c).unsqueeze(1) == self._dir_index).to(c.dtype)  # [N, 4]; no one_hot (host checks)
        onehot = onehot * (~self._failed).unsqueeze(1)  # not the worlds whose state was garbage this step
        vc, cc = (state.base_lin_vel[:, :2] * c[:, :2]).sum(1), c[:, :2].square().sum(1)
        wc, ww = state.base_ang_vel[:, 2] * c[:, 2], c[:, 2].square()
        vc, wc = torch.where(self._failed, 0.0, vc), torch.where(self._failed, 0.0, wc)
        num = (torch.stack([vc, vc, vc, wc], 1) * onehot).sum(0)
        den = (torch.stack([cc, cc, cc, ww], 1) * onehot).sum(0)
        self._dir_held.copy_(torch.where(den > 0, num / den.clamp(min=1e-9), self._dir_held))
        held = self._dir_held.clone()
        names = [f"Metrics/speed_ratio_{d}" for d in DIRECTIONS[:3]] + ["Metrics/yaw_ratio_turn"]
        return dict(zip(names, held.unbind(0)))
