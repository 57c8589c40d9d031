"""Fault test (issue 19, item 2): resuming never rewrites a run's record, and "newest" is along the resumed branch.

Runs the real ``lalo-train`` (Hydra app, subprocess) as the docs show: a first run into ``hydra.run.dir=D``, then
``resume=D/model_0.pt hydra.run.dir=D`` (abandoning model_1/model_2 of the first branch).
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lalo.cli.train import resolve_checkpoint
from lalo.learning.run_record import LEDGER, RunDirectoryError, append_save, append_start, newest_checkpoint

SMOKE = ["experiment=smoke", "num_envs=2", "export=false", "console=none"]


def lalo_train(*overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "lalo.cli.train", *SMOKE, *overrides], env=env,
                          capture_output=True, text=True, timeout=300)


def digests(run: Path) -> dict[str, str]:
    files = [run / "config.yaml", *sorted((run / ".hydra").iterdir())]
    return {str(f.relative_to(run)): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("record") / "run"
    first = lalo_train("max_iterations=3", f"hydra.run.dir={run}")
    assert first.returncode == 0, first.stderr[-3000:]
    before = digests(run)
    second = lalo_train("max_iterations=1", f"hydra.run.dir={run}", f"resume={run / 'model_0.pt'}")
    assert second.returncode == 0, second.stderr[-3000:]
    return run, before


def test_resume_into_the_same_directory_keeps_the_original_record(resumed_run):
    run, before = resumed_run
    assert digests(run) == before, "the first run's config.yaml / .hydra/ changed"
    # the resumed segment's own config, beside it
    overrides = (run / ".hydra.resume1" / "overrides.yaml").read_text()
    assert "resume=" in overrides and "max_iterations=1" in overrides
    assert "max_iterations: 1" in (run / "config.resume1.yaml").read_text()
    # every start is in chunks.jsonl; launch.json and summary.json are the directory's latest state
    starts = [json.loads(line) for line in (run / "chunks.jsonl").read_text().splitlines()]
    assert [(c["segment"], c["resume"]) for c in starts] == [(0, None), (1, str(run / "model_0.pt"))]
    assert json.loads((run / "launch.json").read_text())["segment"] == 1
    assert json.loads((run / "summary.json").read_text())["last_iteration"] == 1


def test_newest_checkpoint_is_the_newest_along_the_resumed_branch(resumed_run):
    run, _ = resumed_run
    assert (run / "model_2.pt").is_file()  # the abandoned branch holds the highest iteration number
    newest = resolve_checkpoint(str(run))
    assert Path(newest) == run / "model_1.1.pt"
    assert torch.load(newest, weights_only=False)["iter"] == 1


def test_a_new_run_into_a_directory_with_a_record_is_refused(resumed_run):
    run, _ = resumed_run
    names = sorted(p.name for p in run.iterdir())
    out = lalo_train("max_iterations=1", f"hydra.run.dir={run}")
    assert out.returncode != 0 and "RunDirectoryError" in out.stderr and "already holds a run" in out.stderr
    assert "pass resume=" in out.stderr
    assert sorted(p.name for p in run.iterdir()) == names, "the refused launch left files behind"


def test_a_segment_killed_before_its_first_save_resumes_from_its_parent(tmp_path):
    for i in (0, 1, 2):
        (tmp_path / f"model_{i}.pt").write_bytes(b"x")
    append_start(str(tmp_path), 0, None)
    for i in (0, 1, 2):
        append_save(str(tmp_path), str(tmp_path / f"model_{i}.pt"), i)
    append_start(str(tmp_path), 1, str(tmp_path / "model_0.pt"))  # resumed, then killed before any save
    with open(tmp_path / LEDGER, "a") as f:
        f.write('{"event": "save", "iter')  # a line cut by the kill
    assert newest_checkpoint(str(tmp_path)) == str(tmp_path / "model_0.pt")


def test_a_corrupt_ledger_is_named(tmp_path):
    (tmp_path / LEDGER).write_text('not json\n{"event": "start", "segment": 0, "parent": null}\n')
    with pytest.raises(RunDirectoryError, match="line 1 is not JSON"):
        resolve_checkpoint(str(tmp_path))


def test_a_missing_newest_checkpoint_is_named(tmp_path):
    append_save(str(tmp_path), str(tmp_path / "model_7.pt"), 7)
    (tmp_path / "model_3.pt").write_bytes(b"x")  # an older one exists, but the newest along the branch is gone
    with pytest.raises(FileNotFoundError, match="model_7.pt, is missing"):
        resolve_checkpoint(str(tmp_path))


def test_a_launch_that_failed_its_checks_leaves_the_directory_free(tmp_path):
    run = tmp_path / "run"
    bad = lalo_train("max_iterations=0", f"hydra.run.dir={run}")
    assert bad.returncode != 0 and "max_iterations" in bad.stderr
    assert not (run / "config.yaml").exists()
    from lalo.learning.run_record import claim_segment

    assert claim_segment(str(run)) == (0, False)  # the next launch there is a new run, not refused
