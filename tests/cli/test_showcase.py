"""lalo-showcase (the README's main job): PD standing table, then the interim policy's squat demo."""
from lalo.cli.showcase import INTERIM_POLICY, main


def test_showcase_runs_the_trained_policy(tmp_path, capsys):
    assert (INTERIM_POLICY / "policy.pt").is_file()
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy-duration", "5", "--no-render"]) == 0
    out = capsys.readouterr().out
    assert "0.891" in out and "trained policy interim-2026-12-13-h100-iter825" in out
    assert "no fall in 5 s" in out and "0.800" in out


def test_showcase_without_a_policy(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy", str(tmp_path / "none"), "--no-render"]) == 0
    assert "squat demo skipped" in capsys.readouterr().out
