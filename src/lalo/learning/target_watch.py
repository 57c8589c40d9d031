"""Time to policy: the iteration, env steps and wall clock at which training's own metrics first pass the targets.

``conf/eval/targets.yaml`` holds what an evaluated policy must reach (``lalo-eval``). Training logs proxies of
most of those numbers every iteration (the env's ``Metrics/*``, the estimator's MSE, the episode length); this
watches them and writes, once per target, when it was first met, to ``<run>/first_pass.json`` and TensorBoard
(``TimeToTarget/<metric>_env_steps``, ``..._wall_s``). Training metrics are measured on the training
distribution at the training randomization level, so they are a leading indicator: ``lalo-eval`` has the last word.
"""
from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping

TRAINING_PROXIES: dict[str, str] = {
    "lin_vel_error": "Metrics/lin_vel_error",
    "height_error": "Metrics/base_height_error",
    "speed_ratio_forward": "Metrics/speed_ratio_forward",
    "speed_ratio_backward": "Metrics/speed_ratio_backward",
    "speed_ratio_sideways": "Metrics/speed_ratio_sideways",
    "yaw_ratio_turn": "Metrics/yaw_ratio_turn",
    "est_mse_vx": "Estimator/rollout_vx_mse",
    "est_mse_vy": "Estimator/rollout_vy_mse",
    "est_mse_height": "Estimator/rollout_height_mse",
}
"""lalo-eval metric -> the training log key that measures the same thing during training."""

EXTRA_TARGETS: tuple[tuple[str, str, str, float], ...] = (
    ("full_randomization", "Curriculum/randomization_level", "min", 0.99),
    ("episode_length_fraction", "Train/mean_episode_length_fraction", "min", 0.95),
)
"""(name, key, bound, value): milestones with no lalo-eval counterpart: every world at the full Table III, and
episodes that last (mean length >= 95 % of the maximum; the survival target's training proxy)."""


@dataclass
class FirstPass:
    metric: str
    key: str
    bound: str           # "max" | "min"
    value: float
    iteration: int
    env_steps: int
    wall_s: float         # since the run's first runner was built, over resumes (the env was built before it: see
    #                       lalo-train's summary.json; checkpoints of before 2026-12-25 count from the resume)
    measured: float


class TargetWatch:
    """Called once per logged iteration with the iteration's mean training extras.

    A metric counts only once episodes last (``Train/mean_episode_length_fraction`` >= ``min_episode_fraction``):
    a policy that falls right after each reset meets the height target trivially, at its start pose."""

    def __init__(self, log_dir: str | None, targets: list[tuple[str, str, str, float]], t0: float | None = None,
                 min_episode_fraction: float = 0.5, clock: Callable[[], float] | None = None):
        """``clock``: the run's wall-clock seconds so far (:meth:`LaloRunner.run_wall_s`, which counts a resumed
        run's earlier processes too); without it, the seconds since ``t0`` (default: now)."""
        self.log_dir, self.targets = log_dir, targets
        self.min_episode_fraction = min_episode_fraction
        start = time.time() if t0 is None else t0
        self.clock = clock or (lambda: time.time() - start)
        self.passed: dict[str, FirstPass] = {}
        if log_dir is not None and os.path.exists(self.path):  # a resumed run keeps its first passes
            for row in json.loads(open(self.path).read()).get("first_pass", []):
                self.passed[row["metric"]] = FirstPass(**row)

    @property
    def t0(self) -> float:
        """When the run began, as a time.time() (now minus :attr:`clock`)."""
        return time.time() - self.clock()

    @classmethod
    def from_targets_file(cls, log_dir: str | None, path: str | None = None, t0: float | None = None,
                          clock: Callable[[], float] | None = None) -> "TargetWatch":
        from lalo.eval.targets import load_targets

        rows = []
        for t in load_targets(path):
            key = TRAINING_PROXIES.get(t.metric)
            if key is not None and t.cell is None:
                rows.append((t.metric, key, t.op, float(t.threshold)))
        return cls(log_dir, rows + list(EXTRA_TARGETS), t0, clock=clock)

    @property
    def extra_keys(self) -> list[str]:
        """The training log keys (``ep_extras``) the targets are read from (``Train/*`` come from the logger)."""
        return [k for _, k, _, _ in self.targets if not k.startswith("Train/")]

    @property
    def path(self) -> str:
        return os.path.join(self.log_dir or ".", "first_pass.json")

    def observe(self, it: int, env_steps: int, values: dict[str, float | None], writer: Any = None) -> list[FirstPass]:
        new = []
        lasting = (values.get("Train/mean_episode_length_fraction") or 0.0) >= self.min_episode_fraction
        for metric, key, bound, value in self.targets:
            v = values.get(key)
            if metric in self.passed or v is None or not (lasting or key.startswith("Train/")):
                continue
            if (v <= value) if bound == "max" else (v >= value):
                fp = FirstPass(metric, key, bound, value, int(it), int(env_steps), self.clock(), float(v))
                self.passed[metric] = fp
                new.append(fp)
                if writer is not None:
                    writer.add_scalar(f"TimeToTarget/{metric}_env_steps", env_steps, it)
                    writer.add_scalar(f"TimeToTarget/{metric}_wall_s", fp.wall_s, it)
        if new and self.log_dir is not None:
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                json.dump({"first_pass": [asdict(p) for p in self.passed.values()],
                           "pending": [m for m, *_ in self.targets if m not in self.passed]}, f, indent=1)
            os.replace(tmp, self.path)
        return new


def after_log_hook(logger: Any, watch: TargetWatch, max_episode_length: float, on_pass: Callable[[FirstPass], None]
                   ) -> Callable[[Mapping[str, Any], Mapping[str, float | None]], None]:
    """A :meth:`lalo.learning.logger.LaloLogger.add_after_log` hook feeding ``watch`` (add it with
    ``extras=watch.extra_keys``); ``on_pass`` is called with each target first met."""

    def observe(log_args: Mapping[str, Any], means: Mapping[str, float | None]) -> None:
        if logger.writer is None:
            return
        values = {k: means.get(k) for k in watch.extra_keys}
        lengths = getattr(logger, "lenbuffer", None)
        if lengths and max_episode_length > 0:
            values["Train/mean_episode_length_fraction"] = statistics.mean(lengths) / max_episode_length
        for fp in watch.observe(int(log_args["it"]), int(logger.tot_timesteps), values, logger.writer):
            on_pass(fp)

    return observe
