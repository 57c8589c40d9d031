"""docs/results/ablation.md from real (tiny, CPU) lalo-train runs of every variant: resume=auto in place, the
report's curves, lalo-eval numbers and ordering verdicts, and the sweep archive."""
from __future__ import annotations

import json
import tarfile

import pytest
import torch

from lalo.cli.train import train
from lalo.eval import ablation
from lalo.learning import sweep as sw

COMMON = ["experiment=smoke", "num_envs=2", "env.terminations.episode_length_s=0.04", "agent.num_steps_per_env=8",
          "export=false", "resume=auto"]
EVAL = ["--num-envs", "2", "--duration", "0.12", "--steady-after", "0", "--settle", "0", "--device", "cpu",
        "--no-plots", "--targets", "none"]


@pytest.fixture(scope="module")
def smoke_sweep(tmp_path_factory):
    """4 smoke runs (2 iterations of 2 envs): both ablation arms once, Ours twice; Ours s1 in two chunks."""
    sweep = tmp_path_factory.mktemp("ablation") / "sweep"
    specs = sw.ablation_plan(sw.VARIANTS, (1,)) + [sw.RunSpec("lalo_s2", ("variant=lalo", "seed=2"))]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(sw.compose(specs[0], [*COMMON, "max_iterations=1"]), str(sweep / specs[0].name))  # a first chunk
        for spec in specs:
            train(sw.compose(spec, [*COMMON, "max_iterations=2"]), str(sweep / spec.name))
    finally:
        torch.set_num_threads(threads)
    return sweep, specs


def test_resume_auto_continues_in_place_and_skips_finished_runs(smoke_sweep):
    sweep, specs = smoke_sweep
    run = sweep / "lalo_s1"
    chunks = [json.loads(line) for line in (run / "chunks.jsonl").read_text().splitlines()]
    assert len(chunks) == 2 and chunks[0]["resume"] is None and chunks[1]["resume"].endswith("model_0.pt")
    assert json.loads((run / "summary.json").read_text())["iterations"] == 2  # 2 in all, not 1 + 2
    assert len(list(run.glob("events.out.tfevents.*"))) == 2
    train(sw.compose(specs[0], [*COMMON, "max_iterations=2"]), str(run))  # finished: nothing happens
    assert len((run / "chunks.jsonl").read_text().splitlines()) == 2
    st = {s.name: (s.state, s.iteration) for s in sw.sweep_status(specs, sweep, [*COMMON, "max_iterations=2"])}
    assert st == {s.name: ("finished", 1) for s in specs}


def test_report_from_the_smoke_runs(smoke_sweep, tmp_path):
    sweep, specs = smoke_sweep
    runs = ablation.find_runs([sweep])
    assert sorted(r["name"] for r in runs) == sorted(s.name for s in specs)
    eval_json = ablation.evaluate_sweep(runs, tmp_path / "eval", EVAL)
    ev = json.loads(open(eval_json).read())
    assert set(ev["groups"]) == set(sw.VARIANTS) and len(ev["groups"]["lalo"]["runs"]) == 2
    md = tmp_path / "docs" / "results" / "ablation.md"
    res = ablation.build([sweep], eval_json, md, command="python experiments/ablation.py report SWEEP")
    text = md.read_text()
    assert (md.parent / "ablation" / "training_curves.png").stat().st_size > 0
    assert (md.parent / "ablation" / "actions.png").stat().st_size > 0
    assert "Equal budgets: yes, every run 32 env steps" in text
    for name in ("lalo_s1", "lalo_s2", "fixed_offset_ref_s1", "fixed_offset_no_ref_s1"):
        assert f"`{name}`" in text
    # Fig. 4 from the events: both curves logged (episodes of 4 steps end), mean over Ours' two seeds
    curves = ablation.curve_stats(runs)
    ep = curves["variants"]["lalo"]["episode_length"]
    assert ep["n"] == 2 and ep["env_steps"] == [16, 32]
    per_run = [curves["runs"][n]["episode_length_final"] for n in ("lalo_s1", "lalo_s2")]
    assert ep["mean"][-1] == pytest.approx(sum(per_run) / 2)
    # the evaluation numbers are lalo-eval's group means, and every metric gets a verdict
    m = ev["groups"]["fixed_offset_no_ref"]["metrics"]["height_error"]
    assert res["table"]["height_error"]["fixed_offset_no_ref"][0] == pytest.approx(m["mean"])
    assert set(res["verdicts"]) == {*ablation.CURVE_METRICS, *ablation.EVAL_METRICS, *ablation.ACTION_METRICS}
    assert res["verdicts"]["height_error"]["verdict"] in ("holds", "holds within noise", "does not hold")
    assert "Does the paper's ordering hold?" in text and "**" + res["verdicts"]["height_error"]["verdict"] in text
    # the archive to carry: no checkpoint of a finished run, everything the report needs
    tgz = sw.pack(sweep, tmp_path / "sweep.tgz")
    names = tarfile.open(tgz).getnames()
    assert "sweep/lalo_s1/config.yaml" in names and "sweep/lalo_s1/summary.json" in names
    assert not any(n.endswith(".pt") for n in names) and any("events.out.tfevents" in n for n in names)
    # a run stopped short of its budget (a time limit or SIGTERM also write a summary) keeps its checkpoint
    short = sweep / "lalo_s1"
    summary = json.loads((short / "summary.json").read_text())
    assert summary["target_iterations"] == 2 and summary["stopped_by"] is None
    (short / "summary.json").write_text(json.dumps({**summary, "iterations": 1, "stopped_by": "SIGTERM"}))
    names = tarfile.open(sw.pack(sweep, tmp_path / "sweep2.tgz")).getnames()
    assert any(n.startswith("sweep/lalo_s1/model_") and n.endswith(".pt") for n in names)


def test_ordering_verdicts():
    ok = {"lalo": (0.01, 0.001, 3), "fixed_offset_ref": (0.02, 0.002, 3), "fixed_offset_no_ref": (0.04, 0.003, 3)}
    assert ablation.ordering(ok, better=-1)["verdict"] == "holds"
    assert ablation.ordering(ok, better=+1)["verdict"] == "does not hold"
    noisy = {**ok, "fixed_offset_ref": (0.02, 0.05, 3)}
    assert ablation.ordering(noisy, better=-1)["verdict"] == "holds within noise"
    missing = {k: v for k, v in ok.items() if k != "fixed_offset_ref"}
    r = ablation.ordering(missing, better=-1)
    assert r["verdict"] == "not measured" and "Ours Fixed Offset" in r["text"]
