"""lalo as an installed package (issue 21 item 4): the wheel carries conf/, robots/ and policies/ as package
data, and the console scripts work from an empty folder in a fresh virtual environment.

Select with ``pytest -m install``. The wheel is built without dependencies and installed into a temporary venv;
the venv sees this interpreter's site-packages (torch, MuJoCo, ...) through a ``.pth`` file, so nothing is
downloaded, but ``lalo`` itself comes only from the wheel (no PYTHONPATH, no checkout on the path).
"""
from __future__ import annotations

import glob
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.install
REPO = Path(__file__).resolve().parents[2]
DATA = ("conf", "robots", "policies")
DATA_SUFFIXES = (".yaml", ".md", ".xml", ".py", ".json", ".pt", ".onnx")


def _data_files() -> set[str]:
    """The checkout's data files, as paths inside the wheel (``lalo/data/<folder>/...``)."""
    out = set()
    for folder in DATA:
        for p in (REPO / folder).rglob("*"):
            if p.is_file() and p.suffix in DATA_SUFFIXES and "__pycache__" not in p.parts:
                out.add(f"lalo/data/{p.relative_to(REPO).as_posix()}")
    return out


def _build_isolation_flag() -> list[str]:
    """Build with this interpreter's setuptools when it is new enough (no download), else in isolation."""
    try:
        import setuptools

        return ["--no-build-isolation"] if int(setuptools.__version__.split(".")[0]) >= 77 else []
    except ImportError:
        return []


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel --no-deps`` of a copy of the checkout (the checkout gets no build/ or egg-info)."""
    src = tmp_path_factory.mktemp("src")
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("src", *DATA):
        shutil.copytree(REPO / name, src / name, symlinks=True, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *_build_isolation_flag(), "-q", "-w", str(out),
                    str(src)], check=True, timeout=300)
    (whl,) = out.glob("lalo-*.whl")
    return whl


def test_wheel_carries_every_config_robot_and_policy_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = _data_files() - names
    assert not missing, f"package data missing from the wheel: {sorted(missing)}"
    for must in ("lalo/data/conf/config.yaml", "lalo/data/conf/recipe/omni.yaml",
                 "lalo/data/conf/hydra/launcher/slurm.yaml", "lalo/data/conf/experiment/smoke.yaml",
                 "lalo/data/robots/tiangong2pro/robot.xml", "lalo/paths.py"):
        assert must in names
    assert any(n.startswith("lalo/data/policies/") and n.endswith("/policy.pt") for n in names)


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh venv with the wheel installed (not editable); dependencies from this interpreter's site-packages."""
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(root)], check=True, timeout=300)
    py = root / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    parents = [p for p in site.getsitepackages() if os.path.isdir(p)]
    (Path(purelib) / "_lalo_test_deps.pth").write_text(
        "import site; " + "; ".join(f"site.addsitedir({p!r})" for p in parents) + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True, timeout=300)
    return root


def _run(venv: Path, cwd: Path, *cmd: str, timeout: int = 400) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.setdefault("MUJOCO_GL", "egl")
    exe = str(venv / "bin" / cmd[0]) if (venv / "bin" / cmd[0]).exists() else cmd[0]
    r = subprocess.run([exe, *cmd[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout + r.stderr


def test_console_scripts_run_from_an_empty_folder(venv, tmp_path):
    work = tmp_path / "empty"
    work.mkdir()
    where = _run(venv, work, "python", "-c", "import lalo, lalo.paths as p; print(lalo.__file__); print(p.conf_dir()); "
                 "print(p.robots_dir()); print(p.policies_dir())").split()
    assert all(w.startswith(str(venv)) for w in where[-4:]), f"lalo not loaded from the wheel: {where}"
    _run(venv, work, "lalo-train", "experiment=smoke", "num_envs=2")
    (policy_json,) = glob.glob(str(work / "runs" / "*" / "exported" / "policy.json"))
    assert '"armature"' in Path(policy_json).read_text()
    _run(venv, work, "lalo-eval", "default", "--num-envs", "4", "--duration", "1", "--device", "cpu")
    assert glob.glob(str(work / "outputs" / "eval" / "*" / "eval.json"))
