"""The estimator-aware PPO of paper §III-C/D (Table IV), on rsl-rl 5.5's :class:`~rsl_rl.algorithms.PPO`.

* :class:`LaloPPO` owns a :class:`~lalo.learning.estimator.HistoryEstimator` (its SwAV latent loss is in
  :mod:`lalo.learning.estimator`).  In :meth:`LaloPPO.act` the detached estimate ``[v̂, ẑ, z]`` is computed from the
  "history" group and injected as the extra observation group ``"estimate"``; the actor (a plain
  :class:`rsl_rl.models.MLPModel` on ``["policy", "estimate"]``, 78 + 36 = 114 inputs) therefore never holds a
  reference to the estimator, the estimator is not in PPO's optimiser and no gradient crosses between them.  The
  estimate is stored in the rollout, so PPO's ratio is evaluated on exactly the inputs the actions were sampled from.
* The "successor" group returned by ``env.step`` describes the state reached from the observation the action was
  computed from; :meth:`LaloPPO.process_env_step` stores it with that (previous) transition.
* The estimator takes one optimiser step on every PPO mini-batch, on the same mini-batch
  (:class:`EstimatorRolloutStorage` calls a hook from rsl-rl's own mini-batch generator).
* Multi-process training: :class:`LaloPPO` averages the estimator's gradients over the ranks like rsl-rl does for
  the actor/critic and broadcasts the estimator from rank 0 with them.
* :meth:`LaloPPO.construct_algorithm` is rsl-rl's extension point: ``OnPolicyRunner`` builds whatever algorithm
  ``cfg["algorithm"]["class_name"]`` names through it.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Generator
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F
from rsl_rl.algorithms import PPO
from rsl_rl.env import VecEnv
from rsl_rl.extensions import resolve_rnd_config, resolve_symmetry_config
from rsl_rl.models import MLPModel
from rsl_rl.modules import EmpiricalNormalization
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import reduce_gradients_in_buckets, resolve_class, resolve_obs_groups
from tensordict import TensorDict

from lalo.learning.estimator import EST_TARGET_DIM, EstimatorConfig, HistoryEstimator
from lalo.learning.normalization import PrescaledPassThrough, pass_prescaled_through, prescaled_mask
from lalo.learning.rollout_checks import DeferredNaNCheck

__all__ = [
    "POLICY_GROUP",
    "HISTORY_GROUP",
    "CRITIC_GROUP",
    "EST_TARGET_GROUP",
    "SUCCESSOR_GROUP",
    "ESTIMATE_GROUP",
    "REQUIRED_ENV_GROUPS",
    "EstimatorRolloutStorage",
    "LaloPPO",
    "LaloInferencePolicy",
]

POLICY_GROUP = "policy"
HISTORY_GROUP = "history"
CRITIC_GROUP = "critic"
EST_TARGET_GROUP = "est_target"
SUCCESSOR_GROUP = "successor"
ESTIMATE_GROUP = "estimate"
"""Observation group injected by :class:`LaloPPO` (never produced by the env)."""
REQUIRED_ENV_GROUPS = (POLICY_GROUP, HISTORY_GROUP, CRITIC_GROUP, EST_TARGET_GROUP, SUCCESSOR_GROUP)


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

    def _estimator_probe(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(history, est_target, estimate, trained latent) of up to ``SHIFT_PROBE`` samples spread over the rollout,
        before the update: the estimate is what the policy reads, the latent the trained encoder's."""
        hist, target = (self.storage.observations[k].flatten(0, 1) for k in (HISTORY_GROUP, EST_TARGET_GROUP))
        stride = max(1, hist.shape[0] // self.SHIFT_PROBE)
        hist, target = (t[::stride][: self.SHIFT_PROBE].clone() for t in (hist, target))
        with torch.no_grad():
            est = self.estimator.estimate(hist)
            trained = est[:, 4:] if self.estimator.policy_source is None else self.estimator.source(hist)[2]
            return hist, target, est, trained

    def _estimator_shift(self, probe: tuple[torch.Tensor, ...]) -> dict[str, float]:
        """``shift_vel``: RMS change of v̂ (m/s) and ``shift_latent``: 1 - mean cosine of the latents the policy
        reads, between before and after this update, on the same samples. A jump here changes the policy's input
        without any change in the world (the 2026-12-14 collapse and the three of 2026-12-25 began with one).
        ``shift_latent_trained``: the same for the trained encoder (equal to ``shift_latent`` with
        ``policy_tau`` = 1). ``rollout_vx_mse``, ``_vy_``, ``_height_``: the policy's estimate's error on these
        samples before the update -- what lalo-eval measures, where ``vx_mse`` ... are the trained encoder's means
        over the update's 5 epochs on the same batch. One host read."""
        hist, target, before, latent_before = probe
        with torch.no_grad():
            after = self.estimator.estimate(hist)
            dv = (after[:, :3] - before[:, :3]).square().sum(-1).mean().sqrt()
            dz = 1.0 - F.cosine_similarity(after[:, 4:], before[:, 4:], dim=-1).mean()
            latent_after = after[:, 4:] if self.estimator.policy_source is None else self.estimator.source(hist)[2]
            dzt = 1.0 - F.cosine_similarity(latent_after, latent_before, dim=-1).mean()
            mse = (before[:, :4] - target[:, :4]).square().mean(0)
        v, z, zt, mx, my, _, mh = torch.cat([torch.stack([dv, dz, dzt]), mse]).tolist()
        return {"shift_vel": v, "shift_latent": z, "shift_latent_trained": zt,
                "rollout_vx_mse": mx, "rollout_vy_mse": my, "rollout_height_mse": mh}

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
        self.estimator.update_policy_source()  # the policy's slow copy follows (agent.estimator.policy_tau)
        self.estimator_stats = {**self.estimator_stats, **self._estimator_shift(probe)}
        if self.loss_check is not None:
            self.loss_check({**loss_dict, **{f"estimator/{k}": v for k, v in self.estimator_stats.items()}})
        if self.estimator_log_hook is not None:
            self.estimator_log_hook(self.estimator_stats)
        if self.post_update_hook is not None:
            self.post_update_hook()
        return loss_dict

    def discard_graphed_update(self) -> None:
        """graph_update: drop the captured CUDA graphs, so the next :meth:`update` captures them anew on the current
        optimiser state (after a checkpoint was loaded mid-run)."""
        self._graphed = None

    # ------------------------------------------------------------------ modes / io
    def train_mode(self) -> None:
        super().train_mode()
        self.estimator.train()

    def eval_mode(self) -> None:
        super().eval_mode()
        self.estimator.eval()

    def actor_raw_columns(self) -> list[bool]:
        """The actor's input columns its normaliser passes through unnormalized (all False: it normalises all)."""
        norm = getattr(self.actor, "obs_normalizer", None)
        if isinstance(norm, PrescaledPassThrough):
            return norm._raw.squeeze(0).tolist()
        return [False] * int(getattr(self.actor, "obs_dim", 0))

    def _restore_actor_raw_columns(self, raw: list[bool] | None) -> None:
        """Make the actor's normaliser pass through exactly the columns it passed in training: ``raw`` from the
        checkpoint, or, for a checkpoint from before ``actor_raw_columns`` was saved (2026-12-25), none (the actor
        then normalised every column, the latent included)."""
        norm = getattr(self.actor, "obs_normalizer", None)
        if not isinstance(norm, EmpiricalNormalization):
            return
        width = int(norm._mean.shape[-1])
        mask = torch.tensor([False] * width if raw is None else raw, dtype=torch.bool)
        if mask.numel() != width:
            raise ValueError(f"checkpoint actor_raw_columns has {mask.numel()} entries, the actor {width} inputs")
        configured = self.actor_raw_columns()
        if mask.tolist() != configured:
            warnings.warn(f"the checkpoint's actor passed {int(mask.sum())} input columns through unnormalized "
                          f"({'none recorded: from before 2026-12-25' if raw is None else 'actor_raw_columns'}), "
                          f"this config {sum(configured)}: the actor keeps the checkpoint's, as it "
                          "was trained (agent.actor.raw_prescaled_fields applies to fresh runs)")
        if isinstance(norm, PrescaledPassThrough):
            norm._raw.copy_(mask.to(norm._raw.device).unsqueeze(0))
        else:
            pass_prescaled_through(self.actor, "obs_normalizer", mask)

    def save(self) -> dict:
        saved = super().save()
        saved["actor_raw_columns"] = self.actor_raw_columns()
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
        if cfg.get("actor", False):
            self._restore_actor_raw_columns(loaded_dict.get("actor_raw_columns"))
        self.discard_graphed_update()  # graph_update: captured again on the loaded state (and modules)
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
        reduce_gradients_in_buckets(self.estimator.trained_parameters(), self.gpu_world_size, self.grad_reduce_bucket_mb)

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

        raw_actor = actor_cfg.pop("raw_prescaled_fields", True)   # the defaults of NetworkConfig
        raw_critic = critic_cfg.pop("raw_prescaled_fields", True)
        actor: MLPModel = actor_class(obs, cfg["obs_groups"], "actor", env.num_actions, **actor_cfg).to(device)
        if alg_cfg.pop("share_cnn_encoders", None):
            critic_cfg["cnns"] = actor.cnns
        critic: MLPModel = critic_class(obs, cfg["obs_groups"], "critic", 1, **critic_cfg).to(device)
        # ours: the Table III columns (already in [-1, 1]) bypass the normalizers (lalo.learning.normalization)
        frames = getattr(env, "frames", None) or {}
        widths = {g: obs[g].shape[-1] for g in obs.keys()}
        # ... and so does the estimator's unit-norm latent in the actor's input (its std is ~0.07: a shift of it
        # was amplified ~15x)
        latent = torch.arange(estimator.estimate_dim) >= estimator.estimate_dim - est_cfg.latent_dim
        for model, raw, key in ((actor, raw_actor, "actor"), (critic, raw_critic, "critic")):
            if raw and hasattr(model, "obs_normalizer"):
                pass_prescaled_through(model, "obs_normalizer", prescaled_mask(
                    frames, cfg["obs_groups"][key], widths, extra={ESTIMATE_GROUP: latent}))
        if est_cfg.raw_prescaled_fields:
            pass_prescaled_through(estimator.target, "normalizer", prescaled_mask(frames, [SUCCESSOR_GROUP], widths))
        print(f"Actor Model: {actor}")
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
