"""``lalo-showcase``: the README's main job until the trained default policy ships.

1. Load the robot, stand it under PD at q_off(z) for 5 s in MuJoCo at several heights, print a
   summary and render ``robot.png``.
2. Run the shipped default policy (``lalo.default_policy()``, ``policies/lalo-2026-12-14-h100-iter2125``: about 23 min of training
   on one H100; it walks, a little slower than commanded, and squats) in the MuJoCo C deployment loop: stand, walk
   at a commanded 0.8 m/s, stop, squat to 0.70 m; print its speed and height tracking per segment and
   save a filmstrip ``policy_demo.png``.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import mujoco
import numpy as np

# stand, walk forward, stop, squat (segments: start time [s], command [vx, vy, wz, z_b*])
DEMO_SCHEDULE = [(0.0, [0.0, 0.0, 0.0, 0.891]), (2.0, [0.8, 0.0, 0.0, 0.85]), (6.0, [0.0, 0.0, 0.0, 0.85]),
                 (8.0, [0.0, 0.0, 0.0, 0.70])]


def render(robot, qpos: np.ndarray, path: Path, width: int = 640, height: int = 480) -> None:
    from PIL import Image

    model = robot.compile("flat")
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height, width) as r:
        r.update_scene(data, camera="side")
        Image.fromarray(r.render()).save(path)


def filmstrip(frames: list[np.ndarray], path: Path, count: int = 8) -> None:
    """``count`` evenly spaced frames side by side, each cropped to the robot (the camera tracks it)."""
    from PIL import Image

    idx = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    h, w = frames[0].shape[:2]
    box = (int(0.3125 * w), int(0.16 * h), int(0.6875 * w), int(0.72 * h))
    tiles = [Image.fromarray(frames[i]).crop(box) for i in idx]
    strip = Image.new("RGB", (sum(t.width for t in tiles), tiles[0].height))
    x = 0
    for t in tiles:
        strip.paste(t, (x, 0))
        x += t.width
    strip.save(path)


def policy_demo(policy_dir: Path, out: Path, duration: float, images: bool) -> bool:
    """Stand, walk, stop and squat with a trained policy in MuJoCo C; print the tracking, save a filmstrip."""
    from lalo.eval.sim2sim import Sim2SimRunner

    runner = Sim2SimRunner(policy_dir, latency_ms=20.0, seed=0)
    every = max(1, int(round(0.25 / runner.spec.policy_dt)))
    try:
        traj = runner.run(DEMO_SCHEDULE, duration, render=images, render_every=every)
    except Exception as e:  # rendering needs an OpenGL backend (MUJOCO_GL=egl|osmesa)
        if not images:
            raise
        print(f"rendering skipped ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa")
        traj = runner.run(DEMO_SCHEDULE, duration)
    t, h, z = traj["time"], traj["base_height"][0], traj["command"][0, :, 3]
    vx = traj["base_lin_vel"][0, :, 0]
    print(f"\ntrained policy {policy_dir.name} in the MuJoCo C deployment loop (policy 100 Hz, PD 500 Hz, 20 ms latency):")
    print(f"{'segment':>22} {'vx* [m/s]':>10} {'mean vx':>8} {'z* [m]':>7} {'mean h [m]':>11} {'mean |err| [cm]':>16}")
    bounds = [s for s, _ in DEMO_SCHEDULE] + [duration]
    for (start, cmd), end in zip(DEMO_SCHEDULE, bounds[1:]):
        sel = (t >= start + 1.0) & (t < end) & np.isfinite(h)  # 1 s to settle after each change
        if sel.any():
            print(f"{f'{start:.0f}-{end:.0f} s (last {end - start - 1:.0f} s)':>22} {cmd[0]:10.2f} {vx[sel].mean():8.2f} "
                  f"{cmd[3]:7.3f} {h[sel].mean():11.4f} {100 * np.abs(h[sel] - z[sel]).mean():16.2f}")
    fell = bool(traj["fell"][0])
    print("fell at %.2f s" % traj["fall_time"][0] if fell else f"no fall in {duration:.0f} s")
    if traj.get("frames"):
        img = out / "policy_demo.png"
        filmstrip(traj["frames"], img, count=10)
        print(f"rendered {img}")
    return not fell


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import lalo
    from lalo.eval.stand import stand
    from lalo.kinematics.offset import HeightOffsetTable

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--robot", default="tiangong2pro")
    p.add_argument("--out", default="outputs/showcase")
    p.add_argument("--heights", type=float, nargs="+", default=[0.95, 0.891, 0.80, 0.75])
    p.add_argument("--policy", default="default", help="exported policy for the demo (default: the shipped policy; '' = none)")
    p.add_argument("--policy-duration", type=float, default=10.0, help="seconds of the stand-walk-stop-squat demo (default 10)")
    p.add_argument("--no-render", action="store_true", help="skip the images")
    args = p.parse_args(argv)
    robot = lalo.load_robot(args.robot)
    table = HeightOffsetTable.for_robot(robot)
    model = robot.compile("flat")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"robot {robot.name}: {robot.num_joints} actuated joints, nq={model.nq}, nv={model.nv}, "
          f"mass {robot.total_mass:.2f} kg, default pelvis height {robot.default_base_height:.3f} m")
    print(f"height-conditioned offset q_off(z) feasible for z in [{table.z_min:.3f}, {table.z_max:.3f}] m")
    print("\nstanding under PD at q_off(z) for 5 s in MuJoCo C (500 Hz):")
    print(f"{'z* [m]':>8} {'final z [m]':>12} {'max |err| [cm]':>15} {'max tilt [deg]':>15} {'ok':>4}")
    results = stand(robot, args.heights, 5.0)
    for r in results:
        print(f"{r.height_cmd:8.3f} {r.height_final:12.4f} {100 * r.height_max_err:15.2f} {r.tilt_max_deg:15.2f} {'yes' if r.ok else 'NO':>4}")
    qpos = model.qpos0.copy()
    qpos[robot.qpos_adr(model)] = robot.default_pos
    qpos[2] = robot.default_base_height
    img = out / "robot.png"
    if not args.no_render:
        try:
            render(robot, qpos, img)
            print(f"\nrendered {img}")
        except Exception as e:  # rendering needs an OpenGL backend (MUJOCO_GL=egl|osmesa)
            print(f"\nrendering skipped ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa")
    ok = all(r.ok for r in results)
    if args.policy:
        from lalo.policies import resolve_policy_arg

        policy = resolve_policy_arg(args.policy)
        if (policy / "policy.pt").is_file():
            ok &= policy_demo(policy, out, args.policy_duration, images=not args.no_render)
        else:
            print(f"\nno exported policy at {policy} (policy.pt missing)")
            ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
