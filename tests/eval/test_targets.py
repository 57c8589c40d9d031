"""The targets check (conf/eval/targets.yaml -> met / missed / not measured) on hand-made results."""
import json

import pytest

from lalo.eval.targets import check_group, load_targets, main


def _group(survival=0.995, lin_vel=0.2, bins=(0.01, 0.03), payload=((0.99, 0.5), (0.9, 0.4))):
    return {"metrics": {"survival_rate": {"mean": survival}, "lin_vel_error": {"mean": lin_vel}},
            "height_bins": [{"lo": 0.6 + 0.1 * i, "hi": 0.7 + 0.1 * i, "count": 10, "mean": m} for i, m in enumerate(bins)]
            + [{"lo": 0.9, "hi": 1.0, "count": 0, "mean": None}],
            "payload": {"base": [0.0, 10.0], "box": [0.0, 5.0], "survival_rate": {"mean": [list(r) for r in payload]}}}


def _targets(tmp_path, text):
    p = tmp_path / "t.yaml"
    p.write_text(text)
    return load_targets(p)


def test_verdicts(tmp_path):
    t = _targets(tmp_path, """targets:
  - {metric: survival_rate, min: 0.99, source: s}
  - {metric: lin_vel_error, max: 0.15}
  - {metric: height_error_worst_bin, max: 0.02}
  - {metric: est_mse_vx, max: 2.15e-3}
  - {metric: payload_survival_rate, cell: {base: 10, box: 0}, min: 0.85}
  - {metric: payload_survival_rate, cell: {base: 0, box: 5}, min: 0.99}
  - {metric: payload_survival_rate, cell: {base: 20, box: 0}, min: 0.99}
""")
    v = check_group(_group(), t)
    assert [x["status"] for x in v] == ["met", "missed", "missed", "not measured", "met", "missed", "not measured"]
    assert v[1]["margin"] == pytest.approx(0.05) and v[2]["value"] == 0.03  # worst bin with data
    assert v[4]["value"] == 0.9 and v[5]["value"] == 0.5


def test_default_file_loads():
    rows = load_targets()
    assert {r.metric for r in rows} >= {"survival_rate", "lin_vel_error", "est_mse_vx", "est_mse_vy", "est_mse_height"}


@pytest.mark.parametrize("row, message", [
    ("{metric: survival, min: 0.9}", "unknown metric 'survival'"),
    ("{metric: survival_rate, min: 0.9, max: 1.0}", "exactly one of max or min"),
    ("{metric: survival_rate}", "exactly one of max or min"),
    ("{metric: survival_rate, min: high}", "must be a number"),
    ("{metric: survival_rate, min: .nan}", "finite"),
    ("{metric: payload_survival_rate, min: 0.9}", "needs cell"),
    ("{metric: survival_rate, min: 0.9, cell: {base: 1, box: 0}}", "only applies"),
    ("{metric: survival_rate, minimum: 0.9}", "unknown field"),
])
def test_bad_rows_are_named(tmp_path, row, message):
    with pytest.raises(ValueError, match=message):
        _targets(tmp_path, f"targets:\n  - {row}\n")


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="targets file not found"):
        load_targets(tmp_path / "none.yaml")
    with pytest.raises(ValueError, match="non-empty list"):
        _targets(tmp_path, "targets: []\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        _targets(tmp_path, "targets: [\n")


def test_cli_writes_the_section_into_an_existing_report(tmp_path, capsys):
    ev = tmp_path / "eval.json"
    ev.write_text(json.dumps({"metric_info": {"survival_rate": {}, "lin_vel_error": {}}, "groups": {"policy": _group()}}))
    (tmp_path / "report.md").write_text("# lalo-eval report\n\n## Runs\n\nx\n\n## Summary (mean ± std over runs)\n\ny\n")
    t = _targets(tmp_path, "targets:\n  - {metric: survival_rate, min: 0.99}\n  - {metric: lin_vel_error, max: 0.15}\n")
    assert t and main([str(ev), "--targets", str(tmp_path / "t.yaml"), "--write"]) == 1  # one target missed
    assert "**0.2 missed** by 0.05" in capsys.readouterr().out
    md = (tmp_path / "report.md").read_text()
    assert md.index("## Runs") < md.index("## Targets") < md.index("## Summary")
    assert f"Checked against `{tmp_path / 't.yaml'}`" in md
    assert main([str(ev), "--targets", str(tmp_path / "t.yaml"), "--write"]) == 1  # idempotent: one section
    assert (tmp_path / "report.md").read_text().count("## Targets") == 1
    assert json.loads(ev.read_text())["groups"]["policy"]["targets"][0]["status"] == "met"
