"""``lalo-bench``: env steps/s of the full LaloEnv (rewards, randomization, observations) next to
the raw MuJoCo Warp physics rate of the same model, measured in the same run. JSON output.

    lalo-bench --num-envs 4096 8192 16384 --steps 200 --out bench.json
    lalo-bench --num-envs 4096 --learning --out learn.json    # the PPO + estimator learning phase instead
    lalo-bench --num-envs 8192 recipe=paper                   # the env of `lalo-train recipe=paper`

The env (and, with ``--learning``, the agent) is the one ``lalo-train <overrides>`` builds (the default recipe
without overrides), with every world at the full randomization table (no curriculum, no carried box) and random
actions. Since 2026-12-25; earlier figures are of the env's dataclass defaults and rsl-rl's agent defaults.

``--learning`` times one learning phase (Table IV: 5 epochs x 4 mini-batches, one estimator step each) on a
real rollout of the env, with rsl-rl's ``PPO.update`` and with the static-buffer / CUDA-graph update
(``agent.algorithm.graph_update``), in the same process.
"""
from __future__ import annotations

import argparse
import copy
import json
import platform
import time


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def raw_physics_rate(env, steps: int) -> float:
    """Physics steps/s of plain ``mjw.step`` on the env's model/data (CUDA graph of ``decimation`` steps on GPU)."""
    import mujoco_warp as mjw
    import warp as wp

    sim = env.sim
    with wp.ScopedDevice(sim.wp_device):
        def loop():
            for _ in range(sim.decimation):
                mjw.step(sim.m, sim.d)
        graph = None
        if sim.wp_device.is_cuda:
            loop()
            with wp.ScopedCapture() as cap:
                loop()
            graph = cap.graph
        run = (lambda: wp.capture_launch(graph)) if graph is not None else loop
        run()
        wp.synchronize_device(sim.wp_device)
        t = time.perf_counter()
        for _ in range(steps):
            run()
        wp.synchronize_device(sim.wp_device)
        dt = time.perf_counter() - t
    return steps * sim.decimation * sim.num_worlds / dt


def bench_env_config(overrides: list[str] | None = None) -> dict:
    """The env config of ``lalo-train <overrides>`` at the full Table III (:func:`at_full_table`)."""
    from lalo.env.randomization import at_full_table  # the full Table III, not the curriculum's start
    from lalo.learning.launch import compose_train_config, env_config

    cfg = env_config(compose_train_config(list(overrides or [])))
    cfg["randomization"] = at_full_table(cfg.get("randomization"))
    return cfg


def bench(num_envs: int, steps: int, device: str, warmup: int = 20, graph_step: bool = True,
          env_cfg: dict | None = None) -> dict:
    """Env steps/s of ``env_cfg`` (:func:`bench_env_config`; None: the default recipe's) at ``num_envs`` worlds."""
    import torch

    import lalo

    t0 = time.perf_counter()
    env = lalo.make_env(env_cfg if env_cfg is not None else bench_env_config(),
                        sim={"num_worlds": num_envs, "device": device, "graph_step": graph_step})
    setup = time.perf_counter() - t0
    gen = torch.Generator(device=env.device).manual_seed(0)
    acts = torch.empty(num_envs, env.num_actions, device=env.device)
    for _ in range(warmup):
        env.step(acts.normal_(0.0, 0.5, generator=gen))
    _sync(env.device)
    done_sum = torch.zeros((), device=env.device)
    rew_sum = torch.zeros((), device=env.device)
    t = time.perf_counter()
    for _ in range(steps):
        _, rew, dones, _ = env.step(acts.normal_(0.0, 0.5, generator=gen))
        done_sum += dones.sum()  # sanity statistics (device-side, no sync): graphed and eager runs should agree
        rew_sum += rew.mean()
    _sync(env.device)
    env_dt = time.perf_counter() - t
    env_rate = steps * num_envs / env_dt
    raw = raw_physics_rate(env, max(steps // 2, 10))
    dec = env.sim.decimation
    out = {
        "num_envs": num_envs, "device": str(env.device), "steps": steps, "decimation": dec,
        "env_steps_per_s": env_rate, "physics_steps_per_s_in_env": env_rate * dec,
        "raw_physics_steps_per_s": raw, "raw_env_rate_bound": raw / dec,
        "env_over_raw": env_rate / (raw / dec), "setup_s": setup, "graphed_step": env.graphed,
        "randomization_level": float(env.randomizer.level.mean()),
        "nonfinite_resets": int(env.nonfinite_count), "overflow_resets": int(env.overflow_count),
        "episodes_ended_per_1k_env_steps": 1000 * float(done_sum) / (steps * num_envs), "mean_step_reward": float(rew_sum) / steps,
    }
    if env.device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(env.device)
        out["max_memory_gb"] = torch.cuda.max_memory_allocated(env.device) / 1e9
    return out


def bench_learning(num_envs: int, device: str, repeats: int = 5, overrides: list[str] | None = None) -> dict:
    """Seconds per learning phase (median of ``repeats`` after a first, warm-up one that also captures the graph),
    with rsl-rl's update and with ``graph_update``, on the storage of one real rollout each."""
    import statistics

    import torch

    import lalo
    from lalo.learning.launch import build_train_cfg, compose_train_config
    from lalo.learning.runner import LaloRunner

    env = lalo.make_env(bench_env_config(overrides), sim={"num_worlds": num_envs, "device": device})
    out: dict = {"num_envs": num_envs, "device": str(env.device), "repeats": repeats}
    agent = build_train_cfg(compose_train_config([*(overrides or []), "console=none"]))  # lalo-train's agent
    for name, graph in (("rsl_rl", False), ("graph_update", True)):
        cfg = copy.deepcopy(agent)
        cfg["algorithm"]["graph_update"] = graph
        runner = LaloRunner(env, cfg, log_dir=None, device=str(env.device))
        runner.learn(1)  # one rollout + the first update (optimiser state; the capture with graph_update)
        times = []
        for _ in range(repeats):  # the rollout's data stays in the storage; update() only rewinds it
            _sync(env.device)
            t = time.perf_counter()
            runner.alg.update()
            _sync(env.device)
            times.append(time.perf_counter() - t)
        out[f"{name}_update_s"] = statistics.median(times)
        if graph:
            g = runner.alg._graphed
            out["graph_captured"] = g.graph is not None
            out["graph_fallback"] = g.fallback
    out["speedup"] = out["rsl_rl_update_s"] / out["graph_update_update_s"]
    if env.device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(env.device)
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[4096])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default=None, help="write the JSON report here")
    p.add_argument("--eager-baseline", action="store_true",
                   help="also measure the first size with the torch side stepped eagerly (sim.graph_step=false)")
    p.add_argument("--learning", action="store_true",
                   help="time the PPO + estimator learning phase (rsl-rl's update vs graph_update) instead")
    p.add_argument("--repeats", type=int, default=5, help="learning phases timed per variant (--learning)")
    p.add_argument("overrides", nargs="*", help="lalo-train (Hydra) overrides of the env: recipe=paper, env.reference...")
    args = p.parse_args(argv)
    env_cfg = bench_env_config(args.overrides)  # a bad override fails here, before any simulation
    device = ("cuda:0" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    if args.learning:
        report = {"date": time.strftime("%Y-%m-%d"), "host": platform.node(), "torch": torch.__version__,
                  "overrides": args.overrides,
                  "learning": [bench_learning(n, device, args.repeats, args.overrides) for n in args.num_envs]}
        for r in report["learning"]:
            print(f"N={r['num_envs']:6d}  learning phase: rsl-rl {r['rsl_rl_update_s']:.4f} s  graph_update "
                  f"{r['graph_update_update_s']:.4f} s  ({r['speedup']:.2f}x)", flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)
        print(json.dumps(report, indent=2))
        return 0
    runs = [(n, True) for n in args.num_envs]
    if args.eager_baseline:
        runs.insert(1, (args.num_envs[0], False))
    results = []
    report = {"date": time.strftime("%Y-%m-%d"), "host": platform.node(), "torch": torch.__version__,
              "overrides": args.overrides, "results": results}
    for n, graph_step in runs:
        r = bench(n, args.steps, device, graph_step=graph_step, env_cfg=env_cfg)
        results.append(r)
        if args.out:  # after every size, so an interrupted run keeps what it measured
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)
        mode = "graphed" if r["graphed_step"] else "eager"
        print(f"N={n:6d} ({mode:7s})  env {r['env_steps_per_s']:12.0f} steps/s  raw physics {r['raw_physics_steps_per_s']:12.0f} steps/s"
              f"  env/raw-bound {100 * r['env_over_raw']:5.1f} %", flush=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
