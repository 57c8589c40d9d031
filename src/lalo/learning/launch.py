"""What ``lalo-train`` resolves before it trains, as library functions (``lalo-eval``, ``lalo-export`` and the
sweep use them too): the device, the checkpoint of a run directory, whether a run finished, and the runner's
``train_cfg`` from the Hydra config."""
from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from lalo.learning import run_record
from lalo.learning import schemas
from lalo.learning.agent_config import AgentConfig

__all__ = ["AUTO_RESUME", "build_train_cfg", "compose_train_config", "env_config", "newest_checkpoint",
           "resolve_checkpoint", "resolve_device", "run_finished"]


def compose_train_config(overrides: list[str] | tuple[str, ...] = ()) -> DictConfig:
    """The config ``lalo-train <overrides>`` runs with (Hydra's compose, outside a Hydra app): typed by
    :mod:`lalo.learning.schemas`, so a wrong type or an unknown key fails here, naming it."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from lalo.paths import conf_dir

    schemas.register_schemas()  # reward terms registered since the import are typed too
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def env_config(cfg: DictConfig) -> dict[str, Any]:
    """The env section of a lalo-train config as a plain mapping, with its reward and randomization groups."""
    out = OmegaConf.to_container(cfg.env, resolve=True)
    for group in ("reward", "randomization"):
        out[group] = OmegaConf.to_container(cfg[group], resolve=True)
    return out


def resolve_device(name: str, local_rank: int = 0) -> str:
    """``auto``: ``cuda:{local_rank}`` if CUDA is available, else ``cpu``; a bare ``cuda``: ``cuda:{local_rank}``."""
    import torch

    if name == "auto":
        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} requested but CUDA is not available")
    return f"cuda:{local_rank}" if name == "cuda" else name


def resolve_checkpoint(resume: str) -> str:
    """A checkpoint file, or the newest checkpoint of a run directory: the newest along the branch trained last
    (its ``checkpoints.jsonl`` ledger, :mod:`lalo.learning.run_record`); in a directory without a ledger (runs
    from before it) the ``model_*.pt`` with the highest iteration number."""
    p = Path(resume)
    if p.is_file():
        return str(p)
    if p.is_dir():
        newest = run_record.newest_checkpoint(str(p))
        if newest is not None:
            return newest
        ckpts = sorted(glob.glob(str(p / "**" / "model_*.pt"), recursive=True),
                       key=lambda f: int(re.findall(r"model_(\d+)", f)[-1]) if re.findall(r"model_(\d+)", f) else -1)
        if not ckpts:
            raise FileNotFoundError(f"resume={resume!r}: no model_*.pt checkpoint in that run directory")
        return ckpts[-1]
    raise FileNotFoundError(f"resume={resume!r}: no such checkpoint file or run directory")


AUTO_RESUME = "auto"
"""``resume=auto``: continue the run in the run directory itself (its newest checkpoint) up to ``max_iterations``
iterations *in all*, or start it there if it has none; a run that finished (``summary.json``) is not redone. A sweep
rerun after an interruption (a time limit, a preempted SLURM job) so finishes what is left and nothing more."""


def newest_checkpoint(run_dir: str | os.PathLike) -> str | None:
    """The newest checkpoint of a run directory (as :func:`resolve_checkpoint`), None if it has none. A newest
    checkpoint that its ledger names but that is gone raises ``FileNotFoundError`` (no silent fresh start)."""
    if not Path(run_dir).is_dir():
        return None
    along_branch = run_record.newest_checkpoint(str(run_dir))
    if along_branch is not None:
        return along_branch
    try:
        return resolve_checkpoint(str(run_dir))
    except FileNotFoundError:
        return None


def run_finished(run_dir: str | os.PathLike, max_iterations: int) -> bool:
    """Whether ``run_dir`` holds a finished run of at least ``max_iterations`` iterations (its ``summary.json``)."""
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return False
    try:
        return int(json.loads(path.read_text())["iterations"]) >= int(max_iterations)
    except (ValueError, KeyError, TypeError):
        return False


def build_train_cfg(cfg: DictConfig) -> dict[str, Any]:
    """The runner's ``train_cfg`` from conf/agent and the top-level keys; raises ``ValueError`` (``TrainConfigError``
    for a value that cannot train) naming an unknown or bad key, before any simulation."""
    from lalo.learning.runner import default_train_cfg, validate_train_cfg

    agent = OmegaConf.to_container(cfg.agent, resolve=True)
    known = {f.name for f in dataclasses.fields(AgentConfig)}  # a key forced in with + (the schema has the rest)
    unknown = set(agent) - known
    if unknown:
        raise ValueError(f"unknown agent config key(s) {sorted(unknown)}; known: {sorted(known)}")
    train = default_train_cfg(num_steps_per_env=agent["num_steps_per_env"], num_mini_batches=agent["num_mini_batches"],
                              max_iterations=cfg.max_iterations, save_interval=cfg.save_interval, init_std=agent["init_std"],
                              estimator=agent["estimator"], experiment_name="lalo", run_name=cfg.run_name, seed=cfg.seed,
                              console=str(cfg.get("console", "line")), collapse_guard=agent.get("collapse_guard"))
    for group in ("algorithm", "actor", "critic"):
        for k, v in (agent.get(group) or {}).items():
            if k not in train[group]:
                raise ValueError(f"unknown agent.{group} key {k!r}; known: {sorted(train[group])}")
            train[group][k] = v
    train["max_wall_s"] = cfg.get("max_wall_s")  # lalo.learning.runner: stop (with a checkpoint) after this long
    validate_train_cfg(train)
    return train
