"""BoxTaskMachine transitions on a kinematic stand-in of the robot (unicycle base, perfect arm tracking)."""
import math

import numpy as np
import pytest

from lalo.task.boxes import pose_from_xyz_yaw as _T
from lalo.task.perception import BoxDetection
from lalo.task.phases import BoxTaskMachine, MachineConfig, Phase, TaskGoal, TaskObservation

DT = 0.01


class KinematicRobot:
    """x, y, yaw integrate the command (a backward command stands, as the shipped policy does); the pelvis
    height follows z* at 0.5 m/s; the arms track exactly."""

    def __init__(self, x=0.0, y=0.0, yaw=0.0, h=0.85):
        self.x, self.y, self.yaw, self.h = x, y, yaw, h
        self.q = None

    def apply(self, act):
        vx, _, wz, z = act.command
        vx = max(vx, 0.0)
        self.x += vx * math.cos(self.yaw) * DT
        self.y += vx * math.sin(self.yaw) * DT
        self.yaw += wz * DT
        self.h += float(np.clip(z - self.h, -0.005, 0.005))
        self.q = act.q_upper

    def obs(self, t, dets, holding=False, contact=(False, False)):
        T = _T(self.x, self.y, self.h, self.yaw)
        return TaskObservation(time=t, base_xy=np.array([self.x, self.y]), base_yaw=self.yaw, base_height=self.h,
                               T_world_pelvis=T, q_upper=self.q if self.q is not None else np.zeros(15),
                               detections=dets, contact=contact, holding=holding)


def _goal(box, cycles=1, rule="nearest"):
    return TaskGoal(source_center=box[:3, 3].copy(), source_yaw=0.0, place_targets=[_T(-1.6, 0.0, 0.9)] * 2,
                    place_yaw=math.pi, cycles=cycles, pick_rule=rule)


def _run_until(mach, robot, box, phase, t0=0.0, t_max=30.0, holding=lambda m: False, contact=(True, True)):
    t = t0
    while t < t_max:
        act = mach.step(robot.obs(t, [BoxDetection(box, 1.0)], holding=holding(mach), contact=contact))
        robot.apply(act)
        if mach.phase == phase or mach.finished:
            return t, act
        t += DT
    raise AssertionError(f"never reached {phase}; at {mach.phase} after {mach.history}")


def test_pick_sequence_walks_forward_squats_reaches_and_lifts(planner):
    box = _T(1.5, 0.0, 0.75)
    mach = BoxTaskMachine(_goal(box), planner, MachineConfig())
    robot = KinematicRobot()
    t, act = _run_until(mach, robot, box, Phase.NAV_APPROACH)
    assert act.command[0] == 0.0  # the step that left SEEK stands
    t, act = _run_until(mach, robot, box, Phase.NAV_STOP, t)
    assert robot.x == pytest.approx(1.5 - 0.44 - 0.06, abs=0.01)  # stopped coast_distance early
    t, act = _run_until(mach, robot, box, Phase.SQUAT, t)
    assert mach.z_target == pytest.approx(0.75 - 0.08)
    t, act = _run_until(mach, robot, box, Phase.REACH, t)
    assert mach.pick is not None and robot.h == pytest.approx(mach.z_target, abs=0.03)
    t, act = _run_until(mach, robot, box, Phase.GRASP, t)
    t, act = _run_until(mach, robot, box, Phase.LIFT, t, holding=lambda m: m.phase == Phase.GRASP)
    assert act.payload_kg == pytest.approx(5.0) and mach.z_target == pytest.approx(0.85)
    hist = [(a, b) for _, a, b, _ in mach.history]
    assert hist == [("seek", "nav_approach"), ("nav_approach", "nav_stop"), ("nav_stop", "squat"),
                    ("squat", "reach"), ("reach", "grasp"), ("grasp", "lift")]


def test_box_off_to_the_side_turns_first(planner):
    box = _T(1.0, 1.5, 0.9, yaw=math.pi / 2)
    goal = TaskGoal(source_center=box[:3, 3], source_yaw=math.pi / 2, place_targets=[_T(-1.6, 0.0, 0.9)],
                    place_yaw=math.pi, cycles=1)
    mach = BoxTaskMachine(goal, planner, MachineConfig())
    robot = KinematicRobot()
    t, act = _run_until(mach, robot, box, Phase.NAV_TURN)
    t, act = _run_until(mach, robot, box, Phase.NAV_WALK, t)
    assert act.command[2] > 0  # it turned left, toward the box
    _run_until(mach, robot, box, Phase.NAV_STOP, t)
    assert math.hypot(robot.x - 1.0, robot.y - (1.5 - 0.44 - 0.06)) < 0.05  # in front of the box, facing +y
    assert math.cos(robot.yaw - math.pi / 2) > math.cos(math.radians(10))


def test_no_detection_fails_after_the_timeout(planner):
    mach = BoxTaskMachine(_goal(_T(1.5, 0, 0.9)), planner, MachineConfig(perception_timeout=1.0))
    robot = KinematicRobot()
    for k in range(150):
        robot.apply(mach.step(robot.obs(k * DT, [])))
    assert mach.phase == Phase.FAILED and "no box detected" in mach.reason


def test_detections_away_from_the_source_are_ignored_and_highest_rule_picks_the_top(planner):
    top, low, far = _T(1.5, 0, 0.9), _T(1.5, 0, 0.6), _T(-1.6, 0, 0.9)
    mach = BoxTaskMachine(_goal(low, rule="highest"), planner, MachineConfig())
    robot = KinematicRobot()
    mach.step(robot.obs(0.0, [BoxDetection(far, 1.0), BoxDetection(low, 1.0), BoxDetection(top, 1.0)]))
    assert mach.tracked[2, 3] == pytest.approx(0.9)


def test_unreachable_pick_is_refused_not_attempted(planner):
    box = _T(1.5, 0.0, 0.20)  # a box on the floor: below the arms' reach at the lowest squat
    mach = BoxTaskMachine(_goal(box), planner, MachineConfig())
    robot = KinematicRobot()
    _run_until(mach, robot, box, Phase.REACH, t_max=40.0)
    assert mach.phase == Phase.FAILED and mach.reason.startswith("pick refused")
    assert mach.pick is None


def test_grasp_without_contact_fails(planner):
    box = _T(1.5, 0.0, 0.9)
    mach = BoxTaskMachine(_goal(box), planner, MachineConfig(grasp_timeout=0.3))
    robot = KinematicRobot()
    t, _ = _run_until(mach, robot, box, Phase.GRASP, contact=(True, False))
    _run_until(mach, robot, box, Phase.LIFT, t, contact=(True, False))
    assert mach.phase == Phase.FAILED and "no grasp" in mach.reason


def test_drop_while_carrying_fails(planner):
    box = _T(1.5, 0.0, 0.9)
    mach = BoxTaskMachine(_goal(box), planner, MachineConfig())
    robot = KinematicRobot()
    t, _ = _run_until(mach, robot, box, Phase.LIFT, holding=lambda m: m.phase == Phase.GRASP)
    act = mach.step(robot.obs(t + DT, None, holding=False))
    assert mach.phase == Phase.FAILED and "dropped" in mach.reason and act.command[0] <= 0.0


def test_full_cycle_reaches_done(planner):
    box = _T(1.5, 0.0, 0.9)
    goal = TaskGoal(source_center=box[:3, 3], source_yaw=0.0, place_targets=[_T(-1.6, 0.0, 0.9)], place_yaw=math.pi,
                    cycles=1)
    mach = BoxTaskMachine(goal, planner, MachineConfig())
    robot = KinematicRobot()
    t, holding = 0.0, False
    looks: dict[tuple[str, bool], set[bool]] = {}   # (phase, carrying) -> needs_box_pose seen
    while not mach.finished and t < 120.0:
        looks.setdefault((mach.phase.value, mach.pick is not None), set()).add(mach.needs_box_pose)
        act = mach.step(robot.obs(t, [BoxDetection(box, 1.0)], holding=holding, contact=(True, True)))
        if act.attach:
            holding = True
        if act.release:
            holding = False
        robot.apply(act)
        t += DT
    assert mach.phase == Phase.DONE, (mach.reason, mach.history[-3:])
    phases = [b for _, _, b, _ in mach.history]
    for p in ("squat", "reach", "grasp", "lift", "place_squat", "lower", "release", "retract", "done"):
        assert p in phases
    assert len(mach.cycle_times) == 1
    # the camera is needed only while looking for the box: SEEK, walking to it, the squat before the pick
    for (phase, carrying), need in looks.items():
        want = phase in ("seek", "squat") or (phase.startswith("nav_") and not carrying)
        assert need == {want}, (phase, carrying, need)
    assert ("nav_walk", True) in looks and ("seek", False) in looks


def test_bad_goal_is_rejected(planner):
    with pytest.raises(ValueError, match="cycles"):
        BoxTaskMachine(TaskGoal(np.zeros(3), 0.0, [_T(0, 0, 0)], 0.0, cycles=2), planner)
    with pytest.raises(ValueError, match="pick_rule"):
        BoxTaskMachine(TaskGoal(np.zeros(3), 0.0, [_T(0, 0, 0)], 0.0, cycles=1, pick_rule="left"), planner)


def test_a_frame_without_the_tracked_box_does_not_hand_the_track_to_its_neighbour(planner):
    """The stack's lower box sits 0.30 m under the top one; a frame that sees only the lower box keeps the track on
    the top box (association radius 0.15 m), in the Python and in the batched machine. At 0.35 m the track jumped
    and the pick was planned 0.30 m too low (fresh pallet trial 13, seed 11)."""
    import dataclasses

    import torch

    from lalo.task.batched_machine import BatchedTaskMachine

    top, low = _T(1.5, 0, 0.9), _T(1.5, 0, 0.6)
    goal = _goal(top, rule="highest")
    mach = BoxTaskMachine(goal, planner, MachineConfig())
    robot = KinematicRobot()
    t, _ = _run_until(mach, robot, top, Phase.SQUAT)
    mach.step(robot.obs(t + DT, [BoxDetection(low, 1.0)]))
    assert mach.tracked[2, 3] == pytest.approx(0.9)
    moved = _T(1.52, 0.01, 0.9)   # the same box re-estimated 2 cm away: still tracked
    mach.step(robot.obs(t + 2 * DT, [BoxDetection(low, 1.0), BoxDetection(moved, 1.0)]))
    assert mach.tracked[0, 3] == pytest.approx(1.52)

    bm = BatchedTaskMachine(dataclasses.replace(goal, carry="waist"), planner, [5.0], MachineConfig())
    bm.tracked[0] = torch.as_tensor(top)
    bm.has_tracked[0] = True
    det = torch.as_tensor(np.stack([low, moved]))[None]
    ok = bm._track(0.0, torch.tensor([True]), det, torch.tensor([[True, False]]))
    assert not ok[0] and float(bm.tracked[0, 2, 3]) == pytest.approx(0.9)
    ok = bm._track(0.0, torch.tensor([True]), det, torch.tensor([[True, True]]))
    assert ok[0] and float(bm.tracked[0, 0, 3]) == pytest.approx(1.52)
    with pytest.raises(ValueError, match="association_radius"):
        MachineConfig(association_radius=0.0)


def test_the_stand_correction_follows_the_policy():
    """The stand-with-a-box speeds correct the shipped policy (no stand mode); a policy with an explicit stand mode
    walks backward at them, so "auto" drops them for it; --machine stand_correction=on|off decides by hand."""
    from lalo.task.phases import machine_config, resolve_for_policy

    cfg = MachineConfig()
    assert cfg.stand_correction == "auto"
    shipped, stand_mode = resolve_for_policy(cfg, "clock"), resolve_for_policy(cfg, "zero")
    assert (shipped.loaded_stand_vx, shipped.heavy_stand_vx) == (cfg.loaded_stand_vx, cfg.heavy_stand_vx) != (0, 0)
    assert (stand_mode.loaded_stand_vx, stand_mode.heavy_stand_vx) == (0.0, 0.0)
    on = machine_config(["stand_correction=on"])
    assert resolve_for_policy(on, "zero").loaded_stand_vx == cfg.loaded_stand_vx
    assert resolve_for_policy(machine_config(["stand_correction=off"]), "clock").heavy_stand_vx == 0.0
    with pytest.raises(ValueError, match="stand_correction"):
        machine_config(["stand_correction=sometimes"])
    with pytest.raises(ValueError, match="stand_correction"):
        MachineConfig(stand_correction="yes")
    assert stand_mode.sidestep == "on" and shipped.sidestep == "off"   # "auto" resolved per policy
    assert resolve_for_policy(machine_config(["sidestep=off"]), "zero").sidestep == "off"


def test_the_loaded_approach_follows_the_policy_and_the_box(planner):
    """``loaded_approach`` (auto: on for a policy with a stand mode): with a box in the hands the final line to the
    place pose is walked at ``loaded_approach_speed``; without a box, or for the shipped policy (it stands at
    0.2 m/s with the arms raised), at ``approach_speed``."""
    from lalo.task.phases import machine_config, resolve_for_policy

    cfg = MachineConfig()
    assert cfg.loaded_approach == "auto" and cfg.loaded_approach_speed < cfg.approach_speed
    stand_mode, shipped = resolve_for_policy(cfg, "zero"), resolve_for_policy(cfg, "clock")
    assert (stand_mode.loaded_approach, shipped.loaded_approach) == ("on", "off")
    assert resolve_for_policy(machine_config(["loaded_approach=off"]), "zero").loaded_approach == "off"

    def approach_vx(c: MachineConfig, payload: float, kind: str) -> float:
        m = BoxTaskMachine(TaskGoal(source_center=np.zeros(3), source_yaw=0.0, place_targets=[np.eye(4)],
                                    place_yaw=0.0, cycles=1, carry="walk"), planner, c)
        m.phase, m.nav_kind, m.nav_goal, m.payload = Phase.NAV_APPROACH, kind, (np.array([1.0, 0.0]), 0.0), payload
        return float(m._nav_step(0.0, TaskObservation(0.0, np.zeros(2), 0.0, 0.85, np.eye(4), planner.ready))[0])

    assert approach_vx(stand_mode, 5.0, "place") == pytest.approx(cfg.loaded_approach_speed)
    assert approach_vx(stand_mode, 0.0, "pick") == pytest.approx(cfg.approach_speed)
    assert approach_vx(shipped, 5.0, "place") == pytest.approx(cfg.approach_speed)
    for bad in (0.0, -0.1, float("nan"), 1.5):
        with pytest.raises(ValueError, match="loaded_approach_speed"):
            MachineConfig(loaded_approach_speed=bad)
    with pytest.raises(ValueError, match="loaded_approach"):
        MachineConfig(loaded_approach="slow")


def test_the_back_off_before_turning_with_the_box(planner):
    """``back_off`` (auto: on for a policy with a stand mode): with ``carry="walk"`` the robot walks
    ``back_off_distance`` backward after the lift and only then turns toward the place (turning at the pick pose, it
    drifted forward and the held box swept the box under it off the pallet); a robot that cannot back off goes on
    after 3 x the time it should take, and the transition says how far it got."""
    from lalo.task.phases import resolve_for_policy

    cfg = resolve_for_policy(MachineConfig(), "zero")
    assert cfg.back_off == "on" and resolve_for_policy(MachineConfig(), "clock").back_off == "off"

    def machine() -> BoxTaskMachine:
        m = BoxTaskMachine(TaskGoal(source_center=np.array([2.0, 0.0, 0.6]), source_yaw=0.0,
                                    place_targets=[_T(-1.6, 0.0, 0.9)], place_yaw=math.pi, cycles=1, carry="walk"),
                           planner, cfg)
        m.phase, m.phase_start, m._back_off_from, m.payload = Phase.BACK_OFF, 0.0, (np.array([1.56, 0.0]), 0.0), 5.0
        return m

    def obs(t: float, x: float) -> TaskObservation:
        return TaskObservation(t, np.array([x, 0.0]), 0.0, 0.85, np.eye(4), planner.ready, holding=True)

    m = machine()
    act = m.step(obs(0.5, 1.50))
    assert m.phase == Phase.BACK_OFF and act.command[0] == pytest.approx(-cfg.back_off_speed) and act.command[2] == 0
    m.step(obs(3.0, 1.56 - cfg.back_off_distance - 0.01))
    assert m.phase == Phase.NAV_TURN and m.nav_kind == "place"
    assert m.history[-1][3].startswith(f"backed off {cfg.back_off_distance + 0.01:.2f} m; turn toward the place")
    m = machine()
    late = 3.0 * cfg.back_off_distance / cfg.back_off_speed + 0.1
    m.step(obs(late, 1.46))
    assert m.phase == Phase.NAV_TURN and "backed off 0.10 m in 8 s, short of 0.50 m" in m.history[-1][3]
    with pytest.raises(ValueError, match="back_off_speed"):
        MachineConfig(back_off_speed=1.0)


@pytest.mark.parametrize("sees_from", [2.0, None])
def test_seek_walks_toward_a_far_source_until_it_sees_a_box(planner, sees_from):
    """After a place 3.1 m from the source (facing away), SEEK with no box in view turns toward the source, then walks
    toward it while farther than ``seek_distance`` (the depth estimator misses the pallet's lower box from 2.5 m on:
    trials 5 and 9 of ``lalo-task trials pallet -n 100 --seed 17 --carry walk``); a box seen on the way starts the
    navigation, and with none the machine fails ``perception_timeout`` after the walk ended."""
    box = _T(2.0, 0.0, 0.55)
    cfg = MachineConfig()
    mach = BoxTaskMachine(_goal(box), planner, cfg)
    robot = KinematicRobot(-1.12, -0.22, math.pi)
    last_walk, t = 0.0, 0.0
    for k in range(int(40.0 / DT)):
        t = k * DT
        dist = math.hypot(2.0 - robot.x, robot.y)
        frame = k % 25 == 0
        dets = ([BoxDetection(box, 1.0)] if sees_from is not None and dist < sees_from else []) if frame else None
        act = mach.step(robot.obs(t, dets))
        robot.apply(act)
        last_walk = t if mach.phase == Phase.SEEK and act.command[0] > 0 else last_walk
        if mach.phase != Phase.SEEK:
            break
    dist = math.hypot(2.0 - robot.x, robot.y)
    if sees_from is None:
        assert mach.phase == Phase.FAILED and "no box detected" in mach.reason
        assert cfg.seek_distance - 0.05 < dist <= cfg.seek_distance
        assert mach.history[-1][0] == pytest.approx(last_walk + cfg.perception_timeout, abs=2 * DT)
    else:
        assert mach.phase in (Phase.NAV_TURN, Phase.NAV_APPROACH) and mach.tracked is not None
        assert cfg.seek_distance < dist < sees_from
    assert last_walk > 0 and math.cos(robot.yaw) > 0.9   # it walked, facing the source
