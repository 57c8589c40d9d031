"""Bad-input tests (issue 19, item 3): every bad value fails before any simulation, naming its key; a learning
phase whose losses explode stops with a clear message and keeps the last good checkpoint."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

import lalo
from lalo.cli.train import CONF_DIR, train
from lalo.learning.collapse_guard import CollapseGuardConfig, LossExplosionError
from lalo.learning.runner import LaloRunner, TrainConfigError, default_train_cfg, load_checkpoint

WRONG_TYPES = [  # (override, the key the error must name): Hydra's schema (lalo.learning.schemas) rejects them
    ("num_envs=2.7", "num_envs"),
    ("num_envs=abc", "num_envs"),
    ("save_interval=1.5", "save_interval"),
    ("agent.algorithm.learning_rate=fast", "agent.algorithm.learning_rate"),
    ("env.commands.zero_threshold=abc", "env.commands.zero_threshold"),
]
BAD = [  # (override, the key the error must name): the right type, a value that cannot train
    ("num_envs=0", "num_envs"),
    ("max_iterations=0", "max_iterations"),
    ("max_iterations=-3", "max_iterations"),
    ("save_interval=0", "save_interval"),
    ("agent.init_std=inf", "agent.init_std"),
    ("agent.init_std=nan", "agent.init_std"),
    ("agent.init_std=0", "agent.init_std"),
    ("agent.init_std=-1", "agent.init_std"),
    ("agent.algorithm.learning_rate=nan", "agent.algorithm.learning_rate"),
    ("agent.algorithm.learning_rate=-1e-3", "agent.algorithm.learning_rate"),
    ("agent.algorithm.learning_rate=0", "agent.algorithm.learning_rate"),
    ("agent.algorithm.learning_rate=inf", "agent.algorithm.learning_rate"),
    ("agent.estimator.learning_rate=inf", "learning_rate"),
    ("agent.estimator.learning_rate=-1", "learning_rate"),
    ("agent.num_steps_per_env=0", "agent.num_steps_per_env"),
    ("agent.collapse_guard.max_loss=0", "max_loss"),
]


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=["experiment=smoke", *overrides])


@pytest.mark.parametrize("override, key", BAD, ids=[b[0] for b in BAD])
def test_a_bad_value_is_named_before_any_simulation(override, key, tmp_path, monkeypatch):
    def no_simulation(*args, **kwargs):
        raise AssertionError("the env was built before the bad value was found")

    monkeypatch.setattr(lalo, "make_env", no_simulation)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        train(_cfg(override), str(tmp_path / "run"))
    assert not (tmp_path / "run" / "model_0.pt").exists()


@pytest.mark.parametrize("override, key", WRONG_TYPES, ids=[b[0] for b in WRONG_TYPES])
def test_a_wrong_type_fails_when_hydra_composes_the_config(override, key):
    with pytest.raises(ConfigCompositionException) as err:
        _cfg(override)
    assert f"Error merging override {override}" in str(err.value)
    cause = err.value.__cause__
    assert "could not be converted" in str(cause) and cause.full_key == key


def test_lalo_train_exits_nonzero_naming_the_key(tmp_path):
    out = subprocess.run([sys.executable, "-m", "lalo.cli.train", "experiment=smoke", "max_iterations=0",
                          f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode != 0
    assert "TrainConfigError: max_iterations must be an integer >= 1, got 0" in out.stderr
    assert not (tmp_path / "run" / "summary.json").exists() and not (tmp_path / "run" / "exported").exists()


def test_the_runner_checks_its_train_cfg_too():
    cfg = default_train_cfg(save_interval=0)
    with pytest.raises(TrainConfigError, match="save_interval"):
        LaloRunner(None, cfg)  # type: ignore[arg-type]  # fails before it looks at the env


def test_exploding_losses_stop_and_keep_the_last_good_checkpoint(tmp_path):
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, seed=5)
        cfg = default_train_cfg(num_steps_per_env=8, save_interval=1, num_mini_batches=2, console="none")
        runner = LaloRunner(env, cfg, log_dir=str(tmp_path), device="cpu")
        runner.learn(1)  # iteration 0 at Table IV's learning rate: model_0.pt
        good = load_checkpoint(tmp_path / "model_0.pt")
        runner.alg.learning_rate = 5.0  # the case: the value loss reaches ~1e19-1e23
        with pytest.raises(LossExplosionError) as err:
            runner.learn(2)
    finally:
        torch.set_num_threads(threads)
    msg = str(err.value)
    assert "iteration 1 exploded" in msg and "value" in msg and "agent.collapse_guard.max_loss" in msg
    assert f"the last good checkpoint is {tmp_path / 'model_0.pt'} (iteration 0)" in msg
    assert sorted(p.name for p in tmp_path.glob("model_*.pt")) == ["model_0.pt"], "the exploded weights were saved"
    assert all(torch.isfinite(v).all() for v in good["actor_state_dict"].values())


def test_max_loss_must_be_positive():
    with pytest.raises(ValueError, match="max_loss"):
        CollapseGuardConfig.from_dict({"max_loss": -1.0})
