"""``lalo-play``: run an exported policy in MuJoCo C (the sim-to-sim gate) and report its metrics.

    lalo-play runs/x/exported --command 0.5 0 0 0.85 --duration 10 --out outputs/play --gif
    lalo-play runs/x/exported --command 0 0 0 0.70 --episodes 5 --latency-ms 30 --no-frames
    lalo-play runs/x/exported --command 0.5 0 0 0.85 --require-survival 1.0     # exit 2 below that

Writes ``<out>/metrics.json``, ``<out>/trajectory.json`` and, unless ``--no-frames``, the frames of
episode 0 (``<out>/frames/frame_*.png``; ``<out>/play.gif`` with ``--gif``). Rendering is headless
(``MUJOCO_GL=egl``, set automatically when there is no display).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path


def _fmt(v: float | None, unit: str) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.4f} {unit}"


def main(argv: list[str] | None = None) -> int:
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    p = argparse.ArgumentParser(prog="lalo-play", description="Run an exported lalo policy in MuJoCo C (sim-to-sim).")
    p.add_argument("policy_dir", help="export directory (policy.pt + policy.json), or 'default' (the shipped policy)")
    p.add_argument("--command", type=float, nargs=4, metavar=("VX", "VY", "WZ", "Z"), default=[0.0, 0.0, 0.0, 0.891],
                   help="command [v_x* m/s, v_y* m/s, w_z* rad/s, z_b* m] (default: stand at 0.891 m)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per episode (default 10)")
    p.add_argument("--step-in-place", action="store_true",
                   help="a zero velocity command steps in place (walk mode) instead of standing (policies trained so)")
    p.add_argument("--episodes", type=int, default=1, help="episodes (random initial phase and yaw; default 1)")
    p.add_argument("--latency-ms", type=float, default=20.0, help="action latency, ms (default 20)")
    p.add_argument("--obs-latency-ms", type=float, default=None,
                   help="motor/IMU observation latency, ms (default: --latency-ms)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", default="flat")
    p.add_argument("--out", default="outputs/play", help="output directory (default outputs/play)")
    p.add_argument("--gif", action="store_true", help="also write an animated GIF")
    p.add_argument("--no-frames", action="store_true", help="do not render")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate of the rendered frames (default 25)")
    p.add_argument("--shadows", action="store_true", help="render shadows and reflections (slow on a CPU)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--require-survival", type=float, default=None, metavar="S",
                   help="gate: exit with status 2 if the survival rate is below S")
    args = p.parse_args(argv)

    from lalo.eval.sim2sim import Sim2SimRunner, metrics, save_frames, trajectory_to_jsonable

    from lalo.policies import resolve_policy_arg

    args.policy_dir = str(resolve_policy_arg(args.policy_dir))
    t0 = time.perf_counter()
    runner = Sim2SimRunner(args.policy_dir, scene=args.scene, latency_ms=args.latency_ms,
                           obs_latency_ms=args.obs_latency_ms, seed=args.seed, num_episodes=args.episodes,
                           step_in_place=args.step_in_place)
    render = not args.no_frames
    every = max(1, int(round(1.0 / (args.fps * runner.spec.policy_dt))))
    t1 = time.perf_counter()
    traj = runner.run(args.command, args.duration, render=render, render_every=every, width=args.width,
                      height=args.height, shadows=args.shadows)
    t2 = time.perf_counter()
    res = metrics(traj)
    info = traj["info"]
    res["config"] = {k: info[k] for k in ("policy_dir", "scene", "robot", "policy_rate_hz", "physics_rate_hz",
                                          "action_latency_ms", "obs_latency_ms", "seed")}
    res["config"]["command"] = list(args.command)
    res["wall_s"] = {"setup": t1 - t0, "run": t2 - t1}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "trajectory.json").write_text(json.dumps(trajectory_to_jsonable(traj)) + "\n")
    written = {}
    if render:
        written = save_frames(traj["frames"], out / "frames", png=True, gif=False, frame_dt=info["frame_dt"])
        if args.gif:
            written["gif"] = save_frames(traj["frames"], out, png=False, gif=True, frame_dt=info["frame_dt"])["gif"]

    print(f"lalo-play: {info['robot']} in MuJoCo C ({args.scene}), policy {info['policy_rate_hz']:.0f} Hz, "
          f"PD/physics {info['physics_rate_hz']:.0f} Hz, latency action {info['action_latency_ms']:.0f} ms / "
          f"obs {info['obs_latency_ms']:.0f} ms")
    print(f"command {list(args.command)}, {res['episodes']} episode(s) x {res['duration_s']:.2f} s "
          f"(setup {t1 - t0:.1f} s, run {t2 - t1:.1f} s)")
    print(f"  survival rate   {res['survival_rate']:.3f}")
    print(f"  |height error|  {_fmt(res['height_error'], 'm')}")
    print(f"  lin vel error   {_fmt(res['lin_vel_error'], 'm/s')}")
    print(f"  yaw rate error  {_fmt(res['yaw_rate_error'], 'rad/s')}")
    for i, e in enumerate(res["per_episode"]):
        fall = f"fell at {e['fall_time']:.2f} s" if e["fell"] else "no fall"
        print(f"  episode {i}: {fall}, |h err| {_fmt(e['height_error'], 'm')}, "
              f"v err {_fmt(e['lin_vel_error'], 'm/s')}, w err {_fmt(e['yaw_rate_error'], 'rad/s')}")
    print(f"wrote {out / 'metrics.json'}, {out / 'trajectory.json'}")
    if render:
        gif = f", {written['gif']}" if "gif" in written else ""
        print(f"wrote {len(written.get('pngs', []))} frames to {out / 'frames'}{gif}")
    if args.require_survival is not None and res["survival_rate"] < args.require_survival:
        print(f"GATE FAILED: survival {res['survival_rate']:.3f} < {args.require_survival}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
