"""lalo-task: scenario (b) with one box from the command line, with its video and metrics line; the
--perception option (depth by default, truth with its noise options)."""
import json

import pytest

import lalo.task.episode as episode_mod
from lalo.cli.task import main, make_estimator
from lalo.task.depth_perception import DepthBoxEstimator
from lalo.task.perception import GroundTruthBoxEstimator
from lalo.task.scene import TrialConfig


def test_lalo_task_pallet_one_box_writes_video_and_metrics(tmp_path, capsys):
    rc = main(["pallet", "--boxes", "1", "--out", str(tmp_path), "--max-time", "45", "--video-size", "160", "120",
               "--perception", "truth", "--pos-noise", "0.005", "--yaw-noise", "1"])
    out = capsys.readouterr().out
    line = next(s for s in out.splitlines() if s.startswith("scenario=pallet"))
    assert rc == 0, out
    assert "success=1" in line and "cycles=1/1" in line and "falls=0" in line
    assert "perception truth (GroundTruthBoxEstimator: 0.5 cm, 1.0 deg" in out
    video = next(tmp_path.glob("pallet.*"))
    assert video.suffix in (".mp4", ".gif") and video.stat().st_size > 1000
    res = json.loads((tmp_path / "pallet.json").read_text())
    assert res["success"] and res["trial"]["scenario"] == "pallet"
    assert res["frames"] > 0 and 0.0 < max(res["estimate_error"]) < 0.05  # the noise shows in the used estimates


class _FakeEpisode:
    """Stands in for TaskEpisode to check what the CLI builds (no simulation)."""

    made: list = []

    def __init__(self, policy, trial, estimator, **kw):
        _FakeEpisode.made.append((trial, estimator, kw))

    def run(self, **kw):
        trial = _FakeEpisode.made[-1][0]
        return episode_mod.EpisodeResult(
            scenario=trial.scenario, success=True, reason="", cycles_done=1, cycles=1, cycle_times=[30.0], fell=False,
            drops=0, placement_error=[0.02], placement_yaw_error_deg=[1.0], pose_error=[0.01],
            pose_yaw_error_deg=[1.0], estimate_error=[0.003], estimate_rot_error_deg=[0.2], frames=12,
            height_error={}, duration=30.0, transitions=[], trial=trial)


def test_perception_option_picks_the_estimator_and_camera(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(episode_mod, "TaskEpisode", _FakeEpisode)
    _FakeEpisode.made.clear()
    assert main(["pallet", "--no-video", "--out", str(tmp_path)]) == 0
    trial, est, kw = _FakeEpisode.made[-1]
    assert isinstance(est, DepthBoxEstimator) and est.cfg.track and est.cfg.target == "topmost"
    assert kw["camera"] is episode_mod.TASK_HEAD_CAMERA and kw["perception_period"] == pytest.approx(0.25)
    assert "est_err_cm/deg=0.3/0.2 frames=12" in capsys.readouterr().out

    assert main(["rack", "--no-video", "--out", str(tmp_path), "--perception", "truth", "--pos-noise", "0.01",
                 "--yaw-noise", "2", "--latency", "0.1", "--dropout", "0.2", "--perception-hz", "5"]) == 0
    trial, est, kw = _FakeEpisode.made[-1]
    assert isinstance(est, GroundTruthBoxEstimator) and kw["camera"] is None
    assert kw["perception_period"] == pytest.approx(0.2)
    c = est.cfg
    assert (c.translation_std, c.rotation_std_deg, c.latency, c.dropout, c.target) == (0.01, 2.0, 0.1, 0.2, "nearest")


def test_bad_perception_options_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["pallet", "--perception", "lidar", "--out", str(tmp_path)])
    assert "invalid choice: 'lidar'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="perception-hz must be > 0"):
        main(["pallet", "--perception-hz", "0", "--no-video", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="--perception must be"):
        make_estimator(TrialConfig(), "lidar")


def test_lalo_task_trials_batched_writes_json_and_markdown(tmp_path, capsys):
    assert main(["trials", "pallet", "-n", "2", "--batched", "--max-time", "0.2", "--boxes", "1",
                 "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "trials_pallet.json").read_text())
    assert rep["summary"]["pallet"]["trials"] == 2 and len(rep["trials"]) == 2
    assert all(t["frames"] == 2 and t["duration"] == pytest.approx(0.2) for t in rep["trials"])
    md = (tmp_path / "trials_pallet.md").read_text()
    assert "| pallet | 2 | 0 % |" in md and "MuJoCo Warp on cpu" in md and "success by box mass" in md
    assert "[2/2] mass" in capsys.readouterr().out


def test_batched_trials_refuse_the_depth_camera_and_walk_carry(tmp_path):
    with pytest.raises(SystemExit, match="depth camera is rendered in the MuJoCo C runner only"):
        main(["trials", "pallet", "-n", "1", "--batched", "--perception", "depth", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="carry 'waist' only"):
        main(["trials", "pallet", "-n", "1", "--batched", "--carry", "walk", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--device applies to --batched only"):
        main(["trials", "pallet", "-n", "1", "--device", "cuda:0", "--out", str(tmp_path)])


def test_trials_record_after_every_trial_and_resume_skips_the_done_ones(tmp_path, capsys, monkeypatch):
    """The C runner writes its record after each trial; ``--resume`` runs only the missing trials and keeps the
    finished ones as they were; a record of other trials is refused, naming what differs."""
    import lalo.task.trials as trials_mod

    args = ["trials", "pallet", "--max-time", "0.3", "--boxes", "1", "--perception", "truth", "--out", str(tmp_path)]
    assert main(args + ["-n", "1"]) == 0
    first = json.loads((tmp_path / "trials_pallet.json").read_text())
    assert first["planned"] == 1 and len(first["trials"]) == 1 and first["settings"]["seed"] == 0
    capsys.readouterr()

    ran = []
    real = trials_mod.TaskEpisode

    class Counting(real):
        def run(self, *a, **k):
            ran.append(self.trial)
            return super().run(*a, **k)

    monkeypatch.setattr(trials_mod, "TaskEpisode", Counting)
    seen = []  # the record on disk after each trial of the resumed run
    write = trials_mod.write_report

    def spy(results, path, **kw):
        out = write(results, path, **kw)
        seen.append(len(json.loads(open(path).read())["trials"]))
        return out

    monkeypatch.setattr(trials_mod, "write_report", spy)   # lalo-task imports it from lalo.task.trials per call
    assert main(args + ["-n", "3", "--resume"]) == 0
    out = capsys.readouterr().out
    assert "--resume: 1 of 3 trials already done" in out and "[3/3]" in out
    rep = json.loads((tmp_path / "trials_pallet.json").read_text())
    assert len(rep["trials"]) == 3 and rep["summary"]["pallet"]["trials"] == 3 and rep["planned"] == 3
    assert rep["trials"][0] == first["trials"][0]                     # kept, not rerun
    assert len(ran) == 2 and ran[0] == trials_mod.result_from_json(rep["trials"][1]).trial
    assert seen[:2] == [2, 3]                                         # on disk after each new trial
    assert "from an earlier run (--resume)" in (tmp_path / "trials_pallet.md").read_text()

    with pytest.raises(SystemExit, match=r"seed 0 \(record\) vs 5 \(now\)"):
        main(args + ["-n", "3", "--resume", "--seed", "5"])
    with pytest.raises(SystemExit, match="already holds 3 trials, more than -n 2"):
        main(args + ["-n", "2", "--resume"])
    (tmp_path / "trials_pallet.json").write_text("{not json")
    with pytest.raises(SystemExit, match="cannot read the trials report"):
        main(args + ["-n", "3", "--resume"])
