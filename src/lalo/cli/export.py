"""``lalo-export``: the deployable policy of any checkpoint (``policy.pt``, ``policy.onnx``, ``policy.json``).

    lalo-export runs/<run>                        # newest model_*.pt of the run -> runs/<run>/exported_model_<N>/
    lalo-export runs/<run>/model_500.pt --out deploy/lalo_500

``lalo-train`` exports at the end of a run; this does the same for a run that was stopped early
(a timeout, a crash) or for an intermediate checkpoint. The env-side metadata (joint order, default
pose, offset table, gains, observation layout and scales) comes from the run's ``config.yaml``,
with the nominal model (no randomization); without a ``config.yaml`` the defaults of ``conf/`` are
used, and the command says so.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("lalo.export")


def export_checkpoint(path: str | Path, out: str | Path | None = None) -> dict[str, str]:
    """Export the checkpoint ``path`` (a ``model_*.pt`` or a run dir: its newest checkpoint).

    Returns the written paths keyed ``torchscript``/``onnx``/``metadata`` (see
    :func:`lalo.learning.export.export_policy`). Raises ``FileNotFoundError`` / ``CheckpointError``
    for a missing or corrupt checkpoint and ``ValueError`` for an exported policy given as input.
    """
    from lalo.eval.options import EvalOptions
    from lalo.eval.sources import build_env, load_runner, resolve_source
    from lalo.learning.export import export_policy

    source = resolve_source(path)
    if source.kind != "checkpoint":
        raise ValueError(f"{str(path)!r} is already an exported policy ({source.policy_path})")
    if source.config is None:
        log.warning("%s: no config.yaml next to the checkpoint; using the default env and agent config of conf/",
                    source.policy_path)
    ckpt = Path(source.policy_path)
    out_dir = Path(out) if out is not None else ckpt.parent / f"exported_{ckpt.stem}"
    env = build_env(source, EvalOptions(num_envs=1, randomization=False), seed=0, device="cpu", upper_body="default")
    runner = load_runner(source, env)
    metadata = env.metadata()
    metadata["source_checkpoint"] = {"path": str(ckpt.resolve()), "iteration": runner.current_learning_iteration}
    return export_policy(runner, out_dir, metadata=metadata)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lalo-export", description="Export the deployable policy of a lalo checkpoint.")
    p.add_argument("checkpoint", help="model_*.pt, or a run directory (its newest checkpoint)")
    p.add_argument("--out", default=None, help="output directory (default: exported_<checkpoint> next to it)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        paths = export_checkpoint(args.checkpoint, args.out)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"lalo-export: {exc}", file=sys.stderr)
        return 2
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
