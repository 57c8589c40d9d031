"""Fixtures for the learning tests.

``ToyLaloEnv`` is a *learning-side test double*, not the real ``LaloEnv``: a linear toy system that emits the
observation groups and shapes of docs/dev/contracts.md so the runner, estimator and export can be tested on CPU in
seconds. The real env's end-to-end test lives elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from lalo.learning.runner import LaloRunner, default_train_cfg

FRAME_DIM = 78  # "policy" frame (contracts.md)
HISTORY_LENGTH = 6
NUM_ACTIONS = 12
STATE_DIM = 16
PRIV_DIM = 12  # toy privileged features, appended to "critic" and forming the tail of "successor"
CRITIC_DIM = FRAME_DIM + 3 + 1 + 2 + 2 + PRIV_DIM
SUCCESSOR_DIM = 3 + 1 + PRIV_DIM


class ToyLaloEnv(VecEnv):
    """Linear toy dynamics with the LaloEnv observation contract (test double).

    * state ``x`` [N, 16]: ``x' = x A + a B + noise``; base velocity = ``x[:, :3]``, height = ``0.9 + 0.05 tanh(x_3)``;
    * "policy" is a fixed random projection of ``x`` plus noise, with the last 12 columns = last actions;
    * "history" is kept in a persistent buffer updated **in place** and returned as a view ("policy" is a view of
      its newest frame) to check that the runner does not rely on fresh tensors;
    * "successor" = privileged features of the state reached by the step, computed before resets;
    * ``get_state_dict`` / ``load_state_dict`` carry a curriculum-like scalar ``rho``.
    """

    frame_dim = FRAME_DIM
    priv_dim = PRIV_DIM

    def __init__(self, num_envs: int = 16, max_episode_length: int = 30, seed: int = 0, device: str = "cpu") -> None:
        self.num_envs = num_envs
        self.num_actions = NUM_ACTIONS
        self.max_episode_length = max_episode_length
        self.device = device
        self.cfg: dict[str, Any] = {"name": "toy"}
        self.gen = torch.Generator(device="cpu").manual_seed(seed)
        g = torch.Generator(device="cpu").manual_seed(1234)  # fixed system matrices, independent of `seed`
        self.A = (0.9 * torch.eye(STATE_DIM) + 0.02 * torch.randn(STATE_DIM, STATE_DIM, generator=g)).to(device)
        self.B = (0.1 * torch.randn(NUM_ACTIONS, STATE_DIM, generator=g)).to(device)
        self.C = (torch.randn(STATE_DIM, FRAME_DIM - NUM_ACTIONS, generator=g) / STATE_DIM**0.5).to(device)
        self.P = (torch.randn(STATE_DIM, PRIV_DIM, generator=g) / STATE_DIM**0.5).to(device)
        self.rho = torch.zeros((), device=device)
        self.num_resets = 0
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.x = self._randn(num_envs, STATE_DIM) * 0.3
        self.last_actions = torch.zeros(num_envs, NUM_ACTIONS, device=device)
        self.hist = torch.zeros(num_envs, HISTORY_LENGTH, FRAME_DIM, device=device)
        self.hist[:] = self._frame(self.x).unsqueeze(1)

    # ---------------------------------------------------------------- helpers
    def _randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.gen).to(self.device)

    def _frame(self, x: torch.Tensor, noise: bool = True) -> torch.Tensor:
        clean = torch.tanh(x @ self.C)
        if noise:
            clean = clean + 0.01 * self._randn(*clean.shape)
        return torch.cat([clean, self.last_actions[: x.shape[0]]], dim=-1)

    def _vel_height(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x[:, :3], 0.9 + 0.05 * torch.tanh(x[:, 3:4])

    def _priv(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x @ self.P)

    def _successor(self, x: torch.Tensor) -> torch.Tensor:
        vel, height = self._vel_height(x)
        return torch.cat([vel, height, self._priv(x)], dim=-1)

    # ---------------------------------------------------------------- VecEnv
    def get_observations(self) -> TensorDict:
        x = self.x
        vel, height = self._vel_height(x)
        contacts = (x[:, 4:6] > 0).float()
        critic = torch.cat([self._frame(x, noise=False), vel, height, contacts, 10 * contacts, self._priv(x)], -1)
        return TensorDict(
            {
                "policy": self.hist[:, -1],  # view of the newest history frame
                "history": self.hist.view(self.num_envs, -1),  # view of the persistent buffer
                "critic": critic,
                "est_target": torch.cat([vel, height], dim=-1),
                "successor": self._successor(x),
            },
            batch_size=[self.num_envs],
            device=self.device,
        )

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        actions = actions.clamp(-3.0, 3.0)
        self.x = self.x @ self.A + actions @ self.B + 0.02 * (1.0 + self.rho) * self._randn(*self.x.shape)
        self.last_actions = actions.clone()
        self.episode_length_buf += 1
        successor = self._successor(self.x)  # before the reset of terminated worlds
        rewards = 1.0 - 0.1 * self.x.square().sum(-1) - 0.01 * actions.square().sum(-1)
        terminated = self.x.abs().amax(-1) > 2.5
        time_outs = self.episode_length_buf >= self.max_episode_length
        dones = terminated | time_outs
        # reset
        reset = dones.unsqueeze(-1)
        self.x = torch.where(reset, 0.3 * self._randn(*self.x.shape), self.x)
        self.last_actions = torch.where(reset, torch.zeros_like(self.last_actions), self.last_actions)
        self.episode_length_buf[dones] = 0
        self.num_resets += int(dones.sum())
        self.rho = torch.clamp(self.rho + 0.01, max=1.0)
        # in-place history update
        frame = self._frame(self.x)
        self.hist[:, :-1] = self.hist[:, 1:].clone()
        self.hist[:, -1] = frame
        self.hist[dones] = frame[dones].unsqueeze(1)
        obs = self.get_observations()
        obs["successor"] = successor
        extras = {"time_outs": time_outs, "log": {"/toy/rho": self.rho.clone(), "toy_reward": rewards.mean()}}
        return obs, rewards, dones.to(torch.long), extras

    # ---------------------------------------------------------------- curriculum state
    def get_state_dict(self) -> dict[str, Any]:
        return {"rho": self.rho.clone(), "num_resets": self.num_resets}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rho = state["rho"].to(self.device).clone()
        self.num_resets = int(state["num_resets"])


def small_train_cfg(**kwargs: Any) -> dict:
    """Table IV settings with a short rollout for fast CPU tests."""
    kwargs.setdefault("num_steps_per_env", 8)
    kwargs.setdefault("save_interval", 1)
    cfg = default_train_cfg(**kwargs)
    return cfg


@pytest.fixture(scope="module", autouse=True)
def _single_torch_thread():
    """Small CPU nets: one intra-op thread is as fast and avoids oversubscription on busy shared machines."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# Factories are stateless, hence session-scoped (usable from module-scoped fixtures).
@pytest.fixture(scope="session")
def make_env() -> Callable[..., ToyLaloEnv]:
    return ToyLaloEnv


@pytest.fixture(scope="session")
def make_runner() -> Callable[..., LaloRunner]:
    def _make(
        log_dir: str | None = None, seed: int = 0, num_envs: int = 16, max_episode_length: int = 30, **cfg_kwargs: Any
    ) -> LaloRunner:
        torch.manual_seed(seed)
        env = ToyLaloEnv(num_envs=num_envs, max_episode_length=max_episode_length, seed=seed)
        return LaloRunner(env, small_train_cfg(**cfg_kwargs), log_dir=log_dir, device="cpu")

    return _make


def collect_rollout(runner: LaloRunner) -> TensorDict:
    """Fill the runner's rollout storage exactly like ``OnPolicyRunner.learn`` does; returns the last obs."""
    obs = runner.env.get_observations().to(runner.device)
    runner.alg.train_mode()
    with torch.inference_mode():
        for _ in range(runner.cfg["num_steps_per_env"]):
            actions = runner.alg.act(obs)
            obs, rewards, dones, extras = runner.env.step(actions)
            runner.alg.process_env_step(obs, rewards, dones, extras)
        runner.alg.compute_returns(obs)
    return obs


@pytest.fixture(scope="session")
def rollout() -> Callable[[LaloRunner], TensorDict]:
    return collect_rollout
