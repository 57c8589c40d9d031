""":class:`LaloLogger`: rsl-rl's training logger with lalo's bookkeeping and per-iteration hooks.

rsl-rl's ``OnPolicyRunner.learn`` calls its ``Logger`` twice: ``process_env_step`` after every env step and
``log`` once per iteration. A subclass of that logger is the one place where lalo adds to both (why a subclass,
and not a public hook: see the list in :mod:`lalo.learning.runner`):

* ``process_env_step`` keeps the finished episodes on the device
  (:class:`~lalo.learning.rollout_checks.DeferredEpisodeStats`) and moves them into rsl-rl's ``rewbuffer`` /
  ``lenbuffer`` once per iteration, before ``log``;
* ``log`` writes everything rsl-rl writes to TensorBoard; its console block is replaced by
  :class:`~lalo.learning.progress.ProgressLine` (``console=line`` or ``none``; ``full`` keeps the block);
* after each iteration's log the hooks added with :meth:`LaloLogger.add_after_log` run, in the order they were
  added (the collapse guard, the time-to-target watch, the ``max_wall_s`` stop), with the iteration's mean of
  the ``ep_extras`` keys they asked for, read before rsl-rl's ``log`` clears them.
"""
from __future__ import annotations

import contextlib
import inspect
import io
import statistics
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from rsl_rl.utils.logger import Logger

from lalo.learning.progress import ProgressLine, mean_extra
from lalo.learning.rollout_checks import DeferredEpisodeStats

__all__ = ["AfterLog", "LaloLogger"]

AfterLog = Callable[[Mapping[str, Any], Mapping[str, "float | None"]], None]
"""``hook(log_args, means)``: ``log_args`` are the arguments of rsl-rl's ``Logger.log`` by name (``it``,
``start_it``, ``total_it``, ``collect_time``, ``learn_time``, ``loss_dict``, ...); ``means`` the iteration's mean of
each requested ``ep_extras`` key (None where no entry has it; empty without a writer)."""

_LOG_SIGNATURE = inspect.signature(Logger.log)


class LaloLogger(Logger):
    """rsl-rl's :class:`~rsl_rl.utils.logger.Logger` (same arguments), plus ``console`` and ``dt`` for the
    progress line."""

    def __init__(self, *args: Any, console: str = "line", dt: float | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.episode_stats = DeferredEpisodeStats(self)
        self.progress = ProgressLine(self, console, dt=dt)
        self._after_log: list[tuple[AfterLog, tuple[str, ...]]] = []

    def add_after_log(self, hook: AfterLog, extras: Iterable[str] = ()) -> None:
        """Call ``hook`` after every logged iteration with the means of the ``ep_extras`` keys ``extras``.

        A hook may raise to stop training (rsl-rl's loop then closes the writer as aborted and re-raises)."""
        self._after_log.append((hook, tuple(extras)))

    def process_env_step(self, rewards: torch.Tensor, dones: torch.Tensor, extras: dict,
                         intrinsic_rewards: torch.Tensor | None = None) -> None:
        if intrinsic_rewards is not None:  # RND's extra buffers: rsl-rl's own bookkeeping
            self.episode_stats.flush()
            return super().process_env_step(rewards, dones, extras, intrinsic_rewards)
        self.episode_stats.process_env_step(rewards, dones, extras)

    def log(self, *args: Any, **kwargs: Any) -> None:  # type: ignore[override]
        self.episode_stats.flush()
        log_args = _LOG_SIGNATURE.bind(self, *args, **kwargs).arguments
        keys = dict.fromkeys([*ProgressLine.EXTRA_KEYS, *(k for _, ks in self._after_log for k in ks)])
        means = {k: mean_extra(self.ep_extras, k) for k in keys} if self.writer is not None else {}
        if self.writer is None or self.progress.mode == "full":  # (rsl-rl logs nothing without a writer)
            super().log(*args, **kwargs)
        else:
            with contextlib.redirect_stdout(io.StringIO()):
                super().log(*args, **kwargs)
            self.progress.show(log_args, means)
        for hook, _ in self._after_log:
            hook(log_args, means)

    def add_extras(self, values: Mapping[str, float]) -> None:
        """Log ``values`` (keys with a ``/``, e.g. ``Estimator/vx_mse``) with this iteration's episode extras: rsl-rl
        writes such keys to TensorBoard verbatim and prints them in its block. Nothing without a writer."""
        if self.writer is not None:
            self.ep_extras.append({k: torch.tensor(v) for k, v in values.items()})

    def mean_episode_length(self) -> float | None:
        """Mean length (steps) of the last finished episodes (rsl-rl's 100-episode ``lenbuffer``)."""
        return float(statistics.mean(self.lenbuffer)) if self.lenbuffer else None

    def clear_episodes(self) -> None:
        """Forget the finished episodes (after a rollback their returns and lengths describe other weights)."""
        self.rewbuffer.clear()
        self.lenbuffer.clear()
