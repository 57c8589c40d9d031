"""The rsl-rl ``train_cfg`` of :class:`~lalo.learning.runner.LaloRunner` (paper Table IV) and its checks."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any

from lalo.config_checks import check_number, check_positive_int
from lalo.learning.agent_config import AlgorithmConfig, NetworkConfig
from lalo.learning.algorithm import CRITIC_GROUP, ESTIMATE_GROUP, POLICY_GROUP
from lalo.learning.collapse_guard import CollapseGuardConfig
from lalo.learning.estimator import EstimatorConfig

__all__ = ["TrainConfigError", "default_train_cfg", "validate_train_cfg"]


def default_train_cfg(
    *,
    num_steps_per_env: int = 24,
    num_mini_batches: int = 4,
    max_iterations: int = 10000,
    save_interval: int = 100,
    init_std: float = 1.0,
    estimator: EstimatorConfig | Mapping[str, Any] | None = None,
    experiment_name: str = "lalo",
    run_name: str = "",
    logger: str | dict = "tensorboard",
    seed: int = 1,
    console: str = "line",
    collapse_guard: CollapseGuardConfig | Mapping[str, Any] | None = None,
    max_wall_s: float | None = None,
) -> dict[str, Any]:
    """rsl-rl 5.5.1 ``train_cfg`` for :class:`LaloRunner` with the PPO settings of paper Table IV.

    ``max_wall_s``: :meth:`LaloRunner.learn` stops after the first iteration that ends this many seconds after the
    runner was built, with that iteration's checkpoint (None: no limit).
    ``max_iterations``, ``experiment_name`` and ``seed`` are not read by rsl-rl; they are carried for launch scripts.
    ``console``: ``line`` (one line per iteration, :mod:`lalo.learning.progress`), ``full`` (rsl-rl's block) or ``none``.
    """
    est_cfg = EstimatorConfig.from_dict(estimator)
    return {
        "num_steps_per_env": num_steps_per_env,
        "max_iterations": max_iterations,
        "save_interval": save_interval,
        "experiment_name": experiment_name,
        "run_name": run_name,
        "max_wall_s": max_wall_s,
        "logger": copy.deepcopy(logger),
        "seed": seed,
        "console": console,
        "check_for_nan": True,
        "collapse_guard": CollapseGuardConfig.from_dict(collapse_guard).to_dict(),  # ours: lalo.learning.collapse_guard
        "obs_groups": {"actor": [POLICY_GROUP, ESTIMATE_GROUP], "critic": [CRITIC_GROUP]},
        "actor": {"class_name": "MLPModel", **dataclasses.asdict(NetworkConfig()),  # Table IV (lalo.learning.agent_config)
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": init_std, "std_type": "scalar"}},
        "critic": {"class_name": "MLPModel", **dataclasses.asdict(NetworkConfig())},  # asymmetric, on "critic"
        "algorithm": {"class_name": "lalo.learning.runner:LaloPPO", **AlgorithmConfig().to_dict(),  # Table IV
                      "num_mini_batches": num_mini_batches, "estimator_cfg": est_cfg.to_dict()},
    }


class TrainConfigError(ValueError):
    """A training setting has a value that cannot train (named by its lalo-train key)."""


def validate_train_cfg(cfg: Mapping[str, Any]) -> None:
    """Reject a ``train_cfg`` value that cannot train, naming its lalo-train key (``agent.*`` in conf/agent/ppo.yaml).

    Called by :class:`LaloRunner` before it builds anything, and by ``lalo-train`` before any simulation.

    Raises:
        TrainConfigError: an iteration count, interval or batch count that is not an integer >= 1; an ``init_std``
            or learning rate that is not a finite number > 0.
    """
    alg = cfg.get("algorithm", {})
    ints = {"max_iterations": cfg.get("max_iterations"), "save_interval": cfg.get("save_interval"),
            "agent.num_steps_per_env": cfg.get("num_steps_per_env"),
            "agent.num_mini_batches": alg.get("num_mini_batches"),
            "agent.algorithm.num_learning_epochs": alg.get("num_learning_epochs")}
    for key, value in ints.items():
        check_positive_int(value, key, TrainConfigError)
    std = cfg.get("actor", {}).get("distribution_cfg", {}).get("init_std")
    floats = {"agent.init_std": std, "agent.algorithm.learning_rate": alg.get("learning_rate"),
              "agent.estimator.learning_rate": alg.get("estimator_cfg", {}).get("learning_rate", 1.0)}
    for key, value in floats.items():
        check_number(value, key, TrainConfigError, positive=True)
