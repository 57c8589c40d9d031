"""How much of the training time the box task's motions take under a lalo-train config (docs/task.md,
"Training the locomotion policy for the task").

Steps the env's upper-body, command and reset path without physics (the motions do not depend on it; episodes
end by time-out only, no falls), from rsl-rl's random initial episode lengths, at a given rho, and prints the
share of world-time in a task motion, holding the box, and with a box on the hands (in the box worlds).

Run: ``python scripts/task_motion_share.py [--worlds 32] [--steps 4000] [--rho 1.0] [lalo-train overrides ...]``
"""
from __future__ import annotations

import argparse
import logging
import time

import torch

import lalo
from lalo.learning.launch import compose_train_config, env_config


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", type=int, default=32)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--rho", type=float, default=1.0)
    p.add_argument("overrides", nargs="*",
                   help="lalo-train overrides, e.g. env.upper_body_curriculum.task_motion.probability=0.1")
    a = p.parse_args(argv)
    logging.disable(logging.WARNING)
    torch.set_num_threads(1)
    cfg = env_config(compose_train_config(a.overrides))
    cfg["sim"] = {**cfg["sim"], "num_worlds": a.worlds, "device": "cpu"}
    t0 = time.perf_counter()
    env = lalo.make_env(cfg)
    built = time.perf_counter() - t0
    tm = env.task_motions
    if tm is None:
        raise SystemExit("this config has no task motions (env.upper_body_curriculum.task_motion.probability = 0)")
    ub, box = env.upper_body, env.randomizer.box_mass > 0
    ub.rho.fill_(a.rho)
    ep = torch.randint(0, env.max_episode_length, (env.num_envs,), generator=torch.Generator().manual_seed(0))
    active, held, on_hands = torch.zeros(()), torch.zeros(()), torch.zeros(())
    for _ in range(a.steps):
        ub.step()
        ep += 1
        done = ep >= env.max_episode_length
        ep.masked_fill_(done, 0)
        env._reset(done, resample=done | env.commands.tick())  # as LaloEnv._post_physics
        ub.advance_task_motions()
        active += tm.active.float().mean()
        held += (tm.load > 0).float().mean()
        on_hands += ((tm.load > 0) & box).float().sum() / box.float().sum().clamp(min=1)
    n = a.steps
    print(f"{len(tm.table.clips)} motions ({len(tm.table.refused)} refused), planned in {built:.1f} s (env included); "
          f"{a.worlds} worlds x {n} steps at rho {a.rho}: in a task motion {float(active) / n:.2f} of the time, "
          f"holding the box {float(held) / n:.2f}; box worlds {float(box.float().mean()):.2f}, "
          f"their box on the hands {float(on_hands) / n:.2f}")


if __name__ == "__main__":
    main()
