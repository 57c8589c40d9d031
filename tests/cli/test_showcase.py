"""lalo-showcase (the README's main job): PD standing table, then the interim policy's stand-walk-stop-squat demo."""
from lalo.cli.showcase import INTERIM_POLICY, main


def test_showcase_runs_the_trained_policy(tmp_path, capsys):
    assert (INTERIM_POLICY / "policy.pt").is_file()
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy-duration", "6", "--no-render"]) == 0
    out = capsys.readouterr().out
    assert "0.891" in out and f"trained policy {INTERIM_POLICY.name}" in out
    assert "no fall in 6 s" in out
    walk = next(line.split() for line in out.splitlines() if line.strip().startswith("2-6 s"))
    vx_cmd, vx = float(walk[5]), float(walk[6])  # "2-6 s (last 3 s)  0.80  <mean vx>  0.850 ..."
    assert vx_cmd == 0.8 and vx > 0.4  # it walks forward (slower than commanded: see its README)


def test_showcase_without_a_policy(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--heights", "0.891", "--policy", str(tmp_path / "none"), "--no-render"]) == 0
    assert "policy demo skipped" in capsys.readouterr().out
