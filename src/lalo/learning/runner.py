"""LaloRunner: rsl-rl 5.5's :class:`~rsl_rl.runners.OnPolicyRunner` for the estimator-aware PPO (paper §III-C/D).

The runner is a thin extension; each concern lives in its own module:

* the algorithm (PPO + history estimator, the "estimate" group): :mod:`lalo.learning.algorithm`, built by rsl-rl
  through ``LaloPPO.construct_algorithm`` (``train_cfg["algorithm"]["class_name"]``);
* the ``train_cfg`` (Table IV) and its checks: :mod:`lalo.learning.train_config`;
* checkpoint files (format, reader, atomic never-overwriting writes): :mod:`lalo.learning.checkpoint`;
* the loss-explosion stop and the collapse guard's rollbacks: :mod:`lalo.learning.collapse_guard`;
* logging (deferred episode bookkeeping, the console line, per-iteration hooks): :mod:`lalo.learning.logger`;
* multi-process training (torchrun, docs/multi_gpu.md): :mod:`lalo.learning.distributed`; only rank 0 writes
  checkpoints and logs.

Here: checkpoints carry the estimator, the env's ``extra_state`` and the env-step count and resume the iteration
count; ``max_wall_s``; the deployable policy (history -> actions) for inference and export.

Where rsl-rl 5.5.2 has no public hook, and what lalo does instead (the one list of these workarounds):

1. ``OnPolicyRunner.__init__`` builds its ``Logger`` itself (no class or factory argument): :class:`LaloRunner`
   replaces ``self.logger`` right after ``super().__init__`` by a :class:`~lalo.learning.logger.LaloLogger` (a
   ``Logger`` subclass) built with the same arguments.
2. ``OnPolicyRunner.learn`` has no per-iteration callback and no stop condition: the collapse guard, the
   time-to-target watch and ``max_wall_s`` are ``LaloLogger.add_after_log`` hooks, run right after rsl-rl logs
   an iteration; ``max_wall_s`` raises :class:`WallClockBudgetReached`, a SIGTERM (:func:`stop_on_signals`) its
   subclass :class:`StopRequested`, which :meth:`LaloRunner.learn` catches (the iteration's checkpoint is written).
3. ``Logger.log`` always prints its 50-line block: ``LaloLogger.log`` swallows it (``console=line|none``) and
   prints :class:`~lalo.learning.progress.ProgressLine`.
4. rsl-rl's rollout loop reads the GPU back every env step (``check_nan``, ``Logger.process_env_step``): its
   per-step check is switched off through the public ``cfg["check_for_nan"]`` of the runner's cfg copy and done by
   :class:`~lalo.learning.rollout_checks.DeferredNaNCheck` in ``LaloPPO``; ``LaloLogger.process_env_step`` keeps the
   finished episodes on the device and fills rsl-rl's ``rewbuffer`` / ``lenbuffer`` once per iteration.
5. The only routes from the algorithm into the log are ``update()``'s loss dict (written as ``Loss/<key>``) and
   ``ep_extras`` (keys with a ``/`` written verbatim): the estimator's MSEs go to ``ep_extras`` as
   ``Estimator/<key>`` (``LaloLogger.add_extras``), the names TensorBoard, the progress line and the target watch use.
6. ``Logger`` has no setter for its totals or episode buffers: :meth:`LaloRunner.load` sets ``tot_timesteps`` from
   the checkpoint (a resumed run's step count goes on); a rollback clears the buffers (``LaloLogger.clear_episodes``).
7. ``OnPolicyRunner._configure_multi_gpu`` (private) is overridden: gloo on the CPU, NCCL on ``cuda:{LOCAL_RANK}``,
   an existing process group reused (rsl-rl: NCCL only, always a new group).
8. ``OnPolicyRunner.learn`` starts at ``current_learning_iteration``, the last finished one: :meth:`LaloRunner.learn`
   moves on by one after a completed or loaded iteration; rsl-rl's final save repeats the last periodic save, which
   :meth:`LaloRunner.save` answers with the file already written instead of a second copy.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import signal
import threading
import time
import warnings
from typing import Any

import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner

# The public names of lalo.learning.runner (re-exported: "lalo.learning.runner:LaloPPO" is the class_name in
# train_cfg and run directories, and callers import the group names and checkpoint helpers from here).
from lalo.learning.algorithm import (CRITIC_GROUP, EST_TARGET_GROUP, ESTIMATE_GROUP, HISTORY_GROUP,  # noqa: F401
                                     POLICY_GROUP, REQUIRED_ENV_GROUPS, SUCCESSOR_GROUP, EstimatorRolloutStorage,
                                     LaloInferencePolicy, LaloPPO, _fused_adam)
from lalo.learning.checkpoint import (CHECKPOINT_VERSION, CheckpointError, atomic_torch_save, free_path,
                                      load_checkpoint)
from lalo.learning.collapse_guard import CollapseGuardConfig, RunnerGuard, SavedCheckpoint
from lalo.learning.distributed import dist_info_from_env, init_distributed
from lalo.learning.estimator import HistoryEstimator
from lalo.learning.logger import LaloLogger
from lalo.learning.progress import ProgressLine
from lalo.learning.rollout_checks import DeferredNaNCheck
from lalo.learning.run_record import append_save, remove_stale_checkpoint_temps
from lalo.learning.target_watch import TargetWatch, after_log_hook
from lalo.learning.train_config import TrainConfigError, default_train_cfg, validate_train_cfg

__all__ = [
    "POLICY_GROUP",
    "HISTORY_GROUP",
    "CRITIC_GROUP",
    "EST_TARGET_GROUP",
    "SUCCESSOR_GROUP",
    "ESTIMATE_GROUP",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "TrainConfigError",
    "EstimatorRolloutStorage",
    "LaloPPO",
    "LaloInferencePolicy",
    "LaloRunner",
    "WallClockBudgetReached",
    "StopRequested",
    "stop_on_signals",
    "default_train_cfg",
    "load_checkpoint",
    "validate_train_cfg",
]


class LaloRunner(OnPolicyRunner):
    """:class:`OnPolicyRunner` for :class:`LaloPPO`.

    The env must return the observation groups of docs/dev/contracts.md ("policy", "history", "critic",
    "est_target", "successor"); if it defines ``get_state_dict() -> dict`` / ``load_state_dict(dict)`` (e.g. the
    curriculum ρ) that state is checkpointed as ``extra_state``.
    """

    alg: LaloPPO
    logger: LaloLogger

    def __init__(self, env: VecEnv, train_cfg: dict, log_dir: str | None = None, device: str = "cpu") -> None:
        validate_train_cfg(train_cfg)
        super().__init__(env, train_cfg, log_dir, device)
        if not isinstance(self.alg, LaloPPO):
            raise TypeError(f"LaloRunner requires a LaloPPO algorithm, got {type(self.alg).__name__}")
        self.logger = LaloLogger(  # rsl-rl's Logger, same arguments as OnPolicyRunner.__init__ (workaround 1)
            log_dir=log_dir, cfg=self.cfg, env_cfg=self.env.cfg, num_envs=self.env.num_envs,
            is_distributed=self.is_distributed, gpu_world_size=self.gpu_world_size,
            gpu_global_rank=self.gpu_global_rank, device=self.device,
            console=train_cfg.get("console", "line"), dt=getattr(env, "dt", None))
        self.alg.estimator_log_hook = lambda stats: self.logger.add_extras(
            {f"Estimator/{k}": v for k, v in stats.items()})
        # rsl-rl's per-step NaN check reads the GPU back every env step; this one reads once per iteration
        # (lalo.learning.rollout_checks). ``check_for_nan`` keeps its meaning: a NaN raises.
        self.alg.nan_check = DeferredNaNCheck() if self.cfg.get("check_for_nan", True) else None
        self.cfg = {**self.cfg, "check_for_nan": False}
        if self.is_distributed and hasattr(env, "curriculum_tensors"):
            self.alg.post_update_hook = self._average_curriculum
        # True once ``current_learning_iteration`` is the index of a completed (or loaded) iteration.
        self._iteration_completed = False
        self._last_save: tuple[str, int, str] | None = None  # (requested path, iteration, written path)
        self.run_guard = RunnerGuard(self, CollapseGuardConfig.from_dict(train_cfg.get("collapse_guard")))
        self.collapse_guard = self.run_guard.guard
        self.alg.loss_check = self.run_guard.check_losses
        if self.collapse_guard is not None:
            self.logger.add_after_log(self.run_guard.after_log)
        if self.logger.log_dir is not None and self.is_main_process:
            stale = remove_stale_checkpoint_temps(self.logger.log_dir)
            if stale:
                warnings.warn(f"removed the temporary file(s) of killed checkpoint save(s): {stale}")
        self._t_built = time.time()
        self._wall_before = 0.0  # seconds of this run spent in earlier processes (a resumed checkpoint's progress)
        self.target_watch = None
        if self.logger.log_dir is not None and train_cfg.get("target_watch", True):
            self.target_watch = TargetWatch.from_targets_file(self.logger.log_dir, clock=self.run_wall_s)
            on_pass = lambda fp: print(  # noqa: E731
                f"time to target: {fp.metric} {'<=' if fp.bound == 'max' else '>='} {fp.value:g} first met at "
                f"iteration {fp.iteration}, {fp.env_steps / 1e6:.1f} M env steps, {fp.wall_s:.0f} s "
                f"(training value {fp.measured:.4g})", flush=True)
            self.logger.add_after_log(
                after_log_hook(self.logger, self.target_watch, float(getattr(env, "max_episode_length", 0)), on_pass),
                extras=self.target_watch.extra_keys)
        self.max_wall_s = train_cfg.get("max_wall_s")
        if self.max_wall_s is not None:
            if not (isinstance(self.max_wall_s, (int, float)) and math.isfinite(self.max_wall_s) and self.max_wall_s > 0):
                raise ValueError(f"max_wall_s must be a positive number of seconds or null, got {self.max_wall_s!r}")
            self.logger.add_after_log(self._stop_at_wall_budget)
        self.stop_signal: int | None = None
        """Set by :func:`stop_on_signals`: the signal that asked the run to stop after the iteration in progress."""
        self.logger.add_after_log(self._stop_on_request)

    def _stop_on_request(self, log_args: dict[str, Any], means: dict[str, float | None]) -> None:
        if self.stop_signal is not None:
            print(f"{signal.Signals(self.stop_signal).name}: stopping after iteration {log_args['it']} with its "
                  "checkpoint (a second signal stops at once)", flush=True)
            raise StopRequested(int(log_args["it"]), self.stop_signal)

    def _stop_at_wall_budget(self, log_args: dict[str, Any], means: dict[str, float | None]) -> None:
        if time.time() - self._t_built > self.max_wall_s:  # type: ignore[operator]
            raise WallClockBudgetReached(int(log_args["it"]))

    def _average_curriculum(self) -> None:
        """Multi-GPU: every rank's env raises its curriculum (ρ) from its own episodes; once per iteration the
        ranks replace theirs by the mean over all ranks, so they train on one curriculum."""
        for t in self.env.curriculum_tensors():  # type: ignore[attr-defined]
            torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.SUM)
            t.div_(self.gpu_world_size)

    @property
    def estimator(self) -> HistoryEstimator:
        return self.alg.estimator


    @property
    def progress(self) -> ProgressLine:
        """The console line (``console``), owned by the logger."""
        return self.logger.progress

    @progress.setter
    def progress(self, line: ProgressLine) -> None:
        self.logger.progress = line

    def run_wall_s(self) -> float:
        """Wall-clock seconds of this run so far: this process's since the runner was built, plus those of the
        processes before a resume (carried in the checkpoint's ``progress``)."""
        return self._wall_before + (time.time() - self._t_built)

    @property
    def last_saved(self) -> tuple[int, str] | None:
        """(iteration, path) of the newest checkpoint this runner wrote, None before its first."""
        return None if self._last_save is None else (self._last_save[1], self._last_save[2])

    def roll_back(self, target: SavedCheckpoint, it: int) -> None:
        """Load ``target`` (weights, optimisers, normalisers, env curriculum state) in the middle of a run, keeping
        the run's iteration and env-step counts; scale the learning rate by ``collapse_guard.lr_factor``."""
        self.run_guard.roll_back(target, it)

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """Run ``num_learning_iterations`` iterations, continuing after the last completed/loaded one."""
        if num_learning_iterations <= 0:
            return
        if self._iteration_completed:
            # rsl-rl keeps the index of the last finished iteration; continue with the next one.
            self.current_learning_iteration += 1
        self.run_guard.start_learn(self.current_learning_iteration)
        self.stop_signal = None
        try:
            with stop_on_signals(self):
                super().learn(num_learning_iterations, init_at_random_ep_len)
        except WallClockBudgetReached as stop:  # max_wall_s or a stop signal: end here, with the iteration's checkpoint
            print(str(stop) if isinstance(stop, StopRequested) else
                  f"max_wall_s = {self.max_wall_s} s reached after iteration {stop.iteration}", flush=True)
            if self.logger.writer is not None:
                self.save(os.path.join(self.logger.log_dir, f"model_{self.current_learning_iteration}.pt"))
        finally:
            self.progress.close()
        self._iteration_completed = True
        writer = self.logger.writer
        if writer is not None and hasattr(writer, "flush"):
            writer.flush()

    def _configure_multi_gpu(self) -> None:
        """rsl-rl's multi-GPU setup, with gloo on the CPU and NCCL on ``cuda:{LOCAL_RANK}``; reuses an existing group.

        Raises:
            DistributedConfigError: bad torchrun variables, or a device that is not ``cpu`` / ``cuda:{LOCAL_RANK}``.
        """
        info = dist_info_from_env()
        self.gpu_world_size, self.gpu_global_rank, self.gpu_local_rank = info.world_size, info.rank, info.local_rank
        self.is_distributed = info.is_distributed
        if not info.is_distributed:
            self.cfg["multi_gpu"] = None
            return
        init_distributed(self.device, info)
        self.cfg["multi_gpu"] = {
            "global_rank": info.rank,
            "local_rank": info.local_rank,
            "world_size": info.world_size,
        }

    @property
    def is_main_process(self) -> bool:
        """True on rank 0 (and in single-process training): the process that writes checkpoints and logs."""
        return self.gpu_global_rank == 0

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str, infos: dict | None = None) -> str | None:  # type: ignore[override]
        """Write a checkpoint atomically; never overwrite an existing file. Only rank 0 writes.

        Returns:
            The path written. If ``path`` exists (and was not written by this runner for the same iteration) a
            free name ``<stem>.<k><ext>`` is used instead, with a warning. ``None`` on ranks other than 0, which
            write nothing (all ranks hold the same weights).
        """
        if not self.is_main_process:
            return None
        it = self.current_learning_iteration
        if self._last_save is not None and self._last_save[:2] == (path, it) and os.path.isfile(self._last_save[2]):
            return self._last_save[2]  # rsl-rl's final save after the loop repeats the last periodic save
        target = free_path(path)
        if target != path:
            warnings.warn(f"Checkpoint {path!r} exists; not overwriting, saving to {target!r} instead.")
        saved = self._state()
        saved["infos"] = infos
        # the logger's totals, so a resumed run's "Total steps" continues instead of restarting at 0
        saved["progress"] = {"env_steps": int(self.logger.tot_timesteps), "wall_s": self.run_wall_s()}
        saved["lalo_checkpoint_version"] = CHECKPOINT_VERSION
        atomic_torch_save(saved, target)
        if self.logger.log_dir is not None:  # the run directory's ledger: "newest" = along this branch
            append_save(self.logger.log_dir, target, it)
        self._last_save = (path, it, target)
        self.logger.save_model(target, it)
        if self.collapse_guard is not None:
            self.collapse_guard.record_save(it, target, self.logger.mean_episode_length())
        return target

    def load(
        self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None
    ) -> dict | None:
        """Load a checkpoint (weights, optimisers, normalisers, iteration, env ``extra_state``).

        In multi-process training every rank loads the same file; :meth:`learn` broadcasts rank 0's weights anyway.
        """
        ckpt = load_checkpoint(path, map_location=map_location if map_location is not None else self.device)
        return self.load_state(ckpt, repr(path), load_cfg, strict)

    def snapshot(self) -> dict[str, Any]:
        """A copy of the state :meth:`save` writes (weights, optimisers, normalisers, iteration, env
        ``extra_state``), kept in memory on the training device; :meth:`load_state` restores it."""
        return copy.deepcopy(self._state())

    def _state(self) -> dict[str, Any]:
        """The learning state of a checkpoint (live tensors, not copies)."""
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        saved["extra_state"] = self._env_state()
        return saved

    def load_state(self, ckpt: dict, source: str, load_cfg: dict | None = None, strict: bool = True) -> dict | None:
        """:meth:`load` of a checkpoint already in memory (``source`` names it in errors)."""
        try:
            load_iteration = self.alg.load(ckpt, load_cfg, strict)
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"Checkpoint {source} does not match this runner: {exc}") from exc
        if load_iteration:
            self.current_learning_iteration = int(ckpt["iter"])
            self._iteration_completed = True
            progress = ckpt.get("progress")  # absent in checkpoints written before it was added
            if progress is not None:  # (not rsl-rl's elapsed time: its ETA divides it by this process's iterations)
                self.logger.tot_timesteps = int(progress["env_steps"])
                self._wall_before = float(progress.get("wall_s", 0.0))  # absent before 2026-12-25
        extra_state = ckpt.get("extra_state")
        if extra_state is not None and (load_cfg is None or load_cfg.get("extra_state", True)):
            if callable(getattr(self.env, "load_state_dict", None)):
                self.env.load_state_dict(extra_state)  # type: ignore[attr-defined]
            else:
                warnings.warn(f"Checkpoint {source} has env extra_state but the env has no load_state_dict().")
        return ckpt.get("infos")

    def _env_state(self) -> dict | None:
        get_state = getattr(self.env, "get_state_dict", None)
        return get_state() if callable(get_state) else None

    # ------------------------------------------------------------------ inference / export
    def get_inference_policy(self, device: str | None = None) -> LaloInferencePolicy:  # type: ignore[override]
        """Deterministic policy ``obs (TensorDict) -> actions`` using the estimator (eval mode)."""
        self.alg.eval_mode()
        return LaloInferencePolicy(self.alg.estimator, self.alg.get_policy()).to(device)

    def export_policy_to_jit(self, path: str, filename: str = "policy.pt") -> None:
        """Export the deployable policy (history → actions) to TorchScript; see :mod:`lalo.learning.export`."""
        from lalo.learning.export import export_torchscript

        export_torchscript(self, os.path.join(path, filename))

    def export_policy_to_onnx(self, path: str, filename: str = "policy.onnx", verbose: bool = False) -> None:
        """Export the deployable policy (history → actions) to ONNX; see :mod:`lalo.learning.export`."""
        from lalo.learning.export import export_onnx

        export_onnx(self, os.path.join(path, filename), verbose=verbose)


class WallClockBudgetReached(Exception):
    """``max_wall_s`` ran out (raised after an iteration's log, caught by :meth:`LaloRunner.learn`)."""

    def __init__(self, iteration: int):
        super().__init__(f"wall-clock budget reached after iteration {iteration}")
        self.iteration = iteration


class StopRequested(WallClockBudgetReached):
    """SIGTERM (or a first Ctrl-C) arrived: the run ends after the iteration in progress, with its checkpoint."""

    def __init__(self, iteration: int, signum: int):
        Exception.__init__(self, f"{signal.Signals(signum).name} received; stopped after iteration {iteration}")
        self.iteration, self.signum = iteration, signum


@contextlib.contextmanager
def stop_on_signals(runner: LaloRunner):
    """While training: SIGTERM, and Ctrl-C where Python would raise KeyboardInterrupt, ask ``runner`` to stop after
    the iteration in progress and write its checkpoint (:class:`StopRequested`); a second one stops at once. A
    background job started by a shell ignores SIGINT, and then still does. Main thread of a single-process run only
    (torchrun signals its ranks itself)."""
    if runner.is_distributed or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Any] = {}

    def request(signum: int, frame: Any) -> None:
        if runner.stop_signal is not None:  # the second: now
            for sig, handler in previous.items():
                signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}")
        runner.stop_signal = signum  # reported by the after-log hook (a print here could re-enter stdout)

    signals = [signal.SIGTERM] + ([signal.SIGINT] if signal.getsignal(signal.SIGINT) is signal.default_int_handler else [])
    for sig in signals:
        previous[sig] = signal.signal(sig, request)
    try:
        yield
    finally:
        for sig, handler in previous.items():  # None: a handler installed from C, not restorable from Python
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
