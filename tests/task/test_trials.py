"""Trial sampling and the report summary (no simulation)."""
import numpy as np
import pytest

from lalo.task.episode import EpisodeResult
from lalo.task.scene import TrialConfig
from lalo.task.trials import sample_trials, summarize, write_report


def _result(success, scenario="pallet", reason="", place=(0.05,), cycle=(30.0,), fell=False, drops=0):
    return EpisodeResult(scenario=scenario, success=success, reason=reason, cycles_done=len(place), cycles=2,
                         cycle_times=list(cycle), fell=fell, drops=drops, placement_error=list(place),
                         placement_yaw_error_deg=[1.0] * len(place), pose_error=[0.01], pose_yaw_error_deg=[1.0],
                         estimate_error=[0.004, 0.006], estimate_rot_error_deg=[0.5], frames=10,
                         height_error={"walk": 0.002, "pick": 0.004}, duration=60.0, transitions=[],
                         trial=TrialConfig(scenario=scenario))


def test_sampled_trials_cover_the_ranges_and_are_reproducible():
    a = sample_trials("rack", 200, seed=3)
    b = sample_trials("rack", 200, seed=3)
    assert a == b
    m = np.array([t.box_mass for t in a])
    assert 2.0 <= m.min() < 3.0 and 9.0 < m.max() <= 10.0
    assert all(0.70 <= t.rack_height <= 0.90 and abs(t.box_yaw_deg) <= 10.0 for t in a)
    assert len({t.seed for t in a}) == 200


def test_summary_counts_success_failures_and_means(tmp_path):
    rs = [_result(True), _result(True, place=(0.03, 0.07)),
          _result(False, reason="robot fell", fell=True, place=()), _result(False, reason="place refused: slot 0: x")]
    s = summarize(rs)["pallet"]
    assert s["trials"] == 4 and s["success_rate"] == pytest.approx(0.5)
    assert s["falls"] == 1 and s["failures"] == {"robot fell": 1, "place refused": 1}
    assert s["placement_error_m"] == pytest.approx(np.mean([0.05, 0.03, 0.07, 0.05]))
    assert s["estimate_error_m"] == pytest.approx(0.005) and s["estimate_rot_error_deg"] == pytest.approx(0.5)
    out = write_report(rs, tmp_path / "r.json")
    assert (tmp_path / "r.json").is_file() and out == summarize(rs)


def test_success_by_mass_and_markdown_report(tmp_path):
    import dataclasses

    from lalo.task.trials import write_markdown

    def with_mass(r, m):
        return dataclasses.replace(r, trial=dataclasses.replace(r.trial, box_mass=m))

    rs = [with_mass(_result(True), 2.5), with_mass(_result(False, reason="pick refused: wrist"), 9.0),
          with_mass(_result(True), 10.0), with_mass(_result(True), 4.0)]
    s = summarize(rs)["pallet"]
    assert s["success_by_mass"] == {"2-4 kg": {"trials": 1, "success_rate": 1.0},       # [2, 4): 4 kg is in 4-6
                                    "4-6 kg": {"trials": 1, "success_rate": 1.0},
                                    "8-10 kg": {"trials": 2, "success_rate": 0.5}}      # [8, 10]
    write_markdown(summarize(rs), tmp_path / "r.md", notes=["4 trials"])
    md = (tmp_path / "r.md").read_text()
    assert "| pallet | 4 | 75 % | 1.00 | 30.0 | 0 | 0 | 5.0 | 1.0 / 1.0 | 0.5 / 0.5 | 0.2 / 0.4 / - |" in md
    assert "| 8-10 kg | 2 | 50 % |" in md and "| pick refused | 1 |" in md and md.startswith("# Box-handling trials")


def test_report_indices_are_written_in_index_order_and_read_back(tmp_path):
    """``write_report(..., indices=)``: each trial carries its 1-based ``index``, the trials in index order; a
    report without indices reads as the prefix 1, 2, ...; repeated indices are refused."""
    import json

    from lalo.task.trials import load_report

    rs = [_result(True, reason="a"), _result(False, reason="b"), _result(True, reason="c")]
    write_report(rs, tmp_path / "r.json", planned=3, indices=[7, 2, 30])
    rec = load_report(tmp_path / "r.json")
    assert rec["indices"] == [2, 7, 30] and [r.reason for r in rec["results"]] == ["b", "a", "c"]
    assert [t["index"] for t in json.loads((tmp_path / "r.json").read_text())["trials"]] == [2, 7, 30]
    write_report(rs, tmp_path / "old.json")
    assert load_report(tmp_path / "old.json")["indices"] == [1, 2, 3]
    with pytest.raises(ValueError, match="repeated trial indices"):
        write_report(rs, tmp_path / "bad.json", indices=[1, 1, 2])
    rec = json.loads((tmp_path / "r.json").read_text())
    rec["trials"][1]["index"] = 2
    (tmp_path / "r.json").write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="not distinct 1-based integers"):
        load_report(tmp_path / "r.json")


def test_parallel_trials_refuse_an_estimator_that_cannot_reach_the_workers():
    from lalo.task.trials import run_trials

    with pytest.raises(ValueError, match="must pickle to reach the worker processes"):
        run_trials("unused", [TrialConfig(scenario="pallet")], lambda trial: None, jobs=2)


def test_metrics_line_shortens_a_long_refusal_and_the_record_keeps_it():
    cands = [f"pitch {p} deg, grasp: left_wrist_pitch needs {6 + p / 100:.1f} Nm" for p in range(0, 90, 5)]
    reason = "pick refused: pick of the box at [0.41, -0.05, -0.01] (pelvis frame): " + " | ".join(cands)
    r = _result(False, reason=reason)
    line = r.metrics_line(max_reason=200)
    shown = line.split('reason="')[1].rstrip('"')
    assert len(shown) < 200 + 60 and shown.startswith(reason[:150])
    kept = shown.split(" | ... ")[0].split(" | ")
    assert f"| ... {len(cands) - len(kept)} more (the JSON record has the whole reason)" in shown
    assert r.to_json()["reason"] == reason
    assert _result(False, reason="robot fell").metrics_line().endswith('reason="robot fell"')


def test_a_gz_record_is_written_and_read_gzipped(tmp_path):
    import gzip
    import json

    from lalo.task.trials import load_report

    rs = [_result(True), _result(False, reason="robot fell", fell=True, place=())]
    write_report(rs, tmp_path / "r.json.gz", indices=[4, 9])
    rec = json.loads(gzip.decompress((tmp_path / "r.json.gz").read_bytes()))
    assert [t["index"] for t in rec["trials"]] == [4, 9]
    back = load_report(tmp_path / "r.json.gz")
    assert back["indices"] == [4, 9] and back["results"][1].reason == "robot fell"
    (tmp_path / "bad.json.gz").write_bytes(b"not gzip")
    with pytest.raises(ValueError, match="cannot read the trials report"):
        load_report(tmp_path / "bad.json.gz")
    raw = bytearray((tmp_path / "r.json.gz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF   # corrupt deflate data: zlib.error, not OSError
    (tmp_path / "bad2.json.gz").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="cannot read the trials report"):
        load_report(tmp_path / "bad2.json.gz")


def test_a_worker_ends_when_its_run_is_killed(tmp_path):
    """``--jobs N``: a run killed by SIGKILL (or SIGTERM, which Python does not turn into an exception) takes its
    worker processes with it within about a second, instead of leaving them running trials for nobody."""
    import os
    import signal
    import subprocess
    import sys
    import time

    pid_file, script = tmp_path / "worker.pid", tmp_path / "run.py"
    script.write_text(f"""
import multiprocessing, os, time
from concurrent.futures import ProcessPoolExecutor
from lalo.task.trials import _worker_init

def work(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(),))
    pool.submit(work, {str(pid_file)!r})
    time.sleep(120)
""")
    parent = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.time() + 60
        while not (pid_file.exists() and pid_file.read_text()) and time.time() < deadline:
            time.sleep(0.2)
        worker = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.time() + 10
        while time.time() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                break
            time.sleep(0.2)
        else:
            os.kill(worker, signal.SIGKILL)
            raise AssertionError("the worker outlived its killed parent by 10 s")
    finally:
        if parent.poll() is None:
            parent.kill()
