"""Evaluation metrics of the paper's protocol (§IV-B): vectorised accumulators, rollouts, payload sweeps.

The protocol: N worlds (2000 in the paper) run a policy for 20 s under the env's randomly sampled
velocity and base-height commands, with domain randomization on. Every quantity is accumulated in
torch tensors on the env's device; a step of the rollout runs no Python loop over worlds and reads
nothing back to the host. The only syncs are at the start (group sizes) and in
:meth:`MetricAccumulator.results`.

Pieces:

* :data:`METRICS`, :class:`MetricConfig` (:mod:`lalo.eval.metric_config`) -- what is measured, and the rates,
  thresholds and bins of the accumulators.
* :class:`StepSample` (:mod:`lalo.eval.accumulator`) -- the tensors of one policy step that the metrics read
  (built from the env by :func:`sample_from_env`, or by hand in tests).
* :class:`MetricAccumulator` (:mod:`lalo.eval.accumulator`) -- sums / counts / maxima per *group* of worlds (one
  group for the main evaluation, one per grid cell in a payload sweep); :meth:`~MetricAccumulator.results` turns
  them into plain Python dicts.
* :func:`rollout` -- runs a policy in a :class:`~lalo.env.env.LaloEnv` and accumulates.
* :func:`payload_sweep` -- extra base mass x carried box mass grid, one grid cell per group of worlds.
* :func:`level_sweep` -- the metrics over the randomization level.
* :func:`aggregate` -- mean and sample standard deviation of metric dicts over runs (checkpoints, seeds).

Definitions of every metric: :data:`METRICS` and ``docs/evaluation.md``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch

# the definitions and the accumulators, importable from here as before
from lalo.env.commands import DIRECTIONS, MODES  # noqa: F401
from lalo.eval.accumulator import MetricAccumulator, StepSample, histogram_quantiles  # noqa: F401
from lalo.eval.metric_config import (COMMAND_FACTORS, IMPACT_HIST_BIN, IMPACT_HIST_MAX, METRICS,  # noqa: F401
                                     MetricConfig, command_factors, command_height_range, height_bin_edges)

__all__ = [
    "METRICS",
    "DIRECTIONS",
    "MetricConfig",
    "MetricAccumulator",
    "StepSample",
    "aggregate",
    "height_bin_edges",
    "level_sweep",
    "metric_config_for_env",
    "payload_sweep",
    "rollout",
    "sample_from_env",
]


def metric_config_for_env(env: Any, *, trace_steps: int = 0, trace_env: int | None = 0, height_bin: float = 0.05,
                          settle_s: float = 0.1, steady_after_s: float = 2.0, **overrides: Any) -> MetricConfig:
    """A :class:`MetricConfig` with the env's rates and a height-bin grid over its commanded height range."""
    c = env.cfg.commands
    lo, hi = command_height_range(c)
    dt = float(env.dt)
    factors = command_factors(c) + tuple(env.randomizer.factor_spec())
    overrides.setdefault("factors", factors)
    overrides.setdefault("body_weight", env.robot.weight(env.sim.mjm))
    return MetricConfig(policy_dt=dt, physics_dt=float(env.sim.physics_dt),
                        height_edges=tuple(height_bin_edges(lo, hi, height_bin)),
                        settle_steps=int(round(settle_s / dt)), steady_steps=int(round(steady_after_s / dt)),
                        num_actions=int(env.num_actions), trace_env=trace_env, trace_steps=trace_steps, **overrides)


def sample_from_env(env: Any, obs: Mapping[str, torch.Tensor], est: torch.Tensor, est_target: torch.Tensor,
                    actions: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor, mode: torch.Tensor,
                    standing: torch.Tensor, episode_step: torch.Tensor,
                    recent_push: torch.Tensor | None = None, factors: torch.Tensor | None = None) -> StepSample:
    """:class:`StepSample` of the step that returned ``obs``.

    ``est``, ``est_target`` (of the observation the action was computed from), ``mode``, ``standing`` and
    ``episode_step`` are read before ``env.step``; the foot forces and velocities are the K physics
    substeps of the step (``sim.sensordata_substeps``).
    """
    succ, lay = obs["successor"], env.frames["successor"]  # columns by name (lalo.frames)
    sim = env.sim
    sub = sim.sensordata_substeps
    force_s = env.foot_force_sensors
    vel_s = env.foot_vel_sensors
    force = torch.stack([-sim.sensor(n, sub) for n in force_s], dim=2)  # the env's sign: +z pushes the foot up
    vel = torch.stack([sim.sensor(n, sub) for n in vel_s], dim=2)
    dones = dones.bool()
    return StepSample(
        command=succ[:, lay.slice("command")], lin_vel=succ[:, lay.slice("lin_vel")],
        yaw_rate=succ[:, lay.index("ang_vel", 2)], height=succ[:, lay.index("height")],
        mode=mode, standing=standing, episode_step=episode_step, est=est[:, :4], est_target=est_target[:, :4],
        actions=actions.clamp(-env.cfg.actions.clip, env.cfg.actions.clip), done=dones, fell=dones & ~time_outs.bool(),  # conservative: numerical-failure resets count as falls
        foot_force=force, foot_vel=vel, recent_push=recent_push, factors=factors,
    )


def rollout(env: Any, policy: Callable[[torch.Tensor], torch.Tensor], duration_s: float, *,
            cfg: MetricConfig | None = None, groups: torch.Tensor | None = None, num_groups: int = 1,
            progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Run ``policy`` (history -> actions, with ``policy.estimate(history)``) in ``env`` for ``duration_s``.

    The env is used as it is (commands sampled by the env, its randomization); call ``env.reset()``
    first for a fresh start. Returns ``{"groups": [per-group results], "trace": {...}, "steps", "wall_s",
    "numerical_failures"}``.
    """
    if not duration_s > 0:
        raise ValueError(f"duration must be > 0 s, got {duration_s}")
    steps = max(1, int(round(duration_s / env.dt)))
    cfg = cfg or metric_config_for_env(env, trace_steps=steps)
    acc = MetricAccumulator(env.num_envs, cfg, device=env.device, groups=groups, num_groups=num_groups)
    failures0 = (env.nonfinite_count + env.overflow_count).clone()
    obs = env.get_observations()
    t0 = time.time()
    every = max(1, steps // 10)
    with torch.no_grad():
        for t in range(steps):
            history = obs["history"]
            est = policy.estimate(history)[:, :4]
            est_target = obs["est_target"]
            mode = env.commands.mode.clone()
            standing = env.commands.standing.clone()
            episode_step = env.episode_length_buf.clone()
            recent_push = env.randomizer.pushed_within(cfg.push_window)
            factors = env.randomizer.factors() if len(cfg.factors) > len(COMMAND_FACTORS) else None
            actions = policy(history)
            obs, _, dones, extras = env.step(actions)
            acc.update(sample_from_env(env, obs, est, est_target, actions, dones, extras["time_outs"], mode, standing,
                                       episode_step, recent_push, factors))
            if progress is not None and ((t + 1) % every == 0 or t + 1 == steps):
                progress(t + 1, steps, time.time() - t0)
    res = acc.results()
    failures = int(env.nonfinite_count + env.overflow_count - failures0)
    for r in res:
        r["metrics"]["numerical_failures"] = float(failures)
    return {"groups": res, "trace": acc.trace_dict(), "steps": steps, "wall_s": time.time() - t0,
            "numerical_failures": failures, "config": dataclasses.asdict(cfg)}


def payload_sweep(env: Any, policy: Callable[[torch.Tensor], torch.Tensor], base_masses: Sequence[float],
                  box_masses: Sequence[float], duration_s: float, *, cfg: MetricConfig | None = None,
                  progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Extra base mass x carried box mass grid in one rollout: the worlds are dealt round-robin to the cells.

    The extra base mass is written with ``randomizer.set_param("base_mass_offset", ...)`` (added to the
    pelvis, replacing that row's draw), the box as ``set_param("box_mass", ...)``: ``box / 2`` on each paddle,
    on top of the Hand Mass Offset row's draw (the carried box of ``randomization.carried_box``). Every other
    randomization stays as configured. The env is reset afterwards.

    Returns ``{"base": [...], "box": [...], "envs_per_cell": [[...]], "survival_rate": [[...]],
    "height_error": [[...]], "lin_vel_error": [[...]], "falls": [[...]], "cells": [per-cell results]}``
    (rows: base masses, columns: box masses).
    """
    base, box = [float(b) for b in base_masses], [float(b) for b in box_masses]
    if not base or not box:
        raise ValueError("payload grid needs at least one base mass and one box mass")
    nb, nx = len(base), len(box)
    G, N = nb * nx, env.num_envs
    if N < G:
        raise ValueError(f"payload grid has {G} cells but only {N} worlds: use --num-envs >= {G}")
    rnd = env.randomizer
    m_base = float(getattr(rnd, "_m_base", 0.0))
    m_hand = float(min(getattr(rnd, "_m_hand", [0.0])))
    if m_base and min(base) <= -m_base:
        raise ValueError(f"extra base mass {min(base)} kg makes the base mass ({m_base} kg) non-positive")
    if m_hand and min(box) / 2 <= -m_hand:
        raise ValueError(f"box mass {min(box)} kg makes a hand mass ({m_hand} kg) non-positive")
    dev = env.device
    cell = torch.arange(N, device=dev) % G
    base_t = torch.tensor(base, device=dev)[cell // nx]
    box_t = torch.tensor(box, device=dev)[cell % nx]
    rnd.set_param("base_mass_offset", base_t)
    rnd.set_param("box_mass", box_t)
    env.reset()
    res = rollout(env, policy, duration_s, cfg=cfg, groups=cell, num_groups=G, progress=progress)
    cells = res["groups"]

    def grid(key: str) -> list[list[float | None]]:
        return [[cells[i * nx + j]["metrics"][key] for j in range(nx)] for i in range(nb)]

    return {"base": base, "box": box, "duration_s": duration_s,
            "envs_per_cell": [[cells[i * nx + j]["envs"] for j in range(nx)] for i in range(nb)],
            "survival_rate": grid("survival_rate"), "height_error": grid("height_error"),
            "lin_vel_error": grid("lin_vel_error"), "falls": grid("falls"),
            "numerical_failures": res["numerical_failures"], "wall_s": res["wall_s"],
            "cells": [{"base": base[i // nx], "box": box[i % nx], **c["metrics"]} for i, c in enumerate(cells)]}


LEVEL_SWEEP_KEYS = ("survival_rate", "falls_per_env", "lin_vel_error", "yaw_rate_error", "height_error",
                    "est_mse_vx", "est_mse_vy", "falls_after_push")


def level_sweep(env: Any, policy: Callable[[torch.Tensor], torch.Tensor], levels: Sequence[float],
                duration_s: float, *, cfg: MetricConfig | None = None,
                progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Robustness to the randomization strength in one rollout: the worlds are dealt round-robin to ``levels``
    (ℓ of the per-world curriculum: 0 nominal reset and push rows, 1 the full Table III; the ``startup`` rows
    are always full), held there (``Randomizer.set_levels``), and the env is reset.

    Returns ``{"levels": [...], "envs_per_level": [...], <key>: [...] for LEVEL_SWEEP_KEYS,
    "cells": [per-level metrics]}``.
    """
    lv = [float(v) for v in levels]
    if not lv:
        raise ValueError("level sweep needs at least one level")
    G, N = len(lv), env.num_envs
    if N < G:
        raise ValueError(f"level sweep has {G} levels but only {N} worlds: use --num-envs >= {G}")
    cell = torch.arange(N, device=env.device) % G
    env.randomizer.set_levels(torch.tensor(lv, device=env.device)[cell])  # checks the range
    env.reset()
    res = rollout(env, policy, duration_s, cfg=cfg, groups=cell, num_groups=G, progress=progress)
    cells = res["groups"]
    return {"levels": lv, "duration_s": duration_s, "envs_per_level": [c["envs"] for c in cells],
            **{k: [c["metrics"][k] for c in cells] for k in LEVEL_SWEEP_KEYS},
            "numerical_failures": res["numerical_failures"], "wall_s": res["wall_s"],
            "cells": [{"level": lv[i], **c["metrics"]} for i, c in enumerate(cells)]}


def aggregate(runs: Iterable[Mapping[str, Any]], keys: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single run) of each metric over runs.

    ``None`` and non-finite values are left out; ``n`` counts the values used (mean/std are None if 0).
    """
    runs = list(runs)
    if keys is None:
        keys = list(dict.fromkeys(k for r in runs for k in r))
    out: dict[str, dict[str, Any]] = {}
    for k in keys:
        vals = [float(r[k]) for r in runs if isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool)
                and math.isfinite(float(r[k]))]
        n = len(vals)
        if n == 0:
            out[k] = {"mean": None, "std": None, "n": 0}
            continue
        mean = sum(vals) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else 0.0
        out[k] = {"mean": mean, "std": std, "n": n}
    return out


def aggregate_grids(grids: Sequence[Sequence[Sequence[float | None]]]) -> dict[str, list[list[float | None]]]:
    """Cell-wise mean / sample std / count of equally shaped grids (lists of rows)."""
    if not grids:
        return {"mean": [], "std": [], "n": []}
    rows, cols = len(grids[0]), len(grids[0][0])
    out: dict[str, list[list[Any]]] = {k: [[None] * cols for _ in range(rows)] for k in ("mean", "std", "n")}
    for i in range(rows):
        for j in range(cols):
            a = aggregate([{"v": g[i][j]} for g in grids])["v"]
            for k in out:
                out[k][i][j] = a[k]
    return out
