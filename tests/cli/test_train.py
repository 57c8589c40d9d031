"""lalo-train end to end on the CPU: config -> env -> runner -> checkpoint -> export -> reload,
resume, the ablation variants and bad overrides."""
from __future__ import annotations

import glob
import json
import os

import pytest
import torch
from hydra import compose, initialize_config_dir

from lalo.cli.train import CONF_DIR, build_train_cfg, resolve_checkpoint, train


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_variants_differ_only_as_the_paper_says():
    ours, fixed_ref, base = (_cfg(f"variant={v}") for v in ("lalo", "fixed_offset_ref", "fixed_offset_no_ref"))
    assert ours.env.actions.offset == "ik" and fixed_ref.env.actions.offset == "fixed" == base.env.actions.offset
    assert ours.env.reference.enabled and fixed_ref.env.reference.enabled and not base.env.reference.enabled
    assert ours.reward == fixed_ref.reward
    assert not base.reward.terms.joint_imitation.enabled and not base.reward.terms.foot_height_tracking.enabled
    assert ours.agent == fixed_ref.agent == base.agent and ours.randomization == base.randomization


def test_table_iv_in_agent_config():
    t = build_train_cfg(_cfg("recipe=paper"))
    a = t["algorithm"]
    assert (a["value_loss_coef"], a["num_learning_epochs"], a["clip_param"], a["entropy_coef"]) == (1.0, 5, 0.2, 0.003)
    assert build_train_cfg(_cfg())["algorithm"]["entropy_coef"] == 0.01  # the omni recipe explores more
    assert (a["gamma"], a["lam"], a["desired_kl"], a["learning_rate"], a["schedule"]) == (0.99, 0.95, 0.01, 1e-3, "adaptive")
    assert t["actor"]["hidden_dims"] == [512, 256, 256]


def test_recipes_differ_only_in_commands_tracking_turning_and_exploration():
    omni, paper = _cfg("recipe=omni"), _cfg("recipe=paper")  # the default, omni_task, is omni + the box task
    assert omni.recipe.name == "omni" and paper.recipe.name == "paper"
    assert omni.env.commands.step_in_place and not paper.env.commands.get("step_in_place", False)
    assert omni.reward.terms.vel_tracking_hard.enabled and not paper.reward.terms.vel_tracking_hard.enabled
    # turning with the hips: the reference's sole yaw and hip_deviation's anchor (docs/recipes.md)
    assert omni.env.reference.turn_with_hip_yaw and not paper.env.reference.turn_with_hip_yaw
    assert omni.reward.terms.hip_deviation.yaw_from_reference and not paper.reward.terms.hip_deviation.yaw_from_reference
    for key in ("actions", "observations", "terminations", "upper_body_curriculum", "sim"):
        assert omni.env[key] == paper.env[key], key
    assert {k: v for k, v in omni.env.reference.items() if k != "turn_with_hip_yaw"} == \
        {k: v for k, v in paper.env.reference.items() if k != "turn_with_hip_yaw"}
    assert omni.randomization == paper.randomization
    differ = ("vel_tracking_hard", "hip_deviation")
    assert {k: v for k, v in omni.reward.terms.items() if k not in differ} == \
        {k: v for k, v in paper.reward.terms.items() if k not in differ}
    assert {k: v for k, v in omni.reward.terms.hip_deviation.items() if k != "yaw_from_reference"} == \
        {k: v for k, v in paper.reward.terms.hip_deviation.items() if k != "yaw_from_reference"}


def test_bad_agent_override_is_named():
    with pytest.raises(ValueError, match="clip_parm"):
        build_train_cfg(_cfg("+agent.algorithm.clip_parm=0.3"))


def test_train_checkpoint_export_reload_resume(tmp_path):
    import lalo

    run = str(tmp_path / "run")
    train(_cfg("experiment=smoke", "num_envs=2"), run)
    ckpts = sorted(glob.glob(os.path.join(run, "model_*.pt")))
    assert ckpts, "no checkpoint written"
    assert os.path.isfile(os.path.join(run, "config.yaml"))
    assert glob.glob(os.path.join(run, "events.out.tfevents.*")), "no TensorBoard log"
    # the exported policy runs from the env's history with the metadata a deployment loop needs
    policy = lalo.load_exported_policy(os.path.join(run, "exported"))
    meta = policy.metadata
    for key in ("joint_names", "default_joint_pos", "kp", "kd", "offset_table", "observation_layout", "history_length", "action_scale"):
        assert key in meta
    env = lalo.make_env(sim={"num_worlds": 2, "device": "cpu"})
    actions = policy(env.get_observations()["history"])
    assert actions.shape == (2, 12) and torch.isfinite(actions).all()
    # resume continues the iteration count
    ckpt = resolve_checkpoint(run)
    it0 = torch.load(ckpt, weights_only=False)["iter"]
    run2 = str(tmp_path / "run2")
    train(_cfg("experiment=smoke", "num_envs=2", f"resume={run}"), run2)
    its = [torch.load(f, weights_only=False)["iter"] for f in glob.glob(os.path.join(run2, "model_*.pt"))]
    assert max(its) > it0
    assert len(glob.glob(os.path.join(run, "model_*.pt"))) == len(ckpts), "resume must not touch the old run"


def test_resume_missing_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="no model_"):
        resolve_checkpoint(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="no such"):
        resolve_checkpoint(str(tmp_path / "nope.pt"))


def test_profile_iterations_writes_the_table_and_trace(tmp_path):
    run = tmp_path / "prof"
    train(_cfg("experiment=smoke", "num_envs=2", "max_iterations=3", "profile_iterations=1", "export=false"), str(run))
    table = (run / "profile.txt").read_text()
    assert "1 iteration(s)" in table
    for marked in ("lalo/env.step", "lalo/ppo_update"):
        assert marked in table, marked
    assert (run / "profile_trace.json").stat().st_size > 0


def test_bad_profile_settings_are_named(tmp_path):
    with pytest.raises(ValueError, match="needs max_iterations >= 7"):
        train(_cfg("experiment=smoke", "num_envs=2", "max_iterations=3", "profile_iterations=5"), str(tmp_path / "p"))
    with pytest.raises(ValueError, match="profile_iterations must be"):
        train(_cfg("experiment=smoke", "num_envs=2", "profile_iterations=-1"), str(tmp_path / "q"))


def test_graph_update_trains_the_real_env(tmp_path):
    """agent.algorithm.graph_update=true end to end on the real env (eager on the CPU): the static-buffer update
    runs, checkpoints carry its learning rate, the logs have the estimator stats."""
    from lalo.learning.runner import load_checkpoint

    run = tmp_path / "gu"
    train(_cfg("experiment=smoke", "num_envs=2", "max_iterations=2", "export=false", "agent.algorithm.graph_update=true"),
          str(run))
    assert build_train_cfg(_cfg("agent.algorithm.graph_update=true"))["algorithm"]["graph_update"] is True
    ckpt = load_checkpoint(sorted(glob.glob(str(run / "model_*.pt")))[-1])
    group_lr = ckpt["optimizer_state_dict"]["param_groups"][0]["lr"]
    assert isinstance(group_lr, float) and 1e-5 <= group_lr <= 1e-2  # a float: loadable with either update


def test_resume_auto_refuses_a_finished_run_without_checkpoint(tmp_path):
    from lalo.cli.train import _auto_checkpoint, run_finished

    assert _auto_checkpoint(str(tmp_path)) is None  # a fresh directory starts from scratch
    (tmp_path / "summary.json").write_text('{"iterations": 5}')
    assert run_finished(tmp_path, 5) and not run_finished(tmp_path, 6)
    with pytest.raises(FileNotFoundError, match="no model_"):
        _auto_checkpoint(str(tmp_path))  # asked for more than it has, nothing to continue from


def test_a_run_stopped_by_a_signal_exits_143_with_its_checkpoint_and_resumes(tmp_path, monkeypatch):
    """lalo-train ended by SIGTERM writes its checkpoint, export and summary but exits 128 + 15, so a scheduler or
    the sweep does not take it for finished; resume=auto continues it."""
    import signal

    from lalo.learning.runner import LaloRunner

    learn = LaloRunner.learn

    def stopped_learn(self, n, init_at_random_ep_len=False):
        learn(self, 1, init_at_random_ep_len)
        self.stop_signal = signal.SIGTERM  # as if a SIGTERM had ended it after its first iteration

    monkeypatch.setattr(LaloRunner, "learn", stopped_learn)
    run = str(tmp_path / "run")
    with pytest.raises(SystemExit) as ex:
        train(_cfg("experiment=smoke", "num_envs=2", "max_iterations=3"), run)
    assert ex.value.code == 128 + signal.SIGTERM
    assert glob.glob(os.path.join(run, "model_*.pt"))
    summary = json.loads(open(os.path.join(run, "summary.json")).read())
    assert summary["stopped_by"] == "SIGTERM" and summary["iterations"] < summary["target_iterations"] == 3
    monkeypatch.setattr(LaloRunner, "learn", learn)
    train(_cfg("experiment=smoke", "num_envs=2", "max_iterations=3", "resume=auto"), run)  # continues, exits 0
