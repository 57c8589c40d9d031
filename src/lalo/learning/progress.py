"""The console display of ``lalo-train``: one line per iteration instead of rsl-rl's 50-line block.

    it  843/2000 | 116k steps/s (collect 0.42 s, learn 0.43 s) | reward 30.9 | ep 6.96 s | h-err 1.19 cm | v-err 0.37 m/s | rho 1.00 | dr 1.00 | est vx 5.2e-03 | ETA 0:16:12

On a terminal the line is rewritten in place; in a log file there is one line per iteration.
Everything rsl-rl computes still goes to TensorBoard. ``console=full`` (the ``lalo-train`` option)
keeps rsl-rl's block, ``console=none`` prints nothing.
"""
from __future__ import annotations

import datetime
import statistics
import sys
from typing import Any, TextIO

import torch

CONSOLE_MODES = ("line", "full", "none")


def mean_extra(ep_extras: list[dict[str, Any]], key: str) -> float | None:
    """The iteration's mean of ``key`` over rsl-rl's ``ep_extras`` (None if no entry has it)."""
    vals = [torch.as_tensor(e[key], dtype=torch.float32).reshape(-1) for e in ep_extras if key in e]
    return float(torch.cat(vals).mean()) if vals else None  # one host read per iteration


def _rate(r: float) -> str:
    return f"{r / 1e3:.0f}k" if r >= 1e4 else f"{r:.0f}"


DIRECTION_KEYS = ("Metrics/speed_ratio_forward", "Metrics/speed_ratio_backward", "Metrics/speed_ratio_sideways",
                  "Metrics/yaw_ratio_turn")
"""Shown as ``go f/b/s/t``: achieved / commanded velocity per command direction (1 goes as told, 0 stands)."""


class ProgressLine:
    """The console line of :class:`~lalo.learning.logger.LaloLogger`, which swallows rsl-rl's block (TensorBoard
    logging is untouched) and calls :meth:`show` after each logged iteration."""

    EXTRA_KEYS = ("Metrics/base_height_error", "Metrics/lin_vel_error", "Curriculum/rho",
                  "Curriculum/randomization_level", "Estimator/vx_mse", *DIRECTION_KEYS)
    """The ``ep_extras`` keys the line shows (their iteration means are passed to :meth:`show`)."""

    def __init__(self, logger: Any, mode: str = "line", dt: float | None = None, stream: TextIO | None = None) -> None:
        if mode not in CONSOLE_MODES:
            raise ValueError(f"console must be one of {CONSOLE_MODES}, got {mode!r}")
        self.logger, self.mode, self.dt = logger, mode, dt
        self.stream = stream if stream is not None else sys.stdout
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t_process = 0.0

    def show(self, kw: dict[str, Any], extras: dict[str, float | None]) -> None:
        """Print the iteration's line (``kw``: the arguments of rsl-rl's ``Logger.log``; nothing with ``none``)."""
        if self.mode == "none":
            return
        self._t_process += kw["collect_time"] + kw["learn_time"]
        self._write(self.format(kw, extras))

    def format(self, kw: dict[str, Any], extras: dict[str, float | None]) -> str:
        it, start, total = kw["it"], kw["start_it"], kw["total_it"]
        coll, learn = kw["collect_time"], kw["learn_time"]
        lg = self.logger
        size = lg.cfg["num_steps_per_env"] * lg.num_envs * lg.gpu_world_size
        parts = [f"it {it:>{len(str(total))}}/{total}",
                 f"{_rate(size / max(coll + learn, 1e-9))} steps/s (collect {coll:.2f} s, learn {learn:.2f} s)"]
        if len(lg.rewbuffer):
            ep = statistics.mean(lg.lenbuffer)
            parts += [f"reward {statistics.mean(lg.rewbuffer):.1f}",
                      f"ep {ep * self.dt:.2f} s" if self.dt else f"ep {ep:.0f} steps"]
        if extras["Metrics/base_height_error"] is not None:
            parts.append(f"h-err {100 * extras['Metrics/base_height_error']:.2f} cm")
        if extras["Metrics/lin_vel_error"] is not None:
            parts.append(f"v-err {extras['Metrics/lin_vel_error']:.2f} m/s")
        ratios = [extras.get(k) for k in DIRECTION_KEYS]
        if all(r is not None for r in ratios):  # achieved / commanded: forward, backward, sideways, turn
            parts.append("go " + "/".join(f"{r:.2f}" for r in ratios))
        if extras["Curriculum/rho"] is not None:
            parts.append(f"rho {extras['Curriculum/rho']:.2f}")
        if extras.get("Curriculum/randomization_level") is not None:
            parts.append(f"dr {extras['Curriculum/randomization_level']:.2f}")
        if extras["Estimator/vx_mse"] is not None:
            parts.append(f"est vx {extras['Estimator/vx_mse']:.1e}")
        done = it + 1 - start
        eta = self._t_process / max(done, 1) * (total - start - done)
        parts.append(f"ETA {datetime.timedelta(seconds=int(eta))}")
        return " | ".join(parts)

    def _write(self, line: str) -> None:
        if self._tty:
            self.stream.write("\r\033[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the in-place line on a terminal (so the next output starts on a new line)."""
        if self._tty and self.mode == "line":
            self.stream.write("\n")
            self.stream.flush()
