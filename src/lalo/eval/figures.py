"""The figures of ``lalo-eval`` (matplotlib, Agg), after the paper:

* ``estimator_<k>.png`` -- commanded, true and estimated v_x, v_y and base height of one world over time (Fig. 6);
* ``actions.png`` -- per-joint distribution of the 12 leg actions in steady walking, one violin per group (Fig. 5);
* ``training_curves.png`` -- Episode_Reward/base_height_tracking and Train/mean_episode_length vs env steps from
  the runs' TensorBoard event files (Fig. 4), when run directories were evaluated;
* ``payload.png`` -- survival and base-height error over the payload grid, when a grid was given;
* ``directions.png`` -- achieved / commanded velocity per command direction (forward, backward, sideways, turn);
* ``fall_factors.png``, ``level_sweep.png`` -- falls per factor bin and metrics over the randomization level.
"""
from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

from lalo.eval.formatting import fmt

__all__ = ["CURVE_TAGS", "DIRECTION_RATIOS", "plot_action_distributions", "plot_direction_tracking",
           "plot_estimator_trace", "plot_fall_factors", "plot_level_sweep", "plot_payload", "plot_training_curves"]

CURVE_TAGS = ("Episode_Reward/base_height_tracking", "Train/mean_episode_length",
              "Metrics/base_height_error", "Metrics/lin_vel_error")
"""TensorBoard scalars read from a run; the first two are plotted (Fig. 4 a, b)."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
