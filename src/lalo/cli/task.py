"""``lalo-task``: the box-handling scenarios (paper §IV-D) in MuJoCo C with an exported policy.

    lalo-task pallet                      # scenario (b): depalletize 2 boxes of 5 kg, video + metrics line
    lalo-task pallet --carry waist        # ... placing them beside the pallet by turning the waist (not walking)
    lalo-task rack --boxes 2              # scenario (a): rack -> low platform (squat to place)
    lalo-task trials pallet -n 100        # randomized trials one after the other (CPU), JSON + Markdown report
    lalo-task trials pallet -n 100 --resume   # continue an interrupted run (its record is written after every trial)
    lalo-task trials rack -n 100 --trials 7,12,30-35 --jobs 2   # chosen trials of the 100, in 2 worker processes
    lalo-task trials pallet -n 100 --batched --device cuda:0   # the same trials at once in MuJoCo Warp worlds (waist)

Perception (``--perception``): the box poses reach the phase machine only through a ``BoxPoseEstimator``.
``depth`` (default): the head depth camera is rendered (EGL/OSMesa) while the machine looks for the box and
:class:`lalo.task.depth_perception.DepthBoxEstimator` fits the boxes to it (tracking its target; the top box of
the pallet, the nearest on the rack). ``truth``: :class:`lalo.task.perception.GroundTruthBoxEstimator`, the true
poses with ``--pos-noise`` / ``--rot-noise`` / ``--latency`` / ``--dropout`` (randomized trials: the trial's noise).
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from pathlib import Path

PERCEPTION_HZ = {"depth": 4.0, "truth": 10.0}   # camera frames per second while the machine looks for the box


def make_estimator(trial, perception: str, latency: float = 0.0, dropout: float = 0.0):
    """The estimator of ``--perception`` for ``trial`` (its target rule: the pallet's top box, the rack's nearest)."""
    from lalo.task.depth_perception import DepthBoxEstimator, DepthBoxEstimatorConfig
    from lalo.task.perception import GroundTruthBoxEstimator, GroundTruthEstimatorConfig

    target = "topmost" if trial.scenario == "pallet" else "nearest"
    if perception == "depth":
        return DepthBoxEstimator(DepthBoxEstimatorConfig(box_size=trial.box_size, target=target, track=True,
                                                         seed=trial.seed))
    if perception == "truth":
        return GroundTruthBoxEstimator(GroundTruthEstimatorConfig(
            translation_std=trial.perception_pos_std, rotation_std_deg=trial.perception_yaw_std_deg, latency=latency,
            dropout=dropout, target=target, box_size=trial.box_size, seed=trial.seed + 1))
    raise ValueError(f"--perception must be 'depth' or 'truth', got {perception!r}")


def _machine_config(overrides: list[str]):
    """The phase machine's rules with the ``--machine KEY=VALUE`` overrides; exits naming a bad one."""
    from lalo.task.phases import machine_config

    try:
        return machine_config(overrides)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"lalo-task: --machine: {e}")


def _machine_changes(args: argparse.Namespace) -> dict:
    """The ``--machine`` fields that differ from the defaults (key -> value), for the record and its notes."""
    import dataclasses

    from lalo.task.phases import MachineConfig

    base = MachineConfig()
    return {f.name: getattr(args.machine_cfg, f.name) for f in dataclasses.fields(base)
            if getattr(args.machine_cfg, f.name) != getattr(base, f.name)}


def _episode_kwargs(args: argparse.Namespace) -> dict:
    from lalo.task.episode import TASK_HEAD_CAMERA

    hz = PERCEPTION_HZ[args.perception] if args.perception_hz is None else args.perception_hz
    if not hz > 0:
        raise SystemExit(f"lalo-task: --perception-hz must be > 0, got {hz}")
    return dict(camera=TASK_HEAD_CAMERA if args.perception == "depth" else None, perception_period=1.0 / hz,
                machine=args.machine_cfg)


def _episode(args: argparse.Namespace) -> int:
    from lalo.policies import resolve_policy_arg
    from lalo.task.episode import TaskEpisode
    from lalo.task.scene import TrialConfig

    trial = TrialConfig(scenario=args.scenario, num_boxes=args.boxes, box_mass=args.mass, carry=args.carry,
                        rack_layout=args.rack_layout,
                        perception_pos_std=args.pos_noise, perception_yaw_std_deg=args.yaw_noise, seed=args.seed,
                        **({"rack_height": args.rack_height} if args.rack_height is not None else {}),
                        **({"pallet_height": args.pallet_height} if args.pallet_height is not None else {}),
                        **({"place_height": args.place_height} if args.place_height is not None else {}))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = resolve_policy_arg(args.policy)
    kw = _episode_kwargs(args)
    print(f"scenario {trial.scenario} (carry: {trial.carry}): {trial.num_boxes} box(es) of {trial.box_mass:g} kg, "
          f"policy {policy.name}, "
          f"MuJoCo C (policy 100 Hz, PD 500 Hz, 20 ms latency), perception {args.perception} "
          + (f"(DepthBoxEstimator on the rendered head depth camera, "
             f"{1.0 / kw['perception_period']:g} Hz while looking for the box)"
             if args.perception == "depth" else
             f"(GroundTruthBoxEstimator: {trial.perception_pos_std * 100:.1f} cm, "
             f"{trial.perception_yaw_std_deg:.1f} deg, latency {args.latency:g} s, dropout {args.dropout:g})")
          + "".join(f", {k}={v}" for k, v in _machine_changes(args).items()),
          flush=True)
    estimator = lambda: make_estimator(trial, args.perception, args.latency, args.dropout)
    ep = TaskEpisode(policy, trial, estimator(), **kw)
    video = None if args.no_video else out / f"{trial.scenario}.mp4"
    try:
        res = ep.run(max_time=args.max_time, video=video, size=tuple(args.video_size), fps=10)
    except Exception as e:  # rendering needs an OpenGL backend
        if video is None or "GL" not in f"{type(e).__name__}{e}":
            raise
        print(f"video skipped ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa", flush=True)
        if args.perception == "depth":
            raise SystemExit(f"lalo-task: depth perception needs an OpenGL backend ({e}); set MUJOCO_GL=egl or "
                             "osmesa, or use --perception truth")
        res = TaskEpisode(policy, trial, estimator(), **kw).run(max_time=args.max_time)
    for t, a, b, why in res.transitions:
        print(f"  {t:7.2f} s  {a:>13} -> {b:<13} {why}")
    print(res.metrics_line())
    (out / f"{trial.scenario}.json").write_text(json.dumps(res.to_json(), indent=1, default=str), encoding="utf-8")
    if res.video:
        print(f"video: {res.video}")
    return 0 if res.success else 1


def _trial_settings(args: argparse.Namespace, policy) -> dict:
    """What defines a run's trials and their outcome (all but ``-n``): a ``--resume`` must match it."""
    import dataclasses

    return {"scenario": args.scenario, "seed": args.seed, "mass_min": args.mass_min, "mass_max": args.mass_max,
            "boxes": args.boxes, "carry": args.carry, "rack_layout": args.rack_layout, "perception": args.perception,
            "perception_hz": args.perception_hz,
            "latency": args.latency, "dropout": args.dropout, "max_time": args.max_time, "policy": str(policy.name),
            "runner": f"batched {args.device}" if args.batched else "mujoco_c", "machine": _machine_changes(args),
            "machine_config": {k: v for k, v in dataclasses.asdict(args.machine_cfg).items()
                               if k != "nominal_mass"}}   # every rule (a changed default too); mass: the trial's


def _rules_added_2026_12_25() -> dict:
    """The MachineConfig rules of 2026-12-25 (stand correction, sidestep, loaded approach, back-off) at their
    defaults."""
    import dataclasses

    from lalo.task.phases import MachineConfig

    names = ("stand_correction", "sidestep", "sidestep_gain", "sidestep_speed", "loaded_approach",
             "loaded_approach_speed", "back_off", "back_off_distance", "back_off_speed")
    return {f.name: f.default for f in dataclasses.fields(MachineConfig) if f.name in names}


def _resumed(path: Path, settings: dict, trials: list, selected: list[int]) -> dict:
    """The finished trials of the record at ``path`` that a ``--resume`` keeps (1-based index -> result: every
    trial of the record, whether selected or not); exits naming what differs if the record is of other trials."""
    from lalo.task.trials import format_trial_indices, load_report

    if not path.is_file():
        print(f"--resume: no record at {path}, running every selected trial", flush=True)
        return {}
    try:
        record = load_report(path)
    except ValueError as e:
        raise SystemExit(f"lalo-task: --resume: {e}")
    old = record.get("settings")
    if old is None:
        raise SystemExit(f"lalo-task: --resume: {path} has no settings (written by an older lalo-task); "
                         "use another --out")
    old = {"machine": {}, "rack_layout": "deep", **old}   # older records: the default rules, the deep rack
    # The rules: every rule ("machine_config") decides where the record has them; "machine" (the changes from the
    # defaults of its time) only where it has not.
    was = old.get("machine_config")
    if was is not None:  # rules added on 2026-12-25 that older records lack: at their defaults, what those records
        was = {**_rules_added_2026_12_25(), **was}   # ran ("auto" for a policy without a stand mode, as all were)
        # ... and the SEEK walk (seek_distance), which they did not have: inf (never walk). --machine
        # seek_distance=inf resumes such a record with the rule off, as it ran
        was.setdefault("seek_distance", math.inf)
    skip = ("machine", "machine_config") if was is not None else ("machine_config",)
    diff = [f"{k} {old.get(k)!r} (record) vs {settings[k]!r} (now)" for k in settings
            if k not in skip and old.get(k) != settings[k]]
    now = settings["machine_config"]
    if not diff and was is None:
        diff = ["the record does not say which phase-machine rules it ran (written before lalo-task recorded them)"]
    elif not diff and was != now:
        diff = ["other phase-machine rules: " + ", ".join(
            f"{k} {was.get(k)!r} (record) vs {now.get(k)!r} (now)" for k in sorted(set(was) | set(now))
            if was.get(k) != now.get(k))]
    if diff:
        raise SystemExit(f"lalo-task: --resume: {path} is a record of other trials: " + "; ".join(diff))
    done = dict(zip(record["indices"], record["results"]))
    if len(done) > len(trials):
        raise SystemExit(f"lalo-task: --resume: {path} already holds {len(done)} trials, more than -n {len(trials)}")
    beyond = sorted(k for k in done if k > len(trials))
    if beyond:
        raise SystemExit(f"lalo-task: --resume: {path} holds trial(s) {format_trial_indices(beyond)}, beyond "
                         f"-n {len(trials)}")
    for k, r in sorted(done.items()):
        if r.trial != trials[k - 1]:
            raise SystemExit(f"lalo-task: --resume: trial {k} of {path} is not trial {k} of seed "
                             f"{settings['seed']} (the trial sampler changed since the record was written)")
    planned = len(set(done) | set(selected))
    print(f"--resume: {len(done)} of {planned} trials already done in {path}"
          + (f" (trials {format_trial_indices(list(done))})" if done else ""), flush=True)
    return done


def _selected(args: argparse.Namespace) -> list[int]:
    """The 1-based indices of the sampled trials that ``--trials`` chooses (all ``-n`` without it)."""
    from lalo.task.trials import parse_trial_indices

    if args.trials is None:
        return list(range(1, args.n + 1))
    try:
        return parse_trial_indices(args.trials, args.n)
    except ValueError as e:
        raise SystemExit(f"lalo-task: --trials {args.trials!r}: {e}")


def _trials(args: argparse.Namespace) -> int:
    import time

    from lalo.policies import resolve_policy_arg
    from lalo.task.trials import (TrialFailed, format_trial_indices, run_trials, sample_trials, write_markdown,
                                  write_report)

    if args.n < 1:
        raise SystemExit(f"lalo-task: -n must be >= 1, got {args.n}")
    if args.jobs < 1:
        raise SystemExit(f"lalo-task: --jobs must be >= 1, got {args.jobs}")
    if args.batched and args.jobs != 1:
        raise SystemExit("lalo-task: --jobs applies to the MuJoCo C runner only (--batched runs its worlds in one "
                         "process)")
    selected = _selected(args)
    trials = sample_trials(args.scenario, args.n, seed=args.seed, mass=(args.mass_min, args.mass_max),
                           num_boxes=args.boxes, carry=args.carry, rack_layout=args.rack_layout)
    policy = resolve_policy_arg(args.policy)
    out = Path(args.out)
    report = out / f"trials_{args.scenario}.json"
    settings = _trial_settings(args, policy)
    done = _resumed(report, settings, trials, selected) if args.resume else {}   # 1-based index -> result
    if not args.resume and report.is_file():
        print(f"note: {report} is overwritten (--resume keeps its trials and adds these instead)", flush=True)
    kept = sorted(done)
    todo = [k for k in selected if k not in done]
    planned = len(set(kept) | set(selected))   # the trials the record holds when this run is done

    def record():  # the record after every trial: an interrupted run keeps what it did
        return write_report(list(done.values()), report, planned=planned, settings=settings, indices=list(done))

    def finished(k: int, r) -> None:
        done[k] = r
        print(f"[{len(done)}/{planned}] mass {r.trial.box_mass:.1f} kg (trial {k}): {r.metrics_line()}", flush=True)

    t0 = time.time()
    if not todo:
        how = "resumed: every trial already done"
    elif args.batched:
        how = _batched_trials(args, policy, todo, trials, finished, record)
    else:
        if args.device != "cpu":
            raise SystemExit("lalo-task: --device applies to --batched only (the MuJoCo C runner is CPU)")

        def progress(i, r):
            finished(todo[i], r)
            record()

        estimator = functools.partial(make_estimator, perception=args.perception, latency=args.latency,
                                      dropout=args.dropout)   # pickles, for the worker processes
        try:
            run_trials(policy, [trials[k - 1] for k in todo], estimator, max_time=args.max_time, progress=progress,
                       jobs=args.jobs, **_episode_kwargs(args))
        except TrialFailed as e:
            which = "a trial" if e.index is None else f"trial {todo[e.index]}"
            raise SystemExit(f"lalo-task: {which} failed in a worker process; {report} keeps the {len(done)} "
                             f"finished trial(s) (--resume runs the rest):\n{e.detail}") from e
        how = ("MuJoCo C, one trial after the other" if args.jobs == 1 else
               f"MuJoCo C in {args.jobs} worker processes") + f", perception {args.perception}"
    wall = time.time() - t0
    summary = record()
    which = (f"{args.n} trials" if args.trials is None else
             f"trials {format_trial_indices(selected)} of {args.n} sampled trials")
    notes = [f"`lalo-task {' '.join(args.argv)}`: {which} of scenario {args.scenario} "
             f"(seed {args.seed}, box mass U[{args.mass_min:g}, {args.mass_max:g}] kg, {args.boxes} box(es), "
             + (f"{args.rack_layout} rack, " if args.scenario == "rack" else "") + "carry "
             f"{args.carry}, {args.max_time:g} s per episode at most), policy {policy.name}"
             + "".join(f", {k}={v}" for k, v in settings["machine"].items()) + ".",
             f"{how}" + (f", trial(s) {format_trial_indices(todo)} run now" if todo else "")
             + f"; wall time {wall:.0f} s ({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC)"
             + (f"; {len(kept)} trial(s) from an earlier run (--resume): {format_trial_indices(kept)}."
                if kept else ".")]
    write_markdown(summary, out / f"trials_{args.scenario}.md", notes=notes)
    print(json.dumps(summary, indent=1))
    print(f"report: {report} and .md (wall time {wall:.0f} s)")
    return 0


def _batched_trials(args: argparse.Namespace, policy, todo: list[int], trials: list, finished, record) -> str:
    """The trials ``todo`` (1-based indices into ``trials``) in batches of ``--batch-size`` MuJoCo Warp worlds
    (:class:`lalo.task.batched.BatchedTrials`), each result given to ``finished(index, result)``, recorded after
    every batch; returns how they ran."""
    from lalo.task.batched import BatchedTrials
    from lalo.task.trials import format_trial_indices

    if args.perception == "depth":
        raise SystemExit("lalo-task: --batched runs the ground-truth estimator (--perception truth, the trial's "
                         "noise); the depth camera is rendered in the MuJoCo C runner only")
    if args.carry != "waist":
        raise SystemExit("lalo-task: --batched runs carry 'waist' only")
    hz = PERCEPTION_HZ["truth"] if args.perception_hz is None else args.perception_hz
    if not hz > 0:
        raise SystemExit(f"lalo-task: --perception-hz must be > 0, got {hz}")
    size = args.batch_size or len(todo)
    if size < 1:
        raise SystemExit(f"lalo-task: --batch-size must be >= 1, got {size}")
    for start in range(0, len(todo), size):
        part = todo[start:start + size]
        runner = BatchedTrials(policy, [trials[k - 1] for k in part], device=args.device, perception_period=1.0 / hz,
                               perception_latency=args.latency, dropout=args.dropout, machine=args.machine_cfg)
        print(f"batch {start // size + 1}: trials {format_trial_indices(part)} in {len(part)} MuJoCo Warp worlds "
              f"on {args.device}", flush=True)
        res = runner.run(max_time=args.max_time, progress=lambda t, n: print(f"  t = {t:6.1f} s, {n} ended",
                                                                             flush=True) if int(t) % 10 == 0 else None)
        for k, r in zip(part, res):
            finished(k, r)
        record()
    return (f"MuJoCo Warp on {args.device}, batches of {size} worlds, ground-truth perception "
            f"(the trial's noise, latency {args.latency:g} s, dropout {args.dropout:g}, {hz:g} Hz)")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(prog="lalo-task", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, help_ in (("pallet", "scenario (b): depalletizing"), ("rack", "scenario (a): rack, squat to place")):
        q = sub.add_parser(name, help=help_)
        q.set_defaults(scenario=name, func=_episode)
        q.add_argument("--boxes", type=int, default=2, help="boxes = cycles (1-3, default 2)")
        q.add_argument("--mass", type=float, default=5.0, help="box mass in kg (default 5)")
        q.add_argument("--rack-height", type=float, default=None)
        q.add_argument("--pallet-height", type=float, default=None)
        q.add_argument("--place-height", type=float, default=None)
        q.add_argument("--pos-noise", type=float, default=0.0, help="--perception truth: position noise, m (std)")
        q.add_argument("--yaw-noise", "--rot-noise", dest="yaw_noise", type=float, default=0.0,
                       help="--perception truth: rotation noise, deg (std per axis of a rotation vector)")
        q.add_argument("--no-video", action="store_true")
        q.add_argument("--video-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    t = sub.add_parser("trials", help="randomized trials of a scenario (CPU, sequential or --jobs processes) with a "
                                      "JSON report")
    t.set_defaults(func=_trials)
    t.add_argument("scenario", choices=("rack", "pallet"))
    t.add_argument("-n", type=int, default=100, help="number of trials sampled from --seed (default 100)")
    t.add_argument("--trials", default=None, metavar="SPEC",
                   help="run only these of the -n sampled trials, 1-based: e.g. 1-50 or 7,12,30-35 (default: all)")
    t.add_argument("--jobs", type=int, default=1,
                   help="MuJoCo C: run the trials in this many worker processes (default 1: one after the other)")
    t.add_argument("--boxes", type=int, default=2)
    t.add_argument("--mass-min", type=float, default=2.0)
    t.add_argument("--mass-max", type=float, default=10.0)
    t.add_argument("--batched", action="store_true",
                   help="run the trials at once in MuJoCo Warp worlds (ground-truth perception, carry waist)")
    t.add_argument("--device", default="cpu", help="--batched: Warp/torch device, e.g. cuda:0 (default cpu)")
    t.add_argument("--batch-size", type=int, default=None, help="--batched: worlds per batch (default: all trials)")
    t.add_argument("--resume", action="store_true",
                   help="continue the record in --out (written after every trial): keep its trials and run only the "
                        "selected ones it lacks; refused if it holds other trials (seed, masses, perception, "
                        "policy ...)")
    for q in [*sub.choices.values()]:
        q.add_argument("--perception", choices=("depth", "truth"), default=None,
                       help="depth: the rendered head depth camera and DepthBoxEstimator (default; --batched: truth); "
                            "truth: the true poses with noise (GroundTruthBoxEstimator)")
        q.add_argument("--perception-hz", type=float, default=None,
                       help="camera frames per second while looking for the box (default 4 depth, 10 truth)")
        q.add_argument("--latency", type=float, default=0.0, help="--perception truth: estimate latency, s")
        q.add_argument("--dropout", type=float, default=0.0, help="--perception truth: frame dropout probability")
        q.add_argument("--policy", default="default", help="exported policy dir (default: the shipped policy)")
        q.add_argument("--out", default="outputs/task")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--max-time", type=float, default=120.0, help="simulated seconds per episode (default 120)")
        q.add_argument("--rack-layout", choices=("deep", "row"), default=None,
                       help="rack: deep (the boxes one behind the other, default) or row (side by side, 0.6 m apart: "
                            "failed with iteration 2125, which cannot step 0.6 m sideways; docs/task.md)")
        q.add_argument("--carry", choices=("auto", "waist", "walk"), default="auto",
                       help="walk: carry the box to a station 3 m away (the paper's carry); waist: place it on a table "
                            "beside the pick pose by turning the waist (the only carry of policies that cannot stop "
                            "after walking with a box, e.g. lalo-2026-12-14-h100-iter2125); auto (default): walk for a "
                            "policy with a stand mode (the shipped one), else waist; --batched: waist")
        q.add_argument("--machine", action="append", default=[], metavar="KEY=VALUE",
                       help="set a phase-machine rule (a field of lalo.task.phases.MachineConfig), e.g. "
                            "--machine pick_heading=box --machine association_radius=0.35; repeatable")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.perception is None:
        args.perception = "truth" if getattr(args, "batched", False) else "depth"
    args.machine_cfg = _machine_config(args.machine)
    if args.rack_layout is not None and args.scenario != "rack":
        raise SystemExit(f"lalo-task: --rack-layout applies to the rack scenario, not {args.scenario}")
    args.rack_layout = args.rack_layout or "deep"
    if args.carry == "auto":
        args.carry = "waist" if getattr(args, "batched", False) else _carry_for(args.policy)
    return args.func(args)


def _carry_for(policy_arg: str) -> str:
    """``--carry auto`` (:func:`lalo.task.phases.carry_for_policy`) from the policy's ``policy.json``; "waist" when
    there is none (the episode then names the missing file); a policy.json that does not parse is refused here."""
    from lalo.eval.deployment import DeploymentSpec
    from lalo.policies import resolve_policy_arg
    from lalo.task.phases import carry_for_policy

    path = resolve_policy_arg(policy_arg) / "policy.json"
    try:
        meta = json.loads(path.read_text())
    except OSError:
        return "waist"
    except ValueError as e:
        raise SystemExit(f"lalo-task: {path} is not valid JSON: {e}")
    try:
        return carry_for_policy(DeploymentSpec.from_metadata(meta).stand_phase)
    except (ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"lalo-task: {path}: {e}")


if __name__ == "__main__":
    sys.exit(main())
