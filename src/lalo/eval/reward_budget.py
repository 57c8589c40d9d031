"""Reward budget: what the Table II terms pay per second for simple fixed behaviours.

A reward table is only right if the behaviour it asks for pays more than the safe ones near it.
This runs two behaviours without a policy in the real env (MuJoCo Warp, randomization off, no
observation noise) under one fixed command and reports each weighted term in reward per second
while the robot is up:

- ``stand``: zero residual actions, the legs held at q_off(z*) (§III-B), whatever the command;
- ``reference``: the legs driven open loop to the kinematic reference q_ref of the next policy
  step (§III-C; the reference is meant for rewards only, so this walker falls within ~1-2 s);
- ``policy``: an exported policy (``--policy DIR``), to see what a trained walker earns next to them.

    python -m lalo.eval.reward_budget --command 0.5 0 0 0.891
    python -m lalo.eval.reward_budget --policy policies/<name> --behaviours stand policy

A walking command where ``stand`` pays nearly as much as a perfect walker could (the sum of the
positive weights) is a table that teaches standing. On 2026-12-14 this found ``contact_force``'s
F_max below the robot's weight, which charged the reference gait 1.09/s and standing nothing.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
from pathlib import Path

import torch

BEHAVIOURS = ("stand", "reference", "policy")


@dataclasses.dataclass
class RewardBudget:
    behaviour: str
    command: list[float]
    mean_alive_s: float          # mean time up (capped at the duration)
    survived: float              # fraction of worlds up at the end
    per_second: dict[str, float]  # weighted term, reward per second while up

    @property
    def total(self) -> float:
        return sum(self.per_second.values())


@contextlib.contextmanager
def recorded_terms(env):
    """Within the block, the returned dict holds the weighted reward terms of the env's latest step (eager steps
    only: build the env with ``sim.graph_step`` off)."""
    last: dict[str, torch.Tensor] = {}
    compute = env.rewards.compute

    def recording(state, accumulate: bool = True):
        total, terms = compute(state, accumulate)
        last.update(terms)
        return total, terms

    env.rewards.compute = recording
    try:
        yield last
    finally:
        env.rewards.compute = compute


def _policy_env(policy_dir: str, num_envs: int, device: str):
    """The env an exported policy was trained for (lalo-eval's config), nominal, no noise; and the policy."""
    import lalo
    from lalo.eval.options import EvalOptions
    from lalo.eval.sources import env_config, load_policy, resolve_source, set_upper_body

    source = resolve_source(policy_dir)
    cfg = env_config(source, EvalOptions(num_envs=num_envs, randomization=False), 0, device, "default")
    cfg["observations"] = {**(cfg.get("observations") or {}), "noise": False}
    cfg["sim"] = {**(cfg.get("sim") or {}), "graph_step": False}
    env = lalo.make_env(cfg)
    set_upper_body(env, "default")
    env.reset()
    return env, load_policy(source, env)


def reward_budget(behaviour: str, command: list[float], num_envs: int = 8, duration: float = 2.0,
                  device: str = "cpu", env_overrides: dict | None = None, policy_dir: str | None = None) -> RewardBudget:
    """Run ``behaviour`` (one of :data:`BEHAVIOURS`) under a fixed ``command`` [vx, vy, wz, z_b*]. With
    ``policy_dir`` (required for ``policy``) the env is the one that policy runs in (as ``lalo-eval`` builds it)."""
    import lalo
    from lalo.env.randomization import NOMINAL_CONFIG_PATH, load_config

    if behaviour not in BEHAVIOURS:
        raise ValueError(f"unknown behaviour {behaviour!r}; known: {list(BEHAVIOURS)}")
    if len(command) != 4:
        raise ValueError(f"command must be [vx, vy, wz, z_b*], got {command}")
    if behaviour == "policy" and policy_dir is None:
        raise ValueError("behaviour 'policy' needs policy_dir (an exported policy)")
    policy = None
    if policy_dir is not None:
        env, policy = _policy_env(policy_dir, num_envs, device)
    else:
        overrides = {"randomization": load_config(NOMINAL_CONFIG_PATH), "observations": {"noise": False}, **(env_overrides or {})}
        env = lalo.make_env(sim={"num_worlds": num_envs, "device": device, "graph_step": False}, **overrides)
        env.reset()
    cmd = torch.tensor(command, dtype=torch.float32, device=env.device).repeat(num_envs, 1)
    env.set_command(cmd)

    sums: dict[str, torch.Tensor] = {}
    alive = torch.ones(num_envs, dtype=torch.bool, device=env.device)
    up_steps = torch.zeros(num_envs, device=env.device)
    steps_per_phase = env.reference.cfg.cycle_time / env.dt
    zero = torch.zeros(num_envs, env.num_actions, device=env.device)
    obs = env.get_observations()
    with recorded_terms(env) as last:
        for _ in range(int(round(duration / env.dt))):
            if behaviour == "policy":
                with torch.no_grad():
                    actions = policy(obs["history"])
            elif behaviour == "reference":
                ref = env.reference.compute(env.commands.command, env.commands.standing,
                                            phase=env.reference.phase + 1.0 / steps_per_phase)
                actions = (ref.q_ref - env._leg_nominal) / env.cfg.actions.scale
            else:
                actions = zero
            obs, _, dones, _ = env.step(actions)
            env.set_command(cmd)  # no resampling: the budget is for this command
            for name, value in last.items():
                sums[name] = sums.get(name, 0.0) + (value * alive).sum()
            up_steps += alive
            alive &= ~dones
    up_s = float(up_steps.sum()) * env.dt
    return RewardBudget(
        behaviour=behaviour, command=[float(c) for c in command],
        mean_alive_s=float(up_steps.mean()) * env.dt, survived=float(alive.float().mean()),
        per_second={name: float(v) / up_s for name, v in sums.items()},
    )


def format_budgets(budgets: list[RewardBudget]) -> str:
    """Markdown table: one column per behaviour, one row per term, then the total and time up."""
    names = list(budgets[0].per_second)
    head = "| term (reward/s while up) | " + " | ".join(b.behaviour for b in budgets) + " |"
    rows = [head, "|---|" + "---:|" * len(budgets)]
    rows += [f"| {n} | " + " | ".join(f"{b.per_second[n]:+.3f}" for b in budgets) + " |" for n in names]
    rows.append("| **total** | " + " | ".join(f"**{b.total:+.3f}**" for b in budgets) + " |")
    rows.append("| mean time up (s) | " + " | ".join(f"{b.mean_alive_s:.2f}" for b in budgets) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> list[RewardBudget]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--command", type=float, nargs=4, default=[0.5, 0.0, 0.0, 0.891], metavar=("VX", "VY", "WZ", "Z"))
    p.add_argument("--behaviours", nargs="+", default=["stand", "reference"], choices=BEHAVIOURS)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--policy", default=None, help="exported policy dir: adds the 'policy' behaviour, in its env")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path, help="also write the budgets as JSON")
    a = p.parse_args(argv)
    behaviours = a.behaviours if a.policy is None or "policy" in a.behaviours else [*a.behaviours, "policy"]
    if a.policy is None and "policy" in behaviours:
        p.error("--behaviours policy needs --policy DIR")
    budgets = [reward_budget(b, a.command, a.num_envs, a.duration, a.device, policy_dir=a.policy) for b in behaviours]
    print(f"command {a.command}, {a.num_envs} worlds x {a.duration} s, randomization off")
    print(format_budgets(budgets))
    if a.json:
        a.json.write_text(json.dumps([dataclasses.asdict(b) | {"total": b.total} for b in budgets], indent=1))
    return budgets


if __name__ == "__main__":
    main()
