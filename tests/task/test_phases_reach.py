"""BoxTaskMachine's rules for the randomized trials' failures (docs/task.md "Randomized trials"), on a kinematic robot:
the heading re-aligned to the estimated box before the pick squat, and the place chosen by the arms' reach from where
the robot stands (each free slot in turn, moved toward the robot on its table, a refusal naming both otherwise)."""
import math
from collections import deque

import numpy as np
import pytest

from lalo.robot import load_robot
from lalo.task.boxes import pose_from_xyz_yaw as _T
from lalo.task.perception import BoxDetection
from lalo.task.phases import BoxTaskMachine, MachineConfig, Phase, TaskGoal, TaskObservation, place_candidates
from lalo.task.scene import TrialConfig, build_task_model

DT = 0.01


class LaggyRobot:
    """Unicycle (a backward command stands) whose yaw rate follows the command ``lag`` steps late (the policy's
    latency: a turn overshoots), pelvis height following z* at 0.5 m/s, arms tracking exactly."""

    def __init__(self, x=0.0, y=0.0, yaw=0.0, h=0.85, lag=0):
        self.x, self.y, self.yaw, self.h = x, y, yaw, h
        self.q = None
        self.wz = deque([0.0] * lag)

    def apply(self, act):
        vx, _, wz, z = act.command
        self.wz.append(wz)
        wz = self.wz.popleft()
        vx = max(vx, 0.0)
        self.x += vx * math.cos(self.yaw) * DT
        self.y += vx * math.sin(self.yaw) * DT
        self.yaw += wz * DT
        self.h += float(np.clip(z - self.h, -0.005, 0.005))
        self.q = act.q_upper

    def obs(self, t, dets, holding=False, contact=(True, True)):
        T = _T(self.x, self.y, self.h, self.yaw)
        return TaskObservation(time=t, base_xy=np.array([self.x, self.y]), base_yaw=self.yaw, base_height=self.h,
                               T_world_pelvis=T, q_upper=self.q if self.q is not None else np.zeros(15),
                               detections=dets, contact=contact, holding=holding)


def _pallet_goal(box, places, cycles=1):
    return TaskGoal(source_center=box[:3, 3].copy(), source_yaw=0.0, place_targets=places, place_yaw=0.0,
                    cycles=cycles, pick_rule="highest", carry="waist")


def _run(mach, robot, box, until, t=0.0, t_max=60.0):
    """Step until ``until(mach)`` (or finished); the grasp closes in GRASP and opens in RELEASE."""
    holding = False
    while t < t_max:
        act = mach.step(robot.obs(t, [BoxDetection(box, 1.0)], holding=holding))
        holding = (holding or act.attach) and not act.release
        robot.apply(act)
        if until(mach) or mach.finished:
            return t
        t += DT
    raise AssertionError(f"timed out in {mach.phase}: {mach.history[-3:]}")


def _squat_entry(mach):
    return [h for h in mach.history if h[2] == "squat"]


def test_heading_off_the_box_is_realigned_before_the_squat(planner):
    """Standing at the pick pose 7 deg off the box (inside the 10 deg 'at the pose' and 8 deg turn tolerances, which
    let such a robot squat before), it turns again, slowly, to within 4 deg before it squats."""
    box = _T(1.5, 0.0, 0.75)
    robot = LaggyRobot(x=1.5 - 0.44, yaw=math.radians(7.0))
    goal = _pallet_goal(box, [_T(1.06, 0.56, 0.93, math.pi / 2)])
    mach = BoxTaskMachine(goal, planner, MachineConfig(max_realigns=3))
    rates = []
    t = 0.0
    while mach.phase != Phase.SQUAT and not mach.finished and t < 20.0:
        act = mach.step(robot.obs(t, [BoxDetection(box, 1.0)]))
        if mach.phase == Phase.NAV_ALIGN:
            rates.append(abs(act.command[2]))
        robot.apply(act)
        t += DT
    assert mach.phase == Phase.SQUAT, mach.history
    why = [h[3] for h in mach.history if h[2] == "nav_align"]
    assert why and why[0].startswith("heading -7 deg off the box before the squat: turn again (1/3)")
    assert rates and max(rates) == pytest.approx(MachineConfig().fine_turn_rate)
    assert abs(math.degrees(robot.yaw)) < 4.0
    # the same robot with the re-alignment off squats 7 deg off, as before
    robot = LaggyRobot(x=1.5 - 0.44, yaw=math.radians(7.0))
    mach = BoxTaskMachine(_pallet_goal(box, [_T(1.06, 0.56, 0.93, math.pi / 2)]), planner,
                          MachineConfig(max_realigns=0))
    _run(mach, robot, box, lambda m: m.phase == Phase.SQUAT)
    assert not [h for h in mach.history if h[2] == "nav_align"]
    assert "(-7 deg)" in _squat_entry(mach)[0][3]


def test_realignment_is_bounded_when_the_turn_overshoots(planner):
    """A robot whose turns overshoot by ~14 deg (0.4 s late) never gets within 4 deg: after max_realigns turns it
    squats with the heading it has, and the transition says how far off."""
    box = _T(1.5, 0.0, 0.75)
    robot = LaggyRobot(x=1.5 - 0.44, yaw=math.radians(-9.0), lag=40)
    cfg = MachineConfig(max_realigns=2)
    mach = BoxTaskMachine(_pallet_goal(box, [_T(1.06, 0.56, 0.93, math.pi / 2)]), planner, cfg)
    _run(mach, robot, box, lambda m: m.phase == Phase.SQUAT, t_max=40.0)
    assert mach.phase == Phase.SQUAT
    realigns = [h for h in mach.history if "before the squat: turn again" in h[3]]
    assert [h[3].split("(")[1][:3] for h in realigns] == ["1/2", "2/2"]
    off = float(_squat_entry(mach)[0][3].split("(")[1].split(" deg")[0])
    assert abs(off) > 4.0


def test_place_candidates_slots_in_order_each_then_shifted_toward_the_robot():
    cfg = MachineConfig(place_shift_max=0.10, place_shift_step=0.05)
    left, right = _T(1.56, 0.56, 0.93, math.pi / 2), _T(1.56, -0.56, 0.93, -math.pi / 2)
    c = place_candidates([left, right], [0, 1], np.array([1.56, -0.10]), cfg)
    assert [(i, s) for i, _, s in c] == [(0, 0.0), (0, 0.05), (0, 0.10), (1, 0.0), (1, 0.05), (1, 0.10)]
    T = c[2][1]
    assert T[:2, 3] == pytest.approx([1.56, 0.46])                  # 10 cm toward the robot
    assert T[2, 3] == 0.93 and np.allclose(T[:3, :3], left[:3, :3])  # same height and yaw
    assert [i for i, _, _ in place_candidates([left, right], [0], np.array([1.56, -0.10]), cfg)] == [0, 0, 0]


def _far_slot_run(planner, cfg):
    """The robot picked a box 10 cm right of the pallet's nominal pick pose; the only free slot is the left one,
    0.66 m to its side (the trials' 'place refused': the arms reach ~0.58 m there)."""
    _, L = build_task_model(load_robot(), TrialConfig(scenario="pallet", num_boxes=2))
    box = _T(2.0, -0.10, 0.75)
    robot = LaggyRobot(x=2.0 - 0.44, y=-0.10)
    mach = BoxTaskMachine(_pallet_goal(box, list(L.place_targets[:1])), planner, cfg)
    _run(mach, robot, box, lambda m: m.phase == Phase.RELEASE, t_max=60.0)
    return mach, L


def test_far_slot_is_placed_nearer_the_robot_on_its_table(planner):
    mach, L = _far_slot_run(planner, MachineConfig())
    assert mach.phase == Phase.RELEASE, (mach.reason, mach.history[-3:])
    nominal = L.place_targets[0]
    moved = mach.place_target[:2, 3] - nominal[:2, 3]
    assert 0.04 <= -moved[1] <= 0.10 and abs(moved[0]) < 1e-9      # moved toward the robot (-y), at most 10 cm
    assert mach.place_target[2, 3] == nominal[2, 3]


def test_far_slot_without_the_shift_is_refused_naming_the_slot(planner):
    mach, _ = _far_slot_run(planner, MachineConfig(place_shift_max=0.0))
    assert mach.phase == Phase.FAILED and mach.reason.startswith("place refused: slot 0: place at")
    assert "moved" not in mach.reason
    mach, _ = _far_slot_run(planner, MachineConfig(place_shift_max=0.02, place_shift_step=0.01))
    assert mach.phase == Phase.FAILED and "moved 0.020 m toward the robot" in mach.reason


def test_rack_slots_stand_beside_the_pick_poses_and_the_platform_is_reachable():
    """Scenario (a) with the waist carry: each slot is beside the pick pose of a box, clear of the shelf, on a 0.50 m
    platform (the lowest the arms place on at the 0.60 m squat). The deep rack holds the boxes front to back (the next
    pick pose 0.30 m straight ahead); the row rack side by side, its slots beside the outer boxes."""
    assert TrialConfig(scenario="rack").place_top == 0.50
    assert TrialConfig(scenario="rack", carry="walk").place_top == 0.40
    with pytest.raises(ValueError, match="rack_layout"):
        TrialConfig(scenario="rack", rack_layout="stacked")
    for layout, n in (("deep", 2), ("deep", 3), ("row", 2)):
        model, L = build_task_model(load_robot(), TrialConfig(scenario="rack", num_boxes=n, rack_layout=layout))
        boxes = [np.array(model.body(b).pos) for b in L.box_names]
        shelf = model.geom("rack_shelf")
        front = model.body("rack").pos[0] - shelf.size[0]
        for k, T in enumerate(L.place_targets):
            if layout == "deep":
                assert np.all(np.diff([b[0] for b in boxes]) > 0.29)     # front to back, the nearest first
                assert T[0, 3] == pytest.approx(boxes[k][0] - 0.44) and abs(T[1, 3]) == pytest.approx(0.56)
            else:
                beside = min(boxes, key=lambda p: abs(p[1] - T[1, 3]))
                assert abs(abs(T[1, 3] - beside[1]) - 0.56) < 1e-9
            # a box on the slot (its 0.40 m side along x), moved up to 10 cm toward the robot, misses the shelf
            clear_x = T[0, 3] + 0.20 <= front
            clear_y = abs(T[1, 3]) - 0.15 - 0.10 >= shelf.size[1]
            assert clear_x or clear_y, (layout, k)


def test_retract_turns_the_waist_back_above_the_placed_box(planner):
    """After a release the paddles leave the box above its top: the direct clear -> ready segment lowered them while
    the waist turned back and swept them 2.5-4 cm into the placed box (it dragged boxes off their tables)."""
    from lalo.task.manipulation import JointTrajectory
    from lalo.task.phases import retract_waypoints

    pick = planner.plan_pick(_T(0.44, 0.0, 0.08), 5.0)
    vmax = planner.robot.velocity_limit[planner.ik.upper_ids].copy()
    vmax[0] = 0.3 / 0.25
    for y in (0.56, 0.46):  # the slot's centre and moved 10 cm toward the robot
        T_place = _T(0.0, y, 0.08, math.pi / 2)
        plan = planner.plan_place(T_place, pick, 5.0)
        clearance = {}
        for first in (False, True):
            arm = JointTrajectory(plan.place, vmax, speed_fraction=0.25)
            ends = [arm.go_to(0.0, q) for q in retract_waypoints(plan, planner.ready,
                                                                 MachineConfig(retract_waist_first=first))]
            worst = math.inf
            for t in np.linspace(ends[1], arm.t_end, 300):   # from the clear pose on
                for F in planner.ik.fk(arm.sample(t)):
                    p = np.linalg.inv(T_place) @ np.r_[F[:3, 3], 1.0]
                    worst = min(worst, float((np.abs(p[:3]) - [0.15, 0.20, 0.15]).max()))   # > 0: outside the box
            clearance[first] = worst
        assert clearance[True] > 0.05, clearance
        assert clearance[False] < 0.0, clearance   # the old retract enters the box


@pytest.mark.parametrize("pick_heading", ["box", "source"])
def test_pick_stand_pose_faces_the_box_or_the_source(planner, pick_heading):
    """A box turned 9 deg on the pallet: ``pick_heading="box"`` stands on the box's face normal (9 deg turned, 7 cm to
    the side of the box centre), ``"source"`` faces the source heading in line with the box centre, and the waist and
    arms take the box's yaw: the pick is planned either way."""
    box = _T(1.5, 0.04, 0.75, math.radians(9.0))
    robot = LaggyRobot()
    goal = _pallet_goal(box, [_T(1.06, 0.56, 0.93, math.pi / 2)])
    mach = BoxTaskMachine(goal, planner, MachineConfig(pick_heading=pick_heading))
    _run(mach, robot, box, lambda m: m.phase == Phase.REACH)
    assert mach.phase == Phase.REACH, mach.history[-3:]
    xy, heading = mach.nav_goal
    want = math.radians(9.0) if pick_heading == "box" else 0.0
    assert heading == pytest.approx(want, abs=1e-9)
    assert np.allclose(xy, box[:2, 3] - 0.44 * np.array([math.cos(want), math.sin(want)]))
    assert abs(robot.yaw - want) < math.radians(10.0)


def test_pick_heading_is_checked():
    with pytest.raises(ValueError, match="pick_heading must be 'box' or 'source'"):
        MachineConfig(pick_heading="rack")
