"""Collapse guard: roll a PPO run back to its last healthy checkpoint when its episodes collapse (ours).

A long run can collapse in a few iterations: on 2026-12-14 (H100, iterations 2420-2440 of a resumed run) the
mean episode length fell from ~1800 to 41 steps, the adaptive learning rate dropped to ~0, the per-world
randomization levels fell to 0, and 175 iterations later the policy was still far worse than its own
checkpoint of 300 iterations before. rsl-rl keeps going; here :class:`CollapseGuard` watches the mean episode
length of the logger's last 100 finished episodes (no extra host read) and, when it stays below
``drop_ratio`` x its peak over the last ``window`` iterations for ``patience`` iterations, names the newest
checkpoint written before the drop began whose own episode length was healthy. Checkpoints on disk come every
``save_interval`` iterations, too rarely for a collapse that takes 5 iterations from the peak (every collapse of
2026-12-25 on an H100 found none), so while the run is healthy the guard also keeps the runner's state in memory
every ``snapshot_interval`` iterations (the newest ``snapshots`` of them) and rolls back to those as well.
:class:`RunnerGuard` then
loads it (weights, optimisers, normalisers, env curriculum state), keeps counting iterations and env steps
from where the run is, sets the learning rate to ``lr_factor`` x the checkpoint's, writes the event to
``rollbacks.jsonl`` and ``Train/rollbacks``, and goes on. After ``max_rollbacks`` it stops with :class:`TrainingCollapsedError`.
No checkpoint is ever deleted or overwritten.

The guard needs finished episodes and checkpoints, so it is active only in a run that logs (rank 0 of a
single-process run; multi-GPU runs skip it with a warning, as their ranks would have to roll back together).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

import torch

from lalo.config_checks import check_in, check_number, check_positive_int, did_you_mean

__all__ = ["CollapseGuard", "CollapseGuardConfig", "LossExplosionError", "RunnerGuard", "SavedCheckpoint",
           "TrainingCollapsedError", "exploded_losses"]


class TrainingCollapsedError(RuntimeError):
    """The run collapsed more often than ``collapse_guard.max_rollbacks`` allows."""


class LossExplosionError(TrainingCollapsedError):
    """A learning phase's losses were non-finite or above ``collapse_guard.max_loss``: training stops before the
    exploded weights are saved, so the newest checkpoint stays the last good one."""


def exploded_losses(losses: Mapping[str, float], max_loss: float) -> dict[str, float]:
    """The entries of ``losses`` (one update's means) that are non-finite or above ``max_loss`` in magnitude."""
    return {k: float(v) for k, v in losses.items() if not math.isfinite(float(v)) or abs(float(v)) > max_loss}


@dataclass
class CollapseGuardConfig:
    """``agent.collapse_guard`` (conf/agent/ppo.yaml)."""

    enabled: bool = True
    drop_ratio: float = 0.5
    """A collapse: the mean episode length below this fraction of its recent peak ..."""
    patience: int = 3
    """... for this many iterations in a row."""
    window: int = 200
    """Iterations over which the peak is taken (a slow decline as the curriculum hardens is not a collapse)."""
    warmup: int = 50
    """Iterations after the start, a resume or a rollback before the guard watches (the first episodes are short);
    at least the iterations one full episode takes, as the finished episodes lag the policy by up to that."""
    arm_fraction: float = 0.25
    """The guard arms once the peak reaches this fraction of the env's max episode length."""
    healthy_ratio: float = 0.8
    """A checkpoint to return to: written before the last length of at least this fraction of the peak, at a length
    of at least this fraction of the peak."""
    max_rollbacks: int = 3
    snapshot_interval: int = 10
    """While armed and healthy (length >= healthy_ratio x the peak), keep the runner's state in memory every this
    many iterations to roll back to (0: only the checkpoints on disk). ~10 MB each (weights, optimisers,
    normalisers, env curriculum state), on the training device; nothing is written."""
    snapshots: int = 3
    """In-memory snapshots kept (the newest)."""
    onset_margin: int = 5
    """The checkpoint or snapshot returned to was kept at least this many iterations before the drop began: the
    finished episodes lag the policy, so the weights of the last iterations before it may already be the broken
    ones (2026-12-25: the adaptive learning rate fell 8x at iterations 172-174, the length at 176)."""
    lr_factor: float = 0.5
    """Learning rate after a rollback = this x the checkpoint's (the adaptive schedule adjusts it from there)."""
    max_loss: float = 1.0e10
    """Checked after every update, also with ``enabled: false``: a PPO or estimator loss that is non-finite or
    above this stops training (:class:`LossExplosionError`) before the exploded weights are saved. Measured on
    4 CPU worlds (2026-12-18): value loss 0.5-2.3 over the first 8 iterations at Table IV's lr, 1e16-6e19 at lr 5."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | CollapseGuardConfig | None) -> CollapseGuardConfig:
        """Build and validate; raises ``ValueError`` naming an unknown key or an out-of-range value."""
        if isinstance(d, CollapseGuardConfig):
            d = d.to_dict()
        cfg = cls()
        known = {f.name: f for f in dataclasses.fields(cls)}
        for key, val in (d or {}).items():
            where = f"agent.collapse_guard.{key}"
            if key not in known:
                raise ValueError(f"agent.collapse_guard: unknown key {key!r}{did_you_mean(key, known)}; "
                                 f"known: {sorted(known)}")
            if known[key].type == "bool":
                if not isinstance(val, bool):
                    raise ValueError(f"{where} must be true or false, got {val!r}")
            elif known[key].type == "int":
                if isinstance(val, bool) or not isinstance(val, int):
                    raise ValueError(f"{where} must be an integer, got {val!r}")
            else:
                check_number(val, where)
            setattr(cfg, key, val)
        for key in ("drop_ratio", "arm_fraction", "healthy_ratio", "lr_factor"):
            check_in(getattr(cfg, key), f"agent.collapse_guard.{key}", 0.0, 1.0, open_low=True)
        if cfg.drop_ratio > cfg.healthy_ratio:
            raise ValueError(f"agent.collapse_guard: drop_ratio ({cfg.drop_ratio}) above healthy_ratio "
                             f"({cfg.healthy_ratio}) would call a healthy run collapsed")
        check_number(cfg.max_loss, "agent.collapse_guard.max_loss", positive=True)
        for key, lo in (("patience", 1), ("window", 2), ("warmup", 0), ("max_rollbacks", 0), ("snapshot_interval", 0),
                        ("snapshots", 1), ("onset_margin", 0)):
            check_positive_int(getattr(cfg, key), f"agent.collapse_guard.{key}", minimum=lo)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SavedCheckpoint:
    iteration: int
    path: str
    """The checkpoint file, or a description of an in-memory snapshot."""
    mean_episode_length: float | None
    in_memory: bool = False


class CollapseGuard:
    """Decides when to roll back, and to which checkpoint; :class:`LaloRunner` does the loading."""

    def __init__(self, cfg: CollapseGuardConfig, max_episode_length: float, steps_per_iteration: int = 1) -> None:
        self.cfg = cfg
        self.arm_length = cfg.arm_fraction * float(max_episode_length)
        self.warmup = max(cfg.warmup, math.ceil(float(max_episode_length) / max(1, int(steps_per_iteration))))
        self.history: deque[tuple[int, float]] = deque(maxlen=cfg.window)
        self.saved: list[SavedCheckpoint] = []
        self.rollbacks = 0
        self.no_target_warnings = 0
        self._watched = 0
        self._below = 0
        self._warned = False  # this collapse found no target and was reported (once per collapse)
        self._last_snapshot: int | None = None

    def record_save(self, iteration: int, path: str, mean_episode_length: float | None) -> None:
        """A checkpoint was written at ``iteration`` while the mean episode length was ``mean_episode_length``."""
        self.saved.append(SavedCheckpoint(int(iteration), str(path), mean_episode_length))

    def wants_snapshot(self, iteration: int, mean_episode_length: float | None) -> bool:
        """Whether the run is healthy enough, and the last snapshot old enough, to keep one at ``iteration``
        (called after :meth:`observe` of the same iteration)."""
        if self.cfg.snapshot_interval <= 0 or mean_episode_length is None or not math.isfinite(mean_episode_length):
            return False
        if self._watched <= self.warmup or not self.history:
            return False
        peak = self.peak()[1]  # type: ignore[index]
        if peak < self.arm_length or mean_episode_length < self.cfg.healthy_ratio * peak:
            return False
        return self._last_snapshot is None or iteration - self._last_snapshot >= self.cfg.snapshot_interval

    def record_snapshot(self, iteration: int, mean_episode_length: float | None) -> list[int]:
        """A snapshot of the runner's state was kept at ``iteration``; returns the iterations of the snapshots
        dropped to keep only the newest ``snapshots``."""
        self.saved.append(SavedCheckpoint(int(iteration), f"the in-memory snapshot of iteration {iteration}",
                                          mean_episode_length, in_memory=True))
        self._last_snapshot = int(iteration)
        kept = [c for c in self.saved if c.in_memory][-self.cfg.snapshots:]
        dropped = [c.iteration for c in self.saved if c.in_memory and c not in kept]
        self.saved = [c for c in self.saved if not c.in_memory or c in kept]
        return dropped

    def restart(self, seed: tuple[int, float] | None = None) -> None:
        """After a rollback: forget the lengths seen so far and wait ``warmup`` iterations. ``seed`` (iteration,
        length): the restored checkpoint's length, kept as the peak so that a run that collapses again is seen."""
        self.history.clear()
        if seed is not None and seed[1] is not None:
            self.history.append((int(seed[0]), float(seed[1])))
        self._watched = 0
        self._below = 0

    def peak(self) -> tuple[int, float] | None:
        return max(self.history, key=lambda x: x[1]) if self.history else None

    def observe(self, iteration: int, mean_episode_length: float | None) -> SavedCheckpoint | None:
        """One iteration's mean episode length (``None``: no episode finished yet). Returns the checkpoint to roll
        back to when the run has collapsed, else ``None``."""
        self._watched += 1
        if mean_episode_length is None or not math.isfinite(mean_episode_length):
            return None
        self.history.append((int(iteration), float(mean_episode_length)))
        if self._watched <= self.warmup:
            return None
        peak_it, peak = self.peak()  # type: ignore[misc]
        if peak < self.arm_length:
            return None
        self._below = self._below + 1 if mean_episode_length < self.cfg.drop_ratio * peak else 0
        if self._below == 0:
            self._warned = False
        if self._below < self.cfg.patience:
            return None
        healthy = self.cfg.healthy_ratio * peak
        # the drop began after the last healthy length: an earlier dip the run recovered from is not this collapse
        # (2026-12-25, H100: the length swung between ~1000 and ~1900 with the task-motion curriculum for 90
        # iterations before the collapse at 519; dating it from the first dip sent the guard 344 iterations back)
        last_healthy = next((it for it, n in reversed(self.history) if n >= healthy), peak_it)
        onset = last_healthy + 1
        for ck in reversed(self.saved):
            if (ck.iteration < onset - self.cfg.onset_margin and ck.mean_episode_length is not None
                    and ck.mean_episode_length >= healthy):
                return ck
        if not self._warned:  # reported once per collapse; checked again every `patience` iterations
            self.no_target_warnings += 1
            self._warned = True
        self._below = 0
        return None


class RunnerGuard:
    """The runner's side: checks every update's losses (always) and, when the guard is on, watches every logged
    iteration and rolls ``runner`` (a :class:`~lalo.learning.runner.LaloRunner`) back to the checkpoint
    :class:`CollapseGuard` names."""

    def __init__(self, runner: Any, cfg: CollapseGuardConfig) -> None:
        self.runner, self.max_loss = runner, cfg.max_loss
        self.guard: CollapseGuard | None = None
        """None when off (``enabled: false``, no log directory, or multi-GPU)."""
        if cfg.enabled and runner.logger.log_dir is not None:
            if runner.is_distributed:
                warnings.warn("collapse_guard is off in multi-GPU training "
                              "(every rank would have to roll back together)")
            else:
                self.guard = CollapseGuard(cfg, max_episode_length=float(getattr(runner.env, "max_episode_length", 0)),
                                           steps_per_iteration=int(runner.cfg["num_steps_per_env"]))
        self._snapshots: dict[int, dict[str, Any]] = {}
        """iteration -> :meth:`LaloRunner.snapshot` of the in-memory snapshots the guard keeps."""
        self._updates = 0  # updates of this runner, for the iteration an explosion is reported at
        self._learn_start = self._updates_before_learn = 0

    def start_learn(self, first_iteration: int) -> None:
        """``learn`` starts at ``first_iteration`` (its first update belongs to that iteration)."""
        self._learn_start, self._updates_before_learn = first_iteration, self._updates

    def check_losses(self, losses: dict[str, float]) -> None:
        """Stop (:class:`LossExplosionError`) when an update's losses exploded, before its weights are logged or
        saved: the newest checkpoint stays the last good one."""
        r = self.runner
        self._updates += 1
        bad = exploded_losses(losses, self.max_loss)
        if r.is_distributed:  # every rank stops together (one rank alone would leave the others in a collective)
            flag = torch.tensor(float(bool(bad)), device=r.device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            if flag.item() > 0 and not bad:
                bad = {"(another rank's losses)": float("nan")}
        if not bad:
            return
        it = self._learn_start + self._updates - self._updates_before_learn - 1
        last = r.last_saved
        where = (f"the last good checkpoint is {last[1]} (iteration {last[0]})"
                 if last is not None else "no checkpoint was written before it")
        found = ", ".join(f"{k} = {v:.3g}" for k, v in bad.items())
        raise LossExplosionError(
            f"the learning phase of iteration {it} exploded: {found} (limit agent.collapse_guard.max_loss = "
            f"{self.max_loss:.3g}; learning rate {r.alg.update_start_lr:.3g} at "
            f"the start of the update). Training stopped without saving these "
            f"weights; {where}. Lower agent.algorithm.learning_rate and resume from it.")

    def after_log(self, log_args: Mapping[str, Any], means: Mapping[str, float | None]) -> None:
        """The :class:`~lalo.learning.logger.LaloLogger` hook: watch the iteration just logged."""
        self.watch_iteration(int(log_args["it"]))

    def watch_iteration(self, it: int) -> None:
        guard, logger = self.guard, self.runner.logger
        if guard is None or logger.writer is None:
            return
        warned = guard.no_target_warnings
        length = logger.mean_episode_length()
        target = guard.observe(it, length)
        if target is None:
            if guard.no_target_warnings > warned:
                warnings.warn(f"collapse_guard: the episode length collapsed at iteration {it} but no healthy "
                              "checkpoint or snapshot was kept before it; training goes on")
            elif guard.wants_snapshot(it, length):
                self._snapshots[it] = self.runner.snapshot()
                for old in guard.record_snapshot(it, length):
                    self._snapshots.pop(old, None)
            return
        if guard.rollbacks >= guard.cfg.max_rollbacks:
            raise TrainingCollapsedError(
                f"training collapsed at iteration {it} after {guard.rollbacks} rollback(s) "
                f"(collapse_guard.max_rollbacks = {guard.cfg.max_rollbacks}); the last healthy checkpoint is "
                f"{target.path} (iteration {target.iteration}); every checkpoint is kept in {logger.log_dir}")
        self.roll_back(target, it)

    def roll_back(self, target: SavedCheckpoint, it: int) -> None:
        """Load ``target`` (weights, optimisers, normalisers, env curriculum state) in the middle of a run, keeping
        the run's iteration and env-step counts; scale the learning rate by ``collapse_guard.lr_factor``."""
        guard, r = self.guard, self.runner
        assert guard is not None
        alg, logger = r.alg, r.logger
        now_len, peak = logger.mean_episode_length(), guard.peak()
        steps, wall_before = logger.tot_timesteps, r._wall_before
        if target.in_memory:  # a copy: the optimiser's state would otherwise alias (and later move) the snapshot
            r.load_state(copy.deepcopy(self._snapshots[target.iteration]), target.path)
        else:
            r.load(target.path)
        r.current_learning_iteration = it
        logger.tot_timesteps = steps
        # what was kept after the restored state belongs to the abandoned branch (the onset margin excluded some
        # of it as possibly broken): a later collapse must not return there (the checkpoint files stay on disk)
        guard.saved = [c for c in guard.saved if c.iteration <= target.iteration]
        for k in [k for k in self._snapshots if k > target.iteration]:
            del self._snapshots[k]
        r._wall_before = wall_before  # the run's clock goes on, as its step count does
        # the checkpoint's learning rate (its optimiser's), not the collapsed run's: the adaptive schedule has
        # usually driven that to ~0 by the time the collapse is seen
        alg.learning_rate = float(alg.optimizer.param_groups[0]["lr"]) * guard.cfg.lr_factor
        for group in alg.optimizer.param_groups:
            group["lr"] = alg.learning_rate
        alg.discard_graphed_update()  # graph_update: re-captured on the loaded optimiser state at the next update
        logger.clear_episodes()
        guard.rollbacks += 1
        guard.restart(seed=(it, target.mean_episode_length))
        event = {"iteration": it, "restored": target.path, "restored_iteration": target.iteration,
                 "restored_mean_episode_length": target.mean_episode_length, "mean_episode_length": now_len,
                 "peak_mean_episode_length": peak[1] if peak else None, "peak_iteration": peak[0] if peak else None,
                 "learning_rate": alg.learning_rate, "rollback": guard.rollbacks, "time": time.time()}
        with open(os.path.join(logger.log_dir, "rollbacks.jsonl"), "a") as f:
            f.write(json.dumps(event) + "\n")
        logger.writer.add_scalar("Train/rollbacks", guard.rollbacks, it)

        def steps_of(n: float | None) -> str:
            return "n/a" if n is None else f"{n:.0f}"

        msg = (f"collapse_guard: mean episode length {steps_of(now_len)} steps at iteration {it} against a peak of "
               f"{steps_of(event['peak_mean_episode_length'])}; rolled back to {target.path} (iteration {target.iteration}), "
               f"learning rate {alg.learning_rate:.3g} (rollback {guard.rollbacks}/{guard.cfg.max_rollbacks})")
        warnings.warn(msg)
        print(msg, flush=True)
