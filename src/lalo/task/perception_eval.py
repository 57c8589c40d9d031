"""Box-pose accuracy of the depth estimator against ground truth, by distance and view angle.

``python -m lalo.task.perception_eval [--out docs/data/perception_eval.md] [--trials 3] [--quick]``

For each scene (three boxes on a rack shelf at 0.8 m, 12 cm apart; a 2 x 2 x 2 stack of touching boxes
on a pallet), camera distance (horizontal, head camera to the middle/front box centre), box yaw relative
to the camera's line of sight (the view angle) and depth-noise level, ``--trials`` frames with jittered
box poses (+-3 cm, +-5 deg) are rendered by the head camera at the default standing pose and passed to
:class:`~lalo.task.depth_perception.DepthBoxEstimator`. A ground-truth box is *visible* when at least
100 of its pixels (at 320 x 240) show in the segmentation render; a detection matches the nearest
visible box within 15 cm. Reported per cell: detection rate (matched / visible), false positives per
frame, translation and rotation error (mean and 95th percentile; rotation modulo the box's symmetries),
whether the first detection is the truly nearest visible box (rule ``nearest``), and time per frame.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from lalo.task.boxes import BoxConfig, PalletConfig, RackConfig, box_names, build_box_scene, pallet_stack, rack_row
from lalo.task.camera import HeadCamera, HeadCameraConfig
from lalo.task.depth_perception import DepthBoxEstimator, DepthBoxEstimatorConfig
from lalo.task.perception import box_pose_error

SUPPORT_X = 2.0  # the support stays here; the robot is moved to set the distance


@dataclasses.dataclass
class Cell:
    scene: str
    distance: float
    yaw_deg: float
    noise: float
    trials: int = 0
    visible: int = 0
    matched: int = 0
    false_pos: int = 0
    target_ok: int = 0
    t_err: list = dataclasses.field(default_factory=list)
    r_err: list = dataclasses.field(default_factory=list)
    seconds: float = 0.0


def _scene(kind: str, box: BoxConfig, cam: HeadCameraConfig):
    if kind == "rack":
        rack = RackConfig(pos=(SUPPORT_X, 0.0), shelf_height=0.8)
        poses = rack_row(rack, box, n=3, spacing=0.12)
        spec = build_box_scene(poses, box=box, racks=[rack], camera=cam)
        ref = poses[1][:3, 3]
    elif kind == "pallet":
        pal = PalletConfig(pos=(SUPPORT_X, 0.0))
        poses = pallet_stack(pal, box, rows=2, cols=2, layers=2)
        spec = build_box_scene(poses, box=box, pallets=[pal], camera=cam)
        ref = np.array([SUPPORT_X - box.size[0] / 2, 0.0, 0.0])
    else:
        raise ValueError(f"unknown scene {kind!r}; known: rack, pallet")
    model = spec.compile()
    return model, poses, ref


def _yaw(T: np.ndarray, yaw: float, dpos: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    out = T.copy()
    out[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + dpos
    return out


def _set_boxes(model, data, poses):
    for i, T in enumerate(poses):
        adr = model.joint(f"box_{i}_root").qposadr[0]
        data.qpos[adr:adr + 3] = T[:3, 3]
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, T[:3, :3].reshape(-1))
        data.qpos[adr + 3:adr + 7] = q


def evaluate(scenes=("rack", "pallet"), distances=(0.7, 1.0, 1.5, 2.0, 2.5), yaws_deg=(0.0, 20.0, 40.0),
             noises=(0.0, 0.002), trials: int = 3, width: int = 320, height: int = 240, seed: int = 0) -> list[Cell]:
    rng = np.random.default_rng(seed)
    box = BoxConfig()
    cells = []
    for noise in noises:
        cam_cfg = HeadCameraConfig(width=width, height=height, depth_noise_at_1m=noise)
        for kind in scenes:
            model, poses0, ref = _scene(kind, box, cam_cfg)
            data = mujoco.MjData(model)
            cam = HeadCamera(model, cam_cfg, seed=seed)
            seg = mujoco.Renderer(model, height, width)
            seg.enable_segmentation_rendering()
            geom_ids = [model.geom(n).id for n in box_names(model)]
            min_px = 100 * width * height / (320 * 240)
            est = DepthBoxEstimator(DepthBoxEstimatorConfig(target="nearest"))
            for d in distances:
                for yaw_deg in yaws_deg:
                    cell = Cell(kind, d, yaw_deg, noise)
                    for _ in range(trials):
                        mujoco.mj_resetDataKeyframe(model, data, model.key("default").id)
                        # the camera is 0.10 m ahead of the base: put it d metres (horizontally) from `ref`
                        data.qpos[0] = ref[0] - d - 0.10
                        data.qpos[1] = ref[1]
                        if kind == "rack":
                            poses = [_yaw(T, math.radians(yaw_deg + rng.uniform(-5, 5)),
                                          np.r_[rng.uniform(-0.03, 0.03, 2), 0.0]) for T in poses0]
                        else:  # a stack turns as a whole about its centre
                            yaw = math.radians(yaw_deg + rng.uniform(-5, 5))
                            shift = np.r_[rng.uniform(-0.03, 0.03, 2), 0.0]
                            c = np.array([SUPPORT_X, 0.0, 0.0])
                            R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                                          [0, 0, 1.0]])
                            poses = []
                            for T in poses0:
                                Tn = T.copy()
                                Tn[:3, :3] = R @ T[:3, :3]
                                Tn[:3, 3] = c + R @ (T[:3, 3] - c) + shift
                                poses.append(Tn)
                        _set_boxes(model, data, poses)
                        mujoco.mj_forward(model, data)
                        obs = cam.observe(data, ground_truth=poses, rgb=False)
                        seg.update_scene(data, camera=cam.cam_id)
                        ids = seg.render()[..., 0]
                        vis = [i for i, g in enumerate(geom_ids) if (ids == g).sum() >= min_px]
                        t0 = time.perf_counter()
                        dets = est.estimate(obs)
                        cell.seconds += time.perf_counter() - t0
                        cell.trials += 1
                        cell.visible += len(vis)
                        used = set()
                        for det in dets:
                            dist = [np.linalg.norm(det.T_world_box[:3, 3] - poses[i][:3, 3]) for i in vis]
                            j = int(np.argmin(dist)) if dist else -1
                            if j < 0 or dist[j] > 0.15 or vis[j] in used:
                                cell.false_pos += 1
                                continue
                            used.add(vis[j])
                            te, re = box_pose_error(det.T_world_box, poses[vis[j]], box.size, size_est=det.size)
                            cell.t_err.append(te)
                            cell.r_err.append(re)
                        cell.matched += len(used)
                        if vis and dets:
                            cam_pos = obs.T_world_camera[:3, 3]
                            nearest = min(vis, key=lambda i: np.linalg.norm(poses[i][:3, 3] - cam_pos))
                            cell.target_ok += int(np.linalg.norm(dets[0].T_world_box[:3, 3]
                                                                 - poses[nearest][:3, 3]) < 0.15)
                    cells.append(cell)
                    print(_row(cell), flush=True)
            seg.close()
            cam.close()
    return cells


def _row(c: Cell) -> str:
    t = np.array(c.t_err) * 1000
    r = np.array(c.r_err)
    f = (lambda a, q: f"{np.percentile(a, q):.1f}") if len(t) else (lambda a, q: "-")
    mean = (lambda a: f"{a.mean():.1f}") if len(t) else (lambda a: "-")
    rate = c.matched / c.visible if c.visible else float("nan")
    return (f"| {c.scene} | {c.distance:.1f} | {c.yaw_deg:.0f} | {c.noise * 1000:.0f} | {c.trials} | {c.visible} | "
            f"{rate:.2f} | {c.false_pos / c.trials:.2f} | {mean(t)} | {f(t, 95)} | {mean(r)} | {f(r, 95)} | "
            f"{c.target_ok}/{c.trials} | {1000 * c.seconds / c.trials:.0f} |")


HEADER = ("| scene | distance (m) | view yaw (deg) | depth noise @1 m (mm) | frames | visible boxes | detection rate | "
          "false pos / frame | trans err mean (mm) | trans err p95 (mm) | rot err mean (deg) | rot err p95 (deg) | "
          "nearest target right | ms / frame |\n|" + "---|" * 14)


def markdown(cells: list[Cell], command: str, width: int, height: int) -> str:
    t = np.concatenate([np.array(c.t_err) for c in cells]) * 1000 if cells else np.zeros(0)
    r = np.concatenate([np.array(c.r_err) for c in cells]) if cells else np.zeros(0)
    vis = sum(c.visible for c in cells)
    det = sum(c.matched for c in cells)
    tm = f"{t.mean():.1f} mm (p95 {np.percentile(t, 95):.1f})" if len(t) else "-"
    rm = f"{r.mean():.2f} deg (p95 {np.percentile(r, 95):.2f})" if len(r) else "-"
    lines = [f"Command: `{command}`  ",
             f"Date: {datetime.date.today().isoformat()}, {platform.processor() or platform.machine()} CPU, "
             f"mujoco {mujoco.__version__}, head camera {width} x {height}, fovy 58 deg.", "",
             HEADER, *[_row(c) for c in cells], "",
             f"Overall: detection rate {det / max(vis, 1):.3f} ({det}/{vis}), translation error mean {tm}, "
             f"rotation error mean {rm}."]
    return "\n".join(lines) + "\n"


def picture(path: str | Path, scene: str = "pallet", distance: float = 1.5, width: int = 320, height: int = 240,
            target: str = "topmost") -> Path:
    """PNG of one frame: RGB with the detections' wireframes (target red, others blue; the paper's Fig. of
    multi-box detection) next to the depth image."""
    from PIL import Image, ImageDraw

    box = BoxConfig()
    cam_cfg = HeadCameraConfig(width=width, height=height)
    model, _, ref = _scene(scene, box, cam_cfg)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("default").id)
    data.qpos[0] = ref[0] - distance - 0.10
    mujoco.mj_forward(model, data)
    with HeadCamera(model, cam_cfg) as cam:
        obs = cam.observe(data)
    dets = DepthBoxEstimator(DepthBoxEstimatorConfig(target=target)).estimate(obs)
    rgb = Image.fromarray(obs.rgb).resize((2 * width, 2 * height), Image.BILINEAR)
    draw = ImageDraw.Draw(rgb)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / 2
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    Tc = obs.T_world_camera
    for k, det in reversed(list(enumerate(dets))):
        pts = (corners * np.asarray(det.size)) @ det.T_world_box[:3, :3].T + det.T_world_box[:3, 3]
        pc = (pts - Tc[:3, 3]) @ Tc[:3, :3]
        uv = 2 * ((pc[:, :2] / pc[:, 2:]) * np.diag(obs.intrinsics)[:2] + obs.intrinsics[:2, 2]) + 0.5
        for i, j in edges:
            draw.line([tuple(uv[i]), tuple(uv[j])], fill=(230, 30, 30) if k == 0 else (40, 90, 255), width=2)
    d = obs.depth
    dimg = np.where(d > 0, 255 * (1 - np.clip(d / 4.0, 0, 1)), 0).astype(np.uint8)
    depth = Image.fromarray(dimg).convert("RGB").resize((2 * width, 2 * height), Image.NEAREST)
    out = Image.new("RGB", (4 * width, 2 * height))
    out.paste(rgb, (0, 0))
    out.paste(depth, (2 * width, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out.save(path)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lalo.task.perception_eval", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="write the Markdown table here")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="one distance, one yaw, no noise (a smoke run)")
    ap.add_argument("--distances", type=float, nargs="+", default=None, help="camera distances (m)")
    ap.add_argument("--yaws", type=float, nargs="+", default=None, help="view yaws (deg)")
    ap.add_argument("--noises", type=float, nargs="+", default=None, help="depth noise std at 1 m (m)")
    ap.add_argument("--picture", default=None, help="also save a PNG of one pallet frame with its detections")
    args = ap.parse_args(argv)
    if args.picture:
        print(f"wrote {picture(args.picture, width=args.width, height=args.height)}")
    kw = dict(distances=(1.5,), yaws_deg=(0.0,), noises=(0.0,)) if args.quick else {}
    for key, val in (("distances", args.distances), ("yaws_deg", args.yaws), ("noises", args.noises)):
        if val:
            kw[key] = tuple(val)
    print(HEADER)
    cells = evaluate(trials=args.trials, width=args.width, height=args.height, seed=args.seed, **kw)
    md = markdown(cells, "python -m lalo.task.perception_eval " + " ".join(argv if argv is not None else sys.argv[1:]),
                  args.width, args.height)
    print(md.splitlines()[-1])
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
