"""Outputs of ``lalo-eval``: JSON, a Markdown report, PNG figures (:mod:`lalo.eval.figures`) and estimator traces (CSV).

The figures (after the paper's Figs. 4-6) are listed in :mod:`lalo.eval.figures`.
"""
from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

# the figures and number formatting, importable from here as before
from lalo.eval.figures import (CURVE_TAGS, DIRECTION_RATIOS, _plt, plot_action_distributions,  # noqa: F401
                               plot_direction_tracking, plot_estimator_trace, plot_fall_factors, plot_level_sweep,
                               plot_payload, plot_training_curves)
from lalo.eval.formatting import fmt, fmt_agg, sanitize  # noqa: F401

__all__ = [
    "CURVE_TAGS",
    "fmt",
    "fmt_agg",
    "plot_action_distributions",
    "plot_direction_tracking",
    "plot_estimator_trace",
    "plot_payload",
    "plot_training_curves",
    "read_training_curves",
    "sanitize",
    "summary_table",
    "write_markdown",
    "write_report",
]


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s).strip("_") or "run"


# ---------------------------------------------------------------------------------------------- TensorBoard
def read_training_curves(run_dir: str | os.PathLike, config: Any = None,
                         tags: Sequence[str] = CURVE_TAGS) -> dict[str, Any]:
    """Scalars ``tags`` of a run's TensorBoard event files (all files in the directory, merged by step, the
    latest write of a step wins). ``env_steps = (iteration + 1) * num_envs * num_steps_per_env * world_size``
    when the run's config is known (``world_size`` from the run's ``launch.json``, 1 without it)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = Path(run_dir)
    files = sorted(run_dir.glob("events.out.tfevents.*"))
    per_iter = None
    if config is not None:
        try:
            per_iter = int(config.num_envs) * int(config.agent.num_steps_per_env)
        except Exception:  # noqa: BLE001 - config without those keys
            per_iter = None
        launch = run_dir / "launch.json"
        if per_iter and launch.is_file():
            import json

            per_iter *= int(json.loads(launch.read_text()).get("world_size", 1))
    out: dict[str, Any] = {"run_dir": str(run_dir), "event_files": len(files), "env_steps_per_iteration": per_iter,
                           "tags": {}}
    if not files:
        out["error"] = "no TensorBoard event file"
        return out
    series: dict[str, dict[int, tuple[float, float]]] = {}
    for f in files:
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
        ea.Reload()
        avail = set(ea.Tags().get("scalars", []))
        for tag in tags:
            if tag in avail:
                s = series.setdefault(tag, {})
                for e in ea.Scalars(tag):
                    if e.step not in s or e.wall_time >= s[e.step][0]:
                        s[e.step] = (e.wall_time, float(e.value))
    for tag, s in series.items():
        steps = sorted(s)
        out["tags"][tag] = {"iteration": steps, "value": [s[k][1] for k in steps],
                            "env_steps": [(k + 1) * per_iter for k in steps] if per_iter else None}
    out["missing"] = [t for t in tags if t not in series]
    return out


def level_sweep_lines(groups: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Markdown: per group, one row per level with survival, lin-vel error and estimator MSE (mean ± std)."""
    L: list[str] = []
    for n, g in groups.items():
        ls = g.get("level_sweep")
        if not ls:
            continue
        runs = len(g["runs"])
        L += [f"**{n}**", "", "| ℓ | survival | falls / world | lin-vel error (m/s) | height error (m) | "
              "est. MSE v_x | est. MSE v_y |", "|---|---|---|---|---|---|---|"]
        for i, lv in enumerate(ls["levels"]):
            cell = lambda k: fmt_agg({s: ls[k][s][i] for s in ("mean", "std", "n")}, runs)  # noqa: E731
            L.append(f"| {fmt(lv)} | {cell('survival_rate')} | {cell('falls_per_env')} | {cell('lin_vel_error')} | "
                     f"{cell('height_error')} | {cell('est_mse_vx')} | {cell('est_mse_vy')} |")
        L.append("")
    return L


def fall_factor_lines(groups: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Markdown: per group, falls per world-minute in each factor bin, and the worst / best bin ratio."""
    L: list[str] = []
    for n, g in groups.items():
        ff = g.get("fall_factors") or []
        if not ff:
            continue
        L += [f"**{n}**", "", "| factor | bin edges | falls / world-min per bin | world-s per bin | worst / best |",
              "|---|---|---|---|---|"]
        for f in ff:
            rates = [r for r in f["falls_per_min"] if r is not None]
            ratio = (max(rates) / min(rates) if rates and min(rates) > 0 else (None if not rates or max(rates) == 0
                     else float("inf")))
            L.append(f"| `{f['name']}` ({f['unit']}) | {', '.join(fmt(e) for e in f['edges'])} | "
                     + " / ".join(fmt(r) for r in f["falls_per_min"]) + " | "
                     + " / ".join(fmt(t) for t in f["world_s"]) + f" | {'∞' if ratio == float('inf') else fmt(ratio)} |")
        L.append("")
    return L


# ---------------------------------------------------------------------------------------------- markdown
def _metric_rows(results: Mapping[str, Any]) -> list[str]:
    info = results["metric_info"]
    groups = results["groups"]
    names = list(groups)
    lines = ["| metric | unit | " + " | ".join(f"{n} (n={len(groups[n]['runs'])})" for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for k, d in info.items():
        cells = [fmt_agg(groups[n]["metrics"][k], len(groups[n]["runs"])) for n in names]
        lines.append(f"| `{k}` | {d['unit']} | " + " | ".join(cells) + " |")
    return lines


def summary_table(results: Mapping[str, Any]) -> str:
    """The Markdown table of mean ± std per group (what ``lalo-eval`` prints)."""
    return "\n".join(_metric_rows(results))


def write_markdown(results: Mapping[str, Any], path: str | os.PathLike, figures: Mapping[str, Any]) -> str:
    pr = results["protocol"]
    runs, groups = results["runs"], results["groups"]
    L: list[str] = ["# lalo-eval report", ""]
    L += [f"Protocol (paper §IV-B): **{pr['num_envs']} worlds × {fmt(pr['duration_s'])} s** "
          f"({pr['steps']} policy steps of {fmt(pr['policy_dt'])} s) per run on `{pr['device']}`, {pr['commands']}; "
          f"domain randomization **{'on' if pr['randomization'] else 'off'}**"
          + (f" at level ℓ = {fmt(pr['randomization_level'])}" if pr.get("randomization_level", 1.0) != 1.0
             and pr["randomization"] else "")
          + f"; upper body: {pr['upper_body']}"
          + (f" (curriculum at ρ = {fmt(pr['rho'])})" if pr["upper_body"] == "curriculum" else "")
          + f"; seeds {list(pr['seeds'])}. Aggregates are mean ± sample std over the runs of a group "
          f"(grouped by {pr['group_by']}). Wall time {fmt(pr['wall_s'])} s. "
          "Metric definitions: docs/evaluation.md.", ""]
    L += ["## Runs", "", "| run | group | kind | policy | seed | worlds | rollout wall (s) |",
          "|---|---|---|---|---|---|---|"]
    for r in runs:
        L.append(f"| {r['label']} | {r['group']} | {r['kind']} | `{r['policy']}` | {r['seed']} "
                 f"| {r['env']['num_envs']} | {fmt(r['rollout_wall_s'])} |")
    if results.get("targets"):
        from lalo.eval.targets import Target, markdown

        L += ["", *markdown({n: g["targets"] for n, g in groups.items()}, [Target(**t) for t in results["targets"]],
                            pr.get("targets"))]
        L.pop()
    L += ["", "## Summary (mean ± std over runs)", "", *_metric_rows(results), ""]
    # height bins (rows: the union of the groups' bins)
    names = list(groups)
    by_group = {n: {(b["lo"], b["hi"]): b for b in groups[n]["height_bins"]} for n in names}
    rows = sorted({key for d in by_group.values() for key in d})
    L += ["## Base-height error by commanded height z_b*", "",
          "| z_b* bin (m) | " + " | ".join(f"{n}: error (m)" for n in names) + " | world-steps (all runs) |",
          "|---|" + "---|" * len(names) + "---|"]
    for lo, hi in rows:
        cells = [fmt_agg(by_group[n].get((lo, hi)), len(groups[n]["runs"])) for n in names]
        counts = "/".join(str(by_group[n][(lo, hi)]["count"]) if (lo, hi) in by_group[n] else "–" for n in names)
        L.append(f"| [{lo:.2f}, {hi:.2f}) | " + " | ".join(cells) + f" | {counts} |")
    L.append("")
    # per run
    if len(runs) > 1:
        L += ["## Per-run metrics", "", "| metric | " + " | ".join(r["label"] for r in runs) + " |",
              "|---|" + "---|" * len(runs)]
        for k in results["metric_info"]:
            L.append(f"| `{k}` | " + " | ".join(fmt(r["metrics"].get(k)) for r in runs) + " |")
        L.append("")
    # actions
    L += ["## Leg actions in steady walking", "",
          "Walk mode with a non-zero velocity command, at least "
          f"{fmt(pr['steady_after_s'])} s into the episode; actions as applied (clipped raw policy outputs). "
          "Statistics per joint over all samples of a group's runs (mean ± std of the samples; quantiles from the "
          "histogram).", ""]
    jn = runs[0]["joint_names"]
    for n in names:
        a = _group_action_stats(runs, n)
        note = "" if a["key"] == "steady_walk" else "; no steady walking: all steps"
        L.append(f"**{n}** ({a['samples']} samples{note})")
        L.append("")
        if a["samples"] == 0:
            L += ["no samples", ""]
            continue
        L += ["| joint | mean ± std | q05 | q50 | q95 |", "|---|---|---|---|---|"]
        for j, name in enumerate(jn):
            q = a["quantiles"] or {}
            L.append(f"| {name} | {fmt(a['mean'][j], a['std'][j])} | {fmt(q.get('q05', [None] * len(jn))[j])} | "
                     f"{fmt(q.get('q50', [None] * len(jn))[j])} | {fmt(q.get('q95', [None] * len(jn))[j])} |")
        L.append("")
    # robustness to the randomization level
    lsl = level_sweep_lines(groups)
    if lsl:
        r0 = next(r for r in runs if "level_sweep" in r)
        L += ["## Robustness to the randomization level", "",
              f"The worlds dealt round-robin to the levels ({fmt(r0['level_sweep']['duration_s'])} s per run, "
              f"{min(r0['level_sweep']['envs_per_level'])}+ worlds per level). ℓ blends the reset and push rows of "
              "Table III from nominal (0) to the full table (1); the startup rows (friction, masses) are always full.",
              "", *lsl]
    # fall attribution
    ff = fall_factor_lines(groups)
    if ff:
        L += ["## Falls by command and randomization draw", "",
              "Falls per world-minute with each factor's value (when the falling step's action was taken) in each of "
              "its bins; command factors: planar speed ‖c_xy‖, |ω_z*|, z_b*; the others are Table III draws "
              "(PD/torque factors: mean over the legs; hand mass: both hands). A factor whose bins differ a lot "
              "is where the policy's robustness ends.", "", *ff]
    # payload
    if any("payload" in g for g in groups.values()):
        L += ["## Payload sweep", ""]
        p0 = next(g["payload"] for g in groups.values() if "payload" in g)
        L += [f"Extra base mass (rows, kg) × carried box mass (columns, kg; half on each hand); upper body: "
              f"{p0['upper_body']}; {fmt(runs[0]['payload']['duration_s'])} s per run; the worlds are dealt "
              f"round-robin to the cells ({_cell_sizes(runs[0]['payload'])} worlds per cell). "
              "Mean ± std over runs.", ""]
        for n in names:
            p = groups[n].get("payload")
            if not p:
                continue
            for key, title in (("survival_rate", "survival rate"), ("height_error", "height error (m)")):
                L += [f"**{n}: {title}**", "", "| base \\ box | " + " | ".join(fmt(b) for b in p["box"]) + " |",
                      "|---|" + "---|" * len(p["box"])]
                for i, b in enumerate(p["base"]):
                    L.append(f"| {fmt(b)} | " + " | ".join(
                        fmt_agg({"mean": p[key]["mean"][i][j], "std": p[key]["std"][i][j], "n": p[key]["n"][i][j]},
                                len(groups[n]["runs"])) for j in range(len(p["box"]))) + " |")
                L.append("")
    # training curves
    if results.get("training_curves"):
        L += ["## Training curves", ""]
        for c in results["training_curves"]:
            got = {t: len(s["value"]) for t, s in c["tags"].items()}
            L.append(f"- {c['label']} (`{c['run_dir']}`): {c['event_files']} event file(s); points per tag {got}"
                     + (f"; not logged: {c['missing']}" if c.get("missing") else "")
                     + (f"; {c['error']}" if c.get("error") else ""))
        L.append("")
    if figures:
        L += ["## Figures", ""]
        for key, f in figures.items():
            for one in (f if isinstance(f, list) else [f]):
                L += [f"![{key}]({os.path.basename(one)})", ""]
    Path(path).write_text("\n".join(L) + "\n", encoding="utf-8")
    return str(path)


def _cell_sizes(payload: Mapping[str, Any]) -> str:
    sizes = [n for row in payload["envs_per_cell"] for n in row]
    return str(min(sizes)) if min(sizes) == max(sizes) else f"{min(sizes)}-{max(sizes)}"


def _group_action_stats(runs: Sequence[Mapping[str, Any]], group: str) -> dict[str, Any]:
    """Pooled per-joint mean / std / histogram quantiles of a group's steady-walking actions (all steps if none)."""
    import torch

    from lalo.eval.metrics import histogram_quantiles

    rs = [r for r in runs if r["group"] == group]
    key = "steady_walk" if sum(r["actions"]["steady_walk"]["samples"] for r in rs) > 0 else "all"
    n = sum(r["actions"][key]["samples"] for r in rs)
    A = len(rs[0]["actions"][key]["counts"])
    if n == 0:
        return {"key": key, "samples": 0, "mean": [None] * A, "std": [None] * A, "quantiles": None}
    parts = [(a["samples"], a["mean"] or [0.0] * A, a["std"] or [0.0] * A) for a in (r["actions"][key] for r in rs)]
    mean = [sum(k * mu[j] for k, mu, _ in parts) / n for j in range(A)]
    ex2 = [sum(k * (sd[j] ** 2 + mu[j] ** 2) for k, mu, sd in parts) / n for j in range(A)]
    std = [math.sqrt(max(e - m * m, 0.0)) for e, m in zip(ex2, mean)]
    counts = torch.tensor([r["actions"][key]["counts"] for r in rs], dtype=torch.float64).sum(0)
    q = histogram_quantiles(torch.tensor(rs[0]["actions"]["edges"], dtype=torch.float64), counts, (0.05, 0.5, 0.95))
    return {"key": key, "samples": n, "mean": mean, "std": std, "quantiles": q}


# ---------------------------------------------------------------------------------------------- all outputs
def write_report(results: dict[str, Any], out_dir: str | os.PathLike, plots: bool = True) -> dict[str, Any]:
    """Write ``eval.json``, ``report.md``, the trace CSVs and (``plots``) the PNGs into ``out_dir``.

    The per-run estimator traces move out of the JSON into ``trace_<k>_<run>.csv`` (``run["trace_file"]``).
    Returns the written paths (also stored as ``results["files"]``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Any] = {"json": str(out / "eval.json"), "markdown": str(out / "report.md"), "traces": []}
    figures: dict[str, Any] = {}
    for k, r in enumerate(results["runs"]):
        trace = r.pop("trace", None)
        if not trace:
            continue
        name = f"trace_{k}_{_slug(r['label'])}"
        csv_path = out / f"{name}.csv"
        with open(csv_path, "w", newline="") as f:
            w = csv.writer(f)
            keys = list(trace)
            w.writerow(keys)
            w.writerows(zip(*(trace[c] for c in keys)))
        r["trace_file"] = csv_path.name
        files["traces"].append(str(csv_path))
        if plots and trace["t"]:
            png = out / f"estimator_{k}_{_slug(r['label'])}.png"
            seed = "" if "@seed" in r["label"] else f" (seed {r['seed']})"
            plot_estimator_trace(trace, png, title=f"{r['label']}{seed}, world {results['protocol']['trace_env']}")
            figures.setdefault("estimator", []).append(str(png))
    if plots:
        groups = results["groups"]
        acts = {}
        for n, g in groups.items():
            key = "steady_walk" if g["actions"]["steady_walk"]["samples"] > 0 else "all"
            label = n if key == "steady_walk" else f"{n} (all steps)"
            acts[label] = {"edges": g["actions"]["edges"], **g["actions"][key]}
        figures["actions"] = plot_action_distributions(acts, results["runs"][0]["joint_names"], out / "actions.png")
        if results.get("training_curves"):
            figures["training_curves"] = plot_training_curves(results["training_curves"], out / "training_curves.png")
        lsg = {n: g["level_sweep"] for n, g in groups.items() if g.get("level_sweep")}
        if lsg:
            figures["level_sweep"] = plot_level_sweep(lsg, out / "level_sweep.png")
        directions = plot_direction_tracking(groups, out / "directions.png")
        if directions:
            figures["directions"] = directions
        ff = {n: g["fall_factors"] for n, g in groups.items() if g.get("fall_factors")}
        if ff:
            figures["fall_factors"] = plot_fall_factors(ff, out / "fall_factors.png")
        pay = {n: g["payload"] for n, g in groups.items() if "payload" in g}
        if pay:
            figures["payload"] = plot_payload(pay, out / "payload.png")
    files["figures"] = figures
    results["files"] = files
    write_markdown(results, files["markdown"], figures)
    with open(files["json"], "w", encoding="utf-8") as f:
        json.dump(sanitize(results), f, indent=1, allow_nan=False)
        f.write("\n")
    return files
