"""The rollout's NaN check and episode bookkeeping read the device once per iteration instead of every step, and
give rsl-rl's results: the same episode buffers, and a ValueError naming the output that held a NaN."""
from __future__ import annotations

import pytest
import torch
from rsl_rl.utils.logger import Logger
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode

from lalo.learning.rollout_checks import DeferredEpisodeStats, DeferredNaNCheck


class _CountReads(TorchDispatchMode):
    """Counts the ops that read a tensor back to the host (item, nonzero, copies to the CPU are CPU-only here, so
    count the ones that would sync on a GPU: _local_scalar_dense and nonzero)."""

    def __init__(self) -> None:
        super().__init__()
        self.reads = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if str(func.overloadpacket) in ("aten._local_scalar_dense", "aten.nonzero", "aten.is_nonzero"):
            self.reads += 1
        return func(*args, **(kwargs or {}))


class _Writer:
    def add_scalar(self, *a, **k):
        pass


def _logger(n: int) -> Logger:
    lg = Logger.__new__(Logger)  # only the bookkeeping state of rsl-rl's Logger
    from collections import deque

    lg.writer = _Writer()
    lg.ep_extras = []
    lg.rewbuffer, lg.lenbuffer = deque(maxlen=100), deque(maxlen=100)
    lg.cur_reward_sum = torch.zeros(n)
    lg.cur_episode_length = torch.zeros(n)
    return lg


def test_episode_buffers_match_rsl_rl():
    n, steps = 7, 40
    g = torch.Generator().manual_seed(0)
    stream = [(torch.randn(n, generator=g), (torch.rand(n, generator=g) < 0.15).float()) for _ in range(steps)]
    ref, new = _logger(n), _logger(n)
    deferred = DeferredEpisodeStats(new)
    reads, ref_reads = _CountReads(), _CountReads()
    for rew, done in stream:
        with ref_reads:
            Logger.process_env_step(ref, rew, done, {"log": {}})
        with reads:
            deferred.process_env_step(rew, done, {"log": {}})
    assert ref_reads.reads >= steps and reads.reads == 0  # rsl-rl reads back every step; the deferred one never
    assert len(new.rewbuffer) == 0
    deferred.flush()  # LaloLogger.log calls it first
    assert list(new.rewbuffer) == pytest.approx(list(ref.rewbuffer)) and len(ref.rewbuffer) > 20
    assert list(new.lenbuffer) == list(ref.lenbuffer)
    assert torch.equal(new.cur_reward_sum, ref.cur_reward_sum) and len(new.ep_extras) == steps
    assert deferred._pending == []


def test_nan_is_named_once_per_rollout():
    check = DeferredNaNCheck()
    obs = TensorDict({"policy": torch.zeros(3, 2), "critic": torch.zeros(3, 4)}, batch_size=[3])
    reads = _CountReads()
    with reads:
        check.update(obs, torch.zeros(3), torch.zeros(3))
    assert reads.reads == 0
    check.raise_if_nan()  # clean rollout
    bad = obs.clone()
    bad["critic"][1, 2] = float("nan")
    check.update(bad, torch.zeros(3), torch.zeros(3))
    check.update(obs, torch.tensor([0.0, float("nan"), 0.0]), torch.zeros(3))
    with pytest.raises(ValueError, match="observation group 'critic', rewards"):
        check.raise_if_nan()
    check.raise_if_nan()  # flags cleared with the error


def test_runner_raises_before_the_update(make_runner):
    """A NaN reward from the env stops learn() when the rollout ends, before any update; rsl-rl's per-step
    check is off (its cfg copy), the user's train cfg is untouched."""
    runner = make_runner(console="none")
    assert runner.cfg["check_for_nan"] is False and runner.alg.nan_check is not None
    env = runner.env
    step = env.step

    def bad_step(actions):
        obs, rew, dones, extras = step(actions)
        return obs, torch.full_like(rew, float("nan")), dones, extras

    env.step = bad_step
    before = [p.detach().clone() for p in runner.alg.actor.parameters()]
    with pytest.raises(ValueError, match="rewards"):
        runner.learn(1)
    assert all(torch.equal(a, b) for a, b in zip(before, runner.alg.actor.parameters()))
