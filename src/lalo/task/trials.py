"""Many randomized trials of a scenario on the CPU (MuJoCo C: one episode after the other, or in worker
processes) and their report.

A report's trials carry their 1-based ``index`` in the sampled list (:func:`sample_trials`), so a record may
hold any of them (``--trials``, a resumed run) in index order; a record without indices is the prefix 1, 2, ...

The batched MuJoCo Warp runner (:class:`lalo.task.batched.BatchedTrials`) takes the same
:class:`lalo.task.scene.TrialConfig` list and returns the same :class:`lalo.task.episode.EpisodeResult` per
trial, so :func:`summarize` and :func:`write_report` serve both.
"""
from __future__ import annotations

import dataclasses
import gzip
import json
import multiprocessing
import os
import pickle
import threading
import time
import traceback
import zlib
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from lalo.task.episode import EpisodeResult, TaskEpisode
from lalo.task.perception import BoxPoseEstimator
from lalo.task.scene import TrialConfig

__all__ = ["TrialFailed", "format_trial_indices", "load_report", "parse_trial_indices", "result_from_json",
           "run_trials", "sample_trials", "summarize", "write_markdown", "write_report"]

MASS_BINS = ((2.0, 4.0), (4.0, 6.0), (6.0, 8.0), (8.0, 10.0))   # kg, success rate by box mass


def sample_trials(scenario: str, n: int, seed: int = 0, mass: tuple[float, float] = (2.0, 10.0),
                  **fixed: Any) -> list[TrialConfig]:
    """``n`` randomized trials (:meth:`TrialConfig.sample`) from one seed."""
    rng = np.random.default_rng(seed)
    return [TrialConfig.sample(scenario, rng, mass=mass, **fixed) for _ in range(n)]


def parse_trial_indices(spec: str, n: int) -> list[int]:
    """The 1-based trial indices of ``spec`` (``"1-50"``, ``"7,12,30-35"``) among ``n`` sampled trials, sorted;
    raises ``ValueError`` naming what is wrong (an empty spec or part, not a number, 0, beyond ``n``, a reversed
    range, a trial chosen twice)."""
    if not spec.strip():
        raise ValueError("empty trial list")
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.strip().isdecimal() or (sep and not hi.strip().isdecimal()):
            raise ValueError(f"{part!r} is not a trial number or a range A-B")
        a, b = int(lo), int(hi) if sep else int(lo)
        if a > b:
            raise ValueError(f"{part!r} is a reversed range ({a} > {b})")
        for k in (a, b):
            if not 1 <= k <= n:
                raise ValueError(f"trial {k} is out of range: the sampled trials are 1-{n} (1-based, -n {n})")
        out += range(a, b + 1)
    twice = sorted(k for k, c in Counter(out).items() if c > 1)
    if twice:
        raise ValueError(f"trial(s) {format_trial_indices(twice)} chosen more than once")
    return sorted(out)


def format_trial_indices(indices: Sequence[int]) -> str:
    """Sorted 1-based indices as a spec :func:`parse_trial_indices` reads, with ranges: ``1-3,7,9-10``."""
    parts: list[str] = []
    ks = sorted(indices)
    i = 0
    while i < len(ks):
        j = i
        while j + 1 < len(ks) and ks[j + 1] == ks[j] + 1:
            j += 1
        parts.append(str(ks[i]) if i == j else f"{ks[i]}-{ks[j]}")
        i = j + 1
    return ",".join(parts)


class TrialFailed(RuntimeError):
    """A trial failed in a worker process of :func:`run_trials`: ``index`` is its position in the list given
    (``None`` when a worker process died, which tells not which trial it ran), ``detail`` the worker's traceback
    or what ended it."""

    def __init__(self, index: int | None, detail: str):
        super().__init__(index, detail)
        self.index = index
        self.detail = detail

    def __str__(self) -> str:
        which = "a trial" if self.index is None else f"trial {self.index} of the list"
        return f"{which} failed in a worker process:\n{self.detail}"


def run_trials(policy_dir: str | os.PathLike, trials: Sequence[TrialConfig],
               estimator_for: Callable[[TrialConfig], BoxPoseEstimator], max_time: float = 150.0,
               progress: Callable[[int, EpisodeResult], None] | None = None, jobs: int = 1,
               **episode_kwargs: Any) -> list[EpisodeResult]:
    """Run every trial as one MuJoCo C episode; ``estimator_for(trial)`` gives its estimator (noise per trial);
    ``episode_kwargs`` go to :class:`TaskEpisode` (e.g. ``camera=TASK_HEAD_CAMERA, perception_period=0.25``).

    ``jobs`` > 1: the episodes run in that many worker processes (``spawn``, one torch thread each), so
    ``estimator_for`` and ``episode_kwargs`` must pickle (a module-level function or a ``functools.partial`` of
    one, not a lambda). ``progress(i, result)`` is called in this process as each trial finishes, ``i`` its
    position in ``trials`` (in the order they finish when ``jobs`` > 1). The results come back in ``trials``'
    order. A trial that raises in a worker, or a worker process that dies, stops the run: the workers are ended
    and :class:`TrialFailed` is raised (the trials reported through ``progress`` before it stay reported)."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if jobs == 1:
        out = []
        for i, trial in enumerate(trials):
            res = _episode(policy_dir, trial, estimator_for, max_time, episode_kwargs)
            out.append(res)
            if progress is not None:
                progress(i, res)
        return out
    if not trials:
        return []
    try:
        pickle.dumps((policy_dir, estimator_for, episode_kwargs))
    except Exception as e:  # a lambda, a local function, an open handle ...
        raise ValueError(f"jobs={jobs}: estimator_for and the episode arguments must pickle to reach the worker "
                         f"processes (a module-level function or a functools.partial of one, not a lambda): {e}") from e
    done: dict[int, EpisodeResult] = {}
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(trials)), mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init, initargs=(os.getpid(),))
    try:
        running = {pool.submit(_run_one, policy_dir, trial, estimator_for, max_time, episode_kwargs): i
                   for i, trial in enumerate(trials)}
        for fut in as_completed(running):
            i = running[fut]
            try:
                res, error = fut.result()
            except BrokenProcessPool as e:
                raise TrialFailed(None, f"a worker process ended abruptly ({e}); {len(trials) - len(done)} of the "
                                        f"{len(trials)} trials did not finish") from e
            if error is not None:
                raise TrialFailed(i, error)
            done[i] = res
            if progress is not None:
                progress(i, res)
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown()
    return [done[i] for i in range(len(trials))]


def _stop(pool: ProcessPoolExecutor) -> None:
    """End the worker processes now (the running episodes too), not after the trials they run."""
    procs = list((getattr(pool, "_processes", None) or {}).values())   # no public handle before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=10)


def _worker_init(parent_pid: int | None = None) -> None:
    import torch

    torch.set_num_threads(1)   # TaskEpisode.run sets it for the episode; this covers loading the policy too
    exit_with_parent(os.getppid() if parent_pid is None else parent_pid)


def exit_with_parent(parent_pid: int, period: float = 1.0) -> threading.Thread:
    """End this (worker) process within ``period`` s of the process ``parent_pid`` ending. A run killed by a signal
    Python cannot catch (SIGTERM, SIGKILL) otherwise leaves its workers running their trials for nobody (seen
    2026-12-25: two orphaned workers of a killed ``--jobs 2`` run still busy 23 min later)."""
    def watch() -> None:
        while True:
            time.sleep(period)
            if os.getppid() != parent_pid:   # re-parented: the parent is gone
                os._exit(1)

    t = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    t.start()
    return t


def _episode(policy_dir, trial: TrialConfig, estimator_for, max_time: float, episode_kwargs: dict) -> EpisodeResult:
    """One trial as a MuJoCo C episode with its own estimator."""
    return TaskEpisode(policy_dir, trial, estimator_for(trial), **episode_kwargs).run(max_time=max_time)


def _run_one(policy_dir, trial: TrialConfig, estimator_for, max_time: float,
             episode_kwargs: dict) -> tuple[EpisodeResult | None, str | None]:
    """One trial in a worker process: ``(result, None)``, or ``(None, traceback)`` if it raised."""
    try:
        res = _episode(policy_dir, trial, estimator_for, max_time, episode_kwargs)
    except Exception:
        return None, traceback.format_exc()
    return res, None


def _mean(xs: list[float]) -> float | None:
    return float(np.mean(xs)) if xs else None


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Success rate, cycle time, drops, falls, placement / pose / height errors per scenario, and the failure
    reasons with their counts."""
    out: dict[str, Any] = {}
    for sc in sorted({r.scenario for r in results}):
        rs = [r for r in results if r.scenario == sc]
        reasons: dict[str, int] = {}
        for r in rs:
            if not r.success:
                key = r.reason.split(":")[0] if r.reason else "unknown"
                reasons[key] = reasons.get(key, 0) + 1
        heights: dict[str, list[float]] = {}
        for r in rs:
            for k, v in r.height_error.items():
                heights.setdefault(k, []).append(v)
        out[sc] = {
            "trials": len(rs), "success_rate": float(np.mean([r.success for r in rs])),
            "cycles_done": float(np.mean([r.cycles_done for r in rs])),
            "cycle_time_s": _mean([t for r in rs for t in r.cycle_times]),
            "drops": int(sum(r.drops for r in rs)), "falls": int(sum(r.fell for r in rs)),
            "placement_error_m": _mean([e for r in rs for e in r.placement_error]),
            "pose_error_m": _mean([e for r in rs for e in r.pose_error]),
            "pose_yaw_error_deg": _mean([e for r in rs for e in r.pose_yaw_error_deg]),
            "estimate_error_m": _mean([e for r in rs for e in r.estimate_error]),
            "estimate_rot_error_deg": _mean([e for r in rs for e in r.estimate_rot_error_deg]),
            "height_error_m": {k: float(np.mean(v)) for k, v in heights.items()},
            "failures": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "success_by_mass": _by_mass(rs),
        }
    return out


def _by_mass(rs: Sequence[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Success rate per box-mass bin (``MASS_BINS``: [lo, hi), the last one [lo, hi]), bins with trials only."""
    out = {}
    last = MASS_BINS[-1]
    for lo, hi in MASS_BINS:
        b = [r for r in rs if lo <= r.trial.box_mass < hi or ((lo, hi) == last and r.trial.box_mass == hi)]
        if b:
            out[f"{lo:g}-{hi:g} kg"] = {"trials": len(b), "success_rate": float(np.mean([r.success for r in b]))}
    return out


def write_markdown(summary: dict[str, Any], path: str | os.PathLike, title: str = "Box-handling trials",
                   notes: Sequence[str] = ()) -> None:
    """The summary as a Markdown report (one table of metrics, the success by mass and the failures per scenario)."""
    def cm(v):
        return "-" if v is None else f"{100 * v:.1f}"

    lines = [f"# {title}", ""] + [f"{n}  " for n in notes] + ([""] if notes else [])
    lines += ["| scenario | trials | success | cycles done | cycle time (s) | drops | falls | placement error (cm) | "
              "pose error at pick (cm / deg) | estimate error (cm / deg) | height error walk / pick / place (cm) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for sc, s in summary.items():
        h = s["height_error_m"]
        ct = "-" if s["cycle_time_s"] is None else f"{s['cycle_time_s']:.1f}"
        pyaw = "-" if s["pose_yaw_error_deg"] is None else f"{s['pose_yaw_error_deg']:.1f}"
        erot = "-" if s["estimate_rot_error_deg"] is None else f"{s['estimate_rot_error_deg']:.1f}"
        lines.append(f"| {sc} | {s['trials']} | {100 * s['success_rate']:.0f} % | {s['cycles_done']:.2f} | {ct} | "
                     f"{s['drops']} | {s['falls']} | {cm(s['placement_error_m'])} | {cm(s['pose_error_m'])} / {pyaw} | "
                     f"{cm(s['estimate_error_m'])} / {erot} | "
                     + " / ".join(cm(h.get(g)) for g in ("walk", "pick", "place")) + " |")
    for sc, s in summary.items():
        lines += ["", f"## {sc}: success by box mass", "", "| mass | trials | success |", "|---|---|---|"]
        lines += [f"| {k} | {v['trials']} | {100 * v['success_rate']:.0f} % |" for k, v in s["success_by_mass"].items()]
        lines += ["", f"## {sc}: failures", "", "| reason | trials |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in s["failures"].items()] or ["| (none) | 0 |"]
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_report(results: Sequence[EpisodeResult], path: str | os.PathLike, planned: int | None = None,
                 settings: dict[str, Any] | None = None, indices: Sequence[int] | None = None) -> dict[str, Any]:
    """``path``.json with the summary and every trial's result; ``planned`` (the number of trials the record
    holds when its run is done, when it writes its record after every trial), ``settings`` (what defines the
    trials, checked by a resume) and ``indices`` (each result's 1-based index in the sampled list, stored as its
    trial's ``index``; the trials are written in index order) go with them.
    Written to a temporary file first and renamed, so an interrupted write never leaves a broken record."""
    if indices is not None:
        if len(indices) != len(results):
            raise ValueError(f"{len(indices)} indices for {len(results)} results")
        if len(set(indices)) != len(indices):
            raise ValueError(f"repeated trial indices in {sorted(indices)}")
        order = sorted(range(len(results)), key=lambda j: indices[j])
        results, indices = [results[j] for j in order], [int(indices[j]) for j in order]
    summary = summarize(results)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    trials = [r.to_json() for r in results]
    if indices is not None:
        trials = [{"index": k, **t} for k, t in zip(indices, trials)]
    record = {"summary": summary, "trials": trials}
    if planned is not None:
        record["planned"] = int(planned)
    if settings is not None:
        record["settings"] = settings
    tmp = p.with_name(p.name + ".tmp")
    text = json.dumps(record, indent=1, default=_json_default)
    if p.suffix == ".gz":   # an archived record (docs/data): gzip, ~5x smaller
        tmp.write_bytes(gzip.compress(text.encode("utf-8"), mtime=0))
    else:
        tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
    return summary


def result_from_json(d: dict[str, Any]) -> EpisodeResult:
    """The :class:`EpisodeResult` of one trial of a report (the inverse of ``EpisodeResult.to_json``)."""
    fields = {f.name: f for f in dataclasses.fields(TrialConfig)}
    trial = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d["trial"].items() if k in fields}
    res = dict(d)
    res["trial"] = TrialConfig(**trial)
    res["transitions"] = [tuple(x) for x in d.get("transitions", [])]
    return EpisodeResult(**{f.name: res[f.name] for f in dataclasses.fields(EpisodeResult) if f.name in res})


def load_report(path: str | os.PathLike) -> dict[str, Any]:
    """A report written by :func:`write_report`: its JSON with ``results`` (the trials as :class:`EpisodeResult`)
    and ``indices`` (their 1-based indices in the sampled list; a trial without one is at its position). A path
    ending in ``.gz`` is read as gzipped JSON (the archived records in docs/data)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
        record = json.loads(gzip.decompress(raw) if p.suffix == ".gz" else raw)
    except (OSError, EOFError, zlib.error, json.JSONDecodeError, UnicodeDecodeError) as e:   # BadGzipFile: OSError
        raise ValueError(f"cannot read the trials report {p}: {e}") from e
    if not isinstance(record, dict) or not isinstance(record.get("trials"), list):
        raise ValueError(f"{p} is not a trials report (no 'trials' list)")
    record["results"] = [result_from_json(t) for t in record["trials"]]
    idx = [t.get("index", pos + 1) for pos, t in enumerate(record["trials"])]
    if not all(isinstance(k, int) and k >= 1 for k in idx) or len(set(idx)) != len(idx):
        raise ValueError(f"{p}: the trials' indices are not distinct 1-based integers: {idx}")
    record["indices"] = idx
    return record


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    raise TypeError(type(o).__name__)
