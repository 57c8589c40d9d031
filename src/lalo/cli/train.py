"""``lalo-train``: the Hydra training app (conf/config.yaml).

    lalo-train                                        # paper setup: variant=lalo, 4096 envs
    lalo-train variant=fixed_offset_ref seed=2
    lalo-train resume=runs/2026-12-13_17-00-00_lalo_s1
    lalo-train resume=auto hydra.run.dir=runs/lalo_s1   # continue this run dir to max_iterations in all (or skip)
    lalo-train -m variant=lalo,fixed_offset_ref,fixed_offset_no_ref seed=1,2,3   # ablation sweep
    torchrun --nproc_per_node=4 -m lalo.cli.train num_envs=4096       # 4 GPUs x 4096 envs (docs/multi_gpu.md)

Under torchrun every rank trains on ``cuda:{LOCAL_RANK}`` (or the CPU, with gloo) with seed ``seed + RANK``; rank 0's
run directory is broadcast to the other ranks, and only rank 0 writes files (Hydra's ``.hydra/`` and log file
included: the other ranks log to the console only).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import hydra
from omegaconf import DictConfig, OmegaConf

from lalo.config_checks import check_positive_int
from lalo.learning.launch import (AUTO_RESUME, build_train_cfg, newest_checkpoint,  # noqa: F401 (re-exported)
                                 resolve_checkpoint, resolve_device, run_finished)
from lalo.learning.launch import env_config as launch_env_config
from lalo.learning.run_record import RunDirectoryError, append_start, claim_segment, hydra_subdir, record_name
from lalo.paths import conf_dir

if TYPE_CHECKING:
    from lalo.learning.distributed import DistInfo
    from lalo.learning.runner import LaloRunner

CONF_DIR = str(conf_dir())  # absolute, so Hydra finds it in an installed wheel too
log = logging.getLogger("lalo.train")
# conf/config.yaml: hydra.output_subdir = .hydra, or .hydra.resume<k> where a run was started before
OmegaConf.register_new_resolver("lalo_record_subdir", hydra_subdir, replace=True)

NON_MAIN_RANK_OVERRIDES = ("hydra.output_subdir=null", "hydra/job_logging=none", "hydra.run.dir=.")
"""Appended to the command line of ranks > 0: Hydra writes no files there (rank 0's run directory is used)."""
_MULTIRUN_UNDER_TORCHRUN = "lalo-train -m (multirun) cannot run under torchrun: launch one torchrun per configuration"


def check_launch_values(cfg: DictConfig) -> None:
    """The top-level values lalo-train reads itself (``num_envs``); raises ``TrainConfigError`` naming the key."""
    from lalo.learning.runner import TrainConfigError

    check_positive_int(cfg.num_envs, "num_envs", TrainConfigError)


def _auto_checkpoint(run_dir: str) -> str | None:
    """``resume=auto``: the newest checkpoint of ``run_dir``; None for a fresh directory; an error for a directory
    that holds a run but no checkpoint (starting afresh would mix two runs' logs)."""
    ckpt = newest_checkpoint(run_dir)
    if ckpt is None and (Path(run_dir) / "summary.json").is_file():
        raise FileNotFoundError(f"resume=auto: {run_dir!r} holds a finished run of fewer iterations than asked but "
                                "no model_*.pt checkpoint to continue it from")
    return ckpt


def _check_profile(cfg: DictConfig) -> int:
    """The validated ``profile_iterations`` (0 = no profiling)."""
    from lalo.learning.profiling import IterationProfiler

    n = check_positive_int(cfg.get("profile_iterations") or 0, "profile_iterations", minimum=0)
    if n and int(cfg.max_iterations) < IterationProfiler.iterations_needed(n):
        raise ValueError(f"profile_iterations={n} needs max_iterations >= {IterationProfiler.iterations_needed(n)} "
                         f"(one wait and one warm-up iteration first), got max_iterations={cfg.max_iterations}")
    return n


@dataclass
class TrainResult:
    """What :func:`run_training` did on this rank."""

    run_dir: str
    """The run directory (rank 0's, on every rank)."""
    runner: LaloRunner
    env: Any
    dist: DistInfo
    seed: int
    """This rank's seed: ``cfg.seed + rank`` (env and torch)."""
    device: str
    checkpoint: str | None
    """The checkpoint resumed from (the same file on every rank), or None."""


def train(cfg: DictConfig, run_dir: str) -> str:
    """Train in this process (alone, or as one rank of a torchrun launch) and return the run directory.

    Under torchrun this joins the process group for the rank's device, trains and leaves the group again; the
    ``run_dir`` of ranks > 0 is ignored (rank 0's is used).
    """
    from lalo.learning.distributed import dist_info_from_env, init_distributed, shutdown_distributed

    info = dist_info_from_env()
    if cfg.get("resume") == AUTO_RESUME and run_finished(run_dir, cfg.max_iterations):
        log.info("resume=auto: %s already finished %d iterations; nothing to do", run_dir, cfg.max_iterations)
        return os.path.abspath(run_dir)
    device = resolve_device(cfg.device, info.local_rank)
    created = init_distributed(device, info)
    try:
        result = run_training(cfg, run_dir, info, device)
    except BaseException:
        if created:
            shutdown_distributed(wait=False)
        raise
    if created:
        shutdown_distributed()
    stop = getattr(result.runner, "stop_signal", None)
    if stop is not None:  # ended by SIGTERM / Ctrl-C: saved, exported, summary written -- but not done
        log.info("stopped by signal %d after iteration %d; exit status %d (resume=auto continues the run)",
                 stop, result.runner.current_learning_iteration, 128 + stop)
        raise SystemExit(128 + stop)
    return result.run_dir


def run_training(cfg: DictConfig, run_dir: str, info: DistInfo, device: str) -> TrainResult:
    """Build the env and runner, resume if asked, learn, then (rank 0 only) export and write ``summary.json``.

    Expects the process group of a multi-rank launch to be initialised already (:func:`train` does it).
    """
    import torch

    import lalo
    from lalo.learning.distributed import run_on_main
    from lalo.learning.export import export_policy
    from lalo.learning.runner import LaloRunner

    t0 = time.time()
    seed = int(cfg.seed) + info.rank  # own env/torch streams per rank; the weights are broadcast from rank 0
    check_launch_values(cfg)  # validate before any simulation work
    train_cfg = build_train_cfg(cfg)
    profile_n = _check_profile(cfg)
    run_dir = run_on_main(partial(os.path.abspath, run_dir), info)  # rank 0's directory is authoritative
    if cfg.resume == AUTO_RESUME:
        ckpt = run_on_main(partial(_auto_checkpoint, run_dir), info)
    else:
        ckpt = run_on_main(lambda: os.path.abspath(resolve_checkpoint(cfg.resume)), info) if cfg.resume else None
    if info.is_distributed:
        log.info("rank %d/%d: device %s, seed %d, run dir %s", info.rank, info.world_size, device, seed, run_dir)
    torch.manual_seed(seed)
    env_cfg = launch_env_config(cfg)
    env_cfg["sim"] = {**env_cfg.get("sim", {}), "num_worlds": int(cfg.num_envs), "device": device}
    env_cfg["seed"] = seed
    segment = run_on_main(lambda: _start_segment(run_dir, ckpt, cfg.resume == AUTO_RESUME), info)  # 0, or k
    if info.is_main:
        with open(os.path.join(run_dir, record_name("config.yaml", segment)), "x") as f:
            f.write(OmegaConf.to_yaml(cfg, resolve=True))
        launch = {"world_size": info.world_size, "device": device, "torch": torch.__version__,
                  "card": torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu",
                  "start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "resume": ckpt, "segment": segment}
        with open(os.path.join(run_dir, "launch.json"), "w") as f:  # the latest start: ranks sharing the env steps
            json.dump(launch, f)
        with open(os.path.join(run_dir, "chunks.jsonl"), "a") as f:  # one line per start of this run directory
            f.write(json.dumps(launch) + "\n")
    env = lalo.make_env(env_cfg)
    log.info("env ready: %d worlds on %s in %.1f s", env.num_envs, device, time.time() - t0)
    runner = LaloRunner(env, train_cfg, log_dir=run_dir if info.is_main else None, device=device)
    iterations = int(cfg.max_iterations)
    start = 0
    if ckpt is not None:
        runner.load(ckpt)
        start = runner.current_learning_iteration + 1
        log.info("resumed from %s at iteration %d", ckpt, runner.current_learning_iteration)
        if cfg.resume == AUTO_RESUME:  # max_iterations in all: what is left of them
            iterations = max(0, iterations - start)
            log.info("resume=auto: %d of %d iterations left", iterations, cfg.max_iterations)
    profiler = contextlib.nullcontext()
    if profile_n and info.is_main:
        from lalo.learning.profiling import IterationProfiler

        profiler = IterationProfiler(run_dir, profile_n, device)
        profiler.attach(runner)
    with profiler:
        # Random initial episode lengths, also when resuming: a resumed run starts a fresh env, whose worlds would
        # otherwise all time out together every 20 s (and the episode statistics restart from short episodes only).
        runner.learn(iterations, init_at_random_ep_len=True)
    if info.is_main:
        if cfg.export:
            out = export_policy(runner, os.path.join(run_dir, "exported"), metadata=env.metadata())  # atomic
            log.info("exported deployable policy to %s", out)
        target = (int(cfg.max_iterations) if cfg.resume == AUTO_RESUME else start + int(cfg.max_iterations))
        stop = getattr(runner, "stop_signal", None)
        iterations = runner.current_learning_iteration + 1
        with open(os.path.join(run_dir, "summary.json"), "w") as f:  # the run's totals, resumed iterations included
            json.dump({"iterations": iterations, "last_iteration": runner.current_learning_iteration,
                       "target_iterations": target,  # this launch's budget: a stopped run has fewer iterations
                       "stopped_by": None if stop is None else signal.Signals(stop).name,
                       "wall_s": time.time() - t0, "world_size": info.world_size,
                       "env_steps": iterations * env.num_envs * train_cfg["num_steps_per_env"] * info.world_size}, f)
    return TrainResult(run_dir=run_dir, runner=runner, env=env, dist=info, seed=seed, device=device, checkpoint=ckpt)


def _start_segment(run_dir: str, ckpt: str | None, auto: bool = False) -> int:
    """Claim this launch's segment of ``run_dir`` (:mod:`lalo.learning.run_record`) and write its ledger entry.

    Raises:
        RunDirectoryError: ``run_dir`` holds another run's record and this launch does not resume (it would mix
            two runs' checkpoints in one directory). ``resume=auto`` (``auto``) continues the directory's run, also
            one stopped before its first checkpoint.
    """
    segment, hydra_wrote = claim_segment(run_dir)
    if segment > 0 and ckpt is None and not auto:
        if hydra_wrote:  # Hydra's files of this refused launch, written a moment ago
            shutil.rmtree(os.path.join(run_dir, record_name(".hydra", segment)), ignore_errors=True)
        raise RunDirectoryError(
            f"run directory {run_dir} already holds a run (config.yaml); pass resume={run_dir} (or one of its "
            "checkpoints) to continue it, or choose another hydra.run.dir for a new run")
    os.makedirs(run_dir, exist_ok=True)
    append_start(run_dir, segment, ckpt)
    if segment:
        log.info("run directory %s already holds a run: this resume writes config.resume%d.yaml and .hydra.resume%d/ "
                 "beside its config", run_dir, segment, segment)
    return segment


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from lalo.learning.distributed import dist_info_from_env

    hydra_cfg = HydraConfig.get()
    info = dist_info_from_env()
    if info.is_distributed:
        if hydra_cfg.mode == RunMode.MULTIRUN:
            raise ValueError(_MULTIRUN_UNDER_TORCHRUN)
        if not info.is_main:
            logging.basicConfig(level=logging.INFO, force=True,
                                format=f"[%(asctime)s][rank {info.rank}][%(name)s][%(levelname)s] - %(message)s")
    train(cfg, hydra_cfg.runtime.output_dir)


def main() -> None:
    if "WORLD_SIZE" in os.environ:  # torchrun (torch is only imported here for a multi-process launch)
        _prepare_rank_argv()
    _hydra_main()


def _prepare_rank_argv() -> None:
    """Reject multirun under torchrun; make Hydra write no files on ranks > 0."""
    from lalo.learning.distributed import dist_info_from_env

    info = dist_info_from_env()
    if info.is_distributed:
        args = [a.replace(" ", "") for a in sys.argv[1:]]
        if any(a in ("-m", "--multirun") or a.lower() == "hydra.mode=multirun" for a in args):
            raise SystemExit(_MULTIRUN_UNDER_TORCHRUN)
        if not info.is_main:
            sys.argv.extend(NON_MAIN_RANK_OVERRIDES)


if __name__ == "__main__":
    main()
