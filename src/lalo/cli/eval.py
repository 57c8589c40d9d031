"""``lalo-eval``: the paper's evaluation protocol (§IV-B) for exported policies, checkpoints and run directories.

    lalo-eval runs/<run>                          # newest checkpoint of a run with its env config, 2000 worlds x 20 s
    lalo-eval runs/<run>/exported --num-envs 512 --duration 10 --device cuda:0
    lalo-eval multirun/<date>/*_s{1,2,3} --out eval/ablation      # mean +- std per variant over the seeds
    lalo-eval runs/<run> --no-randomization --payload-grid base=0,5,10 box=0,2.5,5

Outputs in ``--out``: ``eval.json``, ``report.md``, PNG figures and one estimator-trace CSV per run
(see docs/evaluation.md). Python API: :func:`resolve_source`, :func:`build_env`, :func:`load_policy`,
:func:`evaluate_source`, :func:`evaluate`; the metrics themselves are in :mod:`lalo.eval.metrics`.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import logging
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lalo.policy_json import MetadataError, check_policy_json

log = logging.getLogger("lalo.eval")

UPPER_BODY = ("default", "curriculum", "carry")
GROUP_BY = ("variant", "source", "none")


@dataclasses.dataclass
class EvalOptions:
    """Settings of one ``lalo-eval`` invocation (the CLI flags; defaults = the paper's protocol)."""

    num_envs: int = 2000
    duration_s: float = 20.0
    device: str = "auto"
    out: str | None = None
    randomization: bool = True
    randomization_level: float = 1.0     # every world at this level of the per-world curriculum (1: full Table III)
    seeds: tuple[int, ...] = (0,)
    upper_body: str = "default"          # default pose | curriculum (frozen rho) | carry pose
    rho: float = 1.0                     # curriculum intensity when upper_body == "curriculum"
    payload_base: tuple[float, ...] | None = None   # extra base mass (kg) grid
    payload_box: tuple[float, ...] | None = None    # carried box mass (kg) grid, split over both hands
    payload_duration_s: float | None = None         # default: duration_s
    payload_upper_body: str = "carry"
    level_sweep: tuple[float, ...] | None = None    # randomization levels, worlds dealt round-robin
    level_sweep_duration_s: float | None = None     # default: duration_s
    steady_after_s: float = 2.0
    settle_s: float = 0.1
    height_bin: float = 0.05
    trace_env: int = 0
    group_by: str = "variant"
    plots: bool = True
    targets: str | None = "default"      # targets file checked on the results (conf/eval/targets.yaml); None: none

    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(isinstance(self.num_envs, int) and self.num_envs >= 1, f"--num-envs must be >= 1, got {self.num_envs}")
        need(math.isfinite(self.duration_s) and self.duration_s > 0, f"--duration must be > 0 s, got {self.duration_s}")
        need(len(self.seeds) >= 1, "--seeds needs at least one seed")
        need(self.upper_body in UPPER_BODY, f"--upper-body must be one of {UPPER_BODY}, got {self.upper_body!r}")
        need(self.payload_upper_body in UPPER_BODY, f"--payload-upper-body must be one of {UPPER_BODY}")
        need(0.0 <= self.rho <= 1.0, f"--rho must lie in [0, 1], got {self.rho}")
        need(math.isfinite(self.randomization_level) and 0.0 <= self.randomization_level <= 1.0,
             f"--randomization-level must lie in [0, 1], got {self.randomization_level}")
        need(self.steady_after_s >= 0 and self.settle_s >= 0, "--steady-after and --settle must be >= 0")
        need(math.isfinite(self.height_bin) and self.height_bin > 0, f"--height-bin must be > 0, got {self.height_bin}")
        need(0 <= self.trace_env < self.num_envs, f"--trace-env must lie in [0, {self.num_envs}), got {self.trace_env}")
        need(self.group_by in GROUP_BY, f"--group-by must be one of {GROUP_BY}")
        if self.payload_duration_s is not None:
            need(math.isfinite(self.payload_duration_s) and self.payload_duration_s > 0,
                 "--payload-duration must be > 0 s")
        if self.level_sweep is not None:
            need(self.randomization, "--level-sweep needs randomization (drop --no-randomization)")
            need(len(self.level_sweep) >= 1 and all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in self.level_sweep),
                 f"--level-sweep levels must lie in [0, 1], got {list(self.level_sweep)}")
            need(self.num_envs >= len(self.level_sweep),
                 f"--level-sweep has {len(self.level_sweep)} levels but --num-envs is {self.num_envs}")
        if self.level_sweep_duration_s is not None:
            need(math.isfinite(self.level_sweep_duration_s) and self.level_sweep_duration_s > 0,
                 "--level-sweep-duration must be > 0 s")
        if self.payload:
            cells = len(self.payload_base) * len(self.payload_box)  # type: ignore[arg-type]
            need(self.num_envs >= cells, f"--payload-grid has {cells} cells but --num-envs is {self.num_envs}")
            need(all(b >= 0 for b in self.payload_box or ()), "--payload-grid box masses must be >= 0 kg")

    @property
    def payload(self) -> bool:
        return self.payload_base is not None or self.payload_box is not None


@dataclasses.dataclass
class Source:
    """One policy to evaluate, resolved from a path."""

    path: str                       # as given
    kind: str                       # "exported" | "checkpoint"
    policy_path: str                # exported dir or checkpoint file
    run_dir: str | None             # the run directory (config.yaml, TensorBoard events) if known
    config: Any = None              # the run's config.yaml (OmegaConf) or None
    metadata: dict | None = None    # policy.json of an exported policy
    label: str = ""
    group: str = "policy"


# ---------------------------------------------------------------------------------------------- sources
def _is_exported_dir(p: Path) -> bool:
    return (p / "policy.pt").exists() or (p / "policy.json").exists()


def _run_config(run_dir: Path) -> Any:
    from omegaconf import OmegaConf

    path = run_dir / "config.yaml"
    try:
        cfg = OmegaConf.load(path)
    except Exception as exc:
        raise ValueError(f"cannot read the run config {str(path)!r}: {exc}") from exc
    if not hasattr(cfg, "keys") or "env" not in cfg:
        raise ValueError(f"{str(path)!r} is not a lalo-train run config (no 'env' section)")
    return cfg


def resolve_source(path: str | Path, group_by: str = "variant") -> Source:
    """Resolve an exported policy dir, a checkpoint file or a run dir; validate it before any simulation.

    Raises:
        FileNotFoundError: the path, or the checkpoint / policy files it should contain, do not exist.
        CheckpointError: the checkpoint is corrupt or not a LaloRunner checkpoint.
        ValueError: an exported policy or a run config that cannot be read.
    """
    from lalo.cli.train import resolve_checkpoint
    from lalo.learning.export import load_exported_policy
    from lalo.learning.runner import load_checkpoint

    from lalo.policies import resolve_policy_arg

    p = resolve_policy_arg(path)
    if not p.exists():
        raise FileNotFoundError(f"{str(path)!r}: no such exported policy, checkpoint or run directory")
    kind: str
    run_dir: Path | None = None
    metadata = None
    if p.is_file():
        if p.name in ("policy.pt", "policy.json", "policy.onnx"):
            p = p.parent
        else:
            kind, policy = "checkpoint", p
            load_checkpoint(p, map_location="cpu")
            run_dir = p.parent if (p.parent / "config.yaml").is_file() else None
    if p.is_dir():
        if _is_exported_dir(p):
            kind, policy = "exported", p
        elif (p / "config.yaml").is_file() or list(p.glob("model_*.pt")):
            run_dir = p
            try:
                kind, policy = "checkpoint", Path(resolve_checkpoint(str(p)))
            except FileNotFoundError:
                if _is_exported_dir(p / "exported"):
                    kind, policy = "exported", p / "exported"
                else:
                    raise FileNotFoundError(f"{str(path)!r}: run directory without a checkpoint (model_*.pt) "
                                            "or an exported policy (exported/policy.pt)") from None
            if kind == "checkpoint":
                load_checkpoint(policy, map_location="cpu")
        else:
            raise FileNotFoundError(f"{str(path)!r} is neither an exported policy directory (policy.pt + policy.json),"
                                    " a run directory (config.yaml, model_*.pt) nor a checkpoint file")
        if kind == "exported":
            metadata = load_exported_policy(policy).metadata  # FileNotFoundError / ValueError name the file
            check_policy_json(metadata, str(policy / "policy.json"))  # no missing key runs with a default
            if run_dir is None and (policy.parent / "config.yaml").is_file():
                run_dir = policy.parent
    cfg = _run_config(run_dir) if run_dir is not None else None
    if metadata is not None and cfg is not None:  # the run's config builds the env: it must be the export's
        pairs = (("offset", cfg.env.actions.offset), ("action_scale", cfg.env.actions.scale),
                 ("action_clip", cfg.env.actions.clip), ("history_length", cfg.env.observations.history_length))
        for key, want in pairs:
            if metadata[key] != want:
                raise MetadataError(f"{str(policy)!r}: exported with {key} {metadata[key]!r} but "
                                    f"{str(run_dir / 'config.yaml')!r} says {want!r}")
    label = f"{policy.parent.name}/{policy.stem if kind == 'checkpoint' else policy.name}"
    if group_by == "variant":
        group = str(cfg.variant.name) if cfg is not None and "variant" in cfg and "name" in cfg.variant else "policy"
    elif group_by == "source":
        group = label
    else:
        group = "all"
    return Source(path=str(path), kind=kind, policy_path=str(policy), run_dir=str(run_dir) if run_dir else None,
                  config=cfg, metadata=metadata, label=label, group=group)


# ---------------------------------------------------------------------------------------------- env, policy
def _curriculum_mode(upper_body: str) -> str:
    return "curriculum" if upper_body == "curriculum" else "external"  # default and carry: external targets


def env_config(source: Source, opts: EvalOptions, seed: int, device: str, upper_body: str | None = None) -> dict:
    """The env config of ``source`` (its run config, else the defaults + the exported metadata) for evaluation."""
    from omegaconf import OmegaConf

    from lalo.env.randomization import NOMINAL_CONFIG_PATH, at_level, load_config

    if source.config is not None:
        cfg = source.config
        env_cfg = OmegaConf.to_container(cfg.env, resolve=True)
        for key in ("reward", "randomization"):
            if key in cfg and cfg[key] is not None:
                env_cfg[key] = OmegaConf.to_container(cfg[key], resolve=True)
        commands = env_cfg.setdefault("commands", {})
        if "height_rate" not in commands:  # runs from before commands.height_rate were trained with height steps
            commands["height_rate"] = None
    else:
        meta = source.metadata  # checked by resolve_source (lalo.policy_json): every key below is present
        if not meta:  # a checkpoint file without its run's config.yaml
            log.warning("%s: no run config.yaml and no policy.json; the env uses the default config", source.path)
            env_cfg = {}
        else:
            env_cfg = _env_config_of_export(meta, source.policy_path)
    if not opts.randomization:
        env_cfg["randomization"] = load_config(NOMINAL_CONFIG_PATH)
    # evaluation meets the full Table III (a training-time curriculum's level < 1 is off), or a fixed level
    env_cfg["randomization"] = at_level(env_cfg.get("randomization") or None, opts.randomization_level)
    env_cfg["sim"] = {**(env_cfg.get("sim") or {}), "num_worlds": int(opts.num_envs), "device": device}
    env_cfg["seed"] = int(seed)
    ub = upper_body or opts.upper_body
    cur = dict(env_cfg.get("curriculum") or {})
    cur["mode"] = _curriculum_mode(ub)
    if ub == "curriculum":
        cur.update(rho_init=float(opts.rho), rho_step=0.0)  # frozen intensity
    env_cfg["curriculum"] = cur
    return env_cfg


def _env_config_of_export(meta: dict, policy_path: str) -> dict:
    """The env settings an exported policy was trained with, from its (checked) policy.json."""
    command, phase = meta["command"], meta["phase"]
    if not isinstance(command, dict) or "height_rate" not in command:
        raise MetadataError(f"{policy_path}/policy.json: command must state height_rate (m/s, or null for steps)")
    if "training_distribution" in command:  # the commands as trained (exports since 2026-12-18)
        commands = dict(command["training_distribution"])
    else:  # older exports: the height commands as trained, slewing at command.height_rate or steps (null)
        commands = {"height_rate": command["height_rate"]}
    # stepping in place at a zero walk command, or standing there (exports before phase.in_stand_modes: standing)
    commands["step_in_place"] = (phase.get("in_stand_modes", "clock") if isinstance(phase, dict) else "clock") == "zero"
    return {"robot": meta["robot"],
            "actions": {"offset": meta["offset"], "scale": meta["action_scale"], "clip": meta["action_clip"]},
            "observations": {"history_length": int(meta["history_length"])},
            "reference": {"cycle_time": float(meta["gait_cycle_time"])},
            "commands": commands}


def set_upper_body(env: Any, upper_body: str) -> None:
    """Hold the default or the carry pose (env in ``external`` mode); ``curriculum`` needs nothing."""
    import torch

    if upper_body == "curriculum":
        return
    pose = env.robot.pose("carry") if upper_body == "carry" else env.robot.default_pos
    env.set_upper_body_targets(torch.as_tensor(pose, dtype=torch.float32, device=env.device)[env.upper_ids])


def build_env(source: Source, opts: EvalOptions, seed: int, device: str, upper_body: str | None = None) -> Any:
    import lalo

    env = lalo.make_env(env_config(source, opts, seed, device, upper_body))
    set_upper_body(env, upper_body or opts.upper_body)
    return env


def load_runner(source: Source, env: Any) -> Any:
    """A :class:`~lalo.learning.runner.LaloRunner` on ``env`` (the run's agent config, else the defaults) with the
    actor, estimator and iteration of the checkpoint ``source`` loaded (no critic, optimisers or env state)."""
    from lalo.cli.train import build_train_cfg
    from lalo.learning.runner import LaloRunner, default_train_cfg

    has_agent = source.config is not None and "agent" in source.config
    train_cfg = build_train_cfg(source.config) if has_agent else default_train_cfg()
    train_cfg["num_steps_per_env"] = 1  # no rollout storage needed
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model structure
        runner = LaloRunner(env, train_cfg, log_dir=None, device=str(env.device))
    runner.load(source.policy_path, load_cfg={"actor": True, "estimator": True, "critic": False, "optimizer": False,
                                              "iteration": True, "extra_state": False}, map_location=str(env.device))
    return runner


def load_policy(source: Source, env: Any) -> Any:
    """A callable ``history -> actions`` with ``.estimate(history)``, on the env's device.

    Exported: the TorchScript policy. Checkpoint: a :class:`~lalo.learning.runner.LaloRunner` is built on
    ``env`` (with the run's agent config), the actor and estimator are loaded, and the deployable module
    (the same network the export writes) is returned.
    """
    import torch

    device = str(env.device)
    hist_dim = int(env.get_observations()["history"].shape[-1])
    if source.kind == "exported":
        from lalo.learning.export import load_exported_policy

        policy = load_exported_policy(source.policy_path, device=device)
        if policy.input_dim != hist_dim:
            raise ValueError(f"{source.policy_path!r}: the policy takes a history of {policy.input_dim} values, "
                             f"the env gives {hist_dim}")
        return policy
    from lalo.learning.export import make_deployable_policy

    runner = load_runner(source, env)
    policy = make_deployable_policy(runner).to(device).eval()
    del runner
    for p in policy.parameters():
        p.requires_grad_(False)
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return policy


# ---------------------------------------------------------------------------------------------- evaluation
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
    from lalo.cli.train import resolve_device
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


# ---------------------------------------------------------------------------------------------- CLI
def parse_payload_grid(items: Sequence[str]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``["base=0,5,10", "box=0,2.5,5"]`` -> ((0, 5, 10), (0, 2.5, 5)); a missing key means (0,)."""
    grid: dict[str, tuple[float, ...]] = {}
    for item in items:
        m = re.fullmatch(r"\s*(\w+)\s*=\s*(.+)", item)
        if not m:
            raise ValueError(f"--payload-grid: expected KEY=V1,V2,... (KEY: base or box), got {item!r}")
        key, vals = m.group(1), m.group(2)
        if key not in ("base", "box"):
            raise ValueError(f"--payload-grid: unknown key {key!r}; use base=... (extra base mass, kg) "
                             "and box=... (carried box mass, kg)")
        if key in grid:
            raise ValueError(f"--payload-grid: {key} given twice")
        try:
            values = tuple(float(v) for v in vals.split(",") if v.strip() != "")
        except ValueError:
            raise ValueError(f"--payload-grid: {key} values must be numbers, got {vals!r}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise ValueError(f"--payload-grid: {key} needs finite numbers, got {vals!r}")
        grid[key] = values
    if not grid:
        raise ValueError("--payload-grid: give base=... and/or box=...")
    return grid.get("base", (0.0,)), grid.get("box", (0.0,))


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lalo-eval", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Evaluate lalo policies with the paper's protocol (§IV-B): N worlds x T s under random velocity "
                    "and base-height commands, with domain randomization. Inputs: exported policy dirs "
                    "(policy.pt + policy.json), checkpoints (model_*.pt) or run dirs (newest checkpoint, config.yaml).",
        epilog="Metric definitions and outputs: docs/evaluation.md")
    p.add_argument("sources", nargs="+", metavar="POLICY_OR_RUN_DIR", help="exported policy dir, checkpoint or run dir")
    p.add_argument("--num-envs", type=int, default=2000, help="parallel worlds (default 2000)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of simulated time (default 20)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda:N (default auto)")
    p.add_argument("--out", default=None, help="output directory (default outputs/eval/<date>_<time>)")
    p.add_argument("--no-randomization", action="store_true", help="nominal model (conf/randomization/none.yaml)")
    p.add_argument("--randomization-level", type=float, default=1.0,
                   help="hold every world at this level of the randomization curriculum (default 1: full Table III)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="env seeds; each source runs once per seed")
    p.add_argument("--upper-body", choices=UPPER_BODY, default="default",
                   help="upper body: default pose, the training curriculum at a frozen --rho, or the carry pose")
    p.add_argument("--rho", type=float, default=1.0, help="curriculum intensity for --upper-body curriculum")
    p.add_argument("--payload-grid", nargs="+", metavar="KEY=V1,V2", default=None,
                   help="payload sweep: base=extra base masses (kg) box=carried box masses (kg, half on each hand)")
    p.add_argument("--payload-duration", type=float, default=None,
                   help="seconds per payload sweep (default --duration)")
    p.add_argument("--level-sweep", type=float, nargs="+", metavar="L",
                   help="robustness curve: worlds dealt round-robin to these randomization levels (0..1)")
    p.add_argument("--level-sweep-duration", type=float, default=None, help="seconds per level sweep (default --duration)")
    p.add_argument("--payload-upper-body", choices=UPPER_BODY, default="carry", help="upper body in the payload sweep")
    p.add_argument("--steady-after", type=float, default=2.0, help="walking counts as steady this long into an episode")
    p.add_argument("--settle", type=float, default=0.1, help="seconds after a reset ignored by the contact metrics")
    p.add_argument("--height-bin", type=float, default=0.05, help="width of the commanded-height bins (m)")
    p.add_argument("--trace-env", type=int, default=0, help="world whose estimator trace is plotted")
    p.add_argument("--group-by", choices=GROUP_BY, default="variant",
                   help="aggregate runs by training variant (config.yaml), per source, or all together")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--targets", default="default", metavar="FILE",
                   help="targets checked on the results (default conf/eval/targets.yaml; 'none': no check)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def options_from_args(args: argparse.Namespace) -> EvalOptions:
    base = box = None
    if args.payload_grid:
        base, box = parse_payload_grid(args.payload_grid)
    opts = EvalOptions(num_envs=args.num_envs, duration_s=args.duration, device=args.device, out=args.out,
                       randomization=not args.no_randomization, randomization_level=args.randomization_level,
                       seeds=tuple(args.seeds), upper_body=args.upper_body,
                       rho=args.rho, payload_base=base, payload_box=box, payload_duration_s=args.payload_duration,
                       payload_upper_body=args.payload_upper_body,
                       level_sweep=tuple(args.level_sweep) if args.level_sweep else None,
                       level_sweep_duration_s=args.level_sweep_duration, steady_after_s=args.steady_after,
                       settle_s=args.settle, height_bin=args.height_bin, trace_env=args.trace_env,
                       group_by=args.group_by, plots=not args.no_plots,
                       targets=None if args.targets == "none" else args.targets)
    opts.validate()
    return opts


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        opts = options_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))  # exit status 2
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s] %(message)s", stream=sys.stderr)
    from lalo.learning.runner import CheckpointError

    try:
        results = evaluate(args.sources, opts)
    except (FileNotFoundError, CheckpointError, ValueError) as exc:
        if args.debug:
            raise
        print(f"lalo-eval: error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    from lalo.eval.report import summary_table

    print(summary_table(results))
    from lalo.eval.targets import counts

    for name, group in results["groups"].items():
        if "targets" in group:
            missed = [v["metric"] for v in group["targets"] if v["status"] == "missed"]
            print(f"targets ({name}): {counts(group['targets'])['met']} of {len(group['targets'])} met"
                  + (f"; missed: {', '.join(missed)}" if missed else ""))
    for k, v in results["files"].items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
