"""Offscreen rendering of the MuJoCo C loop (``lalo-play``, the showcase, the task episodes)."""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

__all__ = ["make_renderer", "render_frame", "save_frames"]


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """``mujoco.Renderer``, headless when there is no display.

    mujoco picks its GL backend from ``MUJOCO_GL`` when it is first imported (``import lalo`` already
    imports it). If the backend wanted now (``MUJOCO_GL``, else EGL without a display) differs from the
    one picked then, switch to it before the context is created.
    """
    from mujoco.rendering.classic import gl_context

    want = os.environ.get("MUJOCO_GL", "").lower().strip() or ("" if os.environ.get("DISPLAY") else "egl")
    picked = getattr(gl_context, "_MUJOCO_GL", None)
    if want in ("egl", "osmesa") and picked != want:
        try:
            if want == "egl":
                from mujoco.egl import GLContext
            else:
                from mujoco.osmesa import GLContext
            gl_context.GLContext = GLContext
            gl_context._MUJOCO_GL = want
        except Exception:  # pragma: no cover - depends on the platform
            pass
    return mujoco.Renderer(model, height, width)


def render_frame(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str, shadows: bool) -> np.ndarray:
    renderer.update_scene(data, camera=camera)
    if not shadows:  # shadows and reflections are ~3/4 of the time of a software (CPU) render
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    return renderer.render().copy()


def save_frames(frames: Sequence[np.ndarray], out_dir: str | os.PathLike, png: bool = True, gif: bool = False,
                frame_dt: float = 0.04, gif_name: str = "play.gif") -> dict[str, Any]:
    """Write ``frame_00000.png``... and/or an animated GIF (``frame_dt`` s per frame) into ``out_dir``."""
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Any] = {"pngs": []}
    images = [Image.fromarray(f) for f in frames]
    if png:
        for i, im in enumerate(images):
            p = out / f"frame_{i:05d}.png"
            im.save(p)
            written["pngs"].append(str(p))
    if gif and images:
        p = out / gif_name
        images[0].save(p, save_all=True, append_images=images[1:], duration=max(int(round(frame_dt * 1e3)), 20),
                       loop=0)
        written["gif"] = str(p)
    return written
