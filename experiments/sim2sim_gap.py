"""Sim-to-sim gap of an exported policy (issue 5, item 3): the same fixed commands in MuJoCo Warp
(``LaloEnv``, Warp's CPU device) and in plain MuJoCo C (``Sim2SimRunner``, the deployment-style
loop built only from the export's metadata), nominal model, no observation noise, equal action and
observation latency.

    python experiments/sim2sim_gap.py <exported dir> --episodes 4 --duration 10 --latency-ms 20 --out gap.json

Prints a Markdown table (one row per scenario and simulator) and writes the JSON.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

SCENARIOS = {  # [vx, vy, wz, z_b*]
    "stand 0.89 m": [0.0, 0.0, 0.0, 0.891],
    "walk 0.5 m/s": [0.5, 0.0, 0.0, 0.85],
    "walk+turn": [0.3, 0.0, 0.5, 0.85],
    "side 0.2 m/s": [0.0, 0.2, 0.0, 0.85],
    "back 0.3 m/s": [-0.3, 0.0, 0.0, 0.85],
    "turn 0.5 rad/s": [0.0, 0.0, 0.5, 0.85],
    "squat 0.65 m": [0.0, 0.0, 0.0, 0.65],
}
KEYS = ("survival_rate", "height_error", "lin_vel_error", "yaw_rate_error")


def warp_run(policy_dir: str, command: list[float], episodes: int, duration: float, latency_ms: float, seed: int) -> dict:
    import lalo
    from lalo.eval.options import EvalOptions
    from lalo.eval.sources import env_config, load_policy, resolve_source, set_upper_body
    from lalo.eval.metrics import rollout

    source = resolve_source(policy_dir)
    cfg = env_config(source, EvalOptions(num_envs=episodes, randomization=False), seed, "cpu", "default")
    for row in ("action_latency", "obs_latency"):
        cfg["randomization"][row] = {**cfg["randomization"][row], "range": [latency_ms, latency_ms], "enabled": True}
    cfg["observations"] = {**(cfg.get("observations") or {}), "noise": False}  # the MuJoCo C loop adds none
    env = lalo.make_env(cfg)
    set_upper_body(env, "default")
    env.commands.set(torch.tensor(command))
    env.reset()
    policy = load_policy(source, env)
    res = rollout(env, policy, duration)
    return {k: res["groups"][0]["metrics"].get(k) for k in KEYS} | {"wall_s": res["wall_s"]}


def mujoco_run(policy_dir: str, command: list[float], episodes: int, duration: float, latency_ms: float, seed: int) -> dict:
    from lalo.eval.sim2sim import Sim2SimRunner, metrics

    t0 = time.time()
    runner = Sim2SimRunner(policy_dir, latency_ms=latency_ms, seed=seed, num_episodes=episodes)
    m = metrics(runner.run(command, duration))
    return {k: m.get(k) for k in KEYS} | {"wall_s": time.time() - t0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policy_dir")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--latency-ms", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name, cmd in SCENARIOS.items():
        for sim, fn in (("MuJoCo Warp", warp_run), ("MuJoCo C", mujoco_run)):
            r = fn(a.policy_dir, cmd, a.episodes, a.duration, a.latency_ms, a.seed)
            rows.append({"scenario": name, "command": cmd, "simulator": sim, **r})
            print(json.dumps(rows[-1]), flush=True)
    print("\n| scenario | simulator | survival | height err (m) | lin-vel err (m/s) | yaw-rate err (rad/s) |")
    print("|---|---|---:|---:|---:|---:|")
    f = lambda v: "–" if v is None else f"{v:.3g}"  # noqa: E731
    for r in rows:
        print(f"| {r['scenario']} | {r['simulator']} | {f(r['survival_rate'])} | {f(r['height_error'])} | "
              f"{f(r['lin_vel_error'])} | {f(r['yaw_rate_error'])} |")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"policy": a.policy_dir, "episodes": a.episodes, "duration_s": a.duration,
                       "latency_ms": a.latency_ms, "seed": a.seed, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
