"""Typed configs through Hydra (issue 21, item 3): the schema (lalo.learning.schemas) makes Hydra reject a wrong type
or an unknown key when it composes lalo-train's config, naming the key; `lalo-train --cfg job` shows the defaults;
one did-you-mean helper and the domain checks (lalo.config_checks)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import yaml
from hydra.errors import ConfigCompositionException

from lalo.config_checks import check_choice, check_in, check_number, check_positive_int, check_range, did_you_mean
from lalo.env.config import EnvConfigError, env_config_from_dict, upgrade_renamed_keys
from lalo.env.rewards import REGISTRY, reward_schema
from lalo.learning.launch import compose_train_config, env_config


@pytest.mark.parametrize("override, full_key, reason", [
    # a value of the wrong type
    ("env.commands.zero_threshold=fast", "env.commands.zero_threshold", "could not be converted to Float"),
    ("env.observations.history_length=2.5", "env.observations.history_length", "could not be converted to Integer"),
    ("env.reference.enabled=maybe", "env.reference.enabled", "is not a valid bool"),
    ("env.upper_body_curriculum.task_motion.probability=often", "env.upper_body_curriculum.task_motion.probability",
     "could not be converted to Float"),
    ("reward.terms.foot_slip.weight=heavy", "reward.terms.foot_slip.weight", "could not be converted to Float"),
    ("reward.terms.stand_still.height_tolerance=loose", "reward.terms.stand_still.height_tolerance", "Float"),
    ("randomization.ground_friction.range=[0.1,high]", "randomization.ground_friction.range[1]", "Float"),
    ("agent.estimator.latent_dim=big", "agent.estimator.latent_dim", "Integer"),
    ("agent.collapse_guard.enabled=sometimes", "agent.collapse_guard.enabled", "bool"),
    ("num_envs=many", "num_envs", "Integer"),
    # an unknown key: the error names the schema dataclass that lacks it
    ("env.commands.foo=1", "env.commands.foo", "Key 'foo' not in 'CommandConfig'"),
    ("env.upper_body_curriculum.rate=1", "env.upper_body_curriculum.rate", "not in 'UpperBodyCurriculumConfig'"),
    ("env.upper_body_curriculum.task_motion.probabilty=0.1", "env.upper_body_curriculum.task_motion.probabilty",
     "not in 'TaskMotionConfig'"),
    ("reward.terms.foot_slip.force_treshold=2.0", "reward.terms.foot_slip.force_treshold", "not in 'FootSlipTerm'"),
    ("reward.terms.foot_slipp.weight=1.0", "reward.terms.foot_slipp", "Key 'foot_slipp' not in 'RewardTerms'"),
    ("randomization.ground_friction.rnage=[0.1,1.0]", "randomization.ground_friction.rnage", "not in 'Row'"),
    ("agent.estimator.num_protos=8", "agent.estimator.num_protos", "not in 'EstimatorConfig'"),
    ("agent.collapse_guard.patiense=3", "agent.collapse_guard.patiense", "not in 'CollapseGuardConfig'"),
    ("num_env=8", "num_env", "Key 'num_env' not in 'TrainConfig'"),
])
def test_a_bad_override_fails_at_composition_naming_the_key(override, full_key, reason):
    with pytest.raises(ConfigCompositionException) as err:
        compose_train_config([override])
    key = override.split("=")[0]
    assert f"override {key}=" in str(err.value) or f"Could not override '{key}'" in str(err.value)
    cause = err.value.__cause__
    assert cause.full_key == full_key and reason in str(cause)


def test_the_old_curriculum_key_fails_naming_the_new_one():
    with pytest.raises(ConfigCompositionException, match=r"Could not override 'env\.curriculum\.mode'"):
        compose_train_config(["env.curriculum.mode=external"])
    with pytest.raises(EnvConfigError, match="env.curriculum was renamed env.upper_body_curriculum"):
        env_config_from_dict({"curriculum": {"mode": "external"}})
    # the config.yaml of a run saved before the rename still builds its env (lalo-eval of old runs)
    old = upgrade_renamed_keys({"curriculum": {"mode": "external", "rho_init": 0.3}})
    assert env_config_from_dict(old).upper_body_curriculum.rho_init == 0.3


def test_composed_config_is_typed_and_builds_the_env_config():
    cfg = compose_train_config(["variant=fixed_offset_ref", "env.commands.zero_threshold=0.2",
                                "reward.terms.torque.joints=all"])
    assert cfg.env.commands.zero_threshold == 0.2 and cfg.env.reference.clearance == 0.08
    assert cfg.env.actions.offset == "fixed" and cfg.reward.terms.base_height_tracking.weight == 2.0
    assert cfg.agent.estimator.activation == "elu"  # not in conf/agent/ppo.yaml: the schema's default
    assert list(cfg.reward.terms) == list(REGISTRY)  # one typed entry per registered term, in Table II order
    env = env_config_from_dict({**env_config(cfg), "sim": {"num_worlds": 1, "device": "cpu"}})
    assert env.commands.zero_threshold == 0.2 and env.actions.offset == "fixed"
    assert env.reward["terms"]["torque"]["joints"] == "all"


def test_reward_schema_comes_from_the_term_functions():
    schema = reward_schema()()
    assert schema.terms.foot_slip.force_threshold == 1.0 and schema.terms.torque.joints == "legs"
    assert schema.terms.stand_still.height_tolerance == 0.01 and schema.terms.collision.weight == 0.0


def test_cfg_job_prints_every_default():
    out = subprocess.run([sys.executable, "-m", "lalo.cli.train", "--cfg", "job"], capture_output=True, text=True,
                         timeout=180, env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr
    cfg = yaml.safe_load(out.stdout)
    assert cfg["num_envs"] == 4096 and cfg["env"]["sim"]["num_worlds"] == "${num_envs}"
    assert cfg["env"]["commands"]["walk_mix"]["omni"] == 0.5          # the omni recipe
    assert cfg["env"]["upper_body_curriculum"]["update_interval_steps"] == 24
    assert cfg["agent"]["estimator"]["lr_follows_ppo"] is False        # defaults the YAML does not write
    assert cfg["agent"]["algorithm"]["use_clipped_value_loss"] is True
    assert cfg["reward"]["terms"]["joint_vel_limit"] == {"weight": -0.1, "enabled": True, "soft_ratio": 0.9,
                                                         "joints": "legs"}
    assert cfg["randomization"]["restitution"]["min_damping_ratio"] == 0.2


def test_did_you_mean():
    assert did_you_mean("foot_slipp", ["foot_slip", "foot_stumble"]) == " (did you mean 'foot_slip'?)"
    assert did_you_mean("offst", ["offset", "scale"], prefix="env.actions.") == " (did you mean env.actions.'offset'?)"
    assert did_you_mean("zzz", ["offset", "scale"]) == ""
    with pytest.raises(EnvConfigError, match=r"unknown config key env\.commands\.'lin_vel_xx' \(did you mean "
                                             r"env\.commands\.'lin_vel_x'\?\)"):
        env_config_from_dict({"commands": {"lin_vel_xx": [0.0, 1.0]}})


@pytest.mark.parametrize("check, args, message", [
    (check_positive_int, (0, "agent.num_steps_per_env"), "agent.num_steps_per_env must be an integer >= 1, got 0"),
    (check_positive_int, (2.0, "n"), "n must be an integer >= 1, got 2.0"),
    (check_positive_int, (True, "n"), "n must be an integer >= 1, got True"),
    (check_number, (float("nan"), "lr"), "lr must be a finite number, got nan"),
    (check_number, ("1e-5", "lr"), "YAML 1.1 reads '1e-5' as a string"),
    (check_number, (float("inf"), "lr", ValueError), "lr must be a finite number, got inf"),
    (check_range, ((1.0, -1.0), "commands.lin_vel_x"), r"commands.lin_vel_x = \[1.0, -1.0\] is not a range"),
    (check_range, ((0.0, float("inf")), "r"), "is not a range"),
    (check_range, ((0.0,), "r"), r"r must be a range \[lo, hi\], got \(0.0,\)"),
    (check_in, (1.5, "rho_init", 0.0, 1.0), r"rho_init must lie in \[0.0, 1.0\], got 1.5"),
    (check_choice, ("fixd", "actions.offset", ("ik", "fixed")), "did you mean 'fixed'"),
])
def test_domain_checks_name_the_key(check, args, message):
    with pytest.raises(ValueError, match=message):
        check(*args)


def test_domain_checks_pass_good_values_and_raise_the_callers_error():
    assert check_positive_int(3, "n") == 3 and check_number(2, "x", positive=True) == 2.0
    assert check_range([0, 1], "r") == (0.0, 1.0) and check_in(1.0, "x", 0.0, 1.0) == 1.0
    with pytest.raises(EnvConfigError, match="x must be a finite number > 0, got 0"):
        check_number(0, "x", EnvConfigError, positive=True)
    with pytest.raises(ValueError, match=r"x must lie in \(0.0, 1.0\]"):
        check_in(0.0, "x", 0.0, 1.0, open_low=True)
    with pytest.raises(EnvConfigError, match="upper_body_curriculum.rho_init"):
        env_config_from_dict({"upper_body_curriculum": {"rho_init": 2.0}})


def test_lalo_eval_reads_the_config_of_a_run_saved_before_the_rename():
    from omegaconf import OmegaConf

    from lalo.eval.options import EvalOptions
    from lalo.eval.sources import Source, env_config as eval_env_config

    saved = OmegaConf.to_container(compose_train_config(["env.upper_body_curriculum.rho_init=0.3"]), resolve=True)
    saved["env"]["curriculum"] = saved["env"].pop("upper_body_curriculum")  # as lalo-train wrote it before
    del saved["env"]["sim"]["num_worlds"], saved["env"]["sim"]["device"]
    source = Source(path="old", kind="checkpoint", policy_path="old/model_1.pt", run_dir="old",
                    config=OmegaConf.create(saved))
    env = eval_env_config(source, EvalOptions(num_envs=2, device="cpu", upper_body="curriculum", rho=0.7), 0, "cpu")
    assert "curriculum" not in env and env["upper_body_curriculum"]["rho_init"] == 0.7  # frozen at --rho
    cfg = env_config_from_dict(env)
    assert cfg.upper_body_curriculum.mode == "curriculum" and cfg.upper_body_curriculum.rho_step == 0.0
    assert cfg.sim.num_worlds == 2 and cfg.reward["terms"]["foot_slip"]["weight"] == -0.25
