"""Cycle 2 on the deep rack with the depth camera: the next box, 0.8 m ahead, is found from the pose the first cycle
leaves the robot in (10-12 deg off the source; the held-out trials 7 and 12 of ``trials rack --seed 7`` failed there
with "no box detected at the source for 3 s")."""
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
def deep_rack_after_cycle_1(scene_after_cycle_1):
    """Held-out trial 7: the robot standing where cycle 1 left it (1.44, -0.01, -11 deg), box_0 on its place slot."""
    trial = TrialConfig(scenario="rack", box_offset=(0.009, 0.0105), box_yaw_deg=2.76, rack_height=0.835)
    return scene_after_cycle_1(trial)


def _set_base(model, data, x, y, yaw):
    data.qpos[0:2] = x, y
    data.qpos[3:7] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
    mujoco.mj_forward(model, data)


def _box_pose(model, data, name):
    T = np.eye(4)
    T[:3, :3] = data.xmat[model.body(name).id].reshape(3, 3)
    T[:3, 3] = data.xpos[model.body(name).id]
    return T


def test_seek_turns_toward_the_source_and_finds_the_next_box_within_bounds(deep_rack_after_cycle_1):
    model, data, layout, planner, cam = deep_rack_after_cycle_1
    goal = TaskGoal(source_center=layout.source_center, source_yaw=layout.source_yaw,
                    place_targets=layout.place_targets, place_yaw=layout.place_yaw, cycles=2)
    mach = BoxTaskMachine(goal, planner, MachineConfig())
    mach.free_slots.remove(0)       # box_0 is on slot 0
    est = DepthBoxEstimator(DepthBoxEstimatorConfig(box_size=tuple(layout.box_size), track=True))
    x, y, yaw = 1.44, -0.01, math.radians(-11.0)
    _set_base(model, data, x, y, yaw)
    first = est.estimate(cam.observe(data))
    assert not [d for d in first if np.linalg.norm(d.T_world_box[:2, 3] - layout.source_center[:2]) < 0.5], \
        "the next box is cut by the image border at this heading (the case this test is about)"
    truth = _box_pose(model, data, "box_1")
    t = 0.0
    while mach.phase == Phase.SEEK:
        _set_base(model, data, x, y, yaw)
        dets = est.estimate(cam.observe(data)) if round(t / DT) % round(FRAME / DT) == 0 else None
        T_wp = np.eye(4)
        T_wp[:3, :3] = data.xmat[1].reshape(3, 3)
        T_wp[:3, 3] = data.xpos[1]
        act = mach.step(TaskObservation(time=t, base_xy=np.array([x, y]), base_yaw=yaw, base_height=0.85,
                                        T_world_pelvis=T_wp, q_upper=planner.ready, detections=dets))
        yaw += 0.5 * act.command[2] * DT   # the shipped policy turns in place at about half the commanded rate
        t += DT
    assert mach.phase != Phase.FAILED, mach.reason
    te, re = box_pose_error(mach.tracked, truth, tuple(layout.box_size))
    assert te < 0.02 and re < 5.0, (te, re)
    assert t < MachineConfig().perception_timeout
