"""Two CPU diagnostics of an exported policy in the nominal env (randomization off, no observation noise),
the ones behind docs/evaluation.md, "Tracking by command direction":

    python experiments/policy_diagnostics.py torque <export> --command -0.4 0 0 0.85
        leg torque |tau| / tau_max per joint under a fixed command, until each world's first fall
    python experiments/policy_diagnostics.py height-offset <export>
        the estimator's height error z_hat - h_b under the sampled commands, by mode and true height
"""
from __future__ import annotations

import argparse

import torch

from lalo.env.commands import MODES
from lalo.eval.reward_budget import _policy_env


def torque_headroom(policy_dir: str, command: list[float], num_envs: int = 8, duration: float = 1.5) -> dict:
    env, policy = _policy_env(policy_dir, num_envs, "cpu")
    cmd = torch.tensor(command).repeat(num_envs, 1)
    env.set_command(cmd)
    seen: dict = {}
    compute = env.rewards.compute

    def recording(state, accumulate: bool = True):
        seen["state"] = state
        return compute(state, accumulate)

    env.rewards.compute = recording  # eager steps only (graph_step is off in this env)
    obs, alive, ratios = env.get_observations(), torch.ones(num_envs, dtype=torch.bool), []
    try:
        for _ in range(int(round(duration / env.dt))):
            with torch.no_grad():
                obs, _, dones, _ = env.step(policy(obs["history"]))
            env.set_command(cmd)
            s = seen["state"]
            r = s.joint_torque[:, :12].abs() / s.joint_torque_limits[:12]
            ratios.append(r * alive[:, None])
            alive &= ~dones
    finally:
        env.rewards.compute = compute
    R = torch.stack(ratios)  # [T, N, 12]
    return {"joints": list(env.robot.joint_names[:12]), "max": R.amax((0, 1)).tolist(),
            "share_above_0.9": (R > 0.9).float().mean((0, 1)).tolist(), "up_at_end": int(alive.sum())}


def height_offset(policy_dir: str, num_envs: int = 32, steps: int = 600, skip: int = 50,
                  action_std: float = 0.0, seed: int = 0) -> dict:
    """``action_std`` > 0 adds Gaussian action noise of that std, as the stochastic training policy does."""
    env, policy = _policy_env(policy_dir, num_envs, "cpu")
    gen = torch.Generator().manual_seed(seed)
    obs, rows = env.get_observations(), []
    h = env.frames["est_target"].index("height")  # the estimate [v (3), z_b (1), latent] starts with the same columns
    for t in range(steps):
        with torch.no_grad():
            est = policy.estimate(obs["history"])
            action = policy(obs["history"])
            if action_std > 0:
                action = action + action_std * torch.randn(action.shape, generator=gen)
        if t >= skip:
            rows.append(torch.stack([est[:, h] - obs["est_target"][:, h], obs["est_target"][:, h],
                                     env.commands.mode.float()], 1))
        obs, _, _, _ = env.step(action)
    R = torch.cat(rows)
    err = R[:, 0]

    def stats(mask: torch.Tensor) -> dict:
        return {"n": int(mask.sum()), "mean_cm": 100 * float(err[mask].mean()), "std_cm": 100 * float(err[mask].std())}

    out = {"mse": float(err.square().mean()), "all": stats(torch.ones_like(err, dtype=torch.bool))}
    out.update({m: stats(R[:, 2] == i) for i, m in enumerate(MODES) if bool((R[:, 2] == i).any())})
    edges = [0.6, 0.7, 0.8, 0.85, 0.9, 0.95]
    for lo, hi in zip(edges, edges[1:]):
        k = (R[:, 1] >= lo) & (R[:, 1] < hi)
        if bool(k.any()):
            out[f"h [{lo}, {hi})"] = stats(k)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("torque")
    t.add_argument("policy_dir")
    t.add_argument("--command", type=float, nargs=4, required=True, metavar=("VX", "VY", "WZ", "Z"))
    t.add_argument("--num-envs", type=int, default=8)
    t.add_argument("--duration", type=float, default=1.5)
    h = sub.add_parser("height-offset")
    h.add_argument("policy_dir")
    h.add_argument("--num-envs", type=int, default=32)
    h.add_argument("--steps", type=int, default=600)
    h.add_argument("--action-std", type=float, default=0.0,
                   help="Gaussian action noise, as in the stochastic training rollouts (0: deterministic)")
    a = p.parse_args()
    if a.what == "torque":
        r = torque_headroom(a.policy_dir, a.command, a.num_envs, a.duration)
        print(f"worlds up at the end: {r['up_at_end']}")
        for n, m, s in zip(r["joints"], r["max"], r["share_above_0.9"]):
            print(f"{n:20s} max |tau|/tau_max {m:.2f}   steps > 0.9: {100 * s:.1f} %")
    else:
        r = height_offset(a.policy_dir, a.num_envs, a.steps, action_std=a.action_std)
        print(f"MSE {r.pop('mse'):.3g}")
        for k, v in r.items():
            print(f"{k:16s} n {v['n']:6d}   z_hat - h_b {v['mean_cm']:+.2f} cm (std {v['std_cm']:.2f})")


if __name__ == "__main__":
    main()
