"""Fault tests (issue 19, item 5): a ``kill -9`` leaves nothing half-done that looks whole.

A subprocess builds a real 1-world LaloEnv and LaloRunner and is killed with SIGKILL while it writes: in the
middle of a checkpoint's bytes (the save is made to stop there and signal), and after ``policy.pt`` but before
``policy.onnx`` / ``policy.json`` of an export. The next start / export cleans up what the kill left.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import lalo
from lalo.cli.train import resolve_checkpoint
from lalo.learning.export import export_policy, load_exported_policy
from lalo.learning.runner import LaloRunner, default_train_cfg

pytestmark = [pytest.mark.filterwarnings("ignore:.*torch.jit.* is deprecated:DeprecationWarning"),
              pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning")]

CHILD_SETUP = """
import pathlib, sys, time, torch, lalo
from lalo.learning.runner import LaloRunner, default_train_cfg
torch.set_num_threads(1)
target, ready = sys.argv[1], pathlib.Path(sys.argv[2])
env = lalo.make_env(sim={"num_worlds": 1, "device": "cpu"}, seed=0)
cfg = default_train_cfg(num_steps_per_env=4, save_interval=1, num_mini_batches=1, console="none")
"""
KILLED_MID_SAVE = CHILD_SETUP + """
runner = LaloRunner(env, cfg, log_dir=target)
real_save = torch.save
def save_half_then_wait(obj, f):  # write half the checkpoint's bytes, then wait for the kill
    import io
    buf = io.BytesIO(); real_save(obj, buf); data = buf.getvalue()
    f.write(data[: len(data) // 2]); f.flush()
    ready.write_text(str(len(data))); time.sleep(600)
torch.save = save_half_then_wait
runner.learn(1)
"""
KILLED_MID_EXPORT = CHILD_SETUP + """
import lalo.learning.export as export
runner = LaloRunner(env, cfg, log_dir=None)
def wait_after_policy_pt(*args, **kwargs):  # policy.pt is written; wait for the kill before policy.onnx
    ready.write_text("policy.pt written"); time.sleep(600)
export._save_onnx = wait_after_policy_pt
export.export_policy(runner, target, metadata=env.metadata())
"""


def kill_when_ready(code: str, target: Path, tmp_path: Path) -> int:
    """Start ``code`` in a subprocess, SIGKILL it once it signals ``ready``; returns its pid."""
    ready = tmp_path / "ready"
    child = subprocess.Popen([sys.executable, "-c", code, str(target), str(ready)],
                             env={**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"},
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not ready.exists():
        if child.poll() is not None:
            raise AssertionError(f"the child ended before the kill:\n{child.stderr.read()[-3000:]}")
        assert time.time() < deadline, "the child never reached the write"
        time.sleep(0.1)
    os.kill(child.pid, signal.SIGKILL)
    assert child.wait(timeout=30) == -signal.SIGKILL
    child.stderr.close()
    return child.pid


@pytest.fixture(scope="module")
def runner():
    torch.set_num_threads(1)
    env = lalo.make_env(sim={"num_worlds": 1, "device": "cpu"}, seed=0)
    return LaloRunner(env, default_train_cfg(num_steps_per_env=4, save_interval=1, num_mini_batches=1, console="none"))


def test_kill_during_a_checkpoint_save(tmp_path):
    run = tmp_path / "run"
    pid = kill_when_ready(KILLED_MID_SAVE, run, tmp_path)
    assert not (run / "model_0.pt").exists(), "a half-written checkpoint carries a checkpoint's name"
    stale = run / f".model_0.pt.tmp.{pid}"
    assert stale.is_file() and 0 < stale.stat().st_size < int((tmp_path / "ready").read_text())
    with pytest.raises(FileNotFoundError, match="no model_"):
        resolve_checkpoint(str(run))
    # the next start in that directory removes the killed save's temporary file
    env = lalo.make_env(sim={"num_worlds": 1, "device": "cpu"}, seed=0)
    with pytest.warns(UserWarning, match="killed checkpoint save"):
        LaloRunner(env, default_train_cfg(num_steps_per_env=4, console="none"), log_dir=str(run))
    assert not stale.exists()


def test_kill_during_a_first_export(tmp_path, runner):
    out = tmp_path / "exported"
    pid = kill_when_ready(KILLED_MID_EXPORT, out, tmp_path)
    assert not out.exists(), "a killed export left a folder that looks like an export"
    hidden = tmp_path / f".exported.tmp.{pid}"
    assert (hidden / "policy.pt").is_file() and not (hidden / "policy.json").exists()
    # the next export removes the killed one's folder and writes a whole export
    with pytest.warns(UserWarning, match="killed export"):
        export_policy(runner, out, metadata=runner.env.metadata())
    assert not hidden.exists()
    assert sorted(p.name for p in out.iterdir()) == ["policy.json", "policy.onnx", "policy.pt"]
    load_exported_policy(out)


def test_kill_during_a_re_export_keeps_the_previous_export_whole(tmp_path, smoke_run):
    out = tmp_path / "exported"
    shutil.copytree(smoke_run / "exported", out)
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    kill_when_ready(KILLED_MID_EXPORT, out, tmp_path)
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    assert after == before, "a killed re-export changed the previous export"


def test_an_export_never_replaces_a_folder_that_is_not_an_export(tmp_path, runner):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "README.md").write_text("mine")
    with pytest.raises(FileExistsError, match="not an export folder"):
        export_policy(runner, tmp_path / "notes", metadata=runner.env.metadata())
    assert (tmp_path / "notes" / "README.md").read_text() == "mine"
