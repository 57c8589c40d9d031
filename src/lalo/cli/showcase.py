"""``lalo-showcase``: the first half of the README's main job (``scripts/run.sh``; ``lalo-task pallet`` is the second).

1. Load the robot, stand it under PD at q_off(z) for 5 s in MuJoCo at several heights, print a
   summary and render ``robot.png``.
2. Run the shipped default policy (``lalo.default_policy()``, ``policies/lalo-2026-12-25-h200-omni_task-iter1796``:
   about 40 min of training on one H200) in the MuJoCo C deployment loop: stand, walk forward at 0.8 m/s, back at
   0.4 m/s, sideways at 0.3 m/s, turn in place at 0.6 rad/s, stop, squat to 0.70 m; print its velocity and height
   tracking per segment and save a filmstrip ``policy_demo.png``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import mujoco
import numpy as np

# stand, walk forward, backward, sideways, turn in place, stop (stepping in place for a stand-mode policy), squat
# (segments: start time [s], command [vx, vy, wz, z_b*])
DEMO_SCHEDULE = [(0.0, [0.0, 0.0, 0.0, 0.891]), (2.0, [0.8, 0.0, 0.0, 0.85]), (6.0, [-0.4, 0.0, 0.0, 0.85]),
                 (9.0, [0.0, 0.3, 0.0, 0.85]), (12.0, [0.0, 0.0, 0.6, 0.85]), (15.0, [0.0, 0.0, 0.0, 0.85]),
                 (17.0, [0.0, 0.0, 0.0, 0.70])]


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
    """Stand, walk forward, back and sideways, turn, stop and squat with a trained policy in MuJoCo C
    (:data:`DEMO_SCHEDULE`); print the tracking per segment, save a filmstrip."""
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
    vel = np.concatenate([traj["base_lin_vel"][0, :, :2], traj["base_ang_vel"][0, :, 2:3]], axis=1)  # body vx, vy, wz
    print(f"\ntrained policy {policy_dir.name} in the MuJoCo C deployment loop "
          "(policy 100 Hz, PD 500 Hz, 20 ms latency):")
    print(f"{'segment':>22} {'vx*':>5} {'vy*':>5} {'wz*':>5} {'vx':>6} {'vy':>6} {'wz':>6} {'z* [m]':>7} {'h [m]':>7} "
          f"{'|h-z*| [cm]':>12}")
    bounds = [s for s, _ in DEMO_SCHEDULE] + [duration]
    for (start, cmd), end in zip(DEMO_SCHEDULE, bounds[1:]):
        sel = (t >= start + 1.0) & (t < end) & np.isfinite(h)  # 1 s to settle after each change
        if sel.any():
            v = vel[sel].mean(0)
            seg = f"{start:.0f}-{end:.0f} s (last {end - start - 1:.0f} s)"
            print(f"{seg:>22} {cmd[0]:5.2f} {cmd[1]:5.2f} {cmd[2]:5.2f} "
                  f"{v[0]:6.2f} {v[1]:6.2f} {v[2]:6.2f} {cmd[3]:7.3f} {h[sel].mean():7.4f} "
                  f"{100 * np.abs(h[sel] - z[sel]).mean():12.2f}")
    print("(m/s, rad/s: the commanded and the mean measured body velocity over each segment's last seconds)")
    fell = bool(traj["fell"][0])
    print("fell at %.2f s" % traj["fall_time"][0] if fell else f"no fall in {duration:.0f} s")
    if traj.get("frames"):
        img = out / "policy_demo.png"
        filmstrip(traj["frames"], img, count=14)
        print(f"rendered {img}")
    return not fell


def main(argv: list[str] | None = None) -> int:
    import lalo
    from lalo.eval.stand import stand
    from lalo.kinematics.offset import HeightOffsetTable

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--robot", default="tiangong2pro")
    p.add_argument("--out", default="outputs/showcase")
    p.add_argument("--heights", type=float, nargs="+", default=[0.95, 0.891, 0.80, 0.75])
    p.add_argument("--policy", default="default",
                   help="exported policy for the demo (default: the shipped policy; '' = none)")
    p.add_argument("--policy-duration", type=float, default=19.0,
                   help="seconds of the stand, walk (forward, back, sideways, turn), stop, squat demo (default 19)")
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
        print(f"{r.height_cmd:8.3f} {r.height_final:12.4f} {100 * r.height_max_err:15.2f} {r.tilt_max_deg:15.2f} "
              f"{'yes' if r.ok else 'NO':>4}")
    qpos = model.qpos0.copy()
    qpos[robot.qpos_adr(model)] = robot.default_pos
    qpos[2] = robot.default_base_height
    img = out / "robot.png"
    images = not args.no_render
    if images:
        from lalo.task.camera import select_gl_backend

        try:  # headless: MUJOCO_GL if set, else EGL, else OSMesa (mujoco read MUJOCO_GL when this module imported it)
            select_gl_backend()
        except RuntimeError as e:
            print(f"\nrendering skipped: {e}")
            images = False
    if images:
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
            ok &= policy_demo(policy, out, args.policy_duration, images=images)
        else:
            print(f"\nno exported policy at {policy} (policy.pt missing)")
            ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
