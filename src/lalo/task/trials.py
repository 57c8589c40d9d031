"""Many randomized trials of a scenario on the CPU (MuJoCo C, one episode after the other) and their report.

The batched MuJoCo Warp runner (:class:`lalo.task.batched.BatchedTrials`) takes the same
:class:`lalo.task.scene.TrialConfig` list and returns the same :class:`lalo.task.episode.EpisodeResult` per
trial, so :func:`summarize` and :func:`write_report` serve both.
"""
from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lalo.task.episode import EpisodeResult, TaskEpisode
from lalo.task.perception import BoxPoseEstimator
from lalo.task.scene import TrialConfig

__all__ = ["load_report", "result_from_json", "run_trials", "sample_trials", "summarize", "write_markdown",
           "write_report"]

MASS_BINS = ((2.0, 4.0), (4.0, 6.0), (6.0, 8.0), (8.0, 10.0))   # kg, success rate by box mass


def sample_trials(scenario: str, n: int, seed: int = 0, mass: tuple[float, float] = (2.0, 10.0),
                  **fixed: Any) -> list[TrialConfig]:
    """``n`` randomized trials (:meth:`TrialConfig.sample`) from one seed."""
    rng = np.random.default_rng(seed)
    return [TrialConfig.sample(scenario, rng, mass=mass, **fixed) for _ in range(n)]


def run_trials(policy_dir: str | os.PathLike, trials: Sequence[TrialConfig],
               estimator_for: Callable[[TrialConfig], BoxPoseEstimator], max_time: float = 150.0,
               progress: Callable[[int, EpisodeResult], None] | None = None,
               **episode_kwargs: Any) -> list[EpisodeResult]:
    """Run every trial as one MuJoCo C episode; ``estimator_for(trial)`` gives its estimator (noise per trial);
    ``episode_kwargs`` go to :class:`TaskEpisode` (e.g. ``camera=TASK_HEAD_CAMERA, perception_period=0.25``)."""
    out = []
    for i, trial in enumerate(trials):
        res = TaskEpisode(policy_dir, trial, estimator_for(trial), **episode_kwargs).run(max_time=max_time)
        out.append(res)
        if progress is not None:
            progress(i, res)
    return out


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
                 settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """``path``.json with the summary and every trial's result; ``planned`` (the run's trial count, when it writes
    its record after every trial) and ``settings`` (what defines the trials, checked by a resume) go with them.
    Written to a temporary file first and renamed, so an interrupted write never leaves a broken record."""
    summary = summarize(results)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    record = {"summary": summary, "trials": [r.to_json() for r in results]}
    if planned is not None:
        record["planned"] = int(planned)
    if settings is not None:
        record["settings"] = settings
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=_json_default), encoding="utf-8")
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
    """A report written by :func:`write_report`: its JSON with ``results`` (the trials as :class:`EpisodeResult`)."""
    p = Path(path)
    try:
        record = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read the trials report {p}: {e}") from e
    if not isinstance(record, dict) or not isinstance(record.get("trials"), list):
        raise ValueError(f"{p} is not a trials report (no 'trials' list)")
    record["results"] = [result_from_json(t) for t in record["trials"]]
    return record


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    raise TypeError(type(o).__name__)
