"""What one ``lalo-eval`` run does (:class:`EvalOptions`, defaults = the paper's protocol §IV-B) and the
command-line flags that set it (:func:`make_parser`, :func:`options_from_args`; :mod:`lalo.cli.eval` is the
command, :func:`lalo.eval.ablation.evaluate_sweep` passes lalo-eval flags through)."""
from __future__ import annotations

import argparse
import dataclasses
import math
import re
from collections.abc import Sequence

__all__ = ["GROUP_BY", "UPPER_BODY", "EvalOptions", "make_parser", "options_from_args", "parse_payload_grid"]

UPPER_BODY = ("default", "curriculum", "carry")
GROUP_BY = ("variant", "source", "none")

@dataclasses.dataclass
class EvalOptions:
    """Settings of one ``lalo-eval`` invocation (the CLI flags; defaults = the paper's protocol)."""

    num_envs: int = 2000
    duration_s: float = 20.0
    device: str = "auto"
    out: str | None = None
    randomization: bool = True
    randomization_level: float = 1.0     # every world at this level of the per-world curriculum (1: full Table III)
    seeds: tuple[int, ...] = (0,)
    upper_body: str = "default"          # default pose | curriculum (frozen rho) | carry pose
    rho: float = 1.0                     # curriculum intensity when upper_body == "curriculum"
    payload_base: tuple[float, ...] | None = None   # extra base mass (kg) grid
    payload_box: tuple[float, ...] | None = None    # carried box mass (kg) grid, split over both hands
    payload_duration_s: float | None = None         # default: duration_s
    payload_upper_body: str = "carry"
    level_sweep: tuple[float, ...] | None = None    # randomization levels, worlds dealt round-robin
    level_sweep_duration_s: float | None = None     # default: duration_s
    steady_after_s: float = 2.0
    settle_s: float = 0.1
    height_bin: float = 0.05
    trace_env: int = 0
    group_by: str = "variant"
    plots: bool = True
    targets: str | None = "default"      # targets file checked on the results (conf/eval/targets.yaml); None: none

    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(isinstance(self.num_envs, int) and self.num_envs >= 1, f"--num-envs must be >= 1, got {self.num_envs}")
        need(math.isfinite(self.duration_s) and self.duration_s > 0, f"--duration must be > 0 s, got {self.duration_s}")
        need(len(self.seeds) >= 1, "--seeds needs at least one seed")
        need(self.upper_body in UPPER_BODY, f"--upper-body must be one of {UPPER_BODY}, got {self.upper_body!r}")
        need(self.payload_upper_body in UPPER_BODY, f"--payload-upper-body must be one of {UPPER_BODY}")
        need(0.0 <= self.rho <= 1.0, f"--rho must lie in [0, 1], got {self.rho}")
        need(math.isfinite(self.randomization_level) and 0.0 <= self.randomization_level <= 1.0,
             f"--randomization-level must lie in [0, 1], got {self.randomization_level}")
        need(self.steady_after_s >= 0 and self.settle_s >= 0, "--steady-after and --settle must be >= 0")
        need(math.isfinite(self.height_bin) and self.height_bin > 0, f"--height-bin must be > 0, got {self.height_bin}")
        need(0 <= self.trace_env < self.num_envs, f"--trace-env must lie in [0, {self.num_envs}), got {self.trace_env}")
        need(self.group_by in GROUP_BY, f"--group-by must be one of {GROUP_BY}")
        if self.payload_duration_s is not None:
            need(math.isfinite(self.payload_duration_s) and self.payload_duration_s > 0,
                 "--payload-duration must be > 0 s")
        if self.level_sweep is not None:
            need(self.randomization, "--level-sweep needs randomization (drop --no-randomization)")
            need(len(self.level_sweep) >= 1 and all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in self.level_sweep),
                 f"--level-sweep levels must lie in [0, 1], got {list(self.level_sweep)}")
            need(self.num_envs >= len(self.level_sweep),
                 f"--level-sweep has {len(self.level_sweep)} levels but --num-envs is {self.num_envs}")
        if self.level_sweep_duration_s is not None:
            need(math.isfinite(self.level_sweep_duration_s) and self.level_sweep_duration_s > 0,
                 "--level-sweep-duration must be > 0 s")
        if self.payload:
            cells = len(self.payload_base) * len(self.payload_box)  # type: ignore[arg-type]
            need(self.num_envs >= cells, f"--payload-grid has {cells} cells but --num-envs is {self.num_envs}")
            need(all(b >= 0 for b in self.payload_box or ()), "--payload-grid box masses must be >= 0 kg")

    @property
    def payload(self) -> bool:
        return self.payload_base is not None or self.payload_box is not None


def parse_payload_grid(items: Sequence[str]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``["base=0,5,10", "box=0,2.5,5"]`` -> ((0, 5, 10), (0, 2.5, 5)); a missing key means (0,)."""
    grid: dict[str, tuple[float, ...]] = {}
    for item in items:
        m = re.fullmatch(r"\s*(\w+)\s*=\s*(.+)", item)
        if not m:
            raise ValueError(f"--payload-grid: expected KEY=V1,V2,... (KEY: base or box), got {item!r}")
        key, vals = m.group(1), m.group(2)
        if key not in ("base", "box"):
            raise ValueError(f"--payload-grid: unknown key {key!r}; use base=... (extra base mass, kg) "
                             "and box=... (carried box mass, kg)")
        if key in grid:
            raise ValueError(f"--payload-grid: {key} given twice")
        try:
            values = tuple(float(v) for v in vals.split(",") if v.strip() != "")
        except ValueError:
            raise ValueError(f"--payload-grid: {key} values must be numbers, got {vals!r}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise ValueError(f"--payload-grid: {key} needs finite numbers, got {vals!r}")
        grid[key] = values
    if not grid:
        raise ValueError("--payload-grid: give base=... and/or box=...")
    return grid.get("base", (0.0,)), grid.get("box", (0.0,))


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lalo-eval", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Evaluate lalo policies with the paper's protocol (§IV-B): N worlds x T s under random velocity "
                    "and base-height commands, with domain randomization. Inputs: exported policy dirs "
                    "(policy.pt + policy.json), checkpoints (model_*.pt) or run dirs (newest checkpoint, config.yaml).",
        epilog="Metric definitions and outputs: docs/evaluation.md")
    p.add_argument("sources", nargs="+", metavar="POLICY_OR_RUN_DIR", help="exported policy dir, checkpoint or run dir")
    p.add_argument("--num-envs", type=int, default=2000, help="parallel worlds (default 2000)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of simulated time (default 20)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda:N (default auto)")
    p.add_argument("--out", default=None, help="output directory (default outputs/eval/<date>_<time>)")
    p.add_argument("--no-randomization", action="store_true", help="nominal model (conf/randomization/none.yaml)")
    p.add_argument("--randomization-level", type=float, default=1.0,
                   help="hold every world at this level of the randomization curriculum (default 1: full Table III)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="env seeds; each source runs once per seed")
    p.add_argument("--upper-body", choices=UPPER_BODY, default="default",
                   help="upper body: default pose, the training curriculum at a frozen --rho, or the carry pose")
    p.add_argument("--rho", type=float, default=1.0, help="curriculum intensity for --upper-body curriculum")
    p.add_argument("--payload-grid", nargs="+", metavar="KEY=V1,V2", default=None,
                   help="payload sweep: base=extra base masses (kg) box=carried box masses (kg, half on each hand)")
    p.add_argument("--payload-duration", type=float, default=None,
                   help="seconds per payload sweep (default --duration)")
    p.add_argument("--level-sweep", type=float, nargs="+", metavar="L",
                   help="robustness curve: worlds dealt round-robin to these randomization levels (0..1)")
    p.add_argument("--level-sweep-duration", type=float, default=None, help="seconds per level sweep (default --duration)")
    p.add_argument("--payload-upper-body", choices=UPPER_BODY, default="carry", help="upper body in the payload sweep")
    p.add_argument("--steady-after", type=float, default=2.0, help="walking counts as steady this long into an episode")
    p.add_argument("--settle", type=float, default=0.1, help="seconds after a reset ignored by the contact metrics")
    p.add_argument("--height-bin", type=float, default=0.05, help="width of the commanded-height bins (m)")
    p.add_argument("--trace-env", type=int, default=0, help="world whose estimator trace is plotted")
    p.add_argument("--group-by", choices=GROUP_BY, default="variant",
                   help="aggregate runs by training variant (config.yaml), per source, or all together")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--targets", default="default", metavar="FILE",
                   help="targets checked on the results (default conf/eval/targets.yaml; 'none': no check)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def options_from_args(args: argparse.Namespace) -> EvalOptions:
    base = box = None
    if args.payload_grid:
        base, box = parse_payload_grid(args.payload_grid)
    opts = EvalOptions(num_envs=args.num_envs, duration_s=args.duration, device=args.device, out=args.out,
                       randomization=not args.no_randomization, randomization_level=args.randomization_level,
                       seeds=tuple(args.seeds), upper_body=args.upper_body,
                       rho=args.rho, payload_base=base, payload_box=box, payload_duration_s=args.payload_duration,
                       payload_upper_body=args.payload_upper_body,
                       level_sweep=tuple(args.level_sweep) if args.level_sweep else None,
                       level_sweep_duration_s=args.level_sweep_duration, steady_after_s=args.steady_after,
                       settle_s=args.settle, height_bin=args.height_bin, trace_env=args.trace_env,
                       group_by=args.group_by, plots=not args.no_plots,
                       targets=None if args.targets == "none" else args.targets)
    opts.validate()
    return opts
