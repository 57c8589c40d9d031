"""lalo-bench runs on the CPU and reports env and raw physics rates as JSON."""
import json

from lalo.cli.bench import main


def test_bench_cpu_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["--num-envs", "2", "--steps", "3", "--device", "cpu", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    (r,) = report["results"]
    assert r["num_envs"] == 2 and r["env_steps_per_s"] > 0 and r["raw_physics_steps_per_s"] > 0
    assert 0 < r["env_over_raw"] < 2
    assert r["randomization_level"] == 1.0  # the full Table III, not the training curriculum's start


def test_bench_learning_phase_cpu(tmp_path):
    """--learning times rsl-rl's update and graph_update on a real rollout (eager on the CPU: no capture)."""
    out = tmp_path / "learn.json"
    assert main(["--num-envs", "4", "--learning", "--repeats", "2", "--device", "cpu", "--out", str(out)]) == 0
    (r,) = json.loads(out.read_text())["learning"]
    assert r["rsl_rl_update_s"] > 0 and r["graph_update_update_s"] > 0 and r["speedup"] > 0
    assert r["graph_captured"] is False and r["graph_fallback"] is None


def test_bench_builds_the_recipes_env_and_names_a_bad_override(tmp_path):
    """The env is lalo-train's (the default recipe, or the overrides'), at the full table; a typo fails first."""
    import pytest

    from lalo.cli.bench import bench_env_config

    default, paper = bench_env_config(), bench_env_config(["recipe=paper"])
    assert default["reference"]["turn_with_hip_yaw"] is True and paper["reference"]["turn_with_hip_yaw"] is False
    assert default["commands"]["step_in_place"] is True
    assert default["randomization"]["curriculum"]["enabled"] is False
    assert default["randomization"]["carried_box"]["enabled"] is False
    out = tmp_path / "b.json"
    assert main(["--num-envs", "2", "--steps", "2", "--device", "cpu", "--out", str(out), "recipe=paper"]) == 0
    assert json.loads(out.read_text())["overrides"] == ["recipe=paper"]
    with pytest.raises(Exception, match="recip"):
        main(["--num-envs", "2", "--steps", "2", "--device", "cpu", "recip=paper"])
