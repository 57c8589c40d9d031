"""The resumable ablation sweep (lalo.learning.sweep): skipping finished runs, several at once, the time limit, and
the SLURM launcher config (conf/hydra/launcher/slurm.yaml) composing."""
from __future__ import annotations

import json
import sys
import time

import pytest
from hydra import compose, initialize_config_dir

from lalo.cli.train import CONF_DIR
from lalo.learning import sweep as sw


def test_plan_names_and_bad_variant():
    specs = sw.ablation_plan()
    assert [s.name for s in specs][:4] == ["lalo_s1", "lalo_s2", "lalo_s3", "fixed_offset_ref_s1"] and len(specs) == 9
    assert specs[0].overrides == ("variant=lalo", "seed=1")
    with pytest.raises(ValueError, match="fixed_ofset"):
        sw.ablation_plan(("fixed_ofset",))


def test_sweep_skips_finished_runs_runs_jobs_at_once_and_stops_at_the_time_limit(tmp_path, monkeypatch):
    specs = sw.ablation_plan(("lalo",), (1, 2, 3, 4))
    overrides = ["max_iterations=7"]
    done = tmp_path / "lalo_s1"
    done.mkdir()
    (done / "summary.json").write_text(json.dumps({"iterations": 7}))
    short = tmp_path / "lalo_s2"  # finished, but with a smaller budget than this sweep's: continued
    short.mkdir()
    (short / "summary.json").write_text(json.dumps({"iterations": 5}))
    started: list[tuple[str, float]] = []

    def fake_command(spec, sweep_dir, ovr):
        assert list(ovr) == overrides
        started.append((spec.name, time.time()))
        return [sys.executable, "-c", "import time; time.sleep(60)"]

    monkeypatch.setattr(sw, "train_command", fake_command)
    t0 = time.time()
    out = sw.run_sweep(specs, tmp_path, overrides, jobs=2, time_limit_s=2.5, min_start_s=0.5, stagger_s=0.0,
                       poll_s=0.1, grace_s=2.0)
    assert time.time() - t0 < 30   # stopped at the time limit, not after the 60 s runs (10 s was too tight on a loaded 2-core CI)
    assert out == {"lalo_s1": "finished", "lalo_s2": "stopped", "lalo_s3": "stopped", "lalo_s4": "not started"}
    assert [n for n, _ in started] == ["lalo_s2", "lalo_s3"]
    assert (tmp_path / "logs" / "lalo_s2.log").read_text().startswith("\n=== ")
    st = {s.name: s.state for s in sw.sweep_status(specs, tmp_path, overrides)}
    assert st == {"lalo_s1": "finished", "lalo_s2": "new", "lalo_s3": "new", "lalo_s4": "new"}


def test_a_failing_run_is_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(sw, "train_command", lambda *a: [sys.executable, "-c", "raise SystemExit(3)"])
    out = sw.run_sweep(sw.ablation_plan(("lalo",), (1,)), tmp_path, [], poll_s=0.05)
    assert out == {"lalo_s1": "failed (exit 3)"}


def test_bad_override_fails_before_any_launch(tmp_path, monkeypatch):
    monkeypatch.setattr(sw, "train_command", lambda *a: pytest.fail("launched"))
    with pytest.raises(Exception, match="max_iteratons"):
        sw.run_sweep(sw.ablation_plan(("lalo",), (1,)), tmp_path, ["max_iteratons=3"])


def test_slurm_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", return_hydra_config=True,
                      overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "variant=fixed_offset_ref",
                                 "seed=2", "resume=auto"])
    la = cfg.hydra.launcher
    assert la._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert (la.partition, la.gpus_per_node, la.tasks_per_node, la.max_num_timeout) == ("gpu", 1, 1, 3)
    assert cfg.hydra.sweep.subdir == cfg.run_name == "fixed_offset_ref_s2"  # the local sweep's run dirs
    from hydra.utils import instantiate

    launcher = instantiate(la)  # the plugin's SlurmLauncher takes every field
    assert launcher.params["partition"] == "gpu"
    cmd = sw.slurm_command(sw.ablation_plan(), "/tmp/sweep", ["num_envs=4096"])
    assert cmd[3:7] == ["-m", "hydra/launcher=slurm", "variant=lalo,fixed_offset_ref,fixed_offset_no_ref", "seed=1,2,3"]
    assert "resume=auto" in cmd and "hydra.sweep.dir=/tmp/sweep" in cmd


def _ablation_cli():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "experiments" / "ablation.py"
    spec = importlib.util.spec_from_file_location("ablation_cli", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_sweep_keeps_its_plan(tmp_path):
    """experiments/ablation.py stores the plan at the first train; a rerun reuses it and refuses another budget."""
    cli = _ablation_cli()
    specs, ovr = cli._plan(tmp_path, None, [1, 2], ["max_iterations=300"], fresh=True)
    assert [s.name for s in specs] == [f"{v}_s{k}" for v in sw.VARIANTS for k in (1, 2)]
    assert ovr == ["max_iterations=300"]
    again, ovr2 = cli._plan(tmp_path, None, None, [], fresh=True)  # a bare rerun: the stored plan
    assert again == specs and ovr2 == ovr
    with pytest.raises(SystemExit, match="max_iterations=300"):
        cli._plan(tmp_path, None, None, ["max_iterations=500"], fresh=True)
