"""lalo-eval end to end on the CPU: a smoke-trained run -> checkpoint + exported policy -> JSON, Markdown, PNGs;
the payload sweep on a real env; resolution of sources and the error paths."""
from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from lalo.cli.eval import EvalOptions, main, parse_payload_grid, resolve_source
from lalo.eval.metrics import METRICS
from lalo.learning.runner import CheckpointError

PNG = b"\x89PNG\r\n\x1a\n"
# may be None when their sample is empty (no touch-down, no loaded foot, a command mode not drawn)
OPTIONAL = {"impact_force_peak": "touchdowns", "impact_force_mean": "touchdowns", "slip_speed_mean": None,
            "slip_speed_max": None, "stumble_rate": None, "height_error_walk": None, "height_error_stand": None,
            "height_error_squat": None, "swing_time_mean": "swings_per_s", "impact_force_p99": "touchdowns",
            "impact_force_p99_bw": "touchdowns", "in_place_swing_fraction": None,  # no zero walk command drawn
            # by command direction: 4 worlds x 1 s need not draw every direction
            **{k: None for k in METRICS if k.startswith(("lin_vel_error_", "speed_ratio_", "yaw_rate_error_", "yaw_ratio_"))
               and k not in ("lin_vel_error_x", "lin_vel_error_y")}}
NONNEG = [k for k in METRICS if k not in ("survival_rate",) and not k.startswith(("speed_ratio_", "yaw_ratio_"))]


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """4 worlds: one thread is faster than two, and much faster when another process holds a core."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def cli_result(smoke_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_out")
    main([str(smoke_run), str(smoke_run / "exported"), "--num-envs", "4", "--duration", "1", "--device", "cpu",
          "--out", str(out), "--steady-after", "0.3", "--payload-grid", "base=0,5", "box=0,2",
          "--payload-duration", "0.3", "--level-sweep", "0", "1", "--level-sweep-duration", "0.3"])
    return out, json.loads((out / "eval.json").read_text())


def test_json_has_every_metric_in_range(cli_result):
    out, res = cli_result
    assert res["protocol"]["num_envs"] == 4 and res["protocol"]["steps"] == 100
    assert [r["kind"] for r in res["runs"]] == ["checkpoint", "exported"]
    for run in res["runs"]:
        m = run["metrics"]
        assert set(METRICS) <= set(m), set(METRICS) - set(m)
        for k in METRICS:
            v = m[k]
            if v is None:
                assert k in OPTIONAL, f"{k} is None"
                if OPTIONAL[k]:
                    assert m[OPTIONAL[k]] == 0
                continue
            assert math.isfinite(v), k
        assert 0.0 <= m["survival_rate"] <= 1.0
        assert all(m[k] >= 0 for k in NONNEG if m[k] is not None)
        assert 0 < m["mean_episode_length"] <= 1.0 + 1e-9
        assert m["stumble_rate"] is None or 0 <= m["stumble_rate"] <= 1
        assert m["env_steps"] == 4 * 100
        assert sum(b["count"] for b in run["height_bins"]) == 400
        assert len(run["actions"]["all"]["counts"]) == 12 and run["actions"]["all"]["samples"] == 400
        with open(out / run["trace_file"]) as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 100 and {"est_vx", "true_vx", "cmd_vx", "est_h", "true_h"} <= set(rows[0])
    # the checkpoint and its export are the same network in the same (seeded) env
    a, b = (r["metrics"] for r in res["runs"])
    for k in METRICS:
        assert (a[k] is None and b[k] is None) or a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), k


def test_aggregation_over_two_inputs(cli_result):
    _, res = cli_result
    assert list(res["groups"]) == ["lalo"]
    g = res["groups"]["lalo"]
    assert len(g["runs"]) == 2
    for k in ("height_error", "lin_vel_error", "est_mse_vx", "survival_rate"):
        vals = [r["metrics"][k] for r in res["runs"]]
        mean = sum(vals) / 2
        assert g["metrics"][k]["mean"] == pytest.approx(mean)
        assert g["metrics"][k]["std"] == pytest.approx(math.sqrt(sum((v - mean) ** 2 for v in vals)), abs=1e-12)
        assert g["metrics"][k]["n"] == 2


def test_fall_factors_cover_every_world_second(cli_result):
    _, res = cli_result
    for run in res["runs"]:
        ff = {f["name"]: f for f in run["fall_factors"]}
        assert {"command_speed", "command_height", "ground_friction", "kp_factor", "action_latency"} <= set(ff)
        for f in ff.values():  # each factor splits the same 4 worlds x 1 s and the same falls
            assert sum(f["world_s"]) == pytest.approx(4.0) and sum(f["falls"]) == run["metrics"]["falls"], f["name"]
            assert len(f["edges"]) == len(f["world_s"]) + 1 == 5
    g = res["groups"]["lalo"]["fall_factors"]
    assert sum(next(f for f in g if f["name"] == "ground_friction")["world_s"]) == pytest.approx(8.0)  # 2 runs pooled


def test_level_sweep_per_level(cli_result):
    out, res = cli_result
    for run in res["runs"]:
        ls = run["level_sweep"]
        assert ls["levels"] == [0.0, 1.0] and ls["envs_per_level"] == [2, 2] and len(ls["cells"]) == 2
        assert all(0.0 <= v <= 1.0 for v in ls["survival_rate"])
        assert all(v is not None and v >= 0 for v in ls["lin_vel_error"])
    g = res["groups"]["lalo"]["level_sweep"]
    assert g["levels"] == [0.0, 1.0] and len(g["survival_rate"]["mean"]) == 2 and g["survival_rate"]["n"] == [2, 2]
    assert "## Robustness to the randomization level" in (out / "report.md").read_text()
    # the payload sweep after it runs at the protocol's level again, not at the sweep's
    assert all(run["payload"]["randomization_level"] == 1.0 for run in res["runs"])
    assert Path(res["files"]["figures"]["level_sweep"]).read_bytes()[:8] == PNG


def test_payload_grid_shape(cli_result):
    _, res = cli_result
    for run in res["runs"]:
        p = run["payload"]
        assert p["base"] == [0.0, 5.0] and p["box"] == [0.0, 2.0] and p["upper_body"] == "carry"
        for key in ("survival_rate", "height_error", "lin_vel_error", "falls", "envs_per_cell"):
            assert len(p[key]) == 2 and all(len(row) == 2 for row in p[key]), key
        assert p["envs_per_cell"] == [[1, 1], [1, 1]]
        assert all(0 <= v <= 1 for row in p["survival_rate"] for v in row)
        assert len(p["cells"]) == 4
    gp = res["groups"]["lalo"]["payload"]
    assert len(gp["survival_rate"]["mean"]) == 2 and len(gp["height_error"]["std"][0]) == 2


def test_markdown_pngs_and_training_curves(cli_result, smoke_run):
    out, res = cli_result
    md = (out / "report.md").read_text()
    for section in ("## Summary", "## Base-height error by commanded height", "## Leg actions in steady walking",
                    "## Payload sweep", "## Training curves", "![actions](actions.png)",
                    "## Falls by command and randomization draw", "| `ground_friction` (-) |"):
        assert section in md
    figs = res["files"]["figures"]
    pngs = [*figs["estimator"], figs["actions"], figs["training_curves"], figs["payload"], figs["fall_factors"]]
    assert len(pngs) == 6
    for p in pngs:
        assert Path(p).read_bytes()[:8] == PNG, p
    (curves,) = res["training_curves"]
    assert curves["run_dir"] == str(smoke_run)
    s = curves["tags"]["Episode_Reward/base_height_tracking"]
    assert s["iteration"] == [0, 1] and s["env_steps"] == [16, 32]  # (it + 1) x 2 envs x 8 steps


def test_payload_sweep_writes_the_masses():
    import lalo
    from lalo.eval.metrics import payload_sweep

    class Zero:
        def __call__(self, h):
            return torch.zeros(h.shape[0], 12)

        def estimate(self, h):
            return torch.zeros(h.shape[0], 36)

    env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"})
    rnd = env.randomizer
    res = payload_sweep(env, Zero(), [0.0, 3.0], [0.0, 1.0], 0.02)
    cell = torch.arange(4) % 4
    mass = env.sim.model_field("body_mass")
    nominal = env.sim.mjm.body_mass
    base_expected = torch.tensor([0.0, 0.0, 3.0, 3.0])[cell]
    box_expected = torch.tensor([0.0, 1.0, 0.0, 1.0])[cell]
    assert torch.allclose(mass[:, rnd._base] - float(nominal[rnd._base]), base_expected, atol=1e-5)
    for k, h in enumerate(rnd._hands):  # half the box on each hand, on top of the Hand Mass Offset row's draw
        assert torch.allclose(mass[:, h] - float(nominal[h]) - rnd.hand_mass_offset[:, k], box_expected / 2, atol=1e-5)
    assert torch.equal(rnd.box_mass, box_expected)
    assert res["envs_per_cell"] == [[1, 1], [1, 1]] and len(res["survival_rate"]) == 2
    with pytest.raises(ValueError, match="cells but only 4 worlds"):
        payload_sweep(env, Zero(), [0.0, 1.0, 2.0], [0.0, 1.0], 0.02)
    with pytest.raises(ValueError, match="non-positive"):
        payload_sweep(env, Zero(), [-100.0], [0.0], 0.02)


# ------------------------------------------------------------------------------------------ sources / errors
def test_resolve_sources(smoke_run, tmp_path):
    s = resolve_source(smoke_run)
    assert s.kind == "checkpoint" and s.policy_path.endswith("model_1.pt") and s.group == "lalo"
    assert s.run_dir == str(smoke_run) and s.config is not None
    e = resolve_source(smoke_run / "exported")
    assert e.kind == "exported" and e.run_dir == str(smoke_run) and e.metadata["offset"] == "ik"
    assert resolve_source(smoke_run / "exported" / "policy.pt").kind == "exported"
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(smoke_run / "model_0.pt", lone / "model_0.pt")
    c = resolve_source(lone / "model_0.pt", group_by="source")
    assert c.kind == "checkpoint" and c.run_dir is None and c.config is None and c.group == c.label


def test_default_resolves_to_the_shipped_policy():
    from lalo.policies import default_policy

    src = resolve_source("default")
    assert src.kind == "exported" and Path(src.policy_path) == default_policy()


def test_missing_and_corrupt_inputs(smoke_run, tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no such"):
        resolve_source(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="neither"):
        resolve_source(tmp_path)
    bad = tmp_path / "model_7.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        resolve_source(bad)
    run = tmp_path / "run_without_ckpt"
    run.mkdir()
    shutil.copy(smoke_run / "config.yaml", run / "config.yaml")
    with pytest.raises(FileNotFoundError, match="without a checkpoint"):
        resolve_source(run)
    moved = tmp_path / "newest_moved"  # the ledger's newest checkpoint was moved away; an older one is there
    shutil.copytree(smoke_run, moved, ignore=shutil.ignore_patterns("exported"))
    newest = max(moved.glob("model_*.pt"), key=lambda f: int(f.stem.split("_")[1]))
    newest.rename(tmp_path / newest.name)
    with pytest.raises(FileNotFoundError, match=r"is missing; pass a checkpoint file"):
        resolve_source(moved)
    half = tmp_path / "half_export"
    half.mkdir()
    shutil.copy(smoke_run / "exported" / "policy.pt", half / "policy.pt")
    with pytest.raises(FileNotFoundError, match="policy.json"):
        resolve_source(half)
    # the CLI: a clean message and exit status 1, before any simulation
    with pytest.raises(SystemExit) as ex:
        main([str(bad), "--num-envs", "4", "--device", "cpu", "--out", str(tmp_path / "o")])
    assert ex.value.code == 1
    assert "lalo-eval: error:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as ex:
        main([str(smoke_run), str(tmp_path / "nope"), "--num-envs", "4", "--device", "cpu",
              "--out", str(tmp_path / "o")])
    assert ex.value.code == 1 and "no such" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, message", [
    (["--num-envs", "0"], "--num-envs"),
    (["--duration", "-1"], "--duration"),
    (["--trace-env", "9"], "--trace-env"),
    (["--payload-grid", "mass=1,2"], "unknown key"),
    (["--payload-grid", "box=a,b"], "numbers"),
    (["--payload-grid", "base=0,1,2", "box=0,1"], "cells"),
    (["--payload-grid", "box=-1"], "box masses"),
    (["--rho", "2"], "--rho"),
    (["--randomization-level", "1.5"], "--randomization-level"),
    (["--level-sweep", "0", "2"], "--level-sweep"),
    (["--level-sweep", "0", "1", "--no-randomization"], "needs randomization"),
    (["--upper-body", "waving"], "invalid choice"),
])
def test_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as ex:
        main(["somewhere", "--num-envs", "4", *argv] if "--num-envs" not in argv else ["somewhere", *argv])
    assert ex.value.code == 2
    assert message in capsys.readouterr().err


def test_parse_payload_grid_and_options():
    assert parse_payload_grid(["base=0,5,10", "box=0,2.5,5"]) == ((0.0, 5.0, 10.0), (0.0, 2.5, 5.0))
    assert parse_payload_grid(["box=1"]) == ((0.0,), (1.0,))
    with pytest.raises(ValueError, match="twice"):
        parse_payload_grid(["box=1", "box=2"])
    with pytest.raises(ValueError, match="KEY=V1"):
        parse_payload_grid(["5kg"])
    EvalOptions().validate()  # the paper's defaults are valid


def test_height_commands_are_evaluated_as_trained(smoke_run, tmp_path):
    """lalo-eval ramps z_b* only for policies trained with commands.height_rate; older runs/exports step."""
    from omegaconf import OmegaConf

    from lalo.cli.eval import EvalOptions, env_config

    opts = EvalOptions(num_envs=2, device="cpu")
    run = resolve_source(smoke_run)
    assert env_config(run, opts, 0, "cpu")["commands"]["height_rate"] == 0.5
    exported = resolve_source(smoke_run / "exported")
    exported.config = None  # as if the export had been copied away from its run directory
    assert env_config(exported, opts, 0, "cpu")["commands"]["height_rate"] == 0.5  # from policy.json
    old = tmp_path / "old_run"
    old.mkdir()
    cfg = OmegaConf.load(smoke_run / "config.yaml")
    del cfg.env.commands["height_rate"]  # a run from before the option existed
    OmegaConf.save(cfg, old / "config.yaml")
    shutil.copy(smoke_run / "model_1.pt", old / "model_1.pt")
    assert env_config(resolve_source(old), opts, 0, "cpu")["commands"]["height_rate"] is None


def test_randomization_level_holds_every_world(smoke_run):
    """--randomization-level L: every world at level L of the per-world curriculum, frozen; default: full table."""
    import lalo
    from lalo.cli.eval import EvalOptions, env_config

    run = resolve_source(smoke_run)
    full = env_config(run, EvalOptions(num_envs=2, device="cpu"), 0, "cpu")["randomization"]["curriculum"]
    assert full["enabled"] is False
    cfg = env_config(run, EvalOptions(num_envs=3, device="cpu", randomization_level=0.4), 0, "cpu")
    cur = cfg["randomization"]["curriculum"]
    assert cur["enabled"] is True and cur["level_init"] == 0.4 and cur["level_step"] == 0.0
    cfg["terminations"] = {**(cfg.get("terminations") or {}), "episode_length_s": 0.05}  # time-outs every 5 steps
    env = lalo.make_env(cfg)
    ended = 0
    for _ in range(12):
        _, _, dones, _ = env.step(torch.zeros(3, env.num_actions))
        ended += int(dones.sum())
    assert ended >= 3  # episodes ended, and no level moved
    assert torch.allclose(env.randomizer.level, torch.full((3,), 0.4))


def test_level_sweep_draws_each_world_at_its_level(smoke_run):
    """Level-0 worlds get the nominal reset rows (PD factors 1, the shortest latency), level-1 worlds the table."""
    import lalo
    from lalo.cli.eval import env_config
    from lalo.eval.metrics import level_sweep

    class Still:
        def __call__(self, history):
            return torch.zeros(history.shape[0], env.num_actions)

        def estimate(self, history):
            return torch.zeros(history.shape[0], 4)

    env = lalo.make_env(env_config(resolve_source(smoke_run), EvalOptions(num_envs=6, device="cpu"), 0, "cpu"))
    res = level_sweep(env, Still(), [0.0, 1.0], 0.05)
    rz = env.randomizer
    lvl0, lvl1 = torch.arange(6) % 2 == 0, torch.arange(6) % 2 == 1
    assert torch.equal(rz.level, lvl1.float())
    assert bool((rz.kp_factor[lvl0] == 1.0).all()) and bool((rz.kp_factor[lvl1] != 1.0).any())
    assert int(rz.action_delay[lvl0].max()) == int(rz.action_delay[lvl0].min()) < int(rz.action_delay[lvl1].max())
    assert res["envs_per_level"] == [3, 3] and len(res["survival_rate"]) == 2


def test_targets_are_checked_in_json_and_markdown(cli_result):
    """Every group gets one verdict per row of conf/eval/targets.yaml; the verdict follows the value."""
    from lalo.eval.targets import load_targets

    out, res = cli_result
    rows = load_targets()
    assert len(res["targets"]) == len(rows)
    for g in res["groups"].values():
        assert [v["metric"] for v in g["targets"]] == [t.metric for t in rows]
        for v in g["targets"]:
            if v["metric"] == "payload_survival_rate":  # the grid here is base=0,5 x box=0,2: no target cell
                assert v["status"] == "not measured" and v["value"] is None
                continue
            if v["value"] is None:  # 4 worlds x 1 s need not draw every command direction, nor a touch-down
                assert v["status"] == "not measured" and v["metric"] in OPTIONAL, v
                continue
            assert v["status"] in ("met", "missed")
            ok = v["value"] <= v["threshold"] if v["op"] == "max" else v["value"] >= v["threshold"]
            assert (v["status"] == "met") == ok and v["margin"] == pytest.approx(v["value"] - v["threshold"])
    md = (out / "report.md").read_text()
    assert "## Targets" in md and md.index("## Targets") < md.index("## Summary")
    assert "`survival_rate` ≥ 0.99" in md


def test_a_bad_targets_file_fails_before_any_simulation(smoke_run, tmp_path, capsys):
    bad = tmp_path / "targets.yaml"
    bad.write_text("targets:\n  - {metric: survival, min: 0.9}\n")
    with pytest.raises(SystemExit) as ex:
        main([str(smoke_run), "--num-envs", "4", "--device", "cpu", "--out", str(tmp_path / "o"), "--targets", str(bad)])
    assert ex.value.code == 1 and "unknown metric 'survival'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
