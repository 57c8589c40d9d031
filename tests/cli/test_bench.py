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
