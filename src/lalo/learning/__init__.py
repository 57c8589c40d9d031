"""Learning components: history estimator, PPO runner (rsl-rl 5.5.1) and policy export."""

from lalo.learning.estimator import EstimatorConfig, HistoryEstimator, sinkhorn, swapped_prediction_loss
from lalo.learning.export import ExportedPolicy, export_policy, load_exported_policy
from lalo.learning.runner import CheckpointError, LaloPPO, LaloRunner, default_train_cfg, load_checkpoint

__all__ = [
    "CheckpointError",
    "EstimatorConfig",
    "ExportedPolicy",
    "HistoryEstimator",
    "LaloPPO",
    "LaloRunner",
    "default_train_cfg",
    "export_policy",
    "load_checkpoint",
    "load_exported_policy",
    "sinkhorn",
    "swapped_prediction_loss",
]
