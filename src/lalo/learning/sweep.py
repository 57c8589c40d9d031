"""A resumable sweep of ``lalo-train`` runs into one directory (the §IV-B ablation: experiments/ablation.py).

Every run of the plan trains in ``<sweep>/<name>`` with ``resume=auto`` (:data:`lalo.learning.launch.AUTO_RESUME`), so a
rerun of the same sweep -- after a time limit, in another command or session, on another machine -- skips the
finished runs, continues the partial ones from their newest checkpoint up to the same iteration budget, and starts
the rest. Several runs may train at once on one GPU (``jobs``): each is its own ``lalo-train`` process.

    specs = ablation_plan(("lalo", "fixed_offset_ref", "fixed_offset_no_ref"), (1, 2, 3))
    run_sweep(specs, "multirun/ablation", ["num_envs=4096"], jobs=2, time_limit_s=540)
    print(status_table(sweep_status(specs, "multirun/ablation", ["num_envs=4096"])))
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lalo.learning.launch import AUTO_RESUME, newest_checkpoint, run_finished

VARIANTS = ("lalo", "fixed_offset_ref", "fixed_offset_no_ref")
"""The §IV-B arms (conf/variant), "Ours" first."""
LOG_DIR = "logs"
"""Sub-directory of a sweep with one training log per run (appended to by every chunk)."""
PACKED = ("config.yaml", "launch.json", "chunks.jsonl", "summary.json", "rollbacks.jsonl", "events.out.tfevents.*",
          "exported/policy.pt", "exported/policy.json", ".hydra/*", "config.resume*.yaml", ".hydra.resume*/*")
"""What :func:`pack` keeps of a run besides its newest checkpoint: all a report and a resume need (not the ONNX
export, which ``lalo-export`` rewrites from the checkpoint or lalo-eval does not read)."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its directory name and its lalo-train overrides."""

    name: str
    overrides: tuple[str, ...]


@dataclasses.dataclass
class RunStatus:
    name: str
    run_dir: str
    state: str                     # "finished" | "partial" | "new"
    iteration: int | None          # last iteration of the newest checkpoint
    max_iterations: int
    env_steps_per_iteration: int


def ablation_plan(variants: Sequence[str] = VARIANTS, seeds: Sequence[int] = (1, 2, 3)) -> list[RunSpec]:
    """The §IV-B ablation: every variant x every seed, named as lalo-train's ``run_name`` (``<variant>_s<seed>``)."""
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    if not seeds:
        raise ValueError("no seeds")
    return [RunSpec(f"{v}_s{s}", (f"variant={v}", f"seed={s}")) for v in variants for s in seeds]


def compose(spec: RunSpec, overrides: Sequence[str] = ()) -> Any:
    """The run's lalo-train config (validates the overrides before anything is launched)."""
    from lalo.learning.launch import compose_train_config

    return compose_train_config([*spec.overrides, *overrides])


def _iteration(ckpt: str | None) -> int | None:
    if ckpt is None:
        return None
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=False)["iter"])


def sweep_status(specs: Sequence[RunSpec], sweep_dir: str | os.PathLike,
                 overrides: Sequence[str] = ()) -> list[RunStatus]:
    """Where every run of the sweep stands."""
    out = []
    for spec in specs:
        cfg = compose(spec, overrides)
        run_dir = Path(sweep_dir) / spec.name
        it = _iteration(newest_checkpoint(run_dir))
        state = "finished" if run_finished(run_dir, cfg.max_iterations) else ("partial" if it is not None else "new")
        out.append(RunStatus(spec.name, str(run_dir), state, it, int(cfg.max_iterations),
                             int(cfg.num_envs) * int(cfg.agent.num_steps_per_env)))
    return out


def status_table(status: Sequence[RunStatus]) -> str:
    lines = ["| run | state | iterations | env steps |", "|---|---|---|---|"]
    for s in status:
        done = 0 if s.iteration is None else s.iteration + 1
        lines.append(f"| {s.name} | {s.state} | {done} / {s.max_iterations} | "
                     f"{done * s.env_steps_per_iteration:,} / {s.max_iterations * s.env_steps_per_iteration:,} |")
    return "\n".join(lines)


def train_command(spec: RunSpec, sweep_dir: str | os.PathLike, overrides: Sequence[str] = ()) -> list[str]:
    """The lalo-train command of one run (in its own process)."""
    run_dir = os.path.abspath(os.path.join(sweep_dir, spec.name))
    return [sys.executable, "-m", "lalo.cli.train", *spec.overrides, *overrides, f"resume={AUTO_RESUME}",
            f"hydra.run.dir={run_dir}"]


def _stop(procs: dict[str, subprocess.Popen], grace_s: float) -> None:
    """SIGTERM, then SIGKILL after ``grace_s``: each run ends after its iteration in progress and writes its checkpoint
    (:func:`lalo.learning.runner.stop_on_signals`); one killed keeps its checkpoints up to the newest."""
    def signal_group(p: subprocess.Popen, sig: int) -> None:
        try:
            os.killpg(p.pid, sig)  # each run is its own session: its group is its pid
        except ProcessLookupError:  # it has just exited
            pass

    for p in procs.values():
        if p.poll() is None:
            signal_group(p, signal.SIGTERM)
    end = time.time() + grace_s
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, end - time.time()))
        except subprocess.TimeoutExpired:
            signal_group(p, signal.SIGKILL)
            p.wait()


def run_sweep(specs: Sequence[RunSpec], sweep_dir: str | os.PathLike, overrides: Sequence[str] = (), jobs: int = 1,
              time_limit_s: float | None = None, min_start_s: float = 120.0, stagger_s: float = 30.0,
              poll_s: float = 2.0, grace_s: float = 30.0) -> dict[str, str]:
    """Train every unfinished run of the plan, ``jobs`` at a time (one process each, e.g. on one GPU).

    ``time_limit_s``: stop the running trainings after that many seconds (SIGTERM; a rerun continues them) and start
    none with less than ``min_start_s`` left. ``stagger_s``: wait between starts (the first compiles the kernel
    cache the others then load). Returns ``{name: outcome}`` with outcome ``finished`` (before or now), ``stopped``
    (by the time limit), ``not started`` or ``failed (exit N)``; logs in ``<sweep>/logs/<name>.log``.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    sweep = Path(sweep_dir)
    (sweep / LOG_DIR).mkdir(parents=True, exist_ok=True)
    outcome: dict[str, str] = {}
    pending = []
    for spec in specs:
        cfg = compose(spec, overrides)  # every override checked before the first launch
        if run_finished(sweep / spec.name, cfg.max_iterations):
            outcome[spec.name] = "finished"
        else:
            pending.append(spec)
    t0 = time.time()  # the time limit counts from the first launch
    running: dict[str, subprocess.Popen] = {}
    logs: dict[str, Any] = {}
    last_start = -float("inf")

    def terminate(signum: int, frame: Any) -> None:  # SIGTERM: stop the trainings as on Ctrl-C
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, terminate)

    def left() -> float:
        return float("inf") if time_limit_s is None else time_limit_s - (time.time() - t0)

    try:
        while pending or running:
            for name, p in list(running.items()):
                rc = p.poll()
                if rc is not None:
                    outcome[name] = "finished" if rc == 0 else f"failed (exit {rc})"
                    del running[name]
                    logs.pop(name).close()
            if left() <= 0:
                _stop(running, grace_s)
                outcome.update({n: "stopped" for n in running})
                running.clear()
                break
            if (pending and len(running) < jobs and left() >= min_start_s
                    and time.time() - last_start >= (stagger_s if running else 0.0)):
                spec = pending.pop(0)
                cmd = train_command(spec, sweep, overrides)
                log = open(sweep / LOG_DIR / f"{spec.name}.log", "a")
                log.write(f"\n=== {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {' '.join(cmd)}\n")
                log.flush()
                running[spec.name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
                logs[spec.name] = log
                last_start = time.time()
                continue
            if pending and not running and left() < min_start_s:
                break
            time.sleep(poll_s)
    except BaseException:
        _stop(running, grace_s)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        for f in logs.values():
            f.close()
    for spec in pending:
        outcome.setdefault(spec.name, "not started")
    return {s.name: outcome[s.name] for s in specs}


def slurm_command(specs: Sequence[RunSpec], sweep_dir: str | os.PathLike, overrides: Sequence[str] = (),
                  launcher: str = "slurm") -> list[str]:
    """One lalo-train multirun that submits the sweep through Hydra's submitit launcher
    (``conf/hydra/launcher/slurm.yaml``); the same run directories and ``resume=auto`` as :func:`run_sweep`."""
    variants = list(dict.fromkeys(s.overrides[0].split("=", 1)[1] for s in specs))
    seeds = list(dict.fromkeys(s.overrides[1].split("=", 1)[1] for s in specs))
    if [f"{v}_s{s}" for v in variants for s in seeds] != [s.name for s in specs]:
        raise ValueError("a SLURM sweep must be a full variants x seeds grid (ablation_plan)")
    return [sys.executable, "-m", "lalo.cli.train", "-m", f"hydra/launcher={launcher}", f"variant={','.join(variants)}",
            f"seed={','.join(seeds)}", *overrides, f"resume={AUTO_RESUME}",
            f"hydra.sweep.dir={os.path.abspath(sweep_dir)}"]  # subdir: ${run_name} (conf/config.yaml)


def _run_done(run: Path) -> bool:
    """Whether a run directory finished the budget of its last launch: a run stopped early (a time limit, a
    SIGTERM) also writes ``summary.json``, with fewer ``iterations`` than its ``target_iterations``. A summary
    without the target (before 2026-12-25) counts as done, as it did."""
    try:
        summary = json.loads((run / "summary.json").read_text())
        target = summary.get("target_iterations")
        return target is None or int(summary["iterations"]) >= int(target)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def pack(sweep_dir: str | os.PathLike, out: str | os.PathLike, checkpoints: str = "unfinished") -> str:
    """A ``.tar.gz`` of the sweep small enough to carry between machines (unpack it beside the sweep to go on).

    Per run: :data:`PACKED` (config, launch records, events, summary, export) and the newest checkpoint
    (``checkpoints``: ``unfinished`` runs only (a finished run has its export; ~10 MB per checkpoint), ``all``, or
    ``none``); and the sweep's training logs."""
    if checkpoints not in ("unfinished", "all", "none"):
        raise ValueError(f"checkpoints must be unfinished|all|none, got {checkpoints!r}")
    sweep = Path(sweep_dir)
    if not sweep.is_dir():
        raise FileNotFoundError(f"no sweep directory {str(sweep)!r}")
    with tarfile.open(out, "w:gz") as tar:
        runs = [p for p in sweep.iterdir() if p.is_dir() and p.name != LOG_DIR and not p.name.startswith(".")]
        for run in sorted(runs):
            files = {f for pattern in PACKED for f in run.glob(pattern) if f.is_file()}
            ckpt = newest_checkpoint(run)
            finished = _run_done(run)
            if ckpt is not None and (checkpoints == "all" or (checkpoints == "unfinished" and not finished)):
                files.add(Path(ckpt))
            for f in sorted(files):
                tar.add(f, arcname=str(f.relative_to(sweep.parent)))
        if (sweep / LOG_DIR).is_dir():
            tar.add(sweep / LOG_DIR, arcname=str((sweep / LOG_DIR).relative_to(sweep.parent)))
        for f in sorted(p for p in sweep.glob("*.json") if p.is_file()):  # the plan (sweep.json), the last status
            tar.add(f, arcname=str(f.relative_to(sweep.parent)))
    return str(out)


def write_status(status: Sequence[RunStatus], path: str | os.PathLike) -> None:
    Path(path).write_text(json.dumps([dataclasses.asdict(s) for s in status], indent=1) + "\n")
