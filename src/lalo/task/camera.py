"""The head-mounted depth + RGB camera (paper §IV-A: "a head-mounted depth camera"), rendered by MuJoCo.

Usage::

    spec = load_robot("tiangong2pro").spec("flat")
    add_head_camera(spec)                      # a camera named "head_depth" on torso_link
    model = spec.compile(); data = mujoco.MjData(model)
    cam = HeadCamera(model)                    # mujoco.Renderer, headless (EGL, else OSMesa)
    obs = cam.observe(data)                    # CameraObservation: depth [m], rgb, K, T_world_camera

The camera frame of :class:`~lalo.task.perception.CameraObservation` is OpenCV's (x right, y down,
z forward); MuJoCo's camera looks along its -z with y up, so ``T_world_camera = T_world_mjcam @
diag(1, -1, -1, 1)``. ``depth`` is the planar depth (along the optical axis) of every pixel, 0 where
there is no return (nearer than ``min_range``, farther than ``max_range``, or the sky).
"""
from __future__ import annotations

import dataclasses
import math
import os

import mujoco
import numpy as np

from lalo.task.perception import CameraObservation

__all__ = ["HeadCameraConfig", "add_head_camera", "intrinsics", "HeadCamera", "select_gl_backend"]

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class HeadCameraConfig:
    """Mount and optics of the head camera (defaults: a RealSense-D435-like depth camera at 320x240).

    The camera sits on the face of the head sphere of ``torso_link`` (robot.xml: sphere r = 0.09 m at
    z = 0.65 m, ~1.54 m above the floor at the default pose) and looks forward, pitched down by
    ``pitch_deg``. ``fovy_deg`` = 58 gives a 73 deg horizontal field of view at 4:3.
    """

    name: str = "head_depth"
    body: str = "torso_link"
    pos: tuple[float, float, float] = (0.10, 0.0, 0.65)
    pitch_deg: float = 35.0           # downward tilt of the optical axis
    width: int = 320
    height: int = 240
    fovy_deg: float = 58.0
    min_range: float = 0.2            # m; nearer returns are dropped (0)
    max_range: float = 6.0            # m; farther returns are dropped (0)
    depth_noise_at_1m: float = 0.0    # std (m) of Gaussian depth noise at 1 m, growing as z^2 (stereo)

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera image {self.width}x{self.height} is too small (>= 8x8)")
        if not 10.0 <= self.fovy_deg <= 150.0:
            raise ValueError(f"fovy_deg={self.fovy_deg} outside [10, 150]")
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.depth_noise_at_1m < 0:
            raise ValueError(f"depth_noise_at_1m={self.depth_noise_at_1m} < 0")


def add_head_camera(spec: mujoco.MjSpec, cfg: HeadCameraConfig = HeadCameraConfig()) -> str:
    """Add the head camera to ``spec`` (on ``cfg.body``) and make the offscreen buffer large enough.

    Returns the camera name."""
    body = spec.body(cfg.body)
    if body is None:
        raise KeyError(f"camera body {cfg.body!r} not in the spec")
    p = math.radians(cfg.pitch_deg)
    cam = body.add_camera()
    cam.name = cfg.name
    cam.pos = list(cfg.pos)
    # MuJoCo camera: x right (= -y of the body), y up in the image; it looks along -z = (cos p, 0, -sin p)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [0.0, -1.0, 0.0, math.sin(p), 0.0, math.cos(p)]
    cam.fovy = cfg.fovy_deg
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, cfg.width)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, cfg.height)
    return cfg.name


def intrinsics(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """Pinhole K of a MuJoCo camera (square pixels; pixel centres at integer coordinates)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def select_gl_backend() -> str:
    """Make ``mujoco.Renderer`` headless: keep ``MUJOCO_GL`` if set, else EGL, else OSMesa.

    mujoco reads ``MUJOCO_GL`` when first imported; when it picked none (or a windowed one without a
    display) this switches its GL context class before the first renderer is made. On the project's
    CPU machine EGL (Mesa llvmpipe) works; OSMesa's library is not installed there. Returns the backend."""
    from mujoco.rendering.classic import gl_context

    want = os.environ.get("MUJOCO_GL", "").lower().strip()
    if not want and os.environ.get("DISPLAY"):
        return getattr(gl_context, "_MUJOCO_GL", "") or "glfw"
    candidates = [want] if want in ("egl", "osmesa") else ["egl", "osmesa"]
    errors = []
    for name in candidates:
        if getattr(gl_context, "_MUJOCO_GL", None) == name:
            return name
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            else:
                from mujoco.osmesa import GLContext
            GLContext(8, 8).free()
        except Exception as e:  # depends on the platform's GL libraries
            errors.append(f"{name}: {type(e).__name__}: {e}")
            continue
        gl_context.GLContext = GLContext
        gl_context._MUJOCO_GL = name
        return name
    if want and want not in ("egl", "osmesa"):
        return want
    raise RuntimeError("no headless OpenGL backend for mujoco.Renderer (" + "; ".join(errors)
                       + "); install libegl1 (EGL) or libosmesa6 (OSMesa)")


class HeadCamera:
    """Renders :class:`CameraObservation` frames of one MuJoCo camera (RGB + planar depth)."""

    def __init__(self, model: mujoco.MjModel, cfg: HeadCameraConfig = HeadCameraConfig(), seed: int = 0):
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.name)
        if cam_id < 0:
            raise KeyError(f"camera {cfg.name!r} not in the model; add it with add_head_camera(spec, cfg)")
        if abs(model.cam_fovy[cam_id] - cfg.fovy_deg) > 1e-6:
            raise ValueError(f"camera {cfg.name!r} has fovy {model.cam_fovy[cam_id]} but cfg says {cfg.fovy_deg}")
        self.cfg = cfg
        self.model = model
        self.cam_id = cam_id
        self.K = intrinsics(cfg.width, cfg.height, cfg.fovy_deg)
        self.backend = select_gl_backend()
        self._rgb = mujoco.Renderer(model, cfg.height, cfg.width)
        self._depth = mujoco.Renderer(model, cfg.height, cfg.width)
        self._depth.enable_depth_rendering()
        self._rng = np.random.default_rng(seed)

    def pose(self, data: mujoco.MjData) -> np.ndarray:
        """T_world_camera (OpenCV axes) at the state of ``data`` (after mj_forward / mj_step)."""
        T = np.eye(4)
        T[:3, :3] = data.cam_xmat[self.cam_id].reshape(3, 3) @ _MJ_TO_CV
        T[:3, 3] = data.cam_xpos[self.cam_id]
        return T

    def render_depth(self, data: mujoco.MjData) -> np.ndarray:
        """Planar depth [H, W] in metres, 0 = no return, with the configured noise."""
        self._depth.update_scene(data, camera=self.cam_id)
        z = self._depth.render().astype(np.float64)
        if self.cfg.depth_noise_at_1m > 0:
            z = z + self._rng.normal(size=z.shape) * self.cfg.depth_noise_at_1m * z**2
        z[(z < self.cfg.min_range) | (z > self.cfg.max_range) | ~np.isfinite(z)] = 0.0
        return z

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        self._rgb.update_scene(data, camera=self.cam_id)
        return self._rgb.render().copy()

    def observe(self, data: mujoco.MjData, ground_truth: list[np.ndarray] | None = None,
                rgb: bool = True) -> CameraObservation:
        """One frame at ``data.time``; ``ground_truth`` (box poses) is passed through for reference estimators."""
        return CameraObservation(time=float(data.time), T_world_camera=self.pose(data), intrinsics=self.K.copy(),
                                 depth=self.render_depth(data), rgb=self.render_rgb(data) if rgb else None,
                                 ground_truth=ground_truth)

    def close(self) -> None:
        self._rgb.close()
        self._depth.close()

    def __enter__(self) -> "HeadCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
