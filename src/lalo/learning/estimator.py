"""History-based state estimator (paper §III-C, Table IV).

A source encoder maps the flattened history of the last ``H`` policy frames
``O_t = [o_{t-H+1}, ..., o_t]`` to the base linear velocity ``v̂`` (3), the base height ``ẑ`` (1) and an
L2-normalised latent ``z`` (D).  It is trained with

    L_est = c_vel · L_vel + c_height · L_height + c_aux · L_aux,

where ``L_vel = ‖v̂ − v‖²`` and ``L_height = (ẑ − z_b)²`` (paper §III-C, averaged over the batch) and
``L_aux`` is the SwAV-style swapped-prediction loss of HIMLoco/HOMIE: a target encoder embeds the privileged
*successor* observation, both embeddings are scored against learnable unit-norm prototypes, Sinkhorn-Knopp turns
the scores into balanced soft assignments ``q`` and each view predicts the other's assignment.

The estimator owns its Adam optimiser; it is never part of PPO's optimiser and the policy only ever consumes
detached estimates.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F
from rsl_rl.modules import MLP, EmpiricalNormalization
from rsl_rl.utils import resolve_nn_activation

from lalo.config_checks import check_number, check_positive_int, did_you_mean
from lalo.frames import EST_TARGET_LAYOUT

__all__ = [
    "EstimatorConfig",
    "HistoryEstimator",
    "HistorySourceEncoder",
    "SuccessorTargetEncoder",
    "SWAP_REDUCTIONS",
    "sinkhorn",
    "swapped_prediction_loss",
    "VEL_DIM",
    "HEIGHT_DIM",
    "EST_TARGET_DIM",
]

VEL_DIM = EST_TARGET_LAYOUT.field("lin_vel").size
"""Base linear velocity in the base frame (v̂)."""
HEIGHT_DIM = EST_TARGET_LAYOUT.field("height").size
"""Base height (ẑ)."""
EST_TARGET_DIM = EST_TARGET_LAYOUT.dim
"""Regression labels per sample: [v_x, v_y, v_z, z_b] ("est_target" group)."""
SWAP_REDUCTIONS = ("mean", "batchmean")


@dataclass
class EstimatorConfig:
    """Hyper-parameters of :class:`HistoryEstimator` (defaults: paper Table IV and HOMIE's estimator)."""

    history_length: int = 6
    """Number of stacked policy frames H (Table IV: 6)."""
    encoder_hidden_dims: tuple[int, ...] = (256, 256)
    """Source encoder hidden layers (Table IV)."""
    target_hidden_dims: tuple[int, ...] = (256, 256)
    """Target encoder hidden layers (Table IV)."""
    activation: str = "elu"
    latent_dim: int = 32
    """Dimension D of the latent z (Table I: 32)."""
    num_prototypes: int = 64
    """Number K of learnable prototypes (HOMIE: 64, HIMLoco: 32)."""
    temperature: float = 3.0
    """Softmax temperature τ of the swapped prediction (HIMLoco code: 3.0; SwAV paper: 0.1)."""
    sinkhorn_eps: float = 0.05
    sinkhorn_iters: int = 3
    swap_reduction: str = "mean"
    """"mean": over batch and prototypes (HIMLoco's code); "batchmean": cross-entropy per sample (SwAV)."""
    vel_loss_coef: float = 1.0
    """Weight of L_vel = ‖v̂ − v‖² (sum over the 3 components; HIMLoco's F.mse_loss averages them: use 1/3)."""
    height_loss_coef: float = 1.0
    swap_loss_coef: float = 1.0
    learning_rate: float = 1.0e-3
    max_grad_norm: float = 10.0
    lr_follows_ppo: bool = False
    """If True the estimator's lr is set to PPO's adaptive lr before each step (as HIMLoco's code does)."""
    obs_normalization: bool = True
    """Empirical normalisation of the history (exported with the policy) and of the successor input."""
    raw_prescaled_fields: bool = True
    """Ours: the target encoder's normalizer passes the successor frame's pre-scaled fields (Table III parameters,
    rho) through unnormalized (:mod:`lalo.learning.normalization`); false: rsl-rl's normalization of every column."""
    policy_tau: float = 0.1
    """Ours: the policy reads a slow copy of the source encoder (weights and normaliser), moved this fraction of the
    way to the trained encoder after every PPO update (Polyak averaging; time constant ~1/tau updates), and the
    copy is what is exported. 1.0: the policy reads the trained encoder itself (the paper's and HIMLoco's setup).
    Why: the SwAV latent is defined only up to a rotation shared with the prototypes, and a jump of it changes
    the actor's input with no change in the world; on 2026-12-25 (H100) each of three collapses began one
    update after such a jump (``Estimator/shift_latent`` 0.04-0.05 against 0.001-0.015)."""

    def __post_init__(self) -> None:
        self.history_length = _check_int("history_length", self.history_length, minimum=1)
        self.encoder_hidden_dims = _check_dims("encoder_hidden_dims", self.encoder_hidden_dims)
        self.target_hidden_dims = _check_dims("target_hidden_dims", self.target_hidden_dims)
        if not isinstance(self.activation, str):
            raise ValueError(f"EstimatorConfig.activation must be a string, got {self.activation!r}")
        try:
            resolve_nn_activation(self.activation)
        except ValueError as exc:
            raise ValueError(f"EstimatorConfig.activation: {exc}") from None
        self.latent_dim = _check_int("latent_dim", self.latent_dim, minimum=1)
        self.num_prototypes = _check_int("num_prototypes", self.num_prototypes, minimum=1)
        self.sinkhorn_iters = _check_int("sinkhorn_iters", self.sinkhorn_iters, minimum=1)
        for name in ("temperature", "sinkhorn_eps", "learning_rate", "max_grad_norm"):
            setattr(self, name, _check_float(name, getattr(self, name), positive=True))
        for name in ("vel_loss_coef", "height_loss_coef", "swap_loss_coef"):
            setattr(self, name, _check_float(name, getattr(self, name), positive=False))
        if self.swap_reduction not in SWAP_REDUCTIONS:
            raise ValueError(
                f"EstimatorConfig.swap_reduction must be one of {SWAP_REDUCTIONS}, got {self.swap_reduction!r}"
            )
        self.policy_tau = _check_float("policy_tau", self.policy_tau, positive=True)
        if self.policy_tau > 1.0:
            raise ValueError(f"EstimatorConfig.policy_tau must be in (0, 1], got {self.policy_tau}")
        for name in ("lr_follows_ppo", "obs_normalization", "raw_prescaled_fields"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"EstimatorConfig.{name} must be a bool, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | EstimatorConfig | None) -> EstimatorConfig:
        """Build a config from a (possibly partial) mapping, rejecting unknown keys."""
        if cfg is None:
            return cls()
        if isinstance(cfg, EstimatorConfig):
            return dataclasses.replace(cfg)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"Unknown EstimatorConfig field(s) {unknown}{did_you_mean(unknown[0], known)}; "
                             f"valid fields: {sorted(known)}")
        return cls(**dict(cfg))

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict view (lists instead of tuples) suitable for train_cfg / YAML / JSON."""
        out = dataclasses.asdict(self)
        out["encoder_hidden_dims"] = list(self.encoder_hidden_dims)
        out["target_hidden_dims"] = list(self.target_hidden_dims)
        return out


def _check_int(name: str, value: Any, minimum: int) -> int:
    return check_positive_int(value, f"EstimatorConfig.{name}", minimum=minimum)


def _check_float(name: str, value: Any, positive: bool) -> float:
    return check_number(value, f"EstimatorConfig.{name}", positive=positive, nonnegative=not positive)


def _check_dims(name: str, value: Any) -> tuple[int, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) == 0:
        raise ValueError(f"EstimatorConfig.{name} must be a non-empty sequence of positive integers, got {value!r}")
    if any(isinstance(d, bool) or not isinstance(d, int) or d <= 0 for d in value):
        raise ValueError(f"EstimatorConfig.{name} must contain positive integers only, got {value!r}")
    return tuple(int(d) for d in value)


@torch.no_grad()
def sinkhorn(scores: torch.Tensor, eps: float = 0.05, iters: int = 3) -> torch.Tensor:
    """Sinkhorn-Knopp soft assignments (SwAV, HIMLoco), without gradient.

    Args:
        scores: Prototype scores ``s = z · Cᵀ`` of shape [B, K].
        eps: Entropic regularisation ε.
        iters: Number of alternating normalisations.

    Returns:
        Assignments ``q`` of shape [B, K]: every row sums to 1 and every column sums to ≈ B/K
        (equipartition of the batch over the prototypes; exact in the limit of many iterations).
    """
    # Q = exp(s / ε)ᵀ, alternately normalised over samples and prototypes (SwAV). Done in the log domain, which is
    # the same arithmetic but cannot overflow/underflow for large |s| / ε.
    log_q = (scores / eps).t()  # [K, B]
    num_prototypes, batch = log_q.shape
    log_k, log_b = math.log(num_prototypes), math.log(batch)
    log_q = log_q - torch.logsumexp(log_q.flatten(), dim=0)
    for _ in range(iters):
        log_q = log_q - torch.logsumexp(log_q, dim=1, keepdim=True) - log_k  # each prototype gets mass 1/K
        log_q = log_q - torch.logsumexp(log_q, dim=0, keepdim=True) - log_b  # each sample gets mass 1/B
    return torch.exp(log_q + log_b).t()


def swapped_prediction_loss(
    scores_s: torch.Tensor,
    scores_t: torch.Tensor,
    temperature: float = 3.0,
    sinkhorn_eps: float = 0.05,
    sinkhorn_iters: int = 3,
    reduction: str = "mean",
) -> torch.Tensor:
    """Swapped-prediction loss L_aux (SwAV / HIMLoco).

    ``L = −½ · mean[ q_s ⊙ log p_t + q_t ⊙ log p_s ]`` with ``p = softmax(s / τ)`` and ``q = sinkhorn(s)`` (no grad).

    Args:
        reduction: ``"mean"`` averages over batch and prototypes, exactly as HIMLoco's code (≈ log K / K at
            τ = 3); ``"batchmean"`` sums over the K prototypes and averages over the batch, i.e. SwAV's
            per-sample cross-entropy (K times larger).
    """
    if reduction not in SWAP_REDUCTIONS:
        raise ValueError(f"reduction must be one of {SWAP_REDUCTIONS}, got {reduction!r}")
    q_s = sinkhorn(scores_s, sinkhorn_eps, sinkhorn_iters)
    q_t = sinkhorn(scores_t, sinkhorn_eps, sinkhorn_iters)
    log_p_s = F.log_softmax(scores_s / temperature, dim=-1)
    log_p_t = F.log_softmax(scores_t / temperature, dim=-1)
    terms = q_s * log_p_t + q_t * log_p_s  # [B, K]
    if reduction == "batchmean":
        return -0.5 * terms.sum(dim=-1).mean()
    return -0.5 * terms.mean()


class _NormalizedMLP(nn.Module):
    """Empirical input normalisation (optional) and an MLP: the body of both encoders."""

    def __init__(self, input_dim: int, output_dim: int, hidden_dims: Sequence[int], activation: str,
                 obs_normalization: bool) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.obs_normalization = obs_normalization
        self.normalizer = EmpiricalNormalization(input_dim) if obs_normalization else nn.Identity()
        self.mlp = MLP(input_dim, output_dim, list(hidden_dims), activation)


class HistorySourceEncoder(_NormalizedMLP):
    """Source encoder: flattened history [B, H·F] → (v̂ [B, 3], ẑ [B, 1], z [B, D] with ‖z‖ = 1).

    This is the part of the estimator that is deployed with the policy (TorchScript-compatible).
    """

    def __init__(self, input_dim: int, latent_dim: int, hidden_dims: Sequence[int] = (256, 256),
                 activation: str = "elu", obs_normalization: bool = True) -> None:
        super().__init__(input_dim, VEL_DIM + HEIGHT_DIM + latent_dim, hidden_dims, activation, obs_normalization)
        self.latent_dim = latent_dim

    def forward(self, history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.mlp(self.normalizer(history))
        # literal slices (TorchScript): [v̂ (VEL_DIM = 3) | ẑ (HEIGHT_DIM = 1) | z (latent_dim)]
        vel = out[:, 0:3]
        height = out[:, 3:4]
        latent = F.normalize(out[:, 4:], p=2.0, dim=-1)  # z ← z / ‖z‖₂ (paper §III-C)
        return vel, height, latent


class SuccessorTargetEncoder(_NormalizedMLP):
    """Target encoder: privileged successor observation [B, S] → unit-norm embedding [B, D] (training only)."""

    def __init__(self, input_dim: int, latent_dim: int, hidden_dims: Sequence[int] = (256, 256),
                 activation: str = "elu", obs_normalization: bool = True) -> None:
        super().__init__(input_dim, latent_dim, hidden_dims, activation, obs_normalization)

    def forward(self, successor: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(self.normalizer(successor)), p=2.0, dim=-1)


class HistoryEstimator(nn.Module):
    """History estimator with regression heads and a prototype swap loss (paper §III-C).

    Args:
        history_dim: Size of the flattened history input (H · frame size).
        successor_dim: Size of the privileged successor observation S.
        cfg: Hyper-parameters; ``cfg.history_length`` must divide ``history_dim``.
    """

    def __init__(self, history_dim: int, successor_dim: int, cfg: EstimatorConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else EstimatorConfig()
        if history_dim <= 0 or history_dim % self.cfg.history_length != 0:
            raise ValueError(
                f"history_dim ({history_dim}) must be a positive multiple of "
                f"EstimatorConfig.history_length ({self.cfg.history_length})"
            )
        if successor_dim <= 0:
            raise ValueError(f"successor_dim must be positive, got {successor_dim}")
        self.history_dim = history_dim
        self.successor_dim = successor_dim
        self.frame_dim = history_dim // self.cfg.history_length
        self.estimate_dim = VEL_DIM + HEIGHT_DIM + self.cfg.latent_dim

        c = self.cfg
        self.source = HistorySourceEncoder(
            history_dim, c.latent_dim, c.encoder_hidden_dims, c.activation, c.obs_normalization
        )
        self.target = SuccessorTargetEncoder(
            successor_dim, c.latent_dim, c.target_hidden_dims, c.activation, c.obs_normalization
        )
        self.prototypes = nn.Parameter(F.normalize(torch.randn(c.num_prototypes, c.latent_dim), dim=-1))
        self.policy_source: HistorySourceEncoder | None = None
        """The slow copy of :attr:`source` the policy reads (``policy_tau`` < 1), else ``None``: see :attr:`policy_encoder`."""
        if c.policy_tau < 1.0:
            self.policy_source = copy.deepcopy(self.source).requires_grad_(False)
        # Own optimiser (HIMLoco): the estimator is never part of PPO's optimiser.
        self.optimizer = torch.optim.Adam(self.trained_parameters(), lr=c.learning_rate)

    def trained_parameters(self) -> list[nn.Parameter]:
        """The parameters the estimator's optimiser trains (all but the policy's slow copy)."""
        return [p for name, p in self.named_parameters() if not name.startswith("policy_source.")]

    @property
    def policy_encoder(self) -> HistorySourceEncoder:
        """The source encoder the policy reads (in training and when exported): the slow copy, else :attr:`source`."""
        return self.policy_source if self.policy_source is not None else self.source

    @torch.no_grad()
    def update_policy_source(self) -> None:
        """Move the policy's copy ``policy_tau`` of the way to :attr:`source`: weights and normaliser statistics
        (the sample count is copied). Once per PPO update; no host read. No-op without a copy."""
        if self.policy_source is None:
            return
        tau = self.cfg.policy_tau
        slow = list(self.policy_source.parameters())
        torch._foreach_lerp_(slow, [p.detach() for p in self.source.parameters()], tau)
        for (name, b_slow), b_fast in zip(self.policy_source.named_buffers(), self.source.buffers()):
            if name.endswith("count") or not b_slow.is_floating_point():
                b_slow.copy_(b_fast)
            elif not name.endswith("_std"):  # the std follows from the averaged variance, as the normaliser keeps it
                b_slow.lerp_(b_fast, tau)
        for norm in self.policy_source.modules():
            if isinstance(norm, EmpiricalNormalization):
                torch.sqrt(norm._var, out=norm._std)

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False):
        """:meth:`nn.Module.load_state_dict`; a checkpoint from before ``policy_tau`` (no ``policy_source.*``)
        starts the policy's copy from its source encoder, which is what its policy read. A checkpoint whose policy
        read a slow copy cannot load into an estimator without one (the exported policy would change)."""
        has_copy = any(k.startswith("policy_source.") for k in state_dict)
        if has_copy and self.policy_source is None:
            raise ValueError("this checkpoint's policy read a slow copy of the estimator (agent.estimator.policy_tau"
                             " < 1), this estimator has none (policy_tau = 1.0): set agent.estimator.policy_tau "
                             "to the run's value (its config.yaml)")
        if not has_copy and self.policy_source is not None:
            state_dict = {**state_dict, **{f"policy_source.{k[len('source.'):]}": v for k, v in state_dict.items()
                                           if k.startswith("source.")}}
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def forward(self, history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return (v̂, ẑ, z) for a flattened history [B, H·F]; differentiable."""
        return self.source(history)

    @torch.no_grad()
    def estimate(self, history: torch.Tensor) -> torch.Tensor:
        """Detached policy input [v̂, ẑ, z] of shape [B, 4 + D] (Table I's estimator rows), from :attr:`policy_encoder`."""
        return torch.cat(self.policy_encoder(history), dim=-1)

    def update(
        self,
        history: torch.Tensor,
        est_target: torch.Tensor,
        successor: torch.Tensor,
        reduce_gradients: Callable[[], None] | None = None,
    ) -> dict[str, torch.Tensor]:
        """One optimiser step on L_est for a mini-batch.

        Args:
            history: Flattened history [B, H·F] ("history" group).
            est_target: Labels [B, 4] = [v_b (3), z_b (1)] of the current state ("est_target" group).
            successor: Privileged observation of the successor state [B, S] ("successor" group).
            reduce_gradients: Called after the backward pass, before clipping (multi-GPU: averages the gradients
                over the ranks, see :meth:`lalo.learning.runner.LaloPPO.reduce_estimator_gradients`).

        Returns:
            Detached 0-dim tensors (no host sync): ``total``, ``vel``, ``height``, ``swap`` losses and the
            per-component mean squared errors ``vx_mse``, ``vy_mse``, ``vz_mse``, ``height_mse``.
        """
        c = self.cfg
        history, est_target, successor = history.detach(), est_target.detach(), successor.detach()
        if est_target.shape[-1] != EST_TARGET_DIM:
            raise ValueError(f"est_target must have {EST_TARGET_DIM} columns [v(3), z(1)], got {est_target.shape}")

        # Prototypes are kept on the unit sphere (no grad) before each update (SwAV / HIMLoco).
        with torch.no_grad():
            self.prototypes.copy_(F.normalize(self.prototypes, p=2.0, dim=-1))

        vel, height, z_s = self.source(history)
        z_t = self.target(successor)
        swap = swapped_prediction_loss(
            z_s @ self.prototypes.t(),
            z_t @ self.prototypes.t(),
            c.temperature,
            c.sinkhorn_eps,
            c.sinkhorn_iters,
            c.swap_reduction,
        )
        vel_sq = (vel - est_target[:, EST_TARGET_LAYOUT.slice("lin_vel")]).square()  # [B, 3]
        height_sq = (height - est_target[:, EST_TARGET_LAYOUT.slice("height")]).square()  # [B, 1]
        vel_loss = vel_sq.sum(dim=-1).mean()  # ‖v̂ − v‖²
        height_loss = height_sq.sum(dim=-1).mean()  # (ẑ − z)²
        loss = c.vel_loss_coef * vel_loss + c.height_loss_coef * height_loss + c.swap_loss_coef * swap

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if reduce_gradients is not None:
            reduce_gradients()
        nn.utils.clip_grad_norm_(self.trained_parameters(), c.max_grad_norm)
        self.optimizer.step()

        vel_mse = vel_sq.detach().mean(dim=0)
        return {
            "total": loss.detach(),
            "vel": vel_loss.detach(),
            "height": height_loss.detach(),
            "swap": swap.detach(),
            "vx_mse": vel_mse[0],
            "vy_mse": vel_mse[1],
            "vz_mse": vel_mse[2],
            "height_mse": height_sq.detach().mean(),
        }

    def update_normalization(self, history: torch.Tensor, successor: torch.Tensor) -> None:
        """Update the empirical input normalisers (train mode only, like rsl-rl's models).

        With a process group, rsl-rl's :class:`EmpiricalNormalization` pools the statistics over all ranks.
        """
        if self.cfg.obs_normalization:
            self.source.normalizer.update(history)  # type: ignore[operator]
            self.target.normalizer.update(successor)  # type: ignore[operator]

    def extra_repr(self) -> str:
        return (
            f"history_dim={self.history_dim}, successor_dim={self.successor_dim}, "
            f"estimate_dim={self.estimate_dim}, num_prototypes={self.cfg.num_prototypes}, "
            f"policy_tau={self.cfg.policy_tau}"
        )
