"""Outputs of ``lalo-eval``: JSON, a Markdown report, PNG figures (matplotlib, Agg) and estimator traces (CSV).

Figures, after the paper:

* ``estimator_<k>.png`` -- commanded, true and estimated v_x, v_y and base height of one world over time (Fig. 6);
* ``actions.png`` -- per-joint distribution of the 12 leg actions in steady walking, one violin per group (Fig. 5);
* ``training_curves.png`` -- Episode_Reward/base_height_tracking and Train/mean_episode_length vs env steps from
  the runs' TensorBoard event files (Fig. 4), when run directories were evaluated;
* ``payload.png`` -- survival and base-height error over the payload grid, when a grid was given;
* ``directions.png`` -- achieved / commanded velocity per command direction (forward, backward, sideways, turn).
"""
from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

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

CURVE_TAGS = ("Episode_Reward/base_height_tracking", "Train/mean_episode_length",
              "Metrics/base_height_error", "Metrics/lin_vel_error")
"""TensorBoard scalars read from a run; the first two are plotted (Fig. 4 a, b)."""


# ---------------------------------------------------------------------------------------------- helpers
def sanitize(obj: Any) -> Any:
    """JSON-safe copy: NaN / inf -> None, tuples -> lists, Paths -> str."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def fmt(v: Any, std: Any = None) -> str:
    """Compact number (3 significant digits, scientific when small/large); ``mean ± std`` with ``std``."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)

    def one(x: float) -> str:
        if x == 0:
            return "0"
        if float(x).is_integer() and abs(x) < 1e6:
            return str(int(x))
        return f"{x:.3g}" if 1e-3 <= abs(x) < 1e4 else f"{x:.2e}"

    return one(v) if std is None else f"{one(v)} ± {one(std)}"


def fmt_agg(a: Mapping[str, Any] | None, runs: int) -> str:
    """An aggregate ``{"mean", "std", "n"}`` as ``mean ± std``, with ``(n=k)`` if only k of the ``runs`` had one."""
    if not a or a.get("n", 0) == 0:
        return "–"
    if a["n"] < runs:
        return f"{fmt(a['mean'])} (n={a['n']})" if a["n"] == 1 else f"{fmt(a['mean'], a['std'])} (n={a['n']})"
    return fmt(a["mean"], a["std"]) if runs > 1 else fmt(a["mean"])


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s).strip("_") or "run"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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


# ---------------------------------------------------------------------------------------------- plots
def plot_estimator_trace(trace: Mapping[str, Sequence[float]], path: str | os.PathLike, title: str = "") -> str:
    """Commanded, true and estimated v_x, v_y, base height of one world (paper Fig. 6)."""
    plt = _plt()
    t = trace["t"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    rows = (("vx", "cmd_vx", "true_vx", "est_vx", "$v_x$ (m/s)"), ("vy", "cmd_vy", "true_vy", "est_vy", "$v_y$ (m/s)"),
            ("height", "cmd_z", "true_h", "est_h", "base height (m)"))
    resets = [t[i] for i, d in enumerate(trace["done"]) if d > 0.5]
    for ax, (name, c, g, e, ylabel) in zip(axes, rows):
        mse = sum((a - b) ** 2 for a, b in zip(trace[e], trace[g])) / max(len(t), 1)
        ax.plot(t, trace[c], "--", color="0.5", lw=1.2, label="command")
        ax.plot(t, trace[g], color="k", lw=1.4, label="ground truth")
        ax.plot(t, trace[e], color="tab:red", lw=1.1, label=f"estimate (MSE {mse:.2e})")
        for r in resets:
            ax.axvline(r, color="tab:orange", ls=":", lw=1)
        ax.set_ylabel(ylabel)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)" + ("   (dotted: resets)" if resets else ""))
    fig.suptitle(title or "history estimator vs ground truth")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _hist_stats(edges: Sequence[float], counts: Sequence[float]) -> tuple[list[float], list[float], float]:
    inner = counts[1:-1]
    total = float(sum(counts))
    widths = [b - a for a, b in zip(edges, edges[1:])]
    dens = [c / (total * w) if total > 0 else 0.0 for c, w in zip(inner, widths)]
    centers = [(a + b) / 2 for a, b in zip(edges, edges[1:])]
    return centers, dens, total


def plot_action_distributions(groups: Mapping[str, Mapping[str, Any]], joint_names: Sequence[str],
                              path: str | os.PathLike, title: str = "") -> str:
    """Violins (from the per-joint histograms) of the leg actions, one per group and joint (paper Fig. 5).

    ``groups``: ``{label: {"edges": [...], "counts": [[A x (bins + 2)]], "samples": n}}``.
    """
    plt = _plt()
    names = list(groups)
    A = len(joint_names)
    k = max(len(names), 1)
    fig, ax = plt.subplots(figsize=(max(10, 1.1 * A), 4.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    width = 0.8 / k
    for gi, name in enumerate(names):
        g = groups[name]
        edges = g["edges"]
        for j in range(A):
            centers, dens, total = _hist_stats(edges, g["counts"][j])
            if total <= 0:
                continue
            pos = j + (gi - (k - 1) / 2) * width
            m = max(dens) or 1.0
            half = [0.45 * width * d / m for d in dens]
            ax.fill_betweenx(centers, [pos - h for h in half], [pos + h for h in half], color=colors[gi % len(colors)],
                             alpha=0.55, lw=0, label=name if j == 0 else None)
            # median and quartiles from the cumulative counts
            cum, acc = [], 0.0
            for c in g["counts"][j]:
                acc += c
                cum.append(acc / total)
            full = [edges[0], *edges, edges[-1]]
            def q(p: float) -> float:
                for i, cv in enumerate(cum):
                    if cv >= p:
                        prev = cum[i - 1] if i else 0.0
                        f = (p - prev) / max(cv - prev, 1e-12)
                        return full[i] + f * (full[i + 1] - full[i])
                return full[-1]
            ax.plot([pos, pos], [q(0.25), q(0.75)], color="k", lw=2.5)
            ax.plot(pos, q(0.5), "o", color="white", ms=3, mec="k", mew=0.6)
    lo, hi = _occupied_range(groups)
    if lo is not None:
        pad = 0.1 * max(hi - lo, 0.2)
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_xticks(range(A))
    ax.set_xticklabels([n.replace("_", "\n", 1) for n in joint_names], fontsize=8)
    ax.set_ylabel("action (raw policy output, clipped)")
    ax.axhline(0, color="0.6", lw=0.8)
    ax.grid(axis="y", alpha=0.3)
    if names:
        ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title or "leg action distribution in steady walking (bar: interquartile range, dot: median)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _occupied_range(groups: Mapping[str, Mapping[str, Any]]) -> tuple[float | None, float | None]:
    """Lowest and highest edge of the non-empty histogram bins over all groups and joints."""
    lo = hi = None
    for g in groups.values():
        e = g["edges"]
        for row in g["counts"]:
            idx = [i for i, c in enumerate(row) if c > 0]
            if not idx:
                continue
            a = e[0] if idx[0] == 0 else e[idx[0] - 1]            # underflow sits at the range end
            b = e[-1] if idx[-1] == len(row) - 1 else e[idx[-1]]
            lo, hi = (a if lo is None else min(lo, a)), (b if hi is None else max(hi, b))
    return lo, hi


def plot_training_curves(curves: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> str:
    """Fig. 4: (a) Episode_Reward/base_height_tracking, (b) Train/mean_episode_length vs env steps, per run."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    group_color: dict[str, str] = {}
    for ax, tag, letter in zip(axes, CURVE_TAGS[:2], "ab"):
        plotted = False
        for c in curves:
            s = c.get("tags", {}).get(tag)
            if not s:
                continue
            col = group_color.setdefault(c.get("group", ""), colors[len(group_color) % len(colors)])
            x = s["env_steps"] or s["iteration"]
            ax.plot(x, s["value"], color=col, lw=1.3, marker="." if len(x) < 30 else None,
                    label=f"{c.get('label', '')} ({c.get('group', '')})")
            plotted = True
        xs = "env steps" if any((c.get("tags", {}).get(tag) or {}).get("env_steps") for c in curves) else "iteration"
        ax.set_xlabel(xs)
        ax.set_title(f"({letter}) {tag}", fontsize=10)
        ax.grid(alpha=0.3)
        if plotted:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "not logged in these runs", ha="center", va="center", transform=ax.transAxes, color="0.4")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def plot_payload(groups: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> str:
    """Survival rate and base-height error over the payload grid (mean over each group's runs)."""
    plt = _plt()
    names = list(groups)
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 3.6 * len(names)), squeeze=False)
    for row, name in zip(axes, names):
        p = groups[name]
        for ax, key, cmap, label in ((row[0], "survival_rate", "RdYlGn", "survival rate"),
                                     (row[1], "height_error", "viridis", "height error (m)")):
            grid = p[key]["mean"]
            vals = [[float("nan") if v is None else v for v in r] for r in grid]
            kw = {"vmin": 0.0, "vmax": 1.0} if key == "survival_rate" else {}
            im = ax.imshow(vals, cmap=cmap, origin="lower", aspect="auto", **kw)
            ax.set_xticks(range(len(p["box"])))
            ax.set_xticklabels([fmt(b) for b in p["box"]])
            ax.set_yticks(range(len(p["base"])))
            ax.set_yticklabels([fmt(b) for b in p["base"]])
            ax.set_xlabel("box mass (kg)")
            ax.set_ylabel("extra base mass (kg)")
            for i, r in enumerate(grid):
                for j, v in enumerate(r):
                    ax.text(j, i, fmt(v), ha="center", va="center", fontsize=8, color="k",
                            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.7})
            ax.set_title(f"{name}: {label}", fontsize=10)
            fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


DIRECTION_RATIOS = (("forward", "speed_ratio_forward"), ("backward", "speed_ratio_backward"),
                    ("sideways", "speed_ratio_sideways"), ("turn in place", "yaw_ratio_turn"))


def plot_direction_tracking(groups: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> str | None:
    """Achieved / commanded velocity per command direction, one bar per group (mean ± std over its runs): a
    policy that only walks forward shows one bar near 1 and the others near 0. None when no group has a ratio."""
    names = [n for n, g in groups.items() if any((g["metrics"].get(k) or {}).get("mean") is not None
                                                 for _, k in DIRECTION_RATIOS)]
    if not names:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    width = 0.8 / len(names)
    for j, n in enumerate(names):
        ms = [groups[n]["metrics"].get(k) or {} for _, k in DIRECTION_RATIOS]
        mean = [float("nan") if m.get("mean") is None else m["mean"] for m in ms]
        std = [0.0 if not m.get("std") else m["std"] for m in ms]
        ax.bar([i + (j - (len(names) - 1) / 2) * width for i in range(len(ms))], mean, width, yerr=std, label=n,
               capsize=3)
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(range(len(DIRECTION_RATIOS)))
    ax.set_xticklabels([d for d, _ in DIRECTION_RATIOS])
    ax.set_ylabel("achieved / commanded velocity")
    ax.set_title("tracking by command direction (1: goes as told, 0: stands)", fontsize=10)
    if len(names) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def plot_fall_factors(groups: Mapping[str, Sequence[Mapping[str, Any]]], path: str | os.PathLike) -> str:
    """Falls per world-minute in each bin of each factor (command and randomization draws), one bar colour per
    group, each bar labelled with its fall count."""
    plt = _plt()
    names = list(groups)
    factors = [f["name"] for f in groups[names[0]]]
    cols = 4
    rows = max(1, math.ceil(len(factors) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.6 * rows), squeeze=False)
    width = 0.8 / max(len(names), 1)
    for ax, fname in zip(axes.flat, factors):
        for k, n in enumerate(names):
            f = next((x for x in groups[n] if x["name"] == fname), None)
            if f is None:
                continue
            e = f["edges"]
            centres = [i + (k - (len(names) - 1) / 2) * width for i in range(len(e) - 1)]
            bars = ax.bar(centres, [v if v is not None else 0.0 for v in f["falls_per_min"]], width, label=n)
            # the fall count on each bar: a high rate from one fall in a thinly visited bin reads as what it is
            ax.bar_label(bars, labels=[f"{int(x)}" for x in f["falls"]], fontsize=6, padding=1)
            ax.set_xticks(range(len(e) - 1))
            ax.set_xticklabels([f"{fmt(a)}–{fmt(b)}" for a, b in zip(e, e[1:])], fontsize=6)
            ax.set_title(f"{fname} ({f['unit']})", fontsize=9)
        ax.set_ylabel("falls / world-min", fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
    for ax in list(axes.flat)[len(factors):]:
        ax.axis("off")
    if len(names) > 1:
        axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def plot_level_sweep(groups: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> str:
    """Survival, lin-vel error and estimator MSE v_x against the randomization level ℓ, one line per group
    (mean ± std over its runs)."""
    plt = _plt()
    panels = (("survival_rate", "survival rate"), ("lin_vel_error", "lin-vel error (m/s)"),
              ("est_mse_vx", "estimator MSE v_x ((m/s)²)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (key, label) in zip(axes[0], panels):
        for n, g in groups.items():
            x, d = g["levels"], g[key]
            m = [float("nan") if v is None else v for v in d["mean"]]
            e = [0.0 if v is None else v for v in d["std"]]
            ax.errorbar(x, m, yerr=e, marker="o", capsize=3, label=n)
        ax.set_xlabel("randomization level ℓ (1 = full Table III)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylim(0.0, 1.02)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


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
