"""The per-step bookkeeping of rsl-rl's rollout loop without a host read per step.

``OnPolicyRunner.learn`` calls, after every env step, ``check_nan`` (``isnan(...).any()`` of each observation
group, the rewards and the dones: seven host reads with our five groups) and ``Logger.process_env_step``
(``nonzero`` and ``.cpu()`` of the finished episodes: two more). Each read drains the GPU queue, so the next
step's launches cannot overlap the current step's work. Here both keep their results on the device and read them
once per iteration:

* :class:`DeferredNaNCheck` collects one flag per group and raises rsl-rl's ``ValueError`` (naming the group) when
  the rollout ends, before the returns are computed, so no update ever sees a NaN;
* :class:`DeferredEpisodeStats` keeps the finished episodes' returns and lengths of each step on the device and
  moves them into the logger's ``rewbuffer`` / ``lenbuffer`` before it logs: the same values in the same order as
  rsl-rl's per-step code (tests/learning/test_rollout_checks.py).
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict


class DeferredNaNCheck:
    """NaN flags of the env's outputs, accumulated on the device; :meth:`raise_if_nan` reads them once."""

    def __init__(self) -> None:
        self.names: list[str] | None = None
        self.flags: torch.Tensor | None = None

    def update(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        if self.names is None:
            self.names = [f"observation group '{k}'" for k in obs.keys()] + ["rewards", "dones"]
        tensors = [*obs.values(), rewards, dones]
        flags = torch.stack([torch.isnan(t).any() for t in tensors])
        self.flags = flags if self.flags is None else self.flags | flags

    def raise_if_nan(self) -> None:
        """Raise ``ValueError`` naming every output that held a NaN since the last call (one host read)."""
        if self.flags is None:
            return
        bad = [n for n, f in zip(self.names or [], self.flags.tolist()) if f]
        self.flags = None
        if bad:
            raise ValueError(
                f"NaN values from the environment during the rollout in: {', '.join(bad)}. This usually indicates a "
                "bug in the environment's step() or reset() (LaloEnv resets non-finite worlds itself and counts them "
                "as Sim/nonfinite_resets_total).")


class DeferredEpisodeStats:
    """rsl-rl's ``Logger.process_env_step`` (without RND) on the logger's buffers, without a host read per step;
    :meth:`flush` (called by :class:`~lalo.learning.logger.LaloLogger` before ``log``) moves the finished episodes."""

    def __init__(self, logger: Any) -> None:
        self.logger = logger
        self._pending: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def process_env_step(self, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        lg = self.logger
        if lg.writer is None:
            return
        if "episode" in extras:
            lg.ep_extras.append(extras["episode"])
        elif "log" in extras:
            lg.ep_extras.append(extras["log"])
        lg.cur_reward_sum += rewards
        lg.cur_episode_length += 1
        done = dones > 0
        self._pending.append((done.clone(), lg.cur_reward_sum.clone(), lg.cur_episode_length.clone()))
        lg.cur_reward_sum.masked_fill_(done, 0)
        lg.cur_episode_length.masked_fill_(done, 0)

    def flush(self) -> None:
        """Move the pending finished episodes into ``rewbuffer`` / ``lenbuffer`` (one host read)."""
        if not self._pending:
            return
        done, ret, length = (torch.stack(x).cpu() for x in zip(*self._pending))
        self._pending.clear()
        for d, r, n in zip(done, ret, length):
            self.logger.rewbuffer.extend(r[d].tolist())
            self.logger.lenbuffer.extend(n[d].tolist())
