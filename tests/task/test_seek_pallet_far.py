"""Cycle 2 on the lowest pallets with the depth camera: after cycle 1's place the robot turns toward the source 3.5 m
away, where the estimator misses the lower box (its top face too thin in the image, its front face one planar segment
with the riser's, 0.55 m tall: no box face tiling). Trials 5 and 9 of ``lalo-task trials pallet -n 100 --seed 17
--carry walk`` (pallet 0.401-0.402 m) failed there with "no box detected at the source for 3 s"; SEEK now walks
toward the source (``MachineConfig.seek_distance``) and finds it on the way."""
import math

import mujoco
import numpy as np
import pytest

from lalo.task.depth_perception import DepthBoxEstimator, DepthBoxEstimatorConfig
from lalo.task.perception import box_pose_error
from lalo.task.phases import BoxTaskMachine, MachineConfig, Phase, TaskGoal, TaskObservation
from lalo.task.scene import TrialConfig

DT = 0.01
FRAME = 0.25   # s between camera frames (lalo-task's depth perception runs at 4 Hz)


@pytest.fixture(scope="module")
def low_pallet_after_cycle_1(scene_after_cycle_1):
    """Trial 5 (seed 17): pallet 0.4017 m, box offset (1.5, 0.4) cm, yaw -7.6 deg; box_0 on its place slot."""
    trial = TrialConfig(scenario="pallet", carry="walk", box_offset=(0.0153, 0.0042), box_yaw_deg=-7.58,
                        pallet_height=0.4017)
    return scene_after_cycle_1(trial)


def _set_base(model, data, x, y, yaw):
    data.qpos[0:2] = x, y
    data.qpos[3:7] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
    mujoco.mj_forward(model, data)


def test_seek_walks_toward_the_far_pallet_and_finds_the_lower_box(low_pallet_after_cycle_1):
    model, data, layout, planner, cam = low_pallet_after_cycle_1
    goal = TaskGoal(source_center=layout.source_center, source_yaw=layout.source_yaw,
                    place_targets=layout.place_targets, place_yaw=layout.place_yaw, cycles=2, pick_rule="highest")
    cfg = MachineConfig()
    mach = BoxTaskMachine(goal, planner, cfg)
    mach.free_slots.remove(0)       # box_0 is on slot 0
    est = DepthBoxEstimator(DepthBoxEstimatorConfig(box_size=tuple(layout.box_size), target="topmost", track=True))
    x, y, yaw = -1.33, -0.95, math.radians(23.0)   # where trial 5's SEEK stood when it failed
    _set_base(model, data, x, y, yaw)
    assert not est.estimate(cam.observe(data)), "the lower box is missed from 3.5 m (the case this test is about)"
    truth = np.eye(4)
    truth[:3, :3] = data.xmat[model.body("box_1").id].reshape(3, 3)
    truth[:3, 3] = data.xpos[model.body("box_1").id]
    t = 0.0
    while mach.phase == Phase.SEEK and t < 30.0:
        _set_base(model, data, x, y, yaw)
        dets = est.estimate(cam.observe(data)) if round(t / DT) % round(FRAME / DT) == 0 else None
        T_wp = np.eye(4)
        T_wp[:3, :3] = data.xmat[1].reshape(3, 3)
        T_wp[:3, 3] = data.xpos[1]
        act = mach.step(TaskObservation(time=t, base_xy=np.array([x, y]), base_yaw=yaw, base_height=0.85,
                                        T_world_pelvis=T_wp, q_upper=planner.ready, detections=dets))
        vx = max(act.command[0], 0.0)
        x += vx * math.cos(yaw) * DT
        y += vx * math.sin(yaw) * DT
        yaw += 0.5 * act.command[2] * DT   # the policy turns at about half the commanded rate
        t += DT
    assert mach.phase != Phase.FAILED, mach.reason
    dist = float(np.linalg.norm(layout.source_center[:2] - np.array([x, y])))
    assert cfg.seek_distance <= dist < 3.0, dist       # found on the walk, before its end
    te, re = box_pose_error(mach.tracked, truth, tuple(layout.box_size))
    assert te < 0.02 and re < 5.0, (te, re)
