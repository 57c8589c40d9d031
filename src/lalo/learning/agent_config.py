"""The ``agent`` config group (conf/agent/ppo.yaml) as typed dataclasses: PPO (paper Table IV), the actor and critic
networks, the history estimator (:class:`~lalo.learning.estimator.EstimatorConfig`) and the collapse guard
(:class:`~lalo.learning.collapse_guard.CollapseGuardConfig`). Hydra's schema of the group
(:mod:`lalo.learning.schemas`); :func:`lalo.learning.launch.build_train_cfg` turns it into rsl-rl's ``train_cfg``."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from lalo.learning.collapse_guard import CollapseGuardConfig
from lalo.learning.estimator import EstimatorConfig

__all__ = ["AgentConfig", "AlgorithmConfig", "NetworkConfig"]


@dataclass
class AlgorithmConfig:
    """rsl-rl PPO settings (``agent.algorithm``); Table IV's values."""

    value_loss_coef: float = 1.0
    num_learning_epochs: int = 5
    clip_param: float = 0.2
    entropy_coef: float = 0.003
    gamma: float = 0.99
    lam: float = 0.95              # GAE
    desired_kl: Optional[float] = 0.01   # the adaptive schedule's target; null with schedule: fixed
    learning_rate: float = 1.0e-3
    schedule: str = "adaptive"
    max_grad_norm: float = 1.0
    use_clipped_value_loss: bool = True
    normalize_advantage_per_mini_batch: bool = False
    optimizer: str = "adam"
    graph_update: bool = False     # ours: the learning phase as CUDA-graphed static-buffer steps (lalo.learning.graphed_update)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class NetworkConfig:
    """An MLP of rsl-rl (``agent.actor`` / ``agent.critic``)."""

    hidden_dims: list[int] = field(default_factory=lambda: [512, 256, 256])   # Table IV
    activation: str = "elu"
    obs_normalization: bool = True
    raw_prescaled_fields: bool = True
    """Ours: the input normalizer passes the frame fields marked ``prescaled`` (the critic's Table III parameters and
    rho, already in [-1, 1]) through unnormalized (:mod:`lalo.learning.normalization`); false: rsl-rl's."""


@dataclass
class AgentConfig:
    """``agent``: PPO + history estimator (Table IV) and the collapse guard."""

    num_steps_per_env: int = 24
    num_mini_batches: int = 4
    init_std: float = 1.0
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    collapse_guard: CollapseGuardConfig = field(default_factory=CollapseGuardConfig)
    actor: NetworkConfig = field(default_factory=NetworkConfig)
    critic: NetworkConfig = field(default_factory=NetworkConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
