"""The evaluation protocol (§IV-B) over sources and seeds: one run per (source, seed), mean +- std per group,
the targets check and the report files. The metrics themselves are in :mod:`lalo.eval.metrics`."""
from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lalo.eval.options import EvalOptions
from lalo.eval.sources import Source, _curriculum_mode, build_env, load_policy, resolve_source, set_upper_body

__all__ = ["aggregate_group", "evaluate", "evaluate_source", "pool_fall_factors"]

log = logging.getLogger("lalo.eval")


def _progress(label: str):
    def report(step: int, total: int, elapsed: float) -> None:
        log.info("%s: step %d/%d (%.0f%%) %.1f s", label, step, total, 100.0 * step / total, elapsed)
    return report


def evaluate_source(source: Source, opts: EvalOptions, seed: int, device: str) -> dict[str, Any]:
    """Run the protocol (and the payload sweep, if any) for one source and one seed."""
    import torch

    from lalo.eval.metrics import level_sweep, metric_config_for_env, payload_sweep, rollout

    t0 = time.time()
    torch.manual_seed(seed)
    env = build_env(source, opts, seed, device)
    log.info("%s (seed %d): %d worlds on %s, env built in %.1f s", source.label, seed, env.num_envs, device,
             time.time() - t0)
    policy = load_policy(source, env)
    steps = max(1, int(round(opts.duration_s / env.dt)))
    mcfg = metric_config_for_env(env, trace_steps=steps, trace_env=opts.trace_env, height_bin=opts.height_bin,
                                 settle_s=opts.settle_s, steady_after_s=opts.steady_after_s)
    res = rollout(env, policy, opts.duration_s, cfg=mcfg, progress=_progress(f"{source.label} s{seed}"))
    g = res["groups"][0]
    run: dict[str, Any] = {
        "label": source.label if len(opts.seeds) == 1 else f"{source.label}@seed{seed}",
        "source": source.path, "kind": source.kind, "policy": source.policy_path, "run_dir": source.run_dir,
        "group": source.group, "seed": seed, "steps": res["steps"], "rollout_wall_s": res["wall_s"],
        "env": {"offset": env.cfg.actions.offset, "randomization": opts.randomization,
                "randomization_level": float(env.randomizer.level.mean()), "upper_body": opts.upper_body,
                "rho": float(env.upper_body.rho) if opts.upper_body == "curriculum" else None,
                "num_envs": env.num_envs, "policy_dt": env.dt,
                "episode_length_s": env.cfg.terminations.episode_length_s,
                "commands": dataclasses.asdict(env.cfg.commands), "obs_noise": env.cfg.observations.noise},
        "metrics": g["metrics"], "height_bins": g["height_bins"], "actions": g["actions"], "trace": res["trace"],
        "fall_factors": g["fall_factors"],
        "joint_names": list(env.robot.joint_names[:env.num_actions]),
    }
    def sweep_cfg(env: Any) -> Any:  # the sweeps' metrics: no trace
        return metric_config_for_env(env, trace_steps=0, trace_env=None, height_bin=opts.height_bin,
                                     settle_s=opts.settle_s, steady_after_s=opts.steady_after_s)

    if opts.level_sweep:
        run["level_sweep"] = level_sweep(env, policy, opts.level_sweep, opts.level_sweep_duration_s or opts.duration_s,
                                         cfg=sweep_cfg(env), progress=_progress(f"{source.label} s{seed} levels"))
        env.randomizer.set_levels(opts.randomization_level)  # the payload sweep below runs at the protocol's level
    if opts.payload:
        base = list(opts.payload_base or (0.0,))
        box = list(opts.payload_box or (0.0,))
        if _curriculum_mode(opts.payload_upper_body) != _curriculum_mode(opts.upper_body):
            del env
            env = build_env(source, opts, seed, device, upper_body=opts.payload_upper_body)
        else:
            set_upper_body(env, opts.payload_upper_body)
        dur = opts.payload_duration_s or opts.duration_s
        run["payload"] = payload_sweep(env, policy, base, box, dur, cfg=sweep_cfg(env),
                                       progress=_progress(f"{source.label} s{seed} payload"))
        run["payload"]["upper_body"] = opts.payload_upper_body
        run["payload"]["randomization_level"] = float(env.randomizer.level.mean())
    run["wall_s"] = time.time() - t0
    del env, policy
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return run


def _commands_text(c: dict[str, Any]) -> str:
    probs = ", ".join(f"{k} {v:g}" for k, v in c["mode_probs"].items())
    lo, hi = c["resample_interval_s"]
    return (f"the env's random commands (modes {probs}; v_x in {list(c['lin_vel_x'])}, v_y in {list(c['lin_vel_y'])}, "
            f"w_z in {list(c['ang_vel_z'])}; walk z_b* in {list(c['walk_height'])}, "
            f"squat z_b* in {list(c['squat_height'])}; "
            f"resampled every {lo:g}-{hi:g} s)")


def pool_fall_factors(per_run: Sequence[Sequence[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Falls and world-seconds per factor bin summed over runs (factors with the same bins in every run)."""
    out = []
    for f0 in per_run[0] if per_run else []:
        same = [next((f for f in fs if f["name"] == f0["name"] and f["edges"] == f0["edges"]), None) for fs in per_run]
        if any(f is None for f in same):
            continue
        world_s = [sum(f["world_s"][k] for f in same) for k in range(len(f0["world_s"]))]
        falls = [sum(f["falls"][k] for f in same) for k in range(len(f0["falls"]))]
        out.append({"name": f0["name"], "unit": f0["unit"], "edges": f0["edges"], "world_s": world_s, "falls": falls,
                    "falls_per_min": [60.0 * n / t if t > 0 else None for n, t in zip(falls, world_s)]})
    return out


def aggregate_group(rs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean ± std over the runs ``rs`` of one group: metrics, height bins, payload grids; action histograms summed."""
    from lalo.eval.metrics import METRICS, aggregate, aggregate_grids

    g: dict[str, Any] = {"runs": [r["label"] for r in rs],
                         "metrics": aggregate([r["metrics"] for r in rs], list(METRICS))}
    layout = [(b["lo"], b["hi"]) for b in rs[0]["height_bins"]]
    if all([(b["lo"], b["hi"]) for b in r["height_bins"]] == layout for r in rs):
        g["height_bins"] = [{"lo": lo, "hi": hi, "count": sum(r["height_bins"][i]["count"] for r in rs),
                             **aggregate([{"e": r["height_bins"][i]["height_error"]} for r in rs])["e"]}
                            for i, (lo, hi) in enumerate(layout)]
    else:  # different commanded height ranges in one group: no common bins
        g["height_bins"] = []
    acts: dict[str, Any] = {"edges": rs[0]["actions"]["edges"]}
    for key in ("steady_walk", "all"):
        c0 = rs[0]["actions"][key]["counts"]
        acts[key] = {"samples": sum(r["actions"][key]["samples"] for r in rs),
                     "counts": [[sum(r["actions"][key]["counts"][j][k] for r in rs) for k in range(len(c0[0]))]
                                for j in range(len(c0))]}
    g["actions"] = acts
    g["fall_factors"] = pool_fall_factors([r.get("fall_factors", []) for r in rs])
    if all("level_sweep" in r for r in rs):
        from lalo.eval.metrics import LEVEL_SWEEP_KEYS

        l0 = rs[0]["level_sweep"]
        g["level_sweep"] = {"levels": l0["levels"], **{
            k: {stat: v[0] for stat, v in aggregate_grids([[r["level_sweep"][k]] for r in rs]).items()}
            for k in LEVEL_SWEEP_KEYS}}
    if all("payload" in r for r in rs):
        p0 = rs[0]["payload"]
        g["payload"] = {"base": p0["base"], "box": p0["box"], "upper_body": p0["upper_body"],
                        **{k: aggregate_grids([r["payload"][k] for r in rs])
                           for k in ("survival_rate", "height_error", "lin_vel_error", "falls")}}
    return g


def evaluate(paths: Sequence[str | Path], opts: EvalOptions | None = None, write: bool = True) -> dict[str, Any]:
    """Evaluate every path (x every seed), aggregate per group, and (``write``) write the report to ``opts.out``.

    Every path is resolved and validated before the first simulation starts.
    """
    from lalo.learning.launch import resolve_device
    from lalo.eval import report
    from lalo.eval.metrics import METRICS

    opts = opts or EvalOptions()
    opts.validate()
    if not paths:
        raise ValueError("no policy, checkpoint or run directory given")
    sources = [resolve_source(p, opts.group_by) for p in paths]
    targets = None
    if opts.targets is not None:  # a bad targets file fails before any simulation
        from lalo.eval.targets import load_targets

        targets = load_targets(None if opts.targets == "default" else opts.targets, list(METRICS))
    seen: dict[str, int] = {}
    for s in sources:  # unique labels
        k = seen.get(s.label, 0)
        seen[s.label] = k + 1
        if k:
            s.label = f"{s.label}#{k + 1}"
    device = resolve_device(opts.device)
    if device == "cpu" and opts.num_envs * opts.duration_s > 400:
        log.warning("%d worlds x %g s on the CPU will take long; the protocol is meant for a GPU (--device cuda:0)",
                    opts.num_envs, opts.duration_s)
    t0 = time.time()
    runs = [evaluate_source(s, opts, seed, device) for s in sources for seed in opts.seeds]
    groups = {name: aggregate_group([r for r in runs if r["group"] == name])
              for name in dict.fromkeys(r["group"] for r in runs)}
    results: dict[str, Any] = {
        "protocol": {**dataclasses.asdict(opts), "device": device, "policy_dt": runs[0]["env"]["policy_dt"],
                     "steps": runs[0]["steps"], "commands": _commands_text(runs[0]["env"]["commands"]),
                     "wall_s": time.time() - t0},
        "metric_info": {k: {"unit": u, "definition": d} for k, (u, d) in METRICS.items()},
        "runs": runs, "groups": groups,
    }
    curves = {}
    for s in sources:
        if s.run_dir is not None and s.run_dir not in curves:
            curves[s.run_dir] = {"label": s.label, "group": s.group, **report.read_training_curves(s.run_dir, s.config)}
    results["training_curves"] = list(curves.values())
    if targets is not None:
        from lalo.eval.targets import check

        check(results, targets)
    if write:
        out = opts.out or f"outputs/eval/{time.strftime('%Y-%m-%d_%H-%M-%S')}"
        results["files"] = report.write_report(results, out, plots=opts.plots)
    return results
