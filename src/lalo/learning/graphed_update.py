"""PPO + estimator mini-batch steps on static buffers, replayed as one CUDA graph (``agent.algorithm.graph_update``).

rsl-rl's ``PPO.update`` launches every mini-batch's forward, backward and optimiser step from Python and reads
values back to the host (the adaptive learning-rate branch, three loss ``.item()`` calls), so on a GPU the learning
phase is bound by launch overhead, not arithmetic: 0.43 s of the 0.84 s iteration on an H100 for 20 mini-batches
of 24 576 samples (docs/training.md#gpu-figures). :class:`GraphedMiniBatchUpdate` does the arithmetic of
``PPO.update`` with :meth:`HistoryEstimator.update` before each mini-batch (as :class:`LaloPPO` orders them), but

* gathers each mini-batch into static buffers (one ``index_select`` per field);
* applies rsl-rl's adaptive learning-rate rule (KL > 2 KL* -> lr / 1.5, KL* / 2 > KL > 0 -> lr * 1.5, clamped
  to [1e-5, 1e-2]) to a device tensor that the optimisers read, instead of a Python float;
* accumulates the loss means on the device and reads them once per update;
* on CUDA, captures the step once, after ``WARMUP`` eager steps that create the optimiser state, and replays it
  (the Adams are ``fused=True, capturable=True``);
* keeps every module buffer the captured step reads at the address it was captured with: rsl-rl's
  ``EmpiricalNormalization.update`` *rebinds* ``_std`` (``self._std = torch.sqrt(self._var)``), which a replay
  would never see -- it would normalise with the statistics of the capture for the rest of the run. Such a
  buffer's new value is copied into the captured tensor, which is bound again (:meth:`_rebind_buffers`).

On the CPU the same step runs eagerly; tests/learning/test_graphed_update.py holds it to ``PPO.update``. Only the
feed-forward, single-process setup without RND, symmetry or mixed precision is handled; :class:`LaloPPO` uses
rsl-rl's update otherwise.
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict
from torch import nn

from lalo.learning.algorithm import EST_TARGET_GROUP, HISTORY_GROUP, SUCCESSOR_GROUP

if TYPE_CHECKING:  # pragma: no cover
    from lalo.learning.algorithm import LaloPPO

log = logging.getLogger(__name__)

LOSS_KEYS = ("value", "surrogate", "entropy")


def unsupported_reason(alg: LaloPPO) -> str | None:
    """Why ``alg`` cannot use the graphed update (None: it can)."""
    if alg.is_multi_gpu:
        return "multi-GPU training (gradients are all-reduced per mini-batch)"
    if alg.rnd is not None or alg.symmetry is not None:
        return "RND or symmetry extensions"
    if alg.use_mixed_precision:
        return "mixed precision"
    if alg.actor.is_recurrent or alg.critic.is_recurrent:
        return "recurrent models"
    return None


class GraphedMiniBatchUpdate:
    """The learning phase of one PPO iteration for :class:`LaloPPO`: ``run()`` replaces ``PPO.update()``."""

    WARMUP = 3
    """Eager mini-batch steps before the capture (the optimisers create their state on the first one)."""

    def __init__(self, alg: LaloPPO, capture: bool | None = None) -> None:
        reason = unsupported_reason(alg)
        if reason is not None:
            raise ValueError(f"graph_update does not support {reason}")
        self.alg = alg
        st = alg.storage
        self.device = torch.device(alg.device)
        self.capture = self.device.type == "cuda" if capture is None else bool(capture)
        if self.capture and self.device.type != "cuda":
            raise ValueError("graph_update capture needs a CUDA device")
        batch = st.num_envs * st.num_transitions_per_env
        self.mini_batch_size = batch // alg.num_mini_batches
        self.num_samples = self.mini_batch_size * alg.num_mini_batches  # rsl-rl drops the remainder the same way
        m = self.mini_batch_size
        self.obs: TensorDict = st.observations.flatten(0, 1)[:m].clone()
        self.actions = st.actions.flatten(0, 1)[:m].clone()
        self.values = st.values.flatten(0, 1)[:m].clone()
        self.returns = st.returns.flatten(0, 1)[:m].clone()
        self.advantages = st.advantages.flatten(0, 1)[:m].clone()
        self.old_log_prob = st.actions_log_prob.flatten(0, 1)[:m].clone()
        self.old_params = tuple(p.flatten(0, 1)[:m].clone() for p in st.distribution_params)  # type: ignore[union-attr]
        self.lr = torch.tensor(float(alg.learning_rate), device=self.device)
        """The learning rate both Adams read (rsl-rl's ``alg.learning_rate`` is set from it after each update)."""
        self.loss_sums = torch.zeros(len(LOSS_KEYS), device=self.device)
        self.est_keys: list[str] | None = None
        self.est_sums: torch.Tensor | None = None
        self.graph: torch.cuda.CUDAGraph | None = None
        self._captured_buffers: list[tuple[nn.Module, str, torch.Tensor]] = []
        """(module, name, tensor) of every buffer of the actor, critic and estimator when the step was captured."""
        self.buffer_rebinds = 0
        """How many buffers were found rebound (and copied back into their captured tensors) so far."""
        self.eager_steps = 0
        self.fallback: str | None = None
        """Set (with the reason) when a capture failed: the rest of the run steps eagerly."""

    # ------------------------------------------------------------------ learning rate
    def _lr_optimizers(self) -> list[torch.optim.Optimizer]:
        alg = self.alg
        opts = [alg.optimizer]
        if alg.estimator.cfg.lr_follows_ppo:
            opts.append(alg.estimator.optimizer)
        return opts

    def _bind_lr(self) -> None:
        """Every param group of PPO's (and, with ``lr_follows_ppo``, the estimator's) optimiser reads ``self.lr``,
        which starts each update at ``alg.learning_rate`` as rsl-rl's update does (also after a checkpoint load)."""
        self.lr.fill_(float(self.alg.learning_rate))
        for opt in self._lr_optimizers():
            for group in opt.param_groups:
                if group["lr"] is not self.lr:
                    if self.graph is not None:
                        raise RuntimeError("an optimiser's learning rate was replaced after the update was captured")
                    group["lr"] = self.lr

    # ------------------------------------------------------------------ buffers the graph reads
    def _module_buffers(self) -> list[tuple[nn.Module, str, torch.Tensor]]:
        alg = self.alg
        return [(mod, name, buf) for net in (alg.actor, alg.critic, alg.estimator) for mod in net.modules()
                for name, buf in mod._buffers.items() if buf is not None]

    def _record_buffers(self) -> None:
        """Remember the buffers the captured step reads (called right after the capture)."""
        self._captured_buffers = self._module_buffers()

    def _rebind_buffers(self) -> None:
        """Copy a buffer that was rebound since the capture into its captured tensor and bind that again."""
        for mod, name, captured in self._captured_buffers:
            current = mod._buffers.get(name)
            if current is captured:
                continue
            if current is None or current.shape != captured.shape or current.dtype != captured.dtype:
                raise RuntimeError(f"graph_update: buffer {name!r} of {type(mod).__name__} changed shape or dtype "
                                   "after the update was captured")
            captured.copy_(current)
            mod._buffers[name] = captured
            self.buffer_rebinds += 1

    # ------------------------------------------------------------------ one mini-batch
    def _gather(self, flat: dict[str, Any], idx: torch.Tensor) -> None:
        for key in self.obs.keys():
            torch.index_select(flat["obs"][key], 0, idx, out=self.obs[key])
        for name in ("actions", "values", "returns", "advantages", "old_log_prob"):
            torch.index_select(flat[name], 0, idx, out=getattr(self, name))
        for dst, src in zip(self.old_params, flat["old_params"]):
            torch.index_select(src, 0, idx, out=dst)

    def _step(self) -> None:
        """Estimator step, then PPO's loss, adaptive learning rate, backward, clipping and Adam step (rsl-rl 5.5.1
        ``PPO.update``, feed-forward branch), on the static buffers. No host reads."""
        alg, obs = self.alg, self.obs
        stats = alg.estimator.update(obs[HISTORY_GROUP], obs[EST_TARGET_GROUP], obs[SUCCESSOR_GROUP])
        if self.est_keys is None:
            self.est_keys = list(stats)
            self.est_sums = torch.zeros(len(self.est_keys), device=self.device)
        self.est_sums.add_(torch.stack([stats[k] for k in self.est_keys]))  # type: ignore[union-attr]

        advantages = self.advantages
        if alg.normalize_advantage_per_mini_batch:
            with torch.no_grad():
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        # PPO.update calls actor(obs, stochastic_output=True) for the distribution update and drops the sample;
        # the sample (torch.normal with a tensor std) checks std >= 0 with a host read, which a capture forbids
        actor = alg.actor
        actor.distribution.update(actor.mlp(actor.get_latent(obs)))
        log_prob = alg.actor.get_output_log_prob(self.actions)
        values = alg.critic(obs)
        params = alg.actor.output_distribution_params
        entropy = alg.actor.output_entropy
        if alg.desired_kl is not None and alg.schedule == "adaptive":
            with torch.no_grad():
                kl = alg.actor.get_kl_divergence(self.old_params, params).mean()
                lr = self.lr
                lower = torch.clamp(lr / 1.5, min=1e-5)
                higher = torch.clamp(lr * 1.5, max=1e-2)
                up = (kl < alg.desired_kl / 2.0) & (kl > 0.0)
                self.lr.copy_(torch.where(kl > alg.desired_kl * 2.0, lower, torch.where(up, higher, lr)))

        ratio = torch.exp(log_prob - torch.squeeze(self.old_log_prob))
        adv = torch.squeeze(advantages)
        surrogate = -adv * ratio
        surrogate_clipped = -adv * torch.clamp(ratio, 1.0 - alg.clip_param, 1.0 + alg.clip_param)
        surrogate_loss = torch.max(surrogate, surrogate_clipped).mean()
        if alg.use_clipped_value_loss:
            value_clipped = self.values + (values - self.values).clamp(-alg.clip_param, alg.clip_param)
            value_loss = torch.max((values - self.returns).pow(2), (value_clipped - self.returns).pow(2)).mean()
        else:
            value_loss = (self.returns - values).pow(2).mean()
        loss = surrogate_loss + alg.value_loss_coef * value_loss - alg.entropy_coef * entropy.mean()

        alg.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(alg.actor.parameters(), alg.max_grad_norm)
        nn.utils.clip_grad_norm_(alg.critic.parameters(), alg.max_grad_norm)
        alg.optimizer.step()
        self.loss_sums.add_(torch.stack([value_loss.detach(), surrogate_loss.detach(), entropy.mean().detach()]))

    def _run_step(self) -> None:
        if not self.capture or self.fallback is not None:
            self._step()
            return
        if self.graph is None:
            if self.eager_steps < self.WARMUP:
                side = torch.cuda.Stream(self.device)
                side.wait_stream(torch.cuda.current_stream(self.device))
                with torch.cuda.stream(side):
                    self._step()
                torch.cuda.current_stream(self.device).wait_stream(side)
                self.eager_steps += 1
                return
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph):
                    self._step()  # recorded, not run: the replay below runs it
            except Exception as e:  # noqa: BLE001 - any capture failure: keep training, eagerly
                self.fallback = f"{type(e).__name__}: {e}"
                log.exception("graph_update: capturing the mini-batch update failed; stepping eagerly from now on")
                torch.cuda.synchronize(self.device)
                self._step()
                return
            self.graph = graph
            self._record_buffers()
            log.info("graph_update: captured the PPO + estimator mini-batch update")
        self.graph.replay()

    # ------------------------------------------------------------------ one update
    def run(self) -> tuple[dict[str, float], dict[str, float]]:
        """One learning phase over the storage: (rsl-rl's loss dict, the estimator's mean stats). Clears the storage."""
        alg, st = self.alg, self.alg.storage
        self._bind_lr()
        self._rebind_buffers()  # the estimator's normalisers were updated during the rollout
        self.loss_sums.zero_()
        if self.est_sums is not None:
            self.est_sums.zero_()
        flat = {
            "obs": st.observations.flatten(0, 1), "actions": st.actions.flatten(0, 1),
            "values": st.values.flatten(0, 1), "returns": st.returns.flatten(0, 1),
            "advantages": st.advantages.flatten(0, 1), "old_log_prob": st.actions_log_prob.flatten(0, 1),
            "old_params": tuple(p.flatten(0, 1) for p in st.distribution_params),  # type: ignore[union-attr]
        }
        # one permutation for all epochs, drawn where rsl-rl's mini-batch generator draws it
        indices = torch.randperm(self.num_samples, requires_grad=False, device=st.device)
        m = self.mini_batch_size
        for _ in range(alg.num_learning_epochs):
            for i in range(alg.num_mini_batches):
                self._gather(flat, indices[i * m:(i + 1) * m])
                self._run_step()
        n = alg.num_learning_epochs * alg.num_mini_batches
        obs = flat["obs"]
        alg.actor.update_normalization(obs)
        alg.critic.update_normalization(obs)
        self._rebind_buffers()
        sums = torch.cat([self.loss_sums, self.est_sums if self.est_sums is not None else self.loss_sums[:0]])
        means = (sums / n).tolist()  # the one host read of the update
        alg.learning_rate = float(self.lr)
        st.clear()
        losses = dict(zip(LOSS_KEYS, means[: len(LOSS_KEYS)]))
        est = dict(zip(self.est_keys or [], means[len(LOSS_KEYS):]))
        return losses, est
