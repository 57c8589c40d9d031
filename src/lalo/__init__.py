"""lalo: load-aware humanoid locomotion (MuJoCo Warp + rsl-rl).

Public API::

    import lalo
    robot = lalo.load_robot("tiangong2pro")
    env = lalo.make_env(sim={"num_worlds": 4096, "device": "cuda:0"})   # rsl-rl VecEnv
    runner = lalo.LaloRunner(env, lalo.default_train_cfg(), log_dir="runs/x", device="cuda:0")
    policy = lalo.load_exported_policy("runs/x/exported")                 # deployment
    policy = lalo.load_exported_policy(lalo.default_policy())             # the shipped policy
"""
from __future__ import annotations

from typing import Any

from lalo.robot import Robot, RobotConfigError, load_robot

__version__ = "0.1.0"
_LAZY = {
    "make_env": "lalo.env.env", "LaloEnv": "lalo.env.env", "EnvConfig": "lalo.env.config",
    "LaloRunner": "lalo.learning.runner", "default_train_cfg": "lalo.learning.runner",
    "load_exported_policy": "lalo.learning.export", "export_policy": "lalo.learning.export",
    "default_policy": "lalo.policies",
}
__all__ = ["Robot", "RobotConfigError", "load_robot", *_LAZY]


def __getattr__(name: str) -> Any:  # lazy: importing lalo does not start Warp or torch
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lalo' has no attribute {name!r}")
