"""Draws docs/images/architecture.svg, the one picture of docs/architecture.md (matplotlib).

Run: ``python scripts/architecture_figure.py`` after changing the rooms or what flows between them.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "images" / "architecture.svg"
W, H, GAP = 2.8, 2.2, 1.9  # room box size, gap between rooms
X = [0.2 + i * (W + GAP) for i in range(5)]  # robot, sim, env, learning, eval
ROOMS = {  # name: (x, y, title, modules)
    "robot": (X[0], 2.6, "robot", "lalo.robot  (robot.yaml ->\n  Robot, MjModel)\n"
              "lalo.kinematics  (pinocchio,\n  pk, leg IK, q_off(z))"),
    "sim": (X[1], 2.6, "sim", "lalo.sim.Simulator\nMuJoCo Warp, N worlds\none CUDA graph per step\n"
            "(5 x 2 ms PD + physics)"),
    "env": (X[2], 2.6, "env", "lalo.env.LaloEnv (VecEnv)\ncommands, reference,\ncurriculum, randomization,\n"
            "reward_state -> rewards,\nobservations, step_graph"),
    "learning": (X[3], 2.6, "learning", "lalo.learning.LaloRunner\n(rsl-rl PPO + estimator)\n"
                 "graphed_update, collapse\nguard, distributed, export"),
    "eval": (X[4], 2.6, "eval", "lalo.eval.metrics (Warp env)\nlalo.eval.sim2sim (MuJoCo C,\n  policy.json only)\n"
             "targets, reports, reward\n  budget / landscape, ablation"),
    "task": (X[4], -0.4, "task", "lalo.task: perception, IK,\ngrasp, phase machine,\nepisodes, trials\n"
             "(box handling, §IV-D)"),
}
COLORS = {"robot": "#dbe9f6", "sim": "#d9f0e3", "env": "#fde9c9", "learning": "#eadcf2", "eval": "#f6d6d6",
          "task": "#f1f1c8"}


def _room(ax, name: str) -> None:
    x, y, title, body = ROOMS[name]
    ax.add_patch(FancyBboxPatch((x, y), W, H, boxstyle="round,pad=0.05,rounding_size=0.12", fc=COLORS[name],
                                ec="#333333", lw=1.2))
    ax.text(x + W / 2, y + H - 0.22, title, ha="center", va="center", fontsize=12, weight="bold")
    ax.text(x + 0.12, y + H - 0.48, body, ha="left", va="top", fontsize=7.6, family="monospace", linespacing=1.35)


def _arrow(ax, a: tuple[float, float], b: tuple[float, float], label: str = "", dy: float = 0.12,
           color: str = "#222222", rad: float = 0.0, ha: str = "center", fontsize: float = 7.4) -> None:
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=12, lw=1.2, color=color,
                                 connectionstyle=f"arc3,rad={rad}"))
    if label:
        ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2 + dy, label, ha=ha, va="bottom" if dy >= 0 else "top",
                fontsize=fontsize, color=color, linespacing=1.25)


def draw() -> plt.Figure:
    plt.rcParams["svg.fonttype"] = "none"
    plt.rcParams["svg.hashsalt"] = "lalo"  # stable ids: the same picture gives the same file
    fig, ax = plt.subplots(figsize=(19.5, 8.2))
    ax.set_xlim(-0.2, X[4] + W + 0.3)
    ax.set_ylim(-1.9, 7.6)
    ax.axis("off")
    for name in ROOMS:
        _room(ax, name)
    mid = 2.6 + H / 2
    # the main flow, left to right
    _arrow(ax, (X[0] + W, mid + 0.35), (X[1], mid + 0.35), "MjModel\n(Robot.compile(scene))", dy=0.08)
    _arrow(ax, (X[1] + W, mid + 0.45), (X[2], mid + 0.45), "qpos, qvel, sensordata\n(zero-copy torch, per substep)",
           dy=0.08)
    _arrow(ax, (X[2], mid - 0.45), (X[1] + W, mid - 0.45), "ctrl per substep, resets,\nrandomized model fields",
           dy=-0.1)
    _arrow(ax, (X[2] + W, mid + 0.45), (X[3], mid + 0.45), "TensorDict obs: policy,\nhistory, critic, est_target,\n"
           "successor; reward, dones,\nextras['log']", dy=0.08)
    _arrow(ax, (X[3], mid - 0.45), (X[2] + W, mid - 0.45), "actions [N, 12]", dy=-0.1)
    _arrow(ax, (X[3] + W, mid + 0.45), (X[4], mid + 0.45), "checkpoints model_N.pt;\nexport: policy.pt/.onnx\n"
           "+ policy.json", dy=0.08)
    _arrow(ax, (X[0] + W / 2, 2.6), (X[2] + W / 2, 2.6), "joint tables, q_off(z) table (HeightOffsetTable)",
           dy=-0.55, rad=0.22)
    _arrow(ax, (X[4] + W / 2, 2.6), (X[4] + W / 2, -0.4 + H), "deployment loop\n(sim2sim) + policy", dy=0.0,
           ha="left", fontsize=7.2)
    ax.text(X[4] - 0.15, -0.4 + H / 2 - 0.1, "command [vx, vy, wz, z_b*]\n+ 15 upper-body targets ->\n"
            "the locomotion policy", ha="right", va="center", fontsize=7.2)
    # cli on top
    ax.add_patch(FancyBboxPatch((0.2, 6.0), X[4] + W - 0.2, 1.1, boxstyle="round,pad=0.05,rounding_size=0.12",
                                fc="#eeeeee", ec="#333333", lw=1.2))
    ax.text((X[4] + W) / 2, 6.78, "cli", ha="center", va="center", fontsize=12, weight="bold")
    ax.text((X[4] + W) / 2, 6.33, "lalo-train (Hydra: conf/ -> EnvConfig, agent cfg)   lalo-eval   lalo-play   "
            "lalo-export   lalo-bench   lalo-showcase   (lalo-task)", ha="center", va="center", fontsize=8.4,
            family="monospace")
    for name in ("sim", "env", "learning", "eval"):
        x = ROOMS[name][0] + W / 2
        _arrow(ax, (x, 6.0), (x, 2.6 + H + 0.06), color="#777777")
    ax.text(0.35, 5.5, "cli builds and runs the rooms (arrows: what calls what)", ha="left", fontsize=7.4,
            color="#555555")
    # data
    ax.add_patch(FancyBboxPatch((0.2, -1.75), 9.0, 1.6, boxstyle="round,pad=0.05,rounding_size=0.12", fc="white",
                                ec="#888888", lw=1.0, ls="--"))
    ax.text(0.4, -0.4, "package data (lalo.paths, importlib.resources: lalo/data/...)", fontsize=9, weight="bold",
            va="center")
    ax.text(0.4, -0.65,
            "robots/<name>/  robot.yaml (single source) -> build_mjcf.py -> robot.xml (actuators, armature),\n"
            "                scenes, sensors.xml\n"
            "conf/           config.yaml + groups: env, reward (Table II), randomization (Table III), agent,\n"
            "                variant, recipe, experiment, eval (targets), hydra\n"
            "policies/<name>/\n                policy.pt, policy.json (deployment contract), README",
            fontsize=7.4, family="monospace", va="top", linespacing=1.3)
    _arrow(ax, (1.4, -0.12), (1.4, 2.6), color="#888888")
    return fig


def main() -> None:
    fig = draw()
    fig.savefig(OUT, format="svg", bbox_inches="tight", metadata={"Date": None})
    print("wrote", OUT)


if __name__ == "__main__":
    main()
