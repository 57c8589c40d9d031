"""``lalo-showcase``: load the robot, stand it under PD for 5 s in MuJoCo, print a summary and
save a rendered image (the README's main job until a trained policy ships)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import mujoco
import numpy as np


def render(robot, qpos: np.ndarray, path: Path, width: int = 640, height: int = 480) -> None:
    from PIL import Image

    model = robot.compile("flat")
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height, width) as r:
        r.update_scene(data, camera="side")
        Image.fromarray(r.render()).save(path)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import lalo
    from lalo.eval.stand import stand
    from lalo.kinematics.offset import HeightOffsetTable

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--robot", default="tiangong2pro")
    p.add_argument("--out", default="outputs/showcase")
    p.add_argument("--heights", type=float, nargs="+", default=[0.95, 0.891, 0.80, 0.75])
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
    try:
        render(robot, qpos, img)
        print(f"\nrendered {img}")
    except Exception as e:  # rendering needs an OpenGL backend (MUJOCO_GL=egl|osmesa)
        print(f"\nrendering skipped ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa")
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
