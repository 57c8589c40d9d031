"""Shared fixtures."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """A run directory of the CPU smoke training (2 envs, 2 iterations; untrained), made once per session.

    Tests must treat it as read-only."""
    from hydra import compose, initialize_config_dir

    from lalo.cli.train import CONF_DIR, train

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=["experiment=smoke", "num_envs=2"])
    run = tmp_path_factory.mktemp("smoke") / "smoke_run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small nets on a shared 2-core CPU: 1 thread is much faster under load
    try:
        train(cfg, str(run))
    finally:
        torch.set_num_threads(threads)
    return run
