"""``lalo-task``: the box-handling scenarios (paper §IV-D) in MuJoCo C with an exported policy.

    lalo-task pallet                      # scenario (b): depalletize 2 boxes of 5 kg, video + metrics line
    lalo-task pallet --carry walk         # ... carrying them 3 m (fails with the shipped policy, see docs/task.md)
    lalo-task rack --boxes 2              # scenario (a): rack -> low platform (squat to place)
    lalo-task trials pallet -n 100        # randomized trials one after the other (CPU), JSON report

Perception: the box poses reach the phase machine only through a ``BoxPoseEstimator``. Until the depth
camera estimator is merged, the estimator here is :class:`TruthWithNoise`: the scene's true box poses
with the trial's Gaussian position / yaw noise (``TrialConfig.perception_*``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np


class TruthWithNoise:
    """Stand-in estimator: every true box pose (``CameraObservation.ground_truth``) with Gaussian noise on its
    position (``pos_std`` m per axis) and yaw (``yaw_std_deg``), nearest to the camera first."""

    def __init__(self, pos_std: float = 0.0, yaw_std_deg: float = 0.0, seed: int = 0):
        self.pos_std, self.yaw_std = float(pos_std), math.radians(float(yaw_std_deg))
        self.rng = np.random.default_rng(seed)

    def estimate(self, obs):
        from lalo.task.perception import BoxDetection

        if obs.ground_truth is None:
            raise ValueError("TruthWithNoise needs CameraObservation.ground_truth")
        cam = obs.T_world_camera[:3, 3]
        out = []
        for T in sorted(obs.ground_truth, key=lambda T: float(np.linalg.norm(T[:3, 3] - cam))):
            E = np.array(T, dtype=np.float64, copy=True)
            E[:3, 3] += self.rng.normal(0.0, self.pos_std, 3) if self.pos_std > 0 else 0.0
            if self.yaw_std > 0:
                a = self.rng.normal(0.0, self.yaw_std)
                c, s = math.cos(a), math.sin(a)
                E[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ E[:3, :3]
            out.append(BoxDetection(E, 1.0))
        return out


def _estimator(trial):
    return TruthWithNoise(trial.perception_pos_std, trial.perception_yaw_std_deg, seed=trial.seed + 1)


def _episode(args: argparse.Namespace) -> int:
    from lalo.policies import resolve_policy_arg
    from lalo.task.episode import TaskEpisode
    from lalo.task.scene import TrialConfig

    trial = TrialConfig(scenario=args.scenario, num_boxes=args.boxes, box_mass=args.mass, carry=args.carry,
                        perception_pos_std=args.pos_noise, perception_yaw_std_deg=args.yaw_noise, seed=args.seed,
                        **({"rack_height": args.rack_height} if args.rack_height is not None else {}),
                        **({"pallet_height": args.pallet_height} if args.pallet_height is not None else {}),
                        **({"place_height": args.place_height} if args.place_height is not None else {}))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = resolve_policy_arg(args.policy)
    print(f"scenario {trial.scenario} (carry: {trial.carry}): {trial.num_boxes} box(es) of {trial.box_mass:g} kg, "
          f"policy {policy.name}, "
          f"MuJoCo C (policy 100 Hz, PD 500 Hz, 20 ms latency), estimator TruthWithNoise "
          f"({trial.perception_pos_std * 100:.1f} cm, {trial.perception_yaw_std_deg:.1f} deg)", flush=True)
    ep = TaskEpisode(policy, trial, _estimator(trial))
    video = None if args.no_video else out / f"{trial.scenario}.mp4"
    try:
        res = ep.run(max_time=args.max_time, video=video, size=tuple(args.video_size), fps=10)
    except Exception as e:  # rendering needs an OpenGL backend
        if video is None or "GL" not in f"{type(e).__name__}{e}":
            raise
        print(f"video skipped ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa", flush=True)
        res = TaskEpisode(policy, trial, _estimator(trial)).run(max_time=args.max_time)
    for t, a, b, why in res.transitions:
        print(f"  {t:7.2f} s  {a:>13} -> {b:<13} {why}")
    print(res.metrics_line())
    (out / f"{trial.scenario}.json").write_text(json.dumps(res.to_json(), indent=1, default=str), encoding="utf-8")
    if res.video:
        print(f"video: {res.video}")
    return 0 if res.success else 1


def _trials(args: argparse.Namespace) -> int:
    from lalo.policies import resolve_policy_arg
    from lalo.task.trials import run_trials, sample_trials, write_report

    trials = sample_trials(args.scenario, args.n, seed=args.seed, mass=(args.mass_min, args.mass_max),
                           num_boxes=args.boxes, carry=args.carry)
    policy = resolve_policy_arg(args.policy)

    def progress(i, r):
        print(f"[{i + 1}/{len(trials)}] mass {r.trial.box_mass:.1f} kg: {r.metrics_line()}", flush=True)

    results = run_trials(policy, trials, _estimator, max_time=args.max_time, progress=progress)
    summary = write_report(results, Path(args.out) / f"trials_{args.scenario}.json")
    print(json.dumps(summary, indent=1))
    return 0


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
        q.add_argument("--pos-noise", type=float, default=0.0, help="perception position noise, m (std)")
        q.add_argument("--yaw-noise", type=float, default=0.0, help="perception yaw noise, deg (std)")
        q.add_argument("--no-video", action="store_true")
        q.add_argument("--video-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    t = sub.add_parser("trials", help="randomized trials of a scenario (CPU, sequential) with a JSON report")
    t.set_defaults(func=_trials)
    t.add_argument("scenario", choices=("rack", "pallet"))
    t.add_argument("-n", type=int, default=100, help="number of trials (default 100)")
    t.add_argument("--boxes", type=int, default=2)
    t.add_argument("--mass-min", type=float, default=2.0)
    t.add_argument("--mass-max", type=float, default=10.0)
    for q in [*sub.choices.values()]:
        q.add_argument("--policy", default="default", help="exported policy dir (default: the shipped policy)")
        q.add_argument("--out", default="outputs/task")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--max-time", type=float, default=120.0, help="simulated seconds per episode (default 120)")
        q.add_argument("--carry", choices=("waist", "walk"), default="waist",
                       help="waist: place behind the pick pose by turning the waist (default); walk: carry the box to "
                            "a station 3 m away (fails with the shipped policy: it does not stop with a box)")
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
