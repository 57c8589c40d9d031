"""Bad-input tests (issue 19, item 4): consumers of policy.json never fall back silently.

Copies of the shipped policy (lalo.default_policy()) with a key removed, renamed or added are given to lalo-eval,
the sim-to-sim loop behind lalo-play and load_exported_policy; each must fail naming the key, before any simulation.
"""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

import lalo
from lalo.cli.eval import main as lalo_eval
from lalo.cli.eval import resolve_source
from lalo.eval.sim2sim import Sim2SimRunner
from lalo.learning.export import load_exported_policy
from lalo.policy_json import DEPLOYMENT_KEYS, MODEL_KEYS, OPTIONAL_KEYS, MetadataError


def _export_copy(tmp_path: Path, edit) -> Path:
    out = tmp_path / "exported"
    shutil.copytree(lalo.default_policy(), out)
    meta = json.loads((out / "policy.json").read_text())
    edit(meta)
    (out / "policy.json").write_text(json.dumps(meta))
    return out


def _no_simulation(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("an env was built from a policy.json that should have been refused")

    monkeypatch.setattr(lalo, "make_env", fail)


def _rename(meta: dict, old: str, new: str) -> None:
    meta[new] = meta.pop(old)


EDITS = {  # name: (edit, what the error must name)
    "missing action_scale": (lambda m: m.pop("action_scale"), r"lacks key\(s\) \['action_scale'\]"),
    "renamed action_scale": (lambda m: _rename(m, "action_scale", "action_scale_rad"),
                             r"lacks key\(s\) \['action_scale'\] and has unknown key\(s\) \['action_scale_rad'\]"),
    "unknown key": (lambda m: m.update(obs_scales={"ang_vel": 0.25}), r"has unknown key\(s\) \['obs_scales'\]"),
    "missing kp": (lambda m: m.pop("kp"), r"lacks key\(s\) \['kp'\]"),
    "missing command": (lambda m: m.pop("command"), r"lacks key\(s\) \['command'\]"),
}


@pytest.mark.parametrize("name", list(EDITS))
def test_lalo_eval_refuses_a_policy_json_with_a_missing_or_unknown_key(name, tmp_path, monkeypatch, capsys):
    edit, message = EDITS[name]
    policy = _export_copy(tmp_path, edit)
    _no_simulation(monkeypatch)
    with pytest.raises(SystemExit) as exit_:
        lalo_eval([str(policy), "--num-envs", "2", "--duration", "0.2", "--device", "cpu", "--out", str(tmp_path / "o")])
    assert exit_.value.code == 1
    err = capsys.readouterr().err
    assert re.search(f"lalo-eval: error: .*policy.json: policy.json {message}", err), err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", list(EDITS))
def test_the_sim2sim_loop_behind_lalo_play_refuses_it_too(name, tmp_path):
    edit, message = EDITS[name]
    with pytest.raises(MetadataError, match=message):
        Sim2SimRunner(_export_copy(tmp_path, edit))


@pytest.mark.parametrize("key", ["num_actions", "input_shape", "history_length"])
def test_load_exported_policy_refuses_a_model_section_without_a_key(key, tmp_path):
    policy = _export_copy(tmp_path, lambda m: m["model"].pop(key))
    with pytest.raises(MetadataError, match=rf"'model' section lacks key\(s\) \['{key}'\]"):
        load_exported_policy(policy)


def test_load_exported_policy_refuses_a_model_section_that_disagrees_with_policy_pt(tmp_path):
    policy = _export_copy(tmp_path, lambda m: m["model"].update(num_actions=13, output_shape=["batch", 13]))
    with pytest.raises(MetadataError, match="disagrees with policy.pt"):
        load_exported_policy(policy)


def test_a_run_config_that_contradicts_its_export_is_named(smoke_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    meta = json.loads((run / "exported" / "policy.json").read_text())
    meta["action_scale"] = 0.5  # the run's config.yaml says 0.25
    (run / "exported" / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(MetadataError, match="exported with action_scale 0.5 but .*config.yaml' says 0.25"):
        resolve_source(run / "exported")


def test_the_writer_writes_exactly_the_checked_keys(smoke_run):
    """LaloEnv.metadata() + export_policy's model section == the keys every consumer checks (lalo.policy_json)."""
    meta = json.loads((smoke_run / "exported" / "policy.json").read_text())
    assert sorted(meta) == sorted(DEPLOYMENT_KEYS)
    assert sorted(meta["model"]) == sorted(MODEL_KEYS)
    shipped = json.loads((Path(lalo.default_policy()) / "policy.json").read_text())
    assert set(shipped) <= set(DEPLOYMENT_KEYS) | set(OPTIONAL_KEYS)
