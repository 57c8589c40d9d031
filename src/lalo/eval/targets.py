"""Targets check: is a policy good enough? (``conf/eval/targets.yaml``, checked on ``lalo-eval`` results.)

Each target is one row -- a metric, ``max`` (value <= it) or ``min`` (value >= it), and its source -- checked
against a group's aggregate (the mean over its runs). The verdict is ``met``, ``missed`` (with the margin
``value - threshold``) or ``not measured`` (the metric, the height bins or the payload cell are absent)::

    python -m lalo.eval.targets outputs/eval/<date>/eval.json            # print the table
    python -m lalo.eval.targets <eval.json> --write                      # also add it to eval.json / report.md

``lalo-eval`` runs the check on every evaluation (``--targets FILE`` for other targets, ``--targets none``
for none).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from lalo.paths import conf_dir

DEFAULT_TARGETS_PATH = conf_dir() / "eval" / "targets.yaml"
DERIVED = ("height_error_worst_bin", "payload_survival_rate")
PAYLOAD_KEYS = ("base", "box")
SECTION = "## Targets"


@dataclasses.dataclass(frozen=True)
class Target:
    metric: str
    op: str  # "max": value <= threshold | "min": value >= threshold
    threshold: float
    source: str = ""
    cell: tuple[float, float] | None = None  # payload cell (base kg, box kg)

    @property
    def label(self) -> str:
        cell = "" if self.cell is None else f" (base +{_num(self.cell[0])} kg, box {_num(self.cell[1])} kg)"
        return f"`{self.metric}`{cell} {'≤' if self.op == 'max' else '≥'} {_num(self.threshold)}"


def _num(v: float) -> str:
    return f"{v:.3g}"


def load_targets(path: str | os.PathLike | None = None, known_metrics: Sequence[str] | None = None) -> list[Target]:
    """Read and validate a targets file (default: ``conf/eval/targets.yaml``); errors name the row and the field."""
    path = Path(DEFAULT_TARGETS_PATH if path is None else path)
    if not path.is_file():
        raise FileNotFoundError(f"targets file not found: {str(path)!r}")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {exc}") from None
    rows = doc.get("targets") if isinstance(doc, Mapping) else None
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{path}: expected a non-empty list under 'targets'")
    if known_metrics is None:
        from lalo.eval.metrics import METRICS

        known_metrics = list(METRICS)
    known = set(known_metrics) | set(DERIVED)
    out = []
    for i, row in enumerate(rows):
        where = f"{path}: targets[{i}]"
        if not isinstance(row, Mapping):
            raise ValueError(f"{where}: expected a mapping, got {row!r}")
        extra = set(row) - {"metric", "max", "min", "source", "cell"}
        if extra:
            raise ValueError(f"{where}: unknown field(s) {sorted(extra)}; use metric, max or min, source, cell")
        metric = row.get("metric")
        if metric not in known:
            raise ValueError(f"{where}: unknown metric {metric!r}; known: {sorted(known)}")
        if ("max" in row) == ("min" in row):
            raise ValueError(f"{where} ({metric}): give exactly one of max or min")
        op = "max" if "max" in row else "min"
        try:
            threshold = float(row[op])
        except (TypeError, ValueError):
            raise ValueError(f"{where} ({metric}): {op} must be a number, got {row[op]!r}") from None
        if not math.isfinite(threshold):
            raise ValueError(f"{where} ({metric}): {op} must be finite, got {threshold}")
        cell = row.get("cell")
        if metric == "payload_survival_rate":
            if not isinstance(cell, Mapping) or set(cell) != set(PAYLOAD_KEYS):
                raise ValueError(f"{where} ({metric}): needs cell: {{base: kg, box: kg}}, got {cell!r}")
            cell = (float(cell["base"]), float(cell["box"]))
        elif cell is not None:
            raise ValueError(f"{where} ({metric}): 'cell' only applies to payload_survival_rate")
        out.append(Target(metric, op, threshold, str(row.get("source", "")), cell))
    return out


def _value(group: Mapping[str, Any], t: Target) -> float | None:
    if t.metric == "height_error_worst_bin":
        bins = [b["mean"] for b in group.get("height_bins", []) if b.get("count") and b.get("mean") is not None]
        return max(bins) if bins else None
    if t.metric == "payload_survival_rate":
        pay = group.get("payload")
        if not pay:
            return None
        base, box = t.cell  # type: ignore[misc]
        i = next((k for k, v in enumerate(pay["base"]) if math.isclose(v, base, abs_tol=1e-6)), None)
        j = next((k for k, v in enumerate(pay["box"]) if math.isclose(v, box, abs_tol=1e-6)), None)
        return None if i is None or j is None else pay["survival_rate"]["mean"][i][j]
    m = group.get("metrics", {}).get(t.metric)
    return None if m is None else m.get("mean")


def check_group(group: Mapping[str, Any], targets: Sequence[Target]) -> list[dict[str, Any]]:
    """One verdict per target for a group of ``lalo-eval`` results (``results["groups"][name]``)."""
    out = []
    for t in targets:
        v = _value(group, t)
        if v is None or not math.isfinite(float(v)):
            status, margin = "not measured", None
        else:
            ok = v <= t.threshold if t.op == "max" else v >= t.threshold
            status, margin = ("met" if ok else "missed"), float(v) - t.threshold
        out.append({"metric": t.metric, "op": t.op, "threshold": t.threshold, "cell": t.cell, "source": t.source,
                    "value": None if v is None else float(v), "status": status, "margin": margin})
    return out


def check(results: dict[str, Any], targets: Sequence[Target]) -> dict[str, list[dict[str, Any]]]:
    """Verdicts per group, stored as ``results["groups"][name]["targets"]``; the table as ``results["targets"]``."""
    verdicts = {name: check_group(g, targets) for name, g in results["groups"].items()}
    for name, v in verdicts.items():
        results["groups"][name]["targets"] = v
    results["targets"] = [dataclasses.asdict(t) for t in targets]
    return verdicts


def counts(verdicts: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many of a group's verdicts are met, missed and not measured."""
    return {s: sum(v["status"] == s for v in verdicts) for s in ("met", "missed", "not measured")}


def _verdict_cell(v: Mapping[str, Any]) -> str:
    if v["status"] == "not measured":
        return "not measured"
    value = _num(v["value"])
    if v["status"] == "met":
        return f"{value} met"
    rel = f", {v['value'] / v['threshold']:.2g}× the target" if v["op"] == "max" and v["threshold"] > 0 else ""
    return f"**{value} missed** by {_num(abs(v['margin']))}{rel}"


def markdown(verdicts: Mapping[str, Sequence[Mapping[str, Any]]], targets: Sequence[Target],
             path: str | None = None) -> list[str]:
    """The report's "Targets" section (from the targets file ``path``): one row per target, one column per group."""
    names = list(verdicts)
    where = "conf/eval/targets.yaml" if path in (None, "default") else path
    L = [SECTION, "", f"Checked against `{where}`: the group's mean over its runs.", "",
         "| target | source | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for k, t in enumerate(targets):
        source = t.source.replace("|", "\\|")  # a bar would end the table cell
        L.append(f"| {t.label} | {source} | " + " | ".join(_verdict_cell(verdicts[n][k]) for n in names) + " |")
    for n in names:
        c = counts(verdicts[n])
        L.append("")
        L.append(f"{n}: {c['met']} met, {c['missed']} missed, {c['not measured']} not measured.")
    return L + [""]


def _replace_section(text: str, section: list[str]) -> str:
    """Put ``section`` in place of an existing "Targets" section, else before the summary."""
    lines = text.splitlines()
    if SECTION in lines:
        i = lines.index(SECTION)
        j = next((k for k in range(i + 1, len(lines)) if lines[k].startswith("## ")), len(lines))
        lines[i:j] = section
    else:
        i = next((k for k, s in enumerate(lines) if s.startswith("## Summary")), len(lines))
        lines[i:i] = section
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lalo.eval.targets", description=__doc__.split("\n\n")[0])
    p.add_argument("eval_json", help="eval.json written by lalo-eval")
    p.add_argument("--targets", default=None, help="targets file (default conf/eval/targets.yaml)")
    p.add_argument("--write", action="store_true", help="store the verdicts in eval.json and the section in report.md")
    a = p.parse_args(argv)
    path = Path(a.eval_json)
    results = json.loads(path.read_text(encoding="utf-8"))
    targets = load_targets(a.targets, list(results.get("metric_info", {})) or None)
    verdicts = check(results, targets)
    section = markdown(verdicts, targets, a.targets)
    print("\n".join(section))
    if a.write:
        path.write_text(json.dumps(results, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        md = path.with_name("report.md")
        if md.is_file():
            md.write_text(_replace_section(md.read_text(encoding="utf-8"), section), encoding="utf-8")
    return 1 if any(counts(vs)["missed"] for vs in verdicts.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
