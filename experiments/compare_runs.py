"""Training curves of several runs side by side (TensorBoard scalars vs env steps), e.g. before and after a
change of the training setup.

    python experiments/compare_runs.py runs/a=first runs/b=second --out docs/images/compare.png

Each argument is a run directory (its event files are merged, so a resumed run reads as one curve),
optionally ``=label``. Env steps come from the run's ``config.yaml``; without one,
``--steps-per-iteration`` (default 4096 x 24) is used.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from lalo.eval.report import _plt, read_training_curves

TAGS = ("Metrics/lin_vel_error", "Train/mean_episode_length", "Episode_Reward/lin_vel_tracking",
        "Episode_Reward/feet_contact_consistency", "Curriculum/randomization_level", "Curriculum/rho")
DIRECTION_TAGS = ("Metrics/speed_ratio_forward", "Metrics/speed_ratio_backward", "Metrics/speed_ratio_sideways",
                  "Metrics/yaw_ratio_turn", "Train/mean_episode_length", "Curriculum/randomization_level")
"""``--tags directions``: the recipe A/B of issue #17 (does the policy walk every way, does it last, at what level)."""


def main(argv: list[str] | None = None) -> dict[str, int]:
    """Write the figure; returns the number of runs drawn on each panel."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run_dir[=label]")
    p.add_argument("--out", required=True)
    p.add_argument("--steps-per-iteration", type=int, default=4096 * 24)
    p.add_argument("--tags", default="default",
                   help="default | directions | a comma-separated list of TensorBoard scalar tags (up to 9)")
    a = p.parse_args(argv)
    tags = {"default": TAGS, "directions": DIRECTION_TAGS}.get(a.tags) or tuple(t for t in a.tags.split(",") if t)
    if not 1 <= len(tags) <= 9:
        p.error(f"--tags: 1 to 9 tags, got {len(tags)}")
    plt = _plt()
    rows = (len(tags) + 2) // 3
    fig, axes = plt.subplots(rows, 3, figsize=(14, 3.5 * rows), squeeze=False)
    for i, spec in enumerate(a.runs):
        run, _, label = spec.partition("=")
        cfg = None
        if (Path(run) / "config.yaml").is_file():
            from omegaconf import OmegaConf

            cfg = OmegaConf.load(Path(run) / "config.yaml")
        curves = read_training_curves(run, cfg, tags)
        per_iter = curves["env_steps_per_iteration"] or a.steps_per_iteration
        for ax, tag in zip(axes.flat, tags):
            s = curves["tags"].get(tag)
            if s:
                ax.plot([(k + 1) * per_iter for k in s["iteration"]], s["value"], lw=1.2, label=label or run,
                        color=f"C{i % 10}")  # one colour per run on every panel
    drawn = {tag: len(ax.lines) for ax, tag in zip(axes.flat, tags)}
    for ax in axes.flat[len(tags):]:
        ax.axis("off")
    for ax, tag in zip(axes.flat, tags):
        ax.set_title(tag, fontsize=10)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(a.out)
    return drawn


if __name__ == "__main__":
    main()
