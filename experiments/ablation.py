"""Paper §IV-B ablation: 3 variants x 3 seeds at one env-step budget, resumable, then one report.

    python experiments/ablation.py train  SWEEP [--jobs 2] [--time-limit 540] [-- lalo-train overrides]
    python experiments/ablation.py status SWEEP
    python experiments/ablation.py pack   SWEEP sweep.tgz          # what to carry to the next session
    python experiments/ablation.py report SWEEP [--eval-args "--device cuda:0"] [--out docs/results/ablation.md]
    python experiments/ablation.py train  SWEEP --launcher slurm [-- hydra.launcher.partition=gpu ...]

`train` can be rerun as often as needed (another command, session or machine, after unpacking `pack`'s archive):
finished runs are skipped, partial ones continue from their newest checkpoint to the same budget (lalo-train
`resume=auto`). The lalo-train overrides of a sweep are stored in SWEEP/sweep.json by its first `train`; later
calls reuse them and refuse different ones. docs/ablation.md has the whole procedure.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

from lalo.learning import sweep as sw

SWEEP_FILE = "sweep.json"


def _plan(sweep: Path, variants, seeds, overrides: list[str], fresh: bool) -> tuple[list[sw.RunSpec], list[str]]:
    """The sweep's plan and overrides: stored at its first use, then fixed (a resumed sweep keeps its budget)."""
    f = sweep / SWEEP_FILE
    if f.is_file():
        stored = json.loads(f.read_text())
        given = {"variants": list(variants or stored["variants"]), "seeds": list(seeds or stored["seeds"]),
                 "overrides": overrides or stored["overrides"]}
        diff = [k for k in given if given[k] != stored[k]]
        if diff:
            raise SystemExit(f"{f}: this sweep was planned with {({k: stored[k] for k in diff})}, not "
                             f"{({k: given[k] for k in diff})}; use another SWEEP directory")
        plan = stored
    else:
        plan = {"variants": list(variants or sw.VARIANTS), "seeds": list(seeds or (1, 2, 3)), "overrides": overrides}
        if fresh:
            sweep.mkdir(parents=True, exist_ok=True)
            f.write_text(json.dumps(plan, indent=1) + "\n")
    return sw.ablation_plan(plan["variants"], plan["seeds"]), list(plan["overrides"])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, overrides = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(prog="experiments/ablation.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train what is left of the sweep")
    t.add_argument("sweep")
    t.add_argument("--variants", nargs="+", default=None, choices=sw.VARIANTS)
    t.add_argument("--seeds", nargs="+", type=int, default=None)
    t.add_argument("--jobs", type=int, default=1, help="trainings at once (on one GPU: each its own process)")
    t.add_argument("--time-limit", type=float, default=None, help="seconds: stop the trainings then (rerun continues)")
    t.add_argument("--min-start", type=float, default=120.0, help="start no run with fewer seconds than this left")
    t.add_argument("--stagger", type=float, default=30.0, help="seconds between starts (kernel cache)")
    t.add_argument("--launcher", choices=("local", "slurm"), default="local",
                   help="slurm: one Hydra multirun through conf/hydra/launcher/slurm.yaml (needs lalo[slurm])")
    s = sub.add_parser("status", help="where each run stands")
    s.add_argument("sweep")
    k = sub.add_parser("pack", help="a .tar.gz of the sweep to carry to another machine")
    k.add_argument("sweep")
    k.add_argument("out")
    k.add_argument("--checkpoints", choices=("unfinished", "all", "none"), default="unfinished")
    r = sub.add_parser("report", help="lalo-eval of the final policies, then docs/results/ablation.md")
    r.add_argument("sweep")
    r.add_argument("--eval-args", default="", help="lalo-eval arguments (default: the paper's 2000 worlds x 20 s)")
    r.add_argument("--rerun-eval", action="store_true", help="evaluate again although SWEEP/eval/eval.json exists")
    r.add_argument("--out", default="docs/results/ablation.md")
    a = p.parse_args(argv)
    sweep = Path(a.sweep)

    if a.cmd == "train":
        specs, ovr = _plan(sweep, a.variants, a.seeds, overrides, fresh=True)
        if a.launcher == "slurm":
            cmd = sw.slurm_command(specs, sweep, ovr)
            print(shlex.join(cmd), flush=True)
            return subprocess.call(cmd)
        outcome = sw.run_sweep(specs, sweep, ovr, jobs=a.jobs, time_limit_s=a.time_limit, min_start_s=a.min_start,
                               stagger_s=a.stagger)
        status = sw.sweep_status(specs, sweep, ovr)
        sw.write_status(status, sweep / "status.json")
        print(sw.status_table(status))
        for name, o in outcome.items():
            print(f"{name}: {o}")
        return 1 if any(o.startswith("failed") for o in outcome.values()) else 0
    if a.cmd == "status":
        specs, ovr = _plan(sweep, None, None, overrides, fresh=False)
        print(sw.status_table(sw.sweep_status(specs, sweep, ovr)))
        return 0
    if a.cmd == "pack":
        print(sw.pack(sweep, a.out, a.checkpoints))
        return 0
    from lalo.eval import ablation

    finished = [r for r in ablation.find_runs([sweep]) if r["summary"] is not None]  # the final policies
    if not finished:
        raise SystemExit(f"{sweep}: no finished run to evaluate yet (python experiments/ablation.py status {sweep})")
    eval_json = sweep / "eval" / "eval.json"
    evaluated = {os.path.abspath(r["run_dir"]) for r in json.loads(eval_json.read_text())["runs"]} \
        if eval_json.is_file() else None
    stale = evaluated != {os.path.abspath(r["run_dir"]) for r in finished}
    if a.rerun_eval or stale:  # evaluated once per set of finished runs
        eval_json = Path(ablation.evaluate_sweep(finished, sweep / "eval", shlex.split(a.eval_args)))
    command = shlex.join(["python", "experiments/ablation.py", *argv])
    res = ablation.build([sweep], eval_json, a.out, command=command)
    for name, v in res["verdicts"].items():
        print(f"{name}: {v['verdict']}")
    print(f"report: {res['markdown']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
