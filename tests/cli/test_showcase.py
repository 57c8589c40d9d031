"""lalo-showcase (the README's main job): PD standing table, then the shipped policy's stand-walk-stop-squat demo."""
from lalo.cli.showcase import main
from lalo.policies import default_policy


def test_showcase_runs_the_trained_policy(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy-duration", "6", "--no-render"]) == 0
    out = capsys.readouterr().out
    assert "0.891" in out and f"trained policy {default_policy().name}" in out
    assert "no fall in 6 s" in out
    walk = next(line.split() for line in out.splitlines() if line.strip().startswith("2-6 s"))
    vx_cmd, vx = float(walk[5]), float(walk[6])  # "2-6 s (last 3 s)  0.80  <mean vx>  0.850 ..."
    assert vx_cmd == 0.8 and vx > 0.4  # it walks forward (slower than commanded: see its README)


def test_showcase_without_a_policy(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy", "", "--no-render"]) == 0
    assert "trained policy" not in capsys.readouterr().out


def test_showcase_with_a_missing_policy_fails(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy", str(tmp_path / "none"), "--no-render"]) == 1
    assert "no exported policy at" in capsys.readouterr().out
