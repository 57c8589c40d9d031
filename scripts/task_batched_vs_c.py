"""One trial in the batched MuJoCo Warp runner and in the MuJoCo C episode: transitions, metrics, final poses.

    PYTHONPATH=src python scripts/task_batched_vs_c.py --max-time 26      # a whole pick and place (~10 min CPU)
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import lalo
from lalo.task.batched import BatchedTrials
from lalo.task.episode import TaskEpisode
from lalo.task.perception import GroundTruthBoxEstimator, GroundTruthEstimatorConfig
from lalo.task.scene import TrialConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", choices=("pallet", "rack"), default="pallet")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-time", type=float, default=26.0)
    p.add_argument("--device", default="cpu")
    a = p.parse_args()
    trial = TrialConfig(scenario=a.scenario, seed=a.seed)
    target = "topmost" if a.scenario == "pallet" else "nearest"
    t0 = time.time()
    ep = TaskEpisode(lalo.default_policy(), trial, GroundTruthBoxEstimator(GroundTruthEstimatorConfig(target=target)),
                     perception_period=0.1)
    c = ep.run(max_time=a.max_time)
    print(f"MuJoCo C ({time.time() - t0:.0f} s wall): {c.metrics_line()}")
    t0 = time.time()
    bt = BatchedTrials(lalo.default_policy(), [trial], device=a.device, perception_period=0.1)
    w = bt.run(max_time=a.max_time)[0]
    print(f"MuJoCo Warp ({time.time() - t0:.0f} s wall): {w.metrics_line()}")
    for x, y in zip(c.transitions, w.transitions):
        print(f"  C {x[0]:7.2f} {x[1]:>13} -> {x[2]:<13} | Warp {y[0]:7.2f} {y[1]:>13} -> {y[2]:<13}"
              + ("" if x[1:3] == y[1:3] and abs(x[0] - y[0]) < 0.02 else "   <- differs"))
    if len(c.transitions) != len(w.transitions):
        print(f"  transition counts differ: C {len(c.transitions)}, Warp {len(w.transitions)}")
    qw = bt.sim.qpos[0].double().cpu().numpy()
    boxes = bt.sim.xpos[0, bt.box_bodies].double().cpu().numpy()
    print(f"pelvis difference {1000 * np.abs(qw[:3] - ep._data.qpos[:3]).max():.2f} mm, joints "
          f"{np.abs(qw[ep.qadr] - ep._data.qpos[ep.qadr]).max():.4f} rad, boxes "
          f"{1000 * np.abs(boxes - ep._data.xpos[ep.box_ids]).max():.2f} mm")


if __name__ == "__main__":
    main()
