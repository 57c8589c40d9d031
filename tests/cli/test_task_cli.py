"""lalo-task: scenario (b) with one box from the command line, with its video and metrics line; the
--perception option (depth by default, truth with its noise options)."""
import json

import pytest

import lalo
import lalo.task.episode as episode_mod
from lalo.cli.task import main, make_estimator
from lalo.task.depth_perception import DepthBoxEstimator
from lalo.task.perception import GroundTruthBoxEstimator
from lalo.task.scene import TrialConfig


def test_lalo_task_pallet_one_box_writes_video_and_metrics(tmp_path, capsys):
    rc = main(["pallet", "--boxes", "1", "--out", str(tmp_path), "--max-time", "60", "--video-size", "160", "120",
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
    assert trial.carry == "walk"   # --carry auto: the shipped policy has a stand mode, it walks with the box
    assert main(["pallet", "--no-video", "--out", str(tmp_path), "--policy",
                 str(lalo.default_policy("lalo-2026-12-14-h100-iter2125"))]) == 0
    assert _FakeEpisode.made[-1][0].carry == "waist"   # the phase clock while standing: it cannot stop with a box
    assert main(["pallet", "--no-video", "--out", str(tmp_path), "--carry", "waist"]) == 0
    assert _FakeEpisode.made[-1][0].carry == "waist"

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



def _count_episodes(monkeypatch) -> list:
    """Make lalo.task.trials record the trial of every episode it runs (in this process); the list it fills."""
    import lalo.task.trials as trials_mod

    ran = []
    real = trials_mod.TaskEpisode

    class Counting(real):
        def run(self, *a, **k):
            ran.append(self.trial)
            return super().run(*a, **k)

    monkeypatch.setattr(trials_mod, "TaskEpisode", Counting)
    return ran

def test_trials_record_after_every_trial_and_resume_skips_the_done_ones(tmp_path, capsys, monkeypatch):
    """The C runner writes its record after each trial; ``--resume`` runs only the missing trials and keeps the
    finished ones as they were; a record of other trials is refused, naming what differs."""
    import lalo.task.trials as trials_mod

    args = ["trials", "pallet", "--max-time", "0.3", "--boxes", "1", "--perception", "truth", "--out", str(tmp_path)]
    assert main(args + ["-n", "1"]) == 0
    first = json.loads((tmp_path / "trials_pallet.json").read_text())
    assert first["planned"] == 1 and len(first["trials"]) == 1 and first["settings"]["seed"] == 0
    capsys.readouterr()

    ran = _count_episodes(monkeypatch)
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


_CHEAP = ["--max-time", "0.3", "--boxes", "1", "--perception", "truth"]


@pytest.mark.parametrize("spec, why", [
    ("0", "trial 0 is out of range: the sampled trials are 1-3"), ("4", "trial 4 is out of range"),
    ("5-3", "'5-3' is a reversed range"), ("two", "'two' is not a trial number"), ("", "empty trial list"),
    ("1,,2", "'' is not a trial number"), ("1-2,2", r"trial\(s\) 2 chosen more than once")])
def test_bad_trials_specs_are_refused(tmp_path, spec, why):
    with pytest.raises(SystemExit, match=f"--trials '{spec}': {why}"):
        main(["trials", "pallet", "-n", "3", "--trials", spec, "--out", str(tmp_path)] + _CHEAP)
    assert not (tmp_path / "trials_pallet.json").exists()


def test_bad_jobs_are_refused(tmp_path):
    with pytest.raises(SystemExit, match="--jobs must be >= 1, got 0"):
        main(["trials", "pallet", "-n", "2", "--jobs", "0", "--out", str(tmp_path)] + _CHEAP)
    with pytest.raises(SystemExit, match="--jobs applies to the MuJoCo C runner only"):
        main(["trials", "pallet", "-n", "2", "--jobs", "2", "--batched", "--out", str(tmp_path)] + _CHEAP)


def test_parse_and_format_trial_indices():
    from lalo.task.trials import format_trial_indices, parse_trial_indices

    assert parse_trial_indices("7,12,30-35", 50) == [7, 12, 30, 31, 32, 33, 34, 35]
    assert parse_trial_indices(" 12 , 1-2 ", 12) == [1, 2, 12]
    assert format_trial_indices([35, 7, 30, 31, 12, 32, 33, 34]) == "7,12,30-35"
    with pytest.raises(ValueError, match="out of range"):
        parse_trial_indices("1-51", 50)


def _record(path):
    return json.loads(path.read_text())


def test_chosen_trials_run_alone_and_resume_fills_in_the_others(tmp_path, capsys, monkeypatch):
    """``--trials 2,3`` runs (and records, with their indices) only those sampled trials; ``--resume`` after a
    ``--trials 3`` record runs 1-2 and keeps 3; a kept trial that is not the sampled trial at its index is refused;
    a record without indices is read as the prefix it is."""
    from lalo.task.trials import load_report, result_from_json, sample_trials

    sampled = sample_trials("pallet", 3, seed=0, num_boxes=1, carry="walk")   # --carry auto: the shipped policy walks
    a, b = tmp_path / "a", tmp_path / "b"
    args = ["trials", "pallet", "-n", "3"] + _CHEAP
    assert main(args + ["--trials", "2,3", "--out", str(a)]) == 0
    rep = _record(a / "trials_pallet.json")
    assert [t["index"] for t in rep["trials"]] == [2, 3] and rep["planned"] == 2
    assert [result_from_json(t).trial for t in rep["trials"]] == sampled[1:]
    assert rep["summary"]["pallet"]["trials"] == 2
    assert "trials 2-3 of 3 sampled trials" in (a / "trials_pallet.md").read_text()
    out = capsys.readouterr().out
    assert "[1/2] mass" in out and "(trial 2)" in out and "[2/2] mass" in out and "(trial 3)" in out

    assert main(args + ["--trials", "3", "--out", str(b)]) == 0
    only3_text = (b / "trials_pallet.json").read_text()
    only3 = json.loads(only3_text)["trials"]
    assert [t["index"] for t in only3] == [3]
    capsys.readouterr()

    ran = _count_episodes(monkeypatch)
    assert main(args + ["--resume", "--out", str(b)]) == 0
    assert "--resume: 1 of 3 trials already done" in capsys.readouterr().out
    assert ran == sampled[:2]                                          # 1 and 2 run, 3 kept
    rep = _record(b / "trials_pallet.json")
    assert [t["index"] for t in rep["trials"]] == [1, 2, 3] and rep["planned"] == 3
    assert rep["trials"][2] == only3[0]
    assert rep["trials"][1] == _record(a / "trials_pallet.json")["trials"][0]   # trial 2, run twice: the same
    md = (b / "trials_pallet.md").read_text()
    assert "trial(s) 1-2 run now" in md and "1 trial(s) from an earlier run (--resume): 3." in md

    ran.clear()
    assert main(args + ["--resume", "--trials", "1", "--out", str(a)]) == 0      # keeps 2-3, runs 1
    assert ran == sampled[:1]
    assert [t["index"] for t in _record(a / "trials_pallet.json")["trials"]] == [1, 2, 3]

    legacy = _record(b / "trials_pallet.json")
    for t in legacy["trials"]:
        del t["index"]
    (b / "trials_pallet.json").write_text(json.dumps(legacy))
    assert load_report(b / "trials_pallet.json")["indices"] == [1, 2, 3]
    legacy["trials"] = legacy["trials"][1:]                           # indices 1, 2 now: not the sampled 1, 2
    (b / "trials_pallet.json").write_text(json.dumps(legacy))
    with pytest.raises(SystemExit, match="trial 1 of .* is not trial 1 of seed 0"):
        main(args + ["--resume", "--out", str(b)])
    c = tmp_path / "c"
    c.mkdir()
    (c / "trials_pallet.json").write_text(only3_text)
    with pytest.raises(SystemExit, match=r"holds trial\(s\) 3, beyond -n 2"):
        main(["trials", "pallet", "-n", "2", "--resume", "--out", str(c)] + _CHEAP)


def test_jobs_2_gives_the_trials_of_jobs_1_in_index_order(tmp_path, capsys):
    """``--jobs 2``: the trials run in 2 spawned worker processes; the record holds the same per-trial results as
    a ``--jobs 1`` run (the episodes are deterministic per trial seed), in index order, written after every trial."""
    args = ["trials", "pallet", "-n", "3"] + _CHEAP
    assert main(args + ["--out", str(tmp_path / "one")]) == 0
    capsys.readouterr()
    assert main(args + ["--jobs", "2", "--out", str(tmp_path / "two")]) == 0
    out = capsys.readouterr().out
    assert all(f"[{k}/3] mass" in out for k in (1, 2, 3)) and all(f"(trial {k})" in out for k in (1, 2, 3))
    one, two = _record(tmp_path / "one" / "trials_pallet.json"), _record(tmp_path / "two" / "trials_pallet.json")
    assert [t["index"] for t in two["trials"]] == [1, 2, 3] and two["planned"] == 3
    assert two["trials"] == one["trials"] and two["summary"] == one["summary"]   # no wall-clock fields in a trial
    assert all(t["duration"] == pytest.approx(0.3, abs=0.02) for t in two["trials"])
    assert "MuJoCo C in 2 worker processes" in (tmp_path / "two" / "trials_pallet.md").read_text()


def test_a_failing_worker_ends_the_run_and_keeps_the_finished_trials(tmp_path, monkeypatch):
    """A trial that raises in a worker process ends the run with its error (the other workers are ended, no hang);
    the record keeps the trials that finished before it."""
    import dataclasses

    import lalo.task.trials as trials_mod

    real = trials_mod.sample_trials

    def with_a_broken_third(*a, **k):   # trial 3 with a negative box mass: MuJoCo refuses it in the worker
        trials = real(*a, **k)
        broken = dataclasses.replace(trials[2])
        object.__setattr__(broken, "box_mass", -1.0)   # past TrialConfig's check, as a bug in a worker would be
        return trials[:2] + [broken]

    monkeypatch.setattr(trials_mod, "sample_trials", with_a_broken_third)
    with pytest.raises(SystemExit, match=r"(?s)trial 3 failed in a worker process.*mass and inertia of moving bodies"):
        main(["trials", "pallet", "-n", "3", "--jobs", "2", "--out", str(tmp_path)] + _CHEAP)
    rep = _record(tmp_path / "trials_pallet.json")
    assert rep["trials"] and {t["index"] for t in rep["trials"]} <= {1, 2}


def _exit_at_once(trial):   # an estimator factory whose worker process dies (as a crash in MuJoCo's C code would)
    import os

    os._exit(3)


def test_a_dying_worker_process_ends_the_run():
    """A worker process that dies (no Python exception) ends :func:`run_trials` with TrialFailed, no hang."""
    from lalo.policies import default_policy
    from lalo.task.trials import TrialFailed, run_trials, sample_trials

    with pytest.raises(TrialFailed, match="a worker process ended abruptly"):
        run_trials(default_policy(), sample_trials("pallet", 2, num_boxes=1), _exit_at_once, max_time=0.3, jobs=2)
    with pytest.raises(ValueError, match="jobs must be >= 1, got 0"):
        run_trials(default_policy(), [], _exit_at_once, jobs=0)


def test_machine_overrides_reach_the_episode_and_the_record(tmp_path, capsys, monkeypatch):
    """``--machine KEY=VALUE`` sets the phase machine's rules of every trial (with the trial's box mass as its
    nominal mass), is written into the record and its notes, and a ``--resume`` with other rules is refused."""
    import lalo.task.trials as trials_mod

    seen = []
    real = trials_mod.TaskEpisode

    class Spy(real):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            seen.append(self.machine.cfg)

    monkeypatch.setattr(trials_mod, "TaskEpisode", Spy)
    args = ["trials", "pallet", "-n", "1", "--mass-min", "7", "--mass-max", "7", "--out", str(tmp_path)] + _CHEAP
    assert main(args + ["--machine", "pick_heading=box", "--machine", "association_radius=0.2"]) == 0
    assert [(c.pick_heading, c.association_radius, c.nominal_mass) for c in seen] == [("box", 0.2, 7.0)]
    rec = json.loads((tmp_path / "trials_pallet.json").read_text())
    assert rec["settings"]["machine"] == {"pick_heading": "box", "association_radius": 0.2}
    assert "pick_heading=box, association_radius=0.2" in (tmp_path / "trials_pallet.md").read_text()
    with pytest.raises(SystemExit, match=r"other phase-machine rules: association_radius 0.2 \(record\) vs 0.15 "
                                         r"\(now\), pick_heading 'box' \(record\) vs 'source' \(now\)"):
        main(args + ["--resume"])
    assert "nominal_mass" not in rec["settings"]["machine_config"]   # the trial's box mass, not a rule
    # a rule whose default changed since the record was written (the same --machine) is caught, and an older
    # record that does not say which rules it ran is refused
    rules = ["--machine", "pick_heading=box", "--machine", "association_radius=0.2"]
    rec["settings"]["machine_config"]["placed_radius"] = 0.5
    (tmp_path / "trials_pallet.json").write_text(json.dumps(rec))
    with pytest.raises(SystemExit, match=r"other phase-machine rules: placed_radius 0.5 \(record\) vs 0.35 \(now\)"):
        main(args + rules + ["--resume", "-n", "2"])
    # the same rules, named by "machine" against other defaults (here: as if association_radius were 0.2 by default)
    rec["settings"]["machine_config"]["placed_radius"] = 0.35
    rec["settings"]["machine"] = {"pick_heading": "box"}
    (tmp_path / "trials_pallet.json").write_text(json.dumps(rec))
    assert main(args + rules + ["--resume", "-n", "1"]) == 0
    # a record from before the SEEK walk (no seek_distance): it ran without it, so only seek_distance=inf resumes it
    rec = json.loads((tmp_path / "trials_pallet.json").read_text())
    del rec["settings"]["machine_config"]["seek_distance"]
    (tmp_path / "trials_pallet.json").write_text(json.dumps(rec))
    with pytest.raises(SystemExit, match=r"seek_distance inf \(record\) vs 1.8 \(now\)"):
        main(args + rules + ["--resume", "-n", "1"])
    assert main(args + rules + ["--machine", "seek_distance=inf", "--resume", "-n", "1"]) == 0
    rec["settings"]["machine"] = {"pick_heading": "box", "association_radius": 0.2}
    del rec["settings"]["machine_config"]
    (tmp_path / "trials_pallet.json").write_text(json.dumps(rec))
    with pytest.raises(SystemExit, match="does not say which phase-machine rules it ran"):
        main(args + rules + ["--resume", "-n", "2"])


@pytest.mark.parametrize("item, why", [
    ("pick_heading=sideways", r"pick_heading='sideways': expected .*'box', 'source'"),
    ("association_radus=0.2", r"no field 'association_radus' \(did you mean association_radius"),
    ("association_radius=-1", "association_radius must be > 0 m"),
    ("max_realigns=1.5", "max_realigns='1.5': expected int"),
    ("nominal_mass=7", "nominal_mass is not an override"),
    ("walk_speed", "is not KEY=VALUE"),
])
def test_bad_machine_overrides_are_refused(tmp_path, item, why):
    with pytest.raises(SystemExit, match=f"--machine: .*{why}"):
        main(["trials", "pallet", "-n", "1", "--machine", item, "--out", str(tmp_path)] + _CHEAP)


def test_rack_layout_reaches_the_trials_and_is_refused_for_the_pallet(tmp_path):
    args = ["trials", "rack", "-n", "2", "--out", str(tmp_path)] + _CHEAP
    assert main(args + ["--rack-layout", "row"]) == 0
    rec = json.loads((tmp_path / "trials_rack.json").read_text())
    assert [t["trial"]["rack_layout"] for t in rec["trials"]] == ["row", "row"]
    assert rec["settings"]["rack_layout"] == "row" and "row rack" in (tmp_path / "trials_rack.md").read_text()
    with pytest.raises(SystemExit, match=r"rack_layout 'row' \(record\) vs 'deep' \(now\)"):
        main(args + ["--resume"])
    with pytest.raises(SystemExit, match="--rack-layout applies to the rack scenario, not pallet"):
        main(["pallet", "--rack-layout", "row", "--out", str(tmp_path)])


def test_carry_auto_reads_the_policy(tmp_path):
    """``--carry auto``: walk for a policy with a stand mode, waist without one or without a policy.json (the episode
    names the missing file), and a policy.json that does not parse is refused, not read as "waist"."""
    import shutil

    from lalo.cli.task import _carry_for

    assert _carry_for("default") == "walk"
    assert _carry_for(str(lalo.default_policy("lalo-2026-12-14-h100-iter2125"))) == "waist"
    assert _carry_for(str(tmp_path / "none")) == "waist"
    bad = tmp_path / "bad"
    shutil.copytree(lalo.default_policy(), bad)
    (bad / "policy.json").write_text("{not json")
    with pytest.raises(SystemExit, match="not valid JSON"):
        _carry_for(str(bad))
    (bad / "policy.json").write_text('{"robot": "tiangong2pro"}')
    with pytest.raises(SystemExit, match="policy.json"):
        _carry_for(str(bad))
