"""lalo-showcase (the README's main job): PD standing table, then the shipped policy walking every way and squatting."""
import pytest

from lalo.cli.showcase import main
from lalo.policies import default_policy


def test_showcase_runs_the_trained_policy(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy-duration", "12", "--no-render"]) == 0
    out = capsys.readouterr().out
    assert "0.891" in out and f"trained policy {default_policy().name}" in out
    assert "no fall in 12 s" in out
    rows = {line.split()[0]: [float(x) for x in line.split()[5:11]] for line in out.splitlines()
            if line.strip()[:1].isdigit() and " s (last " in line}  # "2-6 s (last 3 s)  vx* vy* wz*  vx vy wz ..."
    assert rows["2-6"][:3] == [0.8, 0.0, 0.0] and rows["2-6"][3] > 0.6     # forward (0.75 on 2026-12-25)
    assert rows["6-9"][:3] == [-0.4, 0.0, 0.0] and rows["6-9"][3] < -0.25  # backward (-0.33)
    assert rows["9-12"][:3] == [0.0, 0.3, 0.0] and rows["9-12"][4] > 0.15  # sideways (0.22)


def test_showcase_without_a_policy(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy", "", "--no-render"]) == 0
    assert "trained policy" not in capsys.readouterr().out


def test_showcase_with_a_missing_policy_fails(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy", str(tmp_path / "none"), "--no-render"]) == 1
    assert "no exported policy at" in capsys.readouterr().out


def test_showcase_renders_headless_without_mujoco_gl(tmp_path):
    """A fresh process with MUJOCO_GL unset and no display: mujoco picks GLFW at import, which cannot open a window;
    the showcase switches to EGL/OSMesa (``select_gl_backend``) and renders, where it used to abort in libc++."""
    import os
    import subprocess
    import sys

    from lalo.task.camera import select_gl_backend

    try:
        select_gl_backend()
    except RuntimeError as e:
        pytest.skip(f"no headless OpenGL: {e}")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    res = subprocess.run([sys.executable, "-m", "lalo.cli.showcase", "--out", str(tmp_path), "--heights", "0.891",
                          "--policy", ""], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert f"rendered {tmp_path / 'robot.png'}" in res.stdout and (tmp_path / "robot.png").stat().st_size > 1000
