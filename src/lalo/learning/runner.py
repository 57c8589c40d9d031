"""PPO runner with the history estimator (paper §III-C/D, Table IV), built on rsl-rl 5.5.1.

What is added to :class:`rsl_rl.runners.OnPolicyRunner` / :class:`rsl_rl.algorithms.PPO`:

* :class:`LaloPPO` owns a :class:`~lalo.learning.estimator.HistoryEstimator`.  In :meth:`LaloPPO.act` the detached
  estimate ``[v̂, ẑ, z]`` is computed from the "history" group and injected as the extra observation group
  ``"estimate"``; the actor (a plain :class:`rsl_rl.models.MLPModel` on ``["policy", "estimate"]``, 78 + 36 = 114
  inputs) therefore never holds a reference to the estimator, the estimator is not in PPO's optimiser and no
  gradient crosses between them.  The estimate is stored in the rollout, so PPO's ratio is evaluated on exactly the
  inputs the actions were sampled from.
* The "successor" group returned by ``env.step`` describes the state reached from the observation the action was
  computed from; :meth:`LaloPPO.process_env_step` stores it with that (previous) transition.
* The estimator takes one optimiser step on every PPO mini-batch, on the same mini-batch
  (:class:`EstimatorRolloutStorage` calls a hook from rsl-rl's own mini-batch generator).
* :class:`LaloRunner` adds estimator weights/optimiser and the env's ``extra_state`` to checkpoints, writes them
  atomically without overwriting, resumes the iteration count, logs ``Estimator/...`` scalars and exports the
  deployable policy (history → actions).
* Multi-process training (torchrun, docs/multi_gpu.md): :class:`LaloRunner` joins the process group with NCCL on
  ``cuda:{LOCAL_RANK}`` or gloo on the CPU (:mod:`lalo.learning.distributed`); :class:`LaloPPO` averages the
  estimator's gradients over the ranks like rsl-rl does for the actor/critic and broadcasts the estimator from
  rank 0 with them; only rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import statistics
import time
import warnings
from collections.abc import Callable, Generator, Mapping
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F
from rsl_rl.algorithms import PPO
from rsl_rl.env import VecEnv
from rsl_rl.extensions import resolve_rnd_config, resolve_symmetry_config
from rsl_rl.models import MLPModel
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import reduce_gradients_in_buckets, resolve_class, resolve_obs_groups
from tensordict import TensorDict

from lalo.config_checks import check_number, check_positive_int
from lalo.learning.agent_config import AlgorithmConfig, NetworkConfig
from lalo.learning.collapse_guard import (CollapseGuard, CollapseGuardConfig, LossExplosionError, SavedCheckpoint,
                                          TrainingCollapsedError, exploded_losses)
from lalo.learning.distributed import dist_info_from_env, init_distributed
from lalo.learning.estimator import EST_TARGET_DIM, EstimatorConfig, HistoryEstimator
from lalo.learning.progress import ProgressLine
from lalo.learning.rollout_checks import DeferredEpisodeStats, DeferredNaNCheck
from lalo.learning.run_record import append_save, remove_stale_checkpoint_temps
from lalo.learning.target_watch import TargetWatch, wrap_logger

__all__ = [
    "POLICY_GROUP",
    "HISTORY_GROUP",
    "CRITIC_GROUP",
    "EST_TARGET_GROUP",
    "SUCCESSOR_GROUP",
    "ESTIMATE_GROUP",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "TrainConfigError",
    "EstimatorRolloutStorage",
    "LaloPPO",
    "LaloInferencePolicy",
    "LaloRunner",
    "default_train_cfg",
    "load_checkpoint",
    "validate_train_cfg",
]

POLICY_GROUP = "policy"
HISTORY_GROUP = "history"
CRITIC_GROUP = "critic"
EST_TARGET_GROUP = "est_target"
SUCCESSOR_GROUP = "successor"
ESTIMATE_GROUP = "estimate"
"""Observation group injected by :class:`LaloPPO` (never produced by the env)."""
REQUIRED_ENV_GROUPS = (POLICY_GROUP, HISTORY_GROUP, CRITIC_GROUP, EST_TARGET_GROUP, SUCCESSOR_GROUP)

CHECKPOINT_VERSION = 1
_REQUIRED_CHECKPOINT_KEYS = ("actor_state_dict", "critic_state_dict", "estimator_state_dict", "iter")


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


def _fused_adam(opt: torch.optim.Optimizer, capturable: bool = False) -> torch.optim.Optimizer:
    """The same Adam/AdamW (parameters and settings) with ``fused=True`` (and ``capturable`` for CUDA graphs);
    other optimisers unchanged. Call it before any state exists (the optimiser state is not carried over)."""
    if type(opt) not in (torch.optim.Adam, torch.optim.AdamW) or opt.state:
        return opt
    params = [p for g in opt.param_groups for p in g["params"]]
    return type(opt)(params, **{**opt.defaults, "foreach": None, "fused": True, "capturable": capturable})


class EstimatorRolloutStorage(RolloutStorage):
    """:class:`RolloutStorage` whose feed-forward mini-batch generator calls ``batch_hook`` on every mini-batch."""

    batch_hook: Callable[[RolloutStorage.Batch], None] | None = None

    def mini_batch_generator(
        self, num_mini_batches: int, num_epochs: int = 8
    ) -> Generator[RolloutStorage.Batch, None, None]:
        for batch in super().mini_batch_generator(num_mini_batches, num_epochs):
            if self.batch_hook is not None:
                self.batch_hook(batch)
            yield batch


class LaloPPO(PPO):
    """PPO (rsl-rl) + history estimator trained on the same mini-batches with its own optimiser."""

    storage: EstimatorRolloutStorage

    def __init__(
        self,
        actor: MLPModel,
        critic: MLPModel,
        storage: EstimatorRolloutStorage,
        estimator: HistoryEstimator,
        graph_update: bool = False,
        **kwargs: Any,
    ) -> None:
        if actor.is_recurrent or critic.is_recurrent:
            raise ValueError("LaloPPO supports feed-forward actor/critic models only.")
        if kwargs.get("symmetry_cfg") is not None:
            raise ValueError("Symmetry augmentation is not supported by LaloPPO (estimate group).")
        super().__init__(actor, critic, storage, **kwargs)
        self.estimator = estimator.to(self.device)
        self.graph_update = bool(graph_update)
        """Learning phase by :class:`lalo.learning.graphed_update.GraphedMiniBatchUpdate` (a CUDA graph per
        mini-batch step on CUDA) instead of rsl-rl's ``PPO.update``."""
        if self.graph_update:
            from lalo.learning.graphed_update import unsupported_reason

            reason = unsupported_reason(self)
            if reason is not None:
                warnings.warn(f"graph_update is off: it does not support {reason}; using rsl-rl's PPO.update")
                self.graph_update = False
        if torch.device(self.device).type == "cuda":  # one fused kernel per Adam step instead of a foreach chain
            self.optimizer = _fused_adam(self.optimizer, capturable=self.graph_update)
            self.estimator.optimizer = _fused_adam(self.estimator.optimizer, capturable=self.graph_update)
        self._graphed: Any = None
        self.nan_check: DeferredNaNCheck | None = None
        """Set by :class:`LaloRunner` (``check_for_nan``): NaN flags of the rollout, raised in :meth:`compute_returns`."""
        self.storage.batch_hook = self._estimator_step
        self.estimator_stats: dict[str, float] = {}
        """Mean estimator losses/MSEs of the last :meth:`update`."""
        self.estimator_log_hook: Callable[[dict[str, float]], None] | None = None
        """Called with :attr:`estimator_stats` at the end of :meth:`update` (set by :class:`LaloRunner`)."""
        self.post_update_hook: Callable[[], None] | None = None
        """Called at the end of :meth:`update` on every rank (multi-GPU: averages the env's curriculum state)."""
        self.loss_check: Callable[[dict[str, float]], None] | None = None
        """Called with the update's mean losses before they are logged or saved; raises to stop (set by :class:`LaloRunner`)."""
        self._est_sums: dict[str, torch.Tensor] = {}
        self._est_steps = 0
        self.update_start_lr = float(self.learning_rate)
        """The learning rate at the start of the last :meth:`update` (the adaptive schedule moves it within)."""

    # ------------------------------------------------------------------ rollout
    def augment_obs(self, obs: TensorDict, clone: bool = True) -> TensorDict:
        """Return ``obs`` plus the detached ``"estimate"`` group computed from ``"history"`` (no host sync).

        With ``clone`` the env tensors are copied, so envs that update their observation buffers in place do not
        corrupt the transition stored after ``env.step``.
        """
        out = obs.clone() if clone else obs.copy()
        with torch.no_grad():
            out[ESTIMATE_GROUP] = self.estimator.estimate(obs[HISTORY_GROUP])
        return out

    def act(self, obs: TensorDict) -> torch.Tensor:
        """Sample actions from π(a | o_t, v̂, ẑ, z) and record the transition."""
        return super().act(self.augment_obs(obs))

    def process_env_step(
        self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict[str, Any]
    ) -> None:
        """Record one step; the successor observation returned by ``env.step`` pairs with the previous obs."""
        if self.nan_check is not None:
            self.nan_check.update(obs, rewards, dones)
        self.transition.observations[SUCCESSOR_GROUP] = obs[SUCCESSOR_GROUP]  # type: ignore[index]
        super().process_env_step(obs, rewards, dones, extras)

    def compute_returns(self, obs: TensorDict) -> None:
        if self.nan_check is not None:  # the rollout's NaN flags, before anything is computed from it
            self.nan_check.raise_if_nan()
        super().compute_returns(self.augment_obs(obs, clone=False))

    # ------------------------------------------------------------------ update
    def _estimator_step(self, batch: RolloutStorage.Batch) -> None:
        obs: TensorDict = batch.observations  # type: ignore[assignment]
        if self.estimator.cfg.lr_follows_ppo:
            for group in self.estimator.optimizer.param_groups:
                group["lr"] = self.learning_rate
        reduce = self.reduce_estimator_gradients if self.is_multi_gpu else None
        stats = self.estimator.update(
            obs[HISTORY_GROUP], obs[EST_TARGET_GROUP], obs[SUCCESSOR_GROUP], reduce_gradients=reduce
        )
        for key, value in stats.items():
            self._est_sums[key] = self._est_sums[key] + value if key in self._est_sums else value
        self._est_steps += 1

    def _estimator_means(self) -> dict[str, float]:
        """Means of the estimator stats over the mini-batches of rsl-rl's update (one host read)."""
        expected = self.num_learning_epochs * self.num_mini_batches
        if self._est_steps != expected:  # guards against rsl-rl changing how PPO.update draws mini-batches
            raise RuntimeError(f"estimator took {self._est_steps} steps in PPO.update, expected {expected}")
        keys = list(self._est_sums)
        means = (torch.stack([self._est_sums[k] for k in keys]) / expected).tolist() if keys else []
        return dict(zip(keys, means))

    SHIFT_PROBE = 2048
    """Rollout samples on which :meth:`update` measures how far one update moves the estimator's output."""

    def _estimator_probe(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(history, est_target, estimate) of up to ``SHIFT_PROBE`` samples spread over the rollout, before the update."""
        hist, target = (self.storage.observations[k].flatten(0, 1) for k in (HISTORY_GROUP, EST_TARGET_GROUP))
        stride = max(1, hist.shape[0] // self.SHIFT_PROBE)
        hist, target = (t[::stride][: self.SHIFT_PROBE].clone() for t in (hist, target))
        with torch.no_grad():
            return hist, target, self.estimator.estimate(hist)

    def _estimator_shift(self, probe: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> dict[str, float]:
        """``shift_vel``: RMS change of v̂ (m/s) and ``shift_latent``: 1 - mean cosine of the latents, between
        before and after this update, on the same samples. The policy reads both: a jump here changes its input
        without any change in the world (the 2026-12-14 collapse began with one). ``rollout_vx_mse``, ``_vy_``,
        ``_height_``: the estimator's error on these samples before it trained on them -- what lalo-eval measures,
        where ``vx_mse`` ... are means over the update's 5 epochs on the same batch. One host read."""
        hist, target, before = probe
        with torch.no_grad():
            after = self.estimator.estimate(hist)
            dv = (after[:, :3] - before[:, :3]).square().sum(-1).mean().sqrt()
            dz = 1.0 - F.cosine_similarity(after[:, 4:], before[:, 4:], dim=-1).mean()
            mse = (before[:, :4] - target[:, :4]).square().mean(0)
        v, z, mx, my, _, mh = torch.cat([torch.stack([dv, dz]), mse]).tolist()
        return {"shift_vel": v, "shift_latent": z, "rollout_vx_mse": mx, "rollout_vy_mse": my, "rollout_height_mse": mh}

    def update(self) -> dict[str, float]:
        """PPO update (rsl-rl) with one estimator step per mini-batch; estimator stats go to ``estimator_stats``."""
        probe = self._estimator_probe()
        self._est_sums, self._est_steps = {}, 0
        self.update_start_lr = float(self.learning_rate)
        with torch.profiler.record_function("lalo/ppo_update"):  # a marked range for lalo-train profile_iterations=N
            if self.graph_update:
                if self._graphed is None:
                    from lalo.learning.graphed_update import GraphedMiniBatchUpdate

                    self._graphed = GraphedMiniBatchUpdate(self)
                loss_dict, self.estimator_stats = self._graphed.run()
            else:
                loss_dict = super().update()
                self.estimator_stats = self._estimator_means()
        # Normaliser statistics are refreshed after the epochs, as rsl-rl does for the actor and critic.
        obs = self.storage.observations.flatten(0, 1)
        self.estimator.update_normalization(obs[HISTORY_GROUP], obs[SUCCESSOR_GROUP])
        self.estimator_stats = {**self.estimator_stats, **self._estimator_shift(probe)}
        if self.loss_check is not None:
            self.loss_check({**loss_dict, **{f"estimator/{k}": v for k, v in self.estimator_stats.items()}})
        if self.estimator_log_hook is not None:
            self.estimator_log_hook(self.estimator_stats)
        if self.post_update_hook is not None:
            self.post_update_hook()
        return loss_dict

    # ------------------------------------------------------------------ modes / io
    def train_mode(self) -> None:
        super().train_mode()
        self.estimator.train()

    def eval_mode(self) -> None:
        super().eval_mode()
        self.estimator.eval()

    def save(self) -> dict:
        saved = super().save()
        saved["estimator_state_dict"] = self.estimator.state_dict()
        saved["estimator_optimizer_state_dict"] = self.estimator.optimizer.state_dict()
        for key in ("optimizer_state_dict", "estimator_optimizer_state_dict"):  # graph_update's device lr -> float,
            for group in saved.get(key, {}).get("param_groups", []):           # loadable with either update
                if isinstance(group.get("lr"), torch.Tensor):
                    group["lr"] = float(group["lr"])
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """Load like :meth:`PPO.load`; ``load_cfg["estimator"]`` defaults to ``load_cfg["actor"]``."""
        load_iteration = super().load(loaded_dict, load_cfg, strict)
        cfg = load_cfg if load_cfg is not None else {"actor": True, "optimizer": True}
        if cfg.get("estimator", cfg.get("actor", False)):
            self.estimator.load_state_dict(loaded_dict["estimator_state_dict"], strict=strict)
        if cfg.get("optimizer") and "estimator_optimizer_state_dict" in loaded_dict:
            self.estimator.optimizer.load_state_dict(loaded_dict["estimator_optimizer_state_dict"])
        return load_iteration

    # ------------------------------------------------------------------ multi-GPU
    def broadcast_parameters(self) -> None:
        """Broadcast actor, critic and estimator (weights, prototypes, normalisers) from rank 0."""
        super().broadcast_parameters()
        for tensor in self.estimator.state_dict().values():
            torch.distributed.broadcast(tensor, src=0)

    def reduce_estimator_gradients(self) -> None:
        """Average the estimator's gradients over the ranks, exactly as :meth:`PPO.reduce_parameters` does."""
        reduce_gradients_in_buckets(self.estimator.parameters(), self.gpu_world_size, self.grad_reduce_bucket_mb)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def construct_algorithm(obs: TensorDict, env: VecEnv, cfg: dict, device: str) -> LaloPPO:
        """rsl-rl's :meth:`PPO.construct_algorithm` plus the estimator and the ``"estimate"`` group."""
        alg_class, alg_cfg = resolve_class(cfg["algorithm"])
        actor_class, actor_cfg = resolve_class(cfg["actor"])
        critic_class, critic_cfg = resolve_class(cfg["critic"])
        if not (isinstance(alg_class, type) and issubclass(alg_class, LaloPPO)):
            raise TypeError(f"cfg['algorithm']['class_name'] must resolve to LaloPPO (or a subclass), got {alg_class}")

        # Estimator from the env's observation shapes
        est_cfg = EstimatorConfig.from_dict(alg_cfg.pop("estimator_cfg", None))
        _check_env_obs(obs, est_cfg)
        estimator = HistoryEstimator(obs[HISTORY_GROUP].shape[-1], obs[SUCCESSOR_GROUP].shape[-1], est_cfg)
        print(f"Estimator: {estimator}")

        # Shapes of the injected group (values are computed in act())
        obs = obs.copy()
        obs[ESTIMATE_GROUP] = torch.zeros(obs.batch_size[0], estimator.estimate_dim, device=obs.device)

        # Resolve observation groups (rsl-rl)
        default_sets = ["actor", "critic"]
        if alg_cfg.get("rnd_cfg") is not None:
            default_sets.append("rnd_state")
        cfg["obs_groups"] = resolve_obs_groups(obs, cfg["obs_groups"], default_sets)
        if ESTIMATE_GROUP not in cfg["obs_groups"]["actor"]:
            warnings.warn(f"obs_groups['actor'] does not contain '{ESTIMATE_GROUP}': the policy ignores the estimator.")
        alg_cfg = resolve_rnd_config(alg_cfg, obs, cfg["obs_groups"], env)
        alg_cfg = resolve_symmetry_config(alg_cfg, env)

        actor: MLPModel = actor_class(obs, cfg["obs_groups"], "actor", env.num_actions, **actor_cfg).to(device)
        print(f"Actor Model: {actor}")
        if alg_cfg.pop("share_cnn_encoders", None):
            critic_cfg["cnns"] = actor.cnns
        critic: MLPModel = critic_class(obs, cfg["obs_groups"], "critic", 1, **critic_cfg).to(device)
        print(f"Critic Model: {critic}")

        storage = EstimatorRolloutStorage("rl", env.num_envs, cfg["num_steps_per_env"], obs, [env.num_actions], device)
        alg: LaloPPO = alg_class(
            actor, critic, storage, estimator=estimator, device=device, **alg_cfg, multi_gpu_cfg=cfg["multi_gpu"]
        )
        alg.compile(cfg.get("torch_compile_mode"))
        return alg


def _check_env_obs(obs: TensorDict, est_cfg: EstimatorConfig) -> None:
    missing = [g for g in REQUIRED_ENV_GROUPS if g not in obs.keys()]
    if missing:
        raise ValueError(f"The env observations lack group(s) {missing}; got {list(obs.keys())}.")
    if ESTIMATE_GROUP in obs.keys():
        raise ValueError(f"The env must not provide the '{ESTIMATE_GROUP}' group: it is computed by LaloPPO.")
    frame, history = obs[POLICY_GROUP].shape[-1], obs[HISTORY_GROUP].shape[-1]
    if history != est_cfg.history_length * frame:
        raise ValueError(
            f"'{HISTORY_GROUP}' has {history} columns but EstimatorConfig.history_length ({est_cfg.history_length})"
            f" x '{POLICY_GROUP}' ({frame}) = {est_cfg.history_length * frame}."
        )
    if obs[EST_TARGET_GROUP].shape[-1] != EST_TARGET_DIM:
        raise ValueError(f"'{EST_TARGET_GROUP}' must have {EST_TARGET_DIM} columns, got {obs[EST_TARGET_GROUP].shape}.")
    # The exported policy reads the current observation from the newest history frame (one host sync, at setup).
    if not torch.equal(obs[POLICY_GROUP], obs[HISTORY_GROUP][:, -frame:]):
        warnings.warn(
            f"'{POLICY_GROUP}' differs from the newest frame of '{HISTORY_GROUP}'; the exported policy (history input)"
            " would not reproduce the training-time policy (see docs/dev/contracts.md)."
        )


class LaloInferencePolicy(nn.Module):
    """Deterministic policy on env observations: ``actions = μ(actor([policy, estimator(history)]))``."""

    def __init__(self, estimator: HistoryEstimator, actor: MLPModel) -> None:
        super().__init__()
        self.estimator = estimator
        self.actor = actor

    @torch.no_grad()
    def forward(self, obs: TensorDict) -> torch.Tensor:
        obs = obs.copy()
        obs[ESTIMATE_GROUP] = self.estimator.estimate(obs[HISTORY_GROUP])
        return self.actor(obs)


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable or does not contain a LaloRunner state."""


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = None) -> dict[str, Any]:
    """Read a :class:`LaloRunner` checkpoint, raising a clear error that names ``path`` on any problem.

    Note:
        Uses ``torch.load(weights_only=False)`` like rsl-rl (the file may hold env state / infos);
        only load checkpoints you trust.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Checkpoint not found: {path!r}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # truncated zip, bad pickle, ...
        raise CheckpointError(f"Checkpoint {path!r} is corrupt or unreadable: {type(exc).__name__}: {exc}") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"Checkpoint {path!r} does not contain a dict (got {type(ckpt).__name__}).")
    missing = [k for k in _REQUIRED_CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"Checkpoint {path!r} is not a LaloRunner checkpoint: missing {missing}.")
    return ckpt


class LaloRunner(OnPolicyRunner):
    """:class:`OnPolicyRunner` for :class:`LaloPPO`.

    The env must return the observation groups of docs/dev/contracts.md ("policy", "history", "critic",
    "est_target", "successor"); if it defines ``get_state_dict() -> dict`` / ``load_state_dict(dict)`` (e.g. the
    curriculum ρ) that state is checkpointed as ``extra_state``.
    """

    alg: LaloPPO

    def __init__(self, env: VecEnv, train_cfg: dict, log_dir: str | None = None, device: str = "cpu") -> None:
        validate_train_cfg(train_cfg)
        super().__init__(env, train_cfg, log_dir, device)
        if not isinstance(self.alg, LaloPPO):
            raise TypeError(f"LaloRunner requires a LaloPPO algorithm, got {type(self.alg).__name__}")
        self.alg.estimator_log_hook = self._log_estimator_stats
        self.max_loss = CollapseGuardConfig.from_dict(train_cfg.get("collapse_guard")).max_loss
        self.alg.loss_check = self._check_losses
        self._updates = 0  # updates of this runner, for the iteration an explosion is reported at
        self._learn_start = self._updates_before_learn = 0
        self.progress = ProgressLine(self.logger, train_cfg.get("console", "line"), dt=getattr(env, "dt", None))
        # rsl-rl's per-step NaN check and episode bookkeeping read the GPU back every env step; these read once
        # per iteration (lalo.learning.rollout_checks). ``check_for_nan`` keeps its meaning: a NaN raises.
        self.episode_stats = DeferredEpisodeStats(self.logger)
        self.alg.nan_check = DeferredNaNCheck() if self.cfg.get("check_for_nan", True) else None
        self.cfg = {**self.cfg, "check_for_nan": False}
        if self.is_distributed and hasattr(env, "curriculum_tensors"):
            self.alg.post_update_hook = self._average_curriculum
        # True once ``current_learning_iteration`` is the index of a completed (or loaded) iteration.
        self._iteration_completed = False
        self._last_save: tuple[str, int, str] | None = None  # (requested path, iteration, written path)
        self.collapse_guard = self._make_collapse_guard(train_cfg.get("collapse_guard"))
        if self.logger.log_dir is not None and self.is_main_process:
            stale = remove_stale_checkpoint_temps(self.logger.log_dir)
            if stale:
                warnings.warn(f"removed the temporary file(s) of killed checkpoint save(s): {stale}")
        self._t_built = time.time()
        self.max_wall_s = train_cfg.get("max_wall_s")
        if self.max_wall_s is not None:
            if not (isinstance(self.max_wall_s, (int, float)) and math.isfinite(self.max_wall_s) and self.max_wall_s > 0):
                raise ValueError(f"max_wall_s must be a positive number of seconds or null, got {self.max_wall_s!r}")
            log_fn = self.logger.log

            def log_within_budget(*args: Any, **kwargs: Any) -> None:
                log_fn(*args, **kwargs)
                if time.time() - self._t_built > self.max_wall_s:
                    raise WallClockBudgetReached(int(kwargs["it"]) if "it" in kwargs else int(args[0]))

            self.logger.log = log_within_budget
        self.target_watch = None
        if self.logger.log_dir is not None and train_cfg.get("target_watch", True):
            self.target_watch = TargetWatch.from_targets_file(self.logger.log_dir)
            wrap_logger(self.logger, self.target_watch, float(getattr(env, "max_episode_length", 0)),
                        lambda fp: print(f"time to target: {fp.metric} {'<=' if fp.bound == 'max' else '>='} {fp.value:g} "
                                         f"first met at iteration {fp.iteration}, {fp.env_steps / 1e6:.1f} M env steps, "
                                         f"{fp.wall_s:.0f} s (training value {fp.measured:.4g})", flush=True))

    def _average_curriculum(self) -> None:
        """Multi-GPU: every rank's env raises its curriculum (ρ) from its own episodes; once per iteration the
        ranks replace theirs by the mean over all ranks, so they train on one curriculum."""
        for t in self.env.curriculum_tensors():  # type: ignore[attr-defined]
            torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.SUM)
            t.div_(self.gpu_world_size)

    @property
    def estimator(self) -> HistoryEstimator:
        return self.alg.estimator

    # ------------------------------------------------------------------ collapse guard
    def _make_collapse_guard(self, cfg: Mapping[str, Any] | None) -> CollapseGuard | None:
        gcfg = CollapseGuardConfig.from_dict(cfg)
        if not gcfg.enabled or self.logger.log_dir is None:
            return None
        if self.is_distributed:
            warnings.warn("collapse_guard is off in multi-GPU training (every rank would have to roll back together)")
            return None
        guard = CollapseGuard(gcfg, max_episode_length=float(getattr(self.env, "max_episode_length", 0)),
                              steps_per_iteration=int(self.cfg["num_steps_per_env"]))
        log = self.logger.log

        def log_then_guard(*args: Any, **kwargs: Any) -> None:
            log(*args, **kwargs)
            self._guard_iteration(int(kwargs["it"]) if "it" in kwargs else int(args[0]))

        self.logger.log = log_then_guard
        return guard

    def _check_losses(self, losses: dict[str, float]) -> None:
        """Stop (:class:`LossExplosionError`) when an update's losses exploded, before its weights are logged or
        saved: the newest checkpoint stays the last good one."""
        self._updates += 1
        bad = exploded_losses(losses, self.max_loss)
        if self.is_distributed:  # every rank stops together (one rank alone would leave the others in a collective)
            flag = torch.tensor(float(bool(bad)), device=self.device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            if flag.item() > 0 and not bad:
                bad = {"(another rank's losses)": float("nan")}
        if not bad:
            return
        it = self._learn_start + self._updates - self._updates_before_learn - 1
        where = (f"the last good checkpoint is {self._last_save[2]} (iteration {self._last_save[1]})"
                 if self._last_save is not None else "no checkpoint was written before it")
        found = ", ".join(f"{k} = {v:.3g}" for k, v in bad.items())
        raise LossExplosionError(
            f"the learning phase of iteration {it} exploded: {found} (limit agent.collapse_guard.max_loss = "
            f"{self.max_loss:.3g}; learning rate {self.alg.update_start_lr:.3g} at "
            f"the start of the update). Training stopped without saving these "
            f"weights; {where}. Lower agent.algorithm.learning_rate and resume from it.")

    def _mean_episode_length(self) -> float | None:
        """Mean length (steps) of the logger's last finished episodes (rsl-rl's 100-episode ``lenbuffer``)."""
        lengths = getattr(self.logger, "lenbuffer", None)
        return float(statistics.mean(lengths)) if lengths else None

    def _guard_iteration(self, it: int) -> None:
        guard = self.collapse_guard
        if guard is None or self.logger.writer is None:
            return
        warned = guard.no_target_warnings
        target = guard.observe(it, self._mean_episode_length())
        if target is None:
            if guard.no_target_warnings > warned:
                warnings.warn(f"collapse_guard: the episode length collapsed at iteration {it} but no healthy "
                              "checkpoint was written before it; training goes on")
            return
        if guard.rollbacks >= guard.cfg.max_rollbacks:
            raise TrainingCollapsedError(
                f"training collapsed at iteration {it} after {guard.rollbacks} rollback(s) "
                f"(collapse_guard.max_rollbacks = {guard.cfg.max_rollbacks}); the last healthy checkpoint is "
                f"{target.path} (iteration {target.iteration}); every checkpoint is kept in {self.logger.log_dir}")
        self.roll_back(target, it)

    def roll_back(self, target: SavedCheckpoint, it: int) -> None:
        """Load ``target`` (weights, optimisers, normalisers, env curriculum state) in the middle of a run, keeping
        the run's iteration and env-step counts; scale the learning rate by ``collapse_guard.lr_factor``."""
        guard = self.collapse_guard
        assert guard is not None
        now_len, peak = self._mean_episode_length(), guard.peak()
        steps = self.logger.tot_timesteps
        self.load(target.path)
        self.current_learning_iteration = it
        self.logger.tot_timesteps = steps
        # the checkpoint's learning rate (its optimiser's), not the collapsed run's: the adaptive schedule has
        # usually driven that to ~0 by the time the collapse is seen
        self.alg.learning_rate = float(self.alg.optimizer.param_groups[0]["lr"]) * guard.cfg.lr_factor
        for group in self.alg.optimizer.param_groups:
            group["lr"] = self.alg.learning_rate
        self.alg._graphed = None  # graph_update: re-captured on the loaded optimiser state at the next update
        self.logger.rewbuffer.clear()
        self.logger.lenbuffer.clear()
        guard.rollbacks += 1
        guard.restart(seed=(it, target.mean_episode_length))
        event = {"iteration": it, "restored": target.path, "restored_iteration": target.iteration,
                 "restored_mean_episode_length": target.mean_episode_length, "mean_episode_length": now_len,
                 "peak_mean_episode_length": peak[1] if peak else None, "peak_iteration": peak[0] if peak else None,
                 "learning_rate": self.alg.learning_rate, "rollback": guard.rollbacks, "time": time.time()}
        with open(os.path.join(self.logger.log_dir, "rollbacks.jsonl"), "a") as f:
            f.write(json.dumps(event) + "\n")
        self.logger.writer.add_scalar("Train/rollbacks", guard.rollbacks, it)
        def steps_of(n: float | None) -> str:
            return "n/a" if n is None else f"{n:.0f}"

        msg = (f"collapse_guard: mean episode length {steps_of(now_len)} steps at iteration {it} against a peak of "
               f"{steps_of(event['peak_mean_episode_length'])}; rolled back to {target.path} (iteration {target.iteration}), "
               f"learning rate {self.alg.learning_rate:.3g} (rollback {guard.rollbacks}/{guard.cfg.max_rollbacks})")
        warnings.warn(msg)
        print(msg, flush=True)

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """Run ``num_learning_iterations`` iterations, continuing after the last completed/loaded one."""
        if num_learning_iterations <= 0:
            return
        if self._iteration_completed:
            # rsl-rl keeps the index of the last finished iteration; continue with the next one.
            self.current_learning_iteration += 1
        self._learn_start, self._updates_before_learn = self.current_learning_iteration, self._updates
        try:
            super().learn(num_learning_iterations, init_at_random_ep_len)
        except WallClockBudgetReached as stop:  # max_wall_s: end here, with the iteration's checkpoint
            print(f"max_wall_s = {self.max_wall_s} s reached after iteration {stop.iteration}", flush=True)
            if self.logger.writer is not None:
                self.save(os.path.join(self.logger.log_dir, f"model_{self.current_learning_iteration}.pt"))
        finally:
            self.progress.close()
        self._iteration_completed = True
        writer = self.logger.writer
        if writer is not None and hasattr(writer, "flush"):
            writer.flush()

    def _configure_multi_gpu(self) -> None:
        """rsl-rl's multi-GPU setup, with gloo on the CPU and NCCL on ``cuda:{LOCAL_RANK}``; reuses an existing group.

        Raises:
            DistributedConfigError: bad torchrun variables, or a device that is not ``cpu`` / ``cuda:{LOCAL_RANK}``.
        """
        info = dist_info_from_env()
        self.gpu_world_size, self.gpu_global_rank, self.gpu_local_rank = info.world_size, info.rank, info.local_rank
        self.is_distributed = info.is_distributed
        if not info.is_distributed:
            self.cfg["multi_gpu"] = None
            return
        init_distributed(self.device, info)
        self.cfg["multi_gpu"] = {
            "global_rank": info.rank,
            "local_rank": info.local_rank,
            "world_size": info.world_size,
        }

    @property
    def is_main_process(self) -> bool:
        """True on rank 0 (and in single-process training): the process that writes checkpoints and logs."""
        return self.gpu_global_rank == 0

    def _log_estimator_stats(self, stats: dict[str, float]) -> None:
        # Entries with a "/" in ep_extras are written verbatim by rsl-rl's Logger.log (and printed).
        if self.logger.writer is not None:
            self.logger.ep_extras.append({f"Estimator/{k}": torch.tensor(v) for k, v in stats.items()})

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str, infos: dict | None = None) -> str | None:  # type: ignore[override]
        """Write a checkpoint atomically; never overwrite an existing file. Only rank 0 writes.

        Returns:
            The path written. If ``path`` exists (and was not written by this runner for the same iteration) a
            free name ``<stem>.<k><ext>`` is used instead, with a warning. ``None`` on ranks other than 0, which
            write nothing (all ranks hold the same weights).
        """
        if not self.is_main_process:
            return None
        it = self.current_learning_iteration
        if self._last_save is not None and self._last_save[:2] == (path, it) and os.path.isfile(self._last_save[2]):
            return self._last_save[2]  # rsl-rl's final save after the loop repeats the last periodic save
        target = _free_path(path)
        if target != path:
            warnings.warn(f"Checkpoint {path!r} exists; not overwriting, saving to {target!r} instead.")
        saved = self.alg.save()
        saved["iter"] = it
        saved["infos"] = infos
        saved["extra_state"] = self._env_state()
        # the logger's totals, so a resumed run's "Total steps" continues instead of restarting at 0
        saved["progress"] = {"env_steps": int(self.logger.tot_timesteps)}
        saved["lalo_checkpoint_version"] = CHECKPOINT_VERSION
        _atomic_torch_save(saved, target)
        if self.logger.log_dir is not None:  # the run directory's ledger: "newest" = along this branch
            append_save(self.logger.log_dir, target, it)
        self._last_save = (path, it, target)
        self.logger.save_model(target, it)
        if self.collapse_guard is not None:
            self.collapse_guard.record_save(it, target, self._mean_episode_length())
        return target

    def load(
        self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None
    ) -> dict | None:
        """Load a checkpoint (weights, optimisers, normalisers, iteration, env ``extra_state``).

        In multi-process training every rank loads the same file; :meth:`learn` broadcasts rank 0's weights anyway.
        """
        ckpt = load_checkpoint(path, map_location=map_location if map_location is not None else self.device)
        try:
            load_iteration = self.alg.load(ckpt, load_cfg, strict)
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"Checkpoint {path!r} does not match this runner: {exc}") from exc
        if load_iteration:
            self.current_learning_iteration = int(ckpt["iter"])
            self._iteration_completed = True
            progress = ckpt.get("progress")  # absent in checkpoints written before it was added
            if progress is not None:  # (not the elapsed time: rsl-rl's ETA divides it by this process's iterations)
                self.logger.tot_timesteps = int(progress["env_steps"])
        extra_state = ckpt.get("extra_state")
        if extra_state is not None and (load_cfg is None or load_cfg.get("extra_state", True)):
            if callable(getattr(self.env, "load_state_dict", None)):
                self.env.load_state_dict(extra_state)  # type: ignore[attr-defined]
            else:
                warnings.warn(f"Checkpoint {path!r} has env extra_state but the env has no load_state_dict().")
        return ckpt.get("infos")

    def _env_state(self) -> dict | None:
        get_state = getattr(self.env, "get_state_dict", None)
        return get_state() if callable(get_state) else None

    # ------------------------------------------------------------------ inference / export
    def get_inference_policy(self, device: str | None = None) -> LaloInferencePolicy:  # type: ignore[override]
        """Deterministic policy ``obs (TensorDict) -> actions`` using the estimator (eval mode)."""
        self.alg.eval_mode()
        return LaloInferencePolicy(self.alg.estimator, self.alg.get_policy()).to(device)

    def export_policy_to_jit(self, path: str, filename: str = "policy.pt") -> None:
        """Export the deployable policy (history → actions) to TorchScript; see :mod:`lalo.learning.export`."""
        from lalo.learning.export import export_torchscript

        export_torchscript(self, os.path.join(path, filename))

    def export_policy_to_onnx(self, path: str, filename: str = "policy.onnx", verbose: bool = False) -> None:
        """Export the deployable policy (history → actions) to ONNX; see :mod:`lalo.learning.export`."""
        from lalo.learning.export import export_onnx

        export_onnx(self, os.path.join(path, filename), verbose=verbose)


class WallClockBudgetReached(Exception):
    """``max_wall_s`` ran out (raised after an iteration's log, caught by :meth:`LaloRunner.learn`)."""

    def __init__(self, iteration: int):
        super().__init__(f"wall-clock budget reached after iteration {iteration}")
        self.iteration = iteration


def _free_path(path: str) -> str:
    if not os.path.exists(path):
        return path
    stem, ext = os.path.splitext(path)
    k = 1
    while os.path.exists(f"{stem}.{k}{ext}"):
        k += 1
    return f"{stem}.{k}{ext}"


def _atomic_torch_save(obj: Any, path: str) -> None:
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp.{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
