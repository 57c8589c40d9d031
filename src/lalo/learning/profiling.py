"""Where a training iteration's time goes: ``torch.profiler`` over a few iterations of ``lalo-train``.

    lalo-train profile_iterations=3          # iterations 2..4 (after one wait and one warm-up iteration)

writes ``profile.txt`` (operators by self device time, or self CPU time without CUDA, plus the
totals of the marked ranges ``lalo/env.step`` and ``lalo/ppo_update``) and ``profile_trace.json``
(open it in https://ui.perfetto.dev or chrome://tracing) into the run directory. One profiled
iteration spans from the end of one PPO update to the end of the next: collection, then learning.
Profiling slows those iterations down; the others run at full speed.
"""
from __future__ import annotations

import logging
import os
from typing import Any

import torch

log = logging.getLogger(__name__)

WAIT, WARMUP = 1, 1  # iterations before the recorded ones (the first is dominated by start-up)
RANGES = ("lalo/env.step", "lalo/ppo_update")


class IterationProfiler:
    """Profile ``iterations`` training iterations of a :class:`~lalo.learning.runner.LaloRunner`.

    Use as a context manager around ``runner.learn``; :meth:`attach` makes the runner's PPO update
    advance the profiler schedule once per iteration."""

    def __init__(self, out_dir: str | os.PathLike, iterations: int, device: str) -> None:
        if iterations < 1:
            raise ValueError(f"profile_iterations must be >= 1, got {iterations}")
        self.out_dir, self.iterations = str(out_dir), int(iterations)
        self.cuda = str(device).startswith("cuda")
        acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if self.cuda else [])
        self._prof = torch.profiler.profile(
            activities=acts, schedule=torch.profiler.schedule(wait=WAIT, warmup=WARMUP, active=self.iterations, repeat=1),
            on_trace_ready=self._write)
        self.written: dict[str, str] = {}

    @staticmethod
    def iterations_needed(iterations: int) -> int:
        """Training iterations a profile of ``iterations`` needs (the schedule's wait and warm-up included)."""
        return WAIT + WARMUP + int(iterations)

    def attach(self, runner: Any) -> None:
        alg = runner.alg
        previous = alg.post_update_hook

        def step() -> None:
            if previous is not None:
                previous()
            self._prof.step()

        alg.post_update_hook = step

    def __enter__(self) -> "IterationProfiler":
        self._prof.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._prof.__exit__(*exc)

    def _write(self, prof: torch.profiler.profile) -> None:
        os.makedirs(self.out_dir, exist_ok=True)
        key = "self_cuda_time_total" if self.cuda else "self_cpu_time_total"
        events = prof.key_averages()
        lines = [f"lalo-train profile: {self.iterations} iteration(s), sorted by {key}", ""]
        for name in RANGES:
            ev = [e for e in events if e.key == name]
            if ev:
                e = ev[0]
                dev = getattr(e, "device_time_total", getattr(e, "cuda_time_total", 0.0))
                lines.append(f"{name}: {e.count} calls, CPU {e.cpu_time_total / 1e3:.1f} ms, device {dev / 1e3:.1f} ms in all")
        lines += ["", events.table(sort_by=key, row_limit=40)]
        txt = os.path.join(self.out_dir, "profile.txt")
        with open(txt, "w") as f:
            f.write("\n".join(lines))
        trace = os.path.join(self.out_dir, "profile_trace.json")
        prof.export_chrome_trace(trace)
        self.written = {"table": txt, "trace": trace}
        log.info("profile of %d iteration(s) written to %s", self.iterations, txt)
