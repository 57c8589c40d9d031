"""The §IV-B ablation report (``docs/results/ablation.md``) from the run directories of a sweep.

    python -m lalo.eval.ablation multirun/ablation --eval multirun/ablation/eval --out docs/results/ablation.md

* Fig. 4: ``Episode_Reward/base_height_tracking`` and ``Train/mean_episode_length`` against env steps, mean ± std
  over the seeds of each variant (TensorBoard events of the runs);
* Fig. 5: per-joint distributions of the residual actions in steady walking (``lalo-eval``'s histograms);
* ``lalo-eval`` of every final policy, mean ± std over the seeds (the eval.json of ``lalo-eval <runs> --group-by
  variant``; :func:`evaluate_sweep` runs it);
* per metric: does the paper's ordering (Ours > Ours Fixed Offset > Fixed Offset w/o Reference) hold, by how much.

The numbers come only from the files given; a variant or metric that is absent is reported as not measured.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lalo.eval.report import fmt, read_training_curves

ORDER = ("lalo", "fixed_offset_ref", "fixed_offset_no_ref")
"""The paper's ordering, best first: Ours > Ours Fixed Offset > Fixed Offset w/o Reference."""
TITLES = {"lalo": "Ours", "fixed_offset_ref": "Ours Fixed Offset", "fixed_offset_no_ref": "Fixed Offset w/o Reference"}
CURVES = {"base_height_reward": "Episode_Reward/base_height_tracking", "episode_length": "Train/mean_episode_length"}
"""Fig. 4 (a) and (b)."""
FINAL_FRACTION = 0.1
"""A curve's "final" value: its mean over the last 10 % of the logged iterations."""

# metric -> (better: +1 higher / -1 lower, what it stands for in the paper's claim)
EVAL_METRICS: dict[str, tuple[int, str]] = {
    "height_error": (-1, "height tracking"),
    "height_error_walk": (-1, "height tracking while walking"),
    "height_error_squat": (-1, "height tracking in squat mode"),
    "height_error_stand": (-1, "height tracking standing"),
    "lin_vel_error": (-1, "velocity tracking"),
    "yaw_rate_error": (-1, "yaw-rate tracking"),
    "survival_rate": (+1, "stability"),
    "falls_per_env": (-1, "stability"),
    "mean_episode_length": (+1, "stability (episode length)"),
    "impact_force_mean": (-1, "contact smoothness"),
    "slip_speed_mean": (-1, "contact quality"),
    "stumble_rate": (-1, "contact quality"),
    "est_mse_height": (-1, "height estimate"),
}
CURVE_METRICS: dict[str, tuple[int, str]] = {
    "base_height_reward_final": (+1, "Fig. 4a: final base-height reward"),
    "base_height_reward_mean": (+1, "Fig. 4a: mean over training (speed of convergence)"),
    "episode_length_final": (+1, "Fig. 4b: final episode length"),
    "episode_length_mean": (+1, "Fig. 4b: mean over training (speed of convergence)"),
}
ACTION_METRICS: dict[str, tuple[int, str]] = {
    "action_bias": (-1, "Fig. 5: mean |per-joint mean| of the actions (bias)"),
    "action_spread": (-1, "Fig. 5: mean per-joint std of the actions (spread)"),
    "action_asymmetry": (-1, "Fig. 5: mean |left mean - mirrored right mean| (symmetry)"),
}


def mirror_sign(joint: str) -> float:
    """Sign of a right-leg joint's angle mirrored onto the left leg: both legs' axes point the same way (MJCF), so a
    sagittal mirror flips roll and yaw and keeps pitch."""
    return -1.0 if joint.endswith(("_roll", "_yaw")) else 1.0


# ---------------------------------------------------------------------------------------------- runs
def find_runs(sweeps: Sequence[str | os.PathLike]) -> list[dict[str, Any]]:
    """Run directories (``config.yaml`` with ``variant.name``) in the given sweeps or run directories."""
    from omegaconf import OmegaConf

    dirs: list[Path] = []
    for s in sweeps:
        p = Path(s)
        if not p.is_dir():
            raise FileNotFoundError(f"no sweep or run directory {str(p)!r}")
        if (p / "config.yaml").is_file():
            dirs.append(p)
        else:
            dirs += sorted(d for d in p.iterdir() if (d / "config.yaml").is_file())
    runs = []
    for d in dirs:
        cfg = OmegaConf.load(d / "config.yaml")
        if "variant" not in cfg or "name" not in cfg.variant:
            raise ValueError(f"{str(d / 'config.yaml')!r}: not a lalo-train run config with a variant")
        summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else None
        chunks = [json.loads(line) for line in (d / "chunks.jsonl").read_text().splitlines() if line.strip()] \
            if (d / "chunks.jsonl").is_file() else []
        runs.append({"run_dir": str(d), "name": d.name, "variant": str(cfg.variant.name), "seed": int(cfg.seed),
                     "config": cfg, "summary": summary, "chunks": chunks,
                     "base_height_weight": float(cfg.reward.terms.base_height_tracking.weight)})
    if not runs:
        raise FileNotFoundError(f"no run directory (config.yaml) in {[str(s) for s in sweeps]}")
    return runs


def evaluate_sweep(runs: Sequence[Mapping[str, Any]], out: str | os.PathLike, eval_args: Sequence[str] = ()) -> str:
    """``lalo-eval <every run> --group-by variant --out <out> <eval_args>`` (the final policy of each run: its
    newest checkpoint, else its export); returns the eval.json path."""
    from lalo.eval.options import make_parser, options_from_args
    from lalo.eval.protocol import evaluate

    args = make_parser().parse_args([*(r["run_dir"] for r in runs), "--group-by", "variant", "--out", str(out),
                                     *eval_args])
    results = evaluate(args.sources, options_from_args(args))
    return results["files"]["json"]


# ---------------------------------------------------------------------------------------------- statistics
def _mean_std(vals: Sequence[float]) -> tuple[float | None, float | None, int]:
    vals = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
    n = len(vals)
    if n == 0:
        return None, None, 0
    m = sum(vals) / n
    return m, (math.sqrt(sum((v - m) ** 2 for v in vals) / (n - 1)) if n > 1 else 0.0), n


def curve_stats(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per variant and curve: mean ± std over seeds at each env step the seeds share (Fig. 4), and per run its
    final value and its mean over training (:data:`CURVE_METRICS`)."""
    per_variant: dict[str, dict[str, Any]] = {}
    per_run: dict[str, dict[str, float | None]] = {}
    for r in runs:
        c = read_training_curves(r["run_dir"], r["config"], tags=tuple(CURVES.values()))
        r["curves"] = c
        vals: dict[str, float | None] = {}
        for key, tag in CURVES.items():
            s = c["tags"].get(tag)
            if not s or not s["value"]:
                vals[f"{key}_final"] = vals[f"{key}_mean"] = None
                continue
            v = s["value"]
            k = max(1, int(round(FINAL_FRACTION * len(v))))
            vals[f"{key}_final"] = sum(v[-k:]) / k
            vals[f"{key}_mean"] = sum(v) / len(v)
        per_run[r["name"]] = vals
    for variant in _variants(runs):
        rs = [r for r in runs if r["variant"] == variant]
        out: dict[str, Any] = {"seeds": [r["seed"] for r in rs]}
        for key, tag in CURVES.items():
            series = [r["curves"]["tags"].get(tag) for r in rs]
            series = [s for s in series if s and s["value"]]
            if not series:
                out[key] = None
                continue
            maps = [dict(zip(s["iteration"], s["value"])) for s in series]
            common = sorted(set.intersection(*(set(m) for m in maps)))
            per_iter = rs[0]["curves"]["env_steps_per_iteration"]
            stats = [_mean_std([m[i] for m in maps]) for i in common]
            out[key] = {"iteration": common, "env_steps": [(i + 1) * per_iter for i in common] if per_iter else None,
                        "mean": [s[0] for s in stats], "std": [s[1] for s in stats], "n": len(series)}
        per_variant[variant] = out
    return {"variants": per_variant, "runs": per_run}


def action_stats(eval_results: Mapping[str, Any]) -> dict[str, dict[str, float | None]]:
    """Per evaluated run (label): bias, spread and left/right asymmetry of its steady-walking actions
    (:data:`ACTION_METRICS`); None without steady walking."""
    out = {}
    for r in eval_results["runs"]:
        a = r["actions"]["steady_walk"]
        names = r["joint_names"]
        if not a["samples"] or a.get("mean") is None:
            out[r["label"]] = {k: None for k in ACTION_METRICS}
            continue
        mu, sd = a["mean"], a["std"]
        pairs = []
        for j, n in enumerate(names):
            if n.startswith("left_"):
                joint = n[len("left_"):]
                k = names.index(f"right_{joint}")
                pairs.append(abs(mu[j] - mirror_sign(joint) * mu[k]))
        out[r["label"]] = {"action_bias": sum(abs(m) for m in mu) / len(mu), "action_spread": sum(sd) / len(sd),
                           "action_asymmetry": sum(pairs) / len(pairs) if pairs else None}
    return out


def _variants(runs: Sequence[Mapping[str, Any]]) -> list[str]:
    found = list(dict.fromkeys(r["variant"] for r in runs))
    return [v for v in ORDER if v in found] + [v for v in found if v not in ORDER]


def ordering(values: Mapping[str, tuple[float | None, float | None, int]], better: int) -> dict[str, Any]:
    """Does Ours > Ours Fixed Offset > Fixed Offset w/o Reference hold for one metric (``better`` = +1: higher is
    better, -1: lower)? Each step's gap is signed in the better direction and called *clear* when it exceeds the
    larger of the two seed stds."""
    have = [v for v in ORDER if values.get(v) and values[v][0] is not None]
    if len(have) < len(ORDER):
        missing = [TITLES[v] for v in ORDER if v not in have]
        return {"verdict": "not measured", "text": f"not measured ({', '.join(missing)} missing)", "gaps": []}
    gaps = []
    for a, b in zip(ORDER, ORDER[1:]):
        (ma, sa, _), (mb, sb, _) = values[a], values[b]
        gap = better * (ma - mb)
        noise = max(sa or 0.0, sb or 0.0)
        rel = gap / abs(mb) if mb else None
        gaps.append({"better": a, "worse": b, "gap": gap, "relative": rel, "clear": gap > noise, "noise": noise})
    def says(g: dict[str, Any]) -> str:
        if g["gap"] == 0:
            return f"{TITLES[g['better']]} level with {TITLES[g['worse']]}"
        rel = "" if g["relative"] is None else f" ({100 * g['relative']:+.0f} %)"
        word = "ahead of" if g["gap"] > 0 else "behind"
        clear = "" if g["gap"] < 0 else (", clear of the seed std" if g["clear"] else ", within the seed std")
        return f"{TITLES[g['better']]} {word} {TITLES[g['worse']]} by {fmt(abs(g['gap']))}{rel}{clear}"
    if all(g["gap"] > 0 for g in gaps):
        verdict = "holds" if all(g["clear"] for g in gaps) else "holds within noise"
    else:
        verdict = "does not hold"
    return {"verdict": verdict, "text": "; ".join(says(g) for g in gaps), "gaps": gaps}


def base_height_probe(heights: Sequence[float] = (0.60, 0.65, 0.70, 0.75, 0.80, 0.85, 0.891, 0.93),
                      reward_cfg: Mapping[str, Any] | None = None) -> list[dict[str, float]]:
    """Why a fixed-offset variant may need a larger base-height weight (a static probe, no training).

    In a fixed-offset variant the stand-still row holds the *default* pose (Table II, conf/reward/lalo.yaml: gated
    by |h - z_b*| < tol in stand/squat mode). Squatting at z_b* in a pose like q_off(z_b*) then costs
    |w_ss| * D(z) per second inside the gate, D(z) = sum_legs |q_off(z) - q_default|, while the height row pays
    at most w_h (1 - exp(-sigma tol)) more inside the gate than just outside it. Below
    ``w_h_min = |w_ss| D(z) / (1 - exp(-sigma tol))`` a policy gains by holding the squat just outside the gate
    (>= tol off the commanded height). "Ours" has D = 0 (its stand pose is q_off(z_b*)).
    """
    import torch

    from lalo.env.rewards import load_config
    from lalo.kinematics.offset import HeightOffsetTable
    from lalo.robot import load_robot

    terms = (reward_cfg or load_config())["terms"]
    w_ss = abs(float(terms["stand_still"]["weight"]))
    tol = terms["stand_still"].get("height_tolerance")
    sigma = float(terms["base_height_tracking"].get("sigma", 50.0))
    w_h = float(terms["base_height_tracking"]["weight"])
    robot = load_robot()
    table = HeightOffsetTable.from_robot(robot)
    z = torch.tensor(list(heights), dtype=torch.float64)
    d = (table(z) - torch.as_tensor(robot.default_pos[robot.ids("legs")], dtype=torch.float64)).abs().sum(-1)
    gain = 1.0 - math.exp(-sigma * float(tol)) if tol is not None else 1.0
    return [{"z": float(zi), "D": float(di), "stand_still_per_s": w_ss * float(di), "height_gain_per_s": w_h * gain,
             "w_h_min": w_ss * float(di) / gain} for zi, di in zip(z, d)]


# ---------------------------------------------------------------------------------------------- figures
def plot_curves(stats: Mapping[str, Any], path: str | os.PathLike) -> str:
    """Fig. 4: (a) base-height reward, (b) mean episode length vs env steps, mean ± std over seeds per variant."""
    from lalo.eval.figures import _plt

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, (key, tag), letter in zip(axes, CURVES.items(), "ab"):
        for variant, v in stats["variants"].items():
            s = v.get(key)
            if not s:
                continue
            x = s["env_steps"] or s["iteration"]
            m, sd = s["mean"], s["std"]
            line, = ax.plot(x, m, lw=1.4, label=f"{TITLES.get(variant, variant)} (n={s['n']})")
            ax.fill_between(x, [a - b for a, b in zip(m, sd)], [a + b for a, b in zip(m, sd)], color=line.get_color(),
                            alpha=0.25, lw=0)
        ax.set_xlabel("env steps")
        ax.set_title(f"({letter}) {tag}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


# ---------------------------------------------------------------------------------------------- report
def _cell(m: float | None, s: float | None, n: int) -> str:
    if m is None:
        return "–"
    return fmt(m, s) if n > 1 else f"{fmt(m)} (n=1)"


def build(sweeps: Sequence[str | os.PathLike], eval_json: str | os.PathLike | None, out_md: str | os.PathLike,
          command: str = "") -> dict[str, Any]:
    """Write the report ``out_md`` (figures beside it in ``<stem>/``) and return what it states."""
    runs = find_runs(sweeps)
    out_md = Path(out_md)
    fig_dir = out_md.parent / out_md.stem
    fig_dir.mkdir(parents=True, exist_ok=True)
    variants = _variants(runs)
    curves = curve_stats(runs)
    ev = json.loads(Path(eval_json).read_text()) if eval_json else None
    rel = lambda p: os.path.relpath(p, out_md.parent)  # noqa: E731

    table: dict[str, dict[str, tuple[float | None, float | None, int]]] = {}
    for k in CURVE_METRICS:
        table[k] = {v: _mean_std([curves["runs"][r["name"]][k] for r in runs if r["variant"] == v]) for v in variants}
    if ev is not None:
        for k in EVAL_METRICS:
            table[k] = {}
            for v in variants:
                g = ev["groups"].get(v)
                a = (g or {}).get("metrics", {}).get(k)
                table[k][v] = (a["mean"], a["std"], a["n"]) if a and a.get("n") else (None, None, 0)
        acts = action_stats(ev)
        for k in ACTION_METRICS:
            table[k] = {v: _mean_std([acts[r["label"]][k] for r in ev["runs"] if r["group"] == v]) for v in variants}
    directions = {**CURVE_METRICS, **(EVAL_METRICS if ev else {}), **(ACTION_METRICS if ev else {})}
    verdicts = {k: ordering(table[k], directions[k][0]) for k in directions}

    figures = {"curves": plot_curves(curves, fig_dir / "training_curves.png")}
    if ev is not None:
        from lalo.eval.report import plot_action_distributions

        groups = {TITLES.get(v, v): {"edges": ev["groups"][v]["actions"]["edges"],
                                     **ev["groups"][v]["actions"]["steady_walk"]}
                  for v in variants if v in ev["groups"]}
        figures["actions"] = plot_action_distributions(
            groups, ev["runs"][0]["joint_names"], fig_dir / "actions.png",
            title="residual leg actions in steady walking (Fig. 5; bar: interquartile range, dot: median)")

    L = ["# §IV-B ablation: offset and reference", "",
         "<!-- generated by `python -m lalo.eval.ablation`; do not edit (docs/ablation.md says how to rerun) -->", ""]
    if command:
        L += [f"Regenerate: `{command}`", ""]
    L += ["Variants (conf/variant, docs/ablation.md): **Ours** = IK offset q_off(z_b*) + reference rewards; "
          "**Ours Fixed Offset** = default-pose offset + reference rewards; **Fixed Offset w/o Reference** = "
          "default-pose offset, no reference. The paper's claim: Ours > Ours Fixed Offset > Fixed Offset w/o "
          "Reference in training speed and stability (Fig. 4), height tracking and contact quality, and more "
          "structured residual actions (Fig. 5).", ""]
    # runs
    L += ["## Runs", "",
          "| run | variant | seed | base-height weight | iterations | env steps | card | chunks (UTC starts) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        s = r["summary"] or {}
        cards = sorted({c.get("card", c.get("device", "?")) for c in r["chunks"]}) or ["?"]
        starts = ", ".join(c.get("start_utc", "?") for c in r["chunks"]) or "–"
        L.append(f"| `{r['name']}` | {r['variant']} | {r['seed']} | {fmt(r['base_height_weight'])} | "
                 f"{s.get('iterations', '– (unfinished)')} | {fmt(s.get('env_steps')) if s else '–'} | "
                 f"{', '.join(cards)} | {starts} |")
    budgets = {(r["summary"] or {}).get("env_steps") for r in runs}
    L += ["", "Equal budgets: " + ("yes, every run " + fmt(next(iter(budgets))) + " env steps"
                                   if len(budgets) == 1 and None not in budgets else
                                   f"**no** (env steps {sorted(str(b) for b in budgets)})"), ""]
    # ordering
    L += ["## Does the paper's ordering hold?", "",
          "Per metric: mean ± std over seeds (sample std); the verdict compares means in the metric's better "
          "direction; a gap is *clear* when it exceeds the larger seed std of the two variants.", "",
          "| metric | better | " + " | ".join(TITLES.get(v, v) for v in variants) + " | ordering |",
          "|---|---|" + "---|" * len(variants) + "---|"]
    for k, (better, what) in directions.items():
        cells = [_cell(*table[k][v]) for v in variants]
        L.append(f"| `{k}` ({what}) | {'higher' if better > 0 else 'lower'} | " + " | ".join(cells)
                 + f" | **{verdicts[k]['verdict']}**: {verdicts[k]['text']} |")
    counts = {w: sum(1 for v in verdicts.values() if v["verdict"] == w)
              for w in ("holds", "holds within noise", "does not hold", "not measured")}
    L += ["", "Summary: " + ", ".join(f"{n} {w}" for w, n in counts.items()) + f" (of {len(verdicts)} metrics).", ""]
    # figures
    L += ["## Fig. 4: training curves", "",
          f"![training curves]({rel(figures['curves'])})", "",
          "Mean (line) ± std (band) over the seeds at the iterations every seed logged; env steps = (iteration + 1) "
          "× envs × steps per env × ranks.", ""]
    if ev is not None:
        pr = ev["protocol"]
        L += ["## Fig. 5: residual actions in steady walking", "", f"![actions]({rel(figures['actions'])})", "",
              "Walk mode with a non-zero velocity command, at least "
              f"{fmt(pr['steady_after_s'])} s into an episode, all seeds of a variant pooled (lalo-eval's "
              "histograms). Per joint mean ± std:", "",
              "| joint | " + " | ".join(TITLES.get(v, v) for v in variants if v in ev["groups"]) + " |",
              "|---|" + "---|" * sum(1 for v in variants if v in ev["groups"])]
        from lalo.eval.report import _group_action_stats

        stats = {v: _group_action_stats(ev["runs"], v) for v in variants if v in ev["groups"]}
        for j, name in enumerate(ev["runs"][0]["joint_names"]):
            L.append(f"| {name} | " + " | ".join(
                fmt(s["mean"][j], s["std"][j]) + ("" if s["key"] == "steady_walk" else " (all steps)")
                if s["samples"] else "–" for s in stats.values()) + " |")
        L += ["", "## lalo-eval of the final policies", "",
              f"{pr['num_envs']} worlds × {fmt(pr['duration_s'])} s per policy and seed {list(pr['seeds'])}, "
              f"domain randomization {'on' if pr['randomization'] else 'off'}, on `{pr['device']}`; "
              f"{pr['commands']}. Full report: `{rel(Path(eval_json).parent / 'report.md')}`.", "",
              "| metric | unit | " + " | ".join(TITLES.get(v, v) for v in variants) + " |",
              "|---|---|" + "---|" * len(variants)]
        for k, info in ev["metric_info"].items():
            cells = []
            for v in variants:
                a = ev["groups"].get(v, {}).get("metrics", {}).get(k)
                cells.append(_cell(a["mean"], a["std"], a["n"]) if a and a.get("n") else "–")
            L.append(f"| `{k}` | {info['unit']} | " + " | ".join(cells) + " |")
        L.append("")
    else:
        L += ["## lalo-eval", "", "not run (no eval.json given): Fig. 5 and the evaluation metrics are missing.", ""]
    out_md.write_text("\n".join(L) + "\n", encoding="utf-8")
    return {"runs": [r["name"] for r in runs], "verdicts": verdicts, "table": table, "figures": figures,
            "markdown": str(out_md)}


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m lalo.eval.ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("sweeps", nargs="*", help="sweep directories (or run directories) of the ablation")
    p.add_argument("--base-height-probe", action="store_true",
                   help="print the static base-height-weight probe of the fixed-offset variants (base_height_probe)")
    p.add_argument("--eval", default=None, help="lalo-eval output directory (or eval.json) of the runs; "
                   "with --run-eval it is written there first")
    p.add_argument("--run-eval", action="store_true", help="run lalo-eval on the runs' final policies into --eval")
    p.add_argument("--eval-args", default="", help="more lalo-eval arguments, e.g. \"--num-envs 2000 --device cuda:0\"")
    p.add_argument("--out", default="docs/results/ablation.md", help="the Markdown report (figures in <stem>/)")
    a = p.parse_args(argv)
    if a.base_height_probe:
        print("| z_b* (m) | D = sum_legs |q_off - q_default| (rad) | stand-still cost in the gate (1/s) "
              "| height gain of the gate (1/s) | w_h needed |\n|---|---|---|---|---|")
        for r in base_height_probe():
            print(f"| {r['z']:.3f} | {r['D']:.2f} | {r['stand_still_per_s']:.2f} | {r['height_gain_per_s']:.2f} "
                  f"| {r['w_h_min']:.1f} |")
        return
    if not a.sweeps:
        p.error("give the sweep directories (or --base-height-probe)")
    eval_json = None
    if a.eval:
        e = Path(a.eval)
        if a.run_eval:
            eval_json = evaluate_sweep(find_runs(a.sweeps), e, a.eval_args.split())
        else:
            eval_json = e / "eval.json" if e.is_dir() else e
            if not Path(eval_json).is_file():
                p.error(f"--eval {a.eval}: no eval.json there (add --run-eval to run lalo-eval)")
    elif a.run_eval:
        p.error("--run-eval needs --eval DIR")
    command = shlex.join(["python", "-m", "lalo.eval.ablation", *(sys.argv[1:] if argv is None else argv)])
    res = build(a.sweeps, eval_json, a.out, command=command)
    for k, v in res["verdicts"].items():
        print(f"{k}: {v['verdict']}")
    print(f"report: {res['markdown']}")


if __name__ == "__main__":
    main()
