"""``lalo-eval``: the paper's evaluation protocol (§IV-B) for exported policies, checkpoints and run directories.

    lalo-eval runs/<run>                          # newest checkpoint of a run with its env config, 2000 worlds x 20 s
    lalo-eval runs/<run>/exported --num-envs 512 --duration 10 --device cuda:0
    lalo-eval multirun/<date>/*_s{1,2,3} --out eval/ablation      # mean +- std per variant over the seeds
    lalo-eval runs/<run> --no-randomization --payload-grid base=0,5,10 box=0,2.5,5

Outputs in ``--out``: ``eval.json``, ``report.md``, PNG figures and one estimator-trace CSV per run
(see docs/evaluation.md). Python API: :func:`lalo.eval.sources.resolve_source`, :func:`~lalo.eval.sources.build_env`,
:func:`~lalo.eval.sources.load_policy`, :func:`lalo.eval.protocol.evaluate_source`, :func:`~lalo.eval.protocol.evaluate`
(re-exported here); the options and flags are in :mod:`lalo.eval.options`, the metrics in :mod:`lalo.eval.metrics`.
"""
from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from lalo.eval.options import GROUP_BY, UPPER_BODY, EvalOptions, make_parser, options_from_args, parse_payload_grid
from lalo.eval.protocol import aggregate_group, evaluate, evaluate_source, pool_fall_factors
from lalo.eval.sources import (Source, build_env, env_config, load_policy, load_runner, resolve_source,
                               set_upper_body)

__all__ = ["GROUP_BY", "UPPER_BODY", "EvalOptions", "Source", "aggregate_group", "build_env", "env_config", "evaluate",
           "evaluate_source", "load_policy", "load_runner", "main", "make_parser", "options_from_args",
           "parse_payload_grid", "pool_fall_factors", "resolve_source", "set_upper_body"]


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        opts = options_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))  # exit status 2
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s] %(message)s", stream=sys.stderr)
    from lalo.learning.runner import CheckpointError

    try:
        results = evaluate(args.sources, opts)
    except (FileNotFoundError, CheckpointError, ValueError) as exc:
        if args.debug:
            raise
        print(f"lalo-eval: error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    from lalo.eval.report import summary_table

    print(summary_table(results))
    from lalo.eval.targets import counts

    for name, group in results["groups"].items():
        if "targets" in group:
            missed = [v["metric"] for v in group["targets"] if v["status"] == "missed"]
            print(f"targets ({name}): {counts(group['targets'])['met']} of {len(group['targets'])} met"
                  + (f"; missed: {', '.join(missed)}" if missed else ""))
    for k, v in results["files"].items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
