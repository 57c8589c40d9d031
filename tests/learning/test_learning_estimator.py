"""HistoryEstimator, Sinkhorn and swap loss (paper §III-C)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from lalo.learning.estimator import (
    EstimatorConfig,
    HistoryEstimator,
    sinkhorn,
    swapped_prediction_loss,
)

HISTORY_DIM, SUCCESSOR_DIM = 6 * 78, 20


def _scores(batch: int, k: int, d: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    z = F.normalize(torch.randn(batch, d, generator=g), dim=-1)
    c = F.normalize(torch.randn(k, d, generator=g), dim=-1)
    return z @ c.t()


@pytest.mark.parametrize("batch,k", [(256, 64), (32, 64), (1024, 16)])
def test_sinkhorn_doubly_stochastic(batch: int, k: int) -> None:
    scores = _scores(batch, k)
    q = sinkhorn(scores, eps=0.05, iters=3)
    assert q.shape == (batch, k)
    assert (q >= 0).all()
    torch.testing.assert_close(q.sum(dim=1), torch.ones(batch), atol=1e-5, rtol=0)  # per-sample assignment
    # 3 iterations: prototype marginals already near the uniform B/K
    col = q.sum(dim=0) / (batch / k)
    assert (col - 1).abs().max() < 0.35
    # converges to exact equipartition
    q_inf = sinkhorn(scores, eps=0.05, iters=200)
    torch.testing.assert_close(q_inf.sum(dim=0), torch.full((k,), batch / k), atol=1e-3 * batch / k, rtol=0)
    torch.testing.assert_close(q_inf.sum(dim=1), torch.ones(batch), atol=1e-5, rtol=0)


def test_sinkhorn_has_no_grad_and_is_stable() -> None:
    scores = _scores(64, 64).mul(1.0).requires_grad_(True)
    q = sinkhorn(scores)
    assert not q.requires_grad
    # large score ranges must not overflow exp(s / eps)
    q_big = sinkhorn(scores.detach() * 50.0, eps=0.05, iters=3)
    assert torch.isfinite(q_big).all()
    torch.testing.assert_close(q_big.sum(dim=1), torch.ones(64), atol=1e-5, rtol=0)


def test_sinkhorn_matches_reference_implementation() -> None:
    """Same result as the plain-exponential SwAV/HIMLoco formulation for bounded scores."""
    scores = _scores(200, 64, seed=3)
    q = torch.exp(scores / 0.05).t()
    k, b = q.shape
    q /= q.sum()
    for _ in range(3):
        q /= q.sum(dim=1, keepdim=True)
        q /= k
        q /= q.sum(dim=0, keepdim=True)
        q /= b
    torch.testing.assert_close(sinkhorn(scores, 0.05, 3), (q * b).t(), atol=1e-5, rtol=1e-4)


def test_swapped_prediction_loss_matches_formula() -> None:
    s_s, s_t = _scores(128, 64, seed=1), _scores(128, 64, seed=2)
    tau = 3.0
    q_s, q_t = sinkhorn(s_s), sinkhorn(s_t)
    terms = q_s * torch.log_softmax(s_t / tau, -1) + q_t * torch.log_softmax(s_s / tau, -1)
    # HIMLoco's code: mean over batch and prototypes (default)
    torch.testing.assert_close(swapped_prediction_loss(s_s, s_t, tau), -0.5 * terms.mean())
    # SwAV's per-sample cross-entropy; near-uniform p (τ = 3, |s| ≤ 1) → close to log K
    ce = swapped_prediction_loss(s_s, s_t, tau, reduction="batchmean")
    torch.testing.assert_close(ce, -0.5 * terms.sum(-1).mean())
    assert abs(ce.item() - math.log(64)) < 0.5
    with pytest.raises(ValueError, match="reduction"):
        swapped_prediction_loss(s_s, s_t, tau, reduction="sum")


def test_latent_unit_norm_and_shapes() -> None:
    est = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM)
    history = 3.0 * torch.randn(17, HISTORY_DIM)
    vel, height, z = est(history)
    assert vel.shape == (17, 3) and height.shape == (17, 1) and z.shape == (17, 32)
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(17))
    e = est.estimate(history)
    assert e.shape == (17, 36) and not e.requires_grad
    torch.testing.assert_close(e[:, 4:].norm(dim=-1), torch.ones(17))
    torch.testing.assert_close(e, torch.cat([vel, height, z], -1).detach())
    z_t = est.target(torch.randn(5, SUCCESSOR_DIM))
    torch.testing.assert_close(z_t.norm(dim=-1), torch.ones(5))


@pytest.mark.parametrize("reduction", ["mean", "batchmean"])
def test_losses_fall_on_fixed_batch(reduction: str) -> None:
    torch.manual_seed(0)
    est = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(swap_reduction=reduction))
    history = torch.randn(256, HISTORY_DIM)
    w = torch.randn(HISTORY_DIM, 4) / HISTORY_DIM**0.5
    est_target = history @ w + torch.tensor([0.0, 0.0, 0.0, 0.9])  # learnable labels incl. a height offset
    successor = torch.tanh(history[:, :SUCCESSOR_DIM] * 2.0)
    first = {k: v.item() for k, v in est.update(history, est_target, successor).items()}
    assert set(first) >= {"vel", "height", "swap", "vx_mse", "vy_mse", "height_mse"}
    for _ in range(150):
        last = {k: v.item() for k, v in est.update(history, est_target, successor).items()}
    assert last["vel"] < 0.1 * first["vel"]
    assert last["height"] < 0.1 * first["height"]
    assert last["swap"] < first["swap"]
    assert last["total"] < 0.5 * first["total"]
    assert last["vx_mse"] < first["vx_mse"] and last["vy_mse"] < first["vy_mse"]
    assert last["height_mse"] == pytest.approx(last["height"])


def test_update_renormalises_prototypes_and_uses_own_optimizer() -> None:
    est = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(num_prototypes=16))
    assert est.prototypes.shape == (16, 32)
    with torch.no_grad():
        est.prototypes.mul_(7.0)
    est.update(torch.randn(32, HISTORY_DIM), torch.randn(32, 4), torch.randn(32, SUCCESSOR_DIM))
    # re-normalised before the step; one Adam step (lr 1e-3) moves each entry by at most ~lr
    assert (est.prototypes.norm(dim=-1) - 1).abs().max() < 0.05
    opt_params = {id(p) for g in est.optimizer.param_groups for p in g["params"]}
    assert opt_params == {id(p) for p in est.trained_parameters()}
    assert not opt_params & {id(p) for p in est.policy_source.parameters()}  # the policy's copy is not trained
    assert est.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)


def test_update_rejects_bad_target_width() -> None:
    est = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM)
    with pytest.raises(ValueError, match="est_target"):
        est.update(torch.randn(8, HISTORY_DIM), torch.randn(8, 3), torch.randn(8, SUCCESSOR_DIM))


@pytest.mark.parametrize(
    "field,value",
    [
        ("temperature", 0.0),
        ("sinkhorn_eps", -1.0),
        ("sinkhorn_iters", 0),
        ("num_prototypes", 0),
        ("latent_dim", 2.5),
        ("history_length", 0),
        ("encoder_hidden_dims", []),
        ("target_hidden_dims", [256, -1]),
        ("activation", "nope"),
        ("vel_loss_coef", -0.1),
        ("learning_rate", float("nan")),
        ("max_grad_norm", 0),
        ("obs_normalization", "yes"),
        ("lr_follows_ppo", 1),
        ("swap_reduction", "sum"),
        ("policy_tau", 0.0),
        ("policy_tau", 1.5),
    ],
)
def test_config_validation_names_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        EstimatorConfig(**{field: value})


def test_config_from_dict() -> None:
    cfg = EstimatorConfig.from_dict({"num_prototypes": 32, "encoder_hidden_dims": [128, 64]})
    assert cfg.num_prototypes == 32 and cfg.encoder_hidden_dims == (128, 64)
    assert EstimatorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="num_protos"):
        EstimatorConfig.from_dict({"num_protos": 3})
    defaults = EstimatorConfig()
    assert (defaults.history_length, defaults.latent_dim, defaults.num_prototypes) == (6, 32, 64)
    assert defaults.encoder_hidden_dims == (256, 256) and defaults.target_hidden_dims == (256, 256)
    assert (defaults.temperature, defaults.sinkhorn_eps, defaults.sinkhorn_iters) == (3.0, 0.05, 3)
    assert (defaults.learning_rate, defaults.max_grad_norm) == (1e-3, 10.0)


def test_history_dim_must_match_history_length() -> None:
    with pytest.raises(ValueError, match="history_length"):
        HistoryEstimator(100, SUCCESSOR_DIM, EstimatorConfig(history_length=6))


def _trained(seed: int = 0, **cfg) -> HistoryEstimator:
    """An estimator after a few updates (and normaliser updates) on random data, its policy copy not yet moved."""
    torch.manual_seed(seed)
    est = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(**cfg))
    for _ in range(3):
        h = 2.0 * torch.randn(64, HISTORY_DIM) + 0.5
        est.update(h, torch.randn(64, 4), torch.randn(64, SUCCESSOR_DIM))
        est.update_normalization(h, torch.randn(64, SUCCESSOR_DIM))
    return est


def test_the_policy_reads_a_slow_copy_that_moves_tau_of_the_way() -> None:
    """policy_tau: the policy's copy of the source encoder (weights and normaliser) stays put while the encoder
    trains, moves policy_tau of the way to it per update_policy_source, and is what estimate() returns."""
    est = _trained(policy_tau=0.25)
    h = torch.randn(16, HISTORY_DIM)
    torch.manual_seed(0)
    fresh = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(policy_tau=0.25))  # same initial weights
    torch.testing.assert_close(est.estimate(h), fresh.estimate(h))  # the updates did not touch the copy
    assert not torch.allclose(est.estimate(h), torch.cat(est(h), -1).detach())  # the trained encoder moved
    before = {k: v.clone() for k, v in est.policy_source.state_dict().items()}
    est.update_policy_source()
    src = est.source.state_dict()
    for k, v in est.policy_source.state_dict().items():
        if k.endswith("count"):
            assert v == src[k]  # the sample count is the encoder's
        elif k.endswith("_std"):  # the std of the averaged variance
            torch.testing.assert_close(v, est.policy_source.state_dict()[k[:-4] + "_var"].sqrt())
        else:
            torch.testing.assert_close(v, before[k] + 0.25 * (src[k] - before[k]), rtol=1e-5, atol=1e-6)
    for _ in range(200):  # repeated, the copy converges to the encoder
        est.update_policy_source()
    torch.testing.assert_close(est.estimate(h), torch.cat(est(h), -1).detach(), rtol=1e-4, atol=1e-5)


def test_policy_tau_one_is_the_trained_encoder_itself() -> None:
    est = _trained(policy_tau=1.0)
    assert est.policy_source is None and est.policy_encoder is est.source
    h = torch.randn(8, HISTORY_DIM)
    est.update_policy_source()  # a no-op
    torch.testing.assert_close(est.estimate(h), torch.cat(est(h), -1).detach())


def test_checkpoints_with_and_without_the_policy_copy() -> None:
    """A state dict from before policy_tau starts the copy from its source encoder (what its policy read); one
    whose policy read a copy is refused by an estimator without one, with the setting to change."""
    old = _trained(policy_tau=1.0)
    new = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(policy_tau=0.1))
    new.load_state_dict(old.state_dict())
    h = torch.randn(8, HISTORY_DIM)
    torch.testing.assert_close(new.estimate(h), old.estimate(h))
    copy_run = _trained(policy_tau=0.1)
    with pytest.raises(ValueError, match="policy_tau"):
        HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(policy_tau=1.0)).load_state_dict(copy_run.state_dict())
    again = HistoryEstimator(HISTORY_DIM, SUCCESSOR_DIM, EstimatorConfig(policy_tau=0.1))
    again.load_state_dict(copy_run.state_dict())  # the copy round-trips as it is
    torch.testing.assert_close(again.estimate(h), copy_run.estimate(h))
    assert not torch.allclose(again.estimate(h), torch.cat(copy_run(h), -1).detach())
