"""Falls of an exported policy under the box task's motions (with carried boxes) against the random upper-body
targets, in the training env on the CPU (docs/task.md, "Training the locomotion policy for the task").

Both runs use the policy's recipe (``--recipe``; default: ``omni_task`` for a policy with a stand mode, as the
shipped one, else ``paper``), the full Table III with
pushes and the curriculum at rho = 1, frozen. ``task``: task motions with ``--probability`` per 1 s interval and
a box of U[``--mass``] kg in every world; ``random``: HOMIE's random targets, no box. Falls are counted by
whether the world was in a motion and held its box at the step it fell.

Run: ``python scripts/task_motion_survival.py [--policy policies/<name>] [--worlds 16] [--seconds 20] [task|random]``
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch

import lalo
from lalo.env.randomization import at_full_table
from lalo.learning.export import load_exported_policy
from lalo.learning.launch import compose_train_config, env_config


def run(task: bool, a: argparse.Namespace) -> str:
    cfg = env_config(compose_train_config([f"recipe={a.recipe}"]))
    cfg["sim"] = {**cfg["sim"], "num_worlds": a.worlds, "device": "cpu"}
    cfg["seed"] = a.seed
    cur = cfg["upper_body_curriculum"] = {**cfg["upper_body_curriculum"], "rho_init": 1.0, "rho_step": 0.0}
    rand = at_full_table(cfg["randomization"])
    if task:
        cur["task_motion"] = {**cur.get("task_motion", {}), "probability": a.probability}
        rand["carried_box"] = {"enabled": True, "fraction": 1.0, "mass": list(a.mass)}
    else:
        cur["task_motion"] = {**cur.get("task_motion", {}), "probability": 0.0}
    cfg["randomization"] = rand
    env = lalo.make_env(cfg)
    policy = load_exported_policy(a.policy, device="cpu")
    obs = env.get_observations()
    n, steps = a.worlds, int(round(a.seconds / env.dt))
    falls = falls_motion = falls_held = motion = held = 0
    none = torch.zeros(n, dtype=torch.bool)
    t0 = time.perf_counter()
    for _ in range(steps):
        with torch.no_grad():
            actions = policy(obs["history"])
        tm = env.task_motions
        in_motion = tm.active.clone() if tm is not None else none
        holding = (tm.load > 0).clone() if tm is not None else none
        obs, _, _, _ = env.step(actions)
        fell = env.termination_reason == env.FALL
        falls += int(fell.sum())
        falls_motion += int((fell & in_motion).sum())
        falls_held += int((fell & holding).sum())
        motion += int(in_motion.sum())
        held += int(holding.sum())
    ws, dt = n * steps * env.dt, env.dt
    per_min = lambda f, s: 60.0 * f / s if s > 0 else 0.0  # noqa: E731
    what = f"task motions, boxes {a.mass[0]:g}-{a.mass[1]:g} kg" if task else "random targets (rho 1), no box"
    return (f"{what}: {n} worlds x {a.seconds:g} s: {falls} falls = {per_min(falls, ws):.1f} per world-minute; "
            f"in a motion {motion * dt / ws:.2f} of the time ({falls_motion} falls), holding a box "
            f"{held * dt / ws:.2f} ({falls_held} falls, {per_min(falls_held, held * dt):.1f} per minute held); "
            f"wall {time.perf_counter() - t0:.0f} s")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("conditions", nargs="*", help="task and/or random (default: both)")
    p.add_argument("--policy", default=str(lalo.default_policy()))
    p.add_argument("--recipe", default=None, help="the policy's training recipe (default: omni_task for a policy "
                   "with a stand mode, policy.json phase.in_stand_modes: zero; else paper)")
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--probability", type=float, default=0.5)
    p.add_argument("--mass", type=float, nargs=2, default=(2.0, 10.0))
    p.add_argument("--seed", type=int, default=5)
    a = p.parse_args(argv)
    if a.recipe is None:
        phase = json.loads((Path(a.policy) / "policy.json").read_text()).get("phase", {})
        a.recipe = "omni_task" if isinstance(phase, dict) and phase.get("in_stand_modes") == "zero" else "paper"
    bad = [c for c in a.conditions if c not in ("task", "random")]
    if bad:
        p.error(f"unknown condition(s) {bad}; known: task, random")
    logging.disable(logging.WARNING)
    torch.set_num_threads(1)
    for c in a.conditions or ("task", "random"):
        print(run(c == "task", a), flush=True)


if __name__ == "__main__":
    main()
