"""``lalo-train``: the Hydra training app (conf/config.yaml).

    lalo-train                                        # paper setup: variant=lalo, 4096 envs
    lalo-train variant=fixed_offset_ref seed=2
    lalo-train resume=runs/2026-12-13_17-00-00_lalo_s1
    lalo-train -m variant=lalo,fixed_offset_ref,fixed_offset_no_ref seed=1,2,3   # ablation sweep
"""
from __future__ import annotations

import glob
import json
import logging
import os
import re
import time
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

CONF_DIR = str(Path(__file__).resolve().parents[3] / "conf")
log = logging.getLogger("lalo.train")


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda:0" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} requested but CUDA is not available")
    return name


def resolve_checkpoint(resume: str) -> str:
    """A checkpoint file, or the newest ``model_*.pt`` of a run directory."""
    p = Path(resume)
    if p.is_file():
        return str(p)
    if p.is_dir():
        ckpts = sorted(glob.glob(str(p / "**" / "model_*.pt"), recursive=True),
                       key=lambda f: int(re.findall(r"model_(\d+)", f)[-1]) if re.findall(r"model_(\d+)", f) else -1)
        if not ckpts:
            raise FileNotFoundError(f"resume={resume!r}: no model_*.pt checkpoint in that run directory")
        return ckpts[-1]
    raise FileNotFoundError(f"resume={resume!r}: no such checkpoint file or run directory")


def build_train_cfg(cfg: DictConfig) -> dict[str, Any]:
    from lalo.learning.runner import default_train_cfg

    agent = OmegaConf.to_container(cfg.agent, resolve=True)
    known = {"num_steps_per_env", "num_mini_batches", "init_std", "algorithm", "actor", "critic", "estimator"}
    unknown = set(agent) - known
    if unknown:
        raise ValueError(f"unknown agent config key(s) {sorted(unknown)}; known: {sorted(known)}")
    train = default_train_cfg(num_steps_per_env=agent["num_steps_per_env"], num_mini_batches=agent["num_mini_batches"],
                              max_iterations=cfg.max_iterations, save_interval=cfg.save_interval, init_std=agent["init_std"],
                              estimator=agent["estimator"], experiment_name="lalo", run_name=cfg.run_name, seed=cfg.seed)
    for group in ("algorithm", "actor", "critic"):
        for k, v in (agent.get(group) or {}).items():
            if k not in train[group]:
                raise ValueError(f"unknown agent.{group} key {k!r}; known: {sorted(train[group])}")
            train[group][k] = v
    return train


def train(cfg: DictConfig, run_dir: str) -> str:
    import torch

    import lalo
    from lalo.learning.export import export_policy
    from lalo.learning.runner import LaloRunner

    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    env_cfg = OmegaConf.to_container(cfg.env, resolve=True)
    env_cfg["sim"] = {**env_cfg.get("sim", {}), "num_worlds": int(cfg.num_envs), "device": device}
    env_cfg["seed"] = int(cfg.seed)
    env_cfg["reward"] = OmegaConf.to_container(cfg.reward, resolve=True)
    env_cfg["randomization"] = OmegaConf.to_container(cfg.randomization, resolve=True)
    train_cfg = build_train_cfg(cfg)  # validate before any simulation work
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.yaml"), "w") as f:
        f.write(OmegaConf.to_yaml(cfg, resolve=True))
    t0 = time.time()
    env = lalo.make_env(env_cfg)
    log.info("env ready: %d worlds on %s in %.1f s", env.num_envs, device, time.time() - t0)
    runner = LaloRunner(env, train_cfg, log_dir=run_dir, device=device)
    if cfg.resume:
        ckpt = resolve_checkpoint(cfg.resume)
        runner.load(ckpt)
        log.info("resumed from %s at iteration %d", ckpt, runner.current_learning_iteration)
    runner.learn(int(cfg.max_iterations), init_at_random_ep_len=not cfg.resume)
    if cfg.export:
        out = export_policy(runner, os.path.join(run_dir, "exported"), metadata=env.metadata())
        log.info("exported deployable policy to %s", out)
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"iterations": runner.current_learning_iteration + 1, "last_iteration": runner.current_learning_iteration,
                   "wall_s": time.time() - t0,
                   "env_steps": int(runner.current_learning_iteration + 1) * env.num_envs * train_cfg["num_steps_per_env"]}, f)
    return run_dir


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    train(cfg, HydraConfig.get().runtime.output_dir)


def main() -> None:
    _hydra_main()


if __name__ == "__main__":
    main()
