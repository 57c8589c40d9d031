"""A box picked from a shelf above the carry height stays clear of the shelf until it is over the place target.

The held-out rack trials (2026-12-18) failed mostly in cycle 1 with "place refused": the carry pose (0.12 m above
the pelvis) pressed the box, picked 0.17 m above the pelvis, back onto the shelf, and the waist swing dragged it
across the shelf and the next box; the friction held the torso while the legs turned the pelvis 30-75 deg the other
way. Now the carry pose keeps the pick height (``GraspConfig.carry_clearance``) and the swing goes over the target at
the carry height before it comes down (``PlacePlan.transfer``). Kinematics only (pinocchio FK of the planned joint
trajectory); the episode numbers are in docs/task.md.
"""
import math

import numpy as np
import pytest

from lalo.task.boxes import pose_from_xyz_yaw as _T
from lalo.task.manipulation import ArmPlanner, GraspConfig, JointTrajectory
from lalo.task.phases import swing_reason

BOX = np.array([0.30, 0.40, 0.30])
PICK = _T(0.44, 0.0, 0.17)              # held-out rack trial 1: a 0.87 m shelf, the pelvis at 0.85 m
SHELF_TOP = 0.17 - 0.15                 # pelvis frame
SHELF_FRONT, SHELF_HALF_WIDTH = 0.44 - 0.15 - 0.05, 0.25   # the deep rack's shelf (scene.py): box + 5 cm
PLACE = _T(0.0, 0.56, 0.65 - 0.60, math.pi / 2)            # the 0.50 m platform, for the 0.60 m squat


def _shelf_clearance(planner, pick, waypoints) -> float:
    """Least height of the held box's bottom above the shelf top wherever the bottom is over the shelf, along the
    minimum-jerk trajectory from the carry pose through ``waypoints`` (the machine's waist speed)."""
    vmax = planner.robot.velocity_limit[planner.ik.upper_ids].copy()
    vmax[0] = 0.3 / 0.25
    arm = JointTrajectory(pick.carry, vmax, speed_fraction=0.25)
    for q in waypoints:
        arm.go_to(0.0, q)
    u = np.linspace(-0.5, 0.5, 7)
    bottom = np.array([[a * BOX[0], b * BOX[1], -0.5 * BOX[2], 1.0] for a in u for b in u]).T
    worst = math.inf
    for t in np.r_[0.0, np.linspace(0.0, arm.t_end, 200)]:
        left, _ = planner.ik.fk(arm.sample(t))
        p = left @ np.linalg.inv(pick.T_box_left) @ bottom          # the box from the left paddle's face
        over = (p[0] > SHELF_FRONT) & (np.abs(p[1]) < SHELF_HALF_WIDTH)
        if over.any():
            worst = min(worst, float((p[2, over] - SHELF_TOP).min()))
    return worst


def test_carry_pose_keeps_a_shelf_box_above_its_pick_height(planner):
    pick = planner.plan_pick(PICK, 5.0)
    assert pick.T_carry_box[2, 3] == pytest.approx(0.17 + planner.cfg.carry_clearance)
    low = planner.plan_pick(_T(0.44, 0.0, 0.08), 5.0)                 # a squatted pick: the nominal carry pose
    assert low.T_carry_box[2, 3] == pytest.approx(planner.cfg.carry_position[2])


def test_swing_goes_over_the_target_at_the_carry_height_then_down(planner):
    pick = planner.plan_pick(PICK, 5.0)
    plan = planner.plan_place(PLACE, pick, 5.0, swing=True)
    assert plan.transfer is not None and plan.swing_waypoints()[-1] is plan.preplace
    left, _ = planner.ik.fk(plan.transfer)
    box = left @ np.linalg.inv(pick.T_box_left)
    assert np.linalg.norm(box[:2, 3] - PLACE[:2, 3]) < 0.01                   # over the target ...
    assert box[2, 3] == pytest.approx(pick.T_carry_box[2, 3], abs=0.01)     # ... at the carry height
    assert "at the carry height" in swing_reason(plan)
    assert planner.plan_place(PLACE, pick, 5.0).transfer is None           # the place after the squat: no transfer
    assert _shelf_clearance(planner, pick, plan.swing_waypoints()) > 0.01     # 2.2 cm


def test_the_old_carry_and_swing_drag_the_box_over_the_shelf(planner):
    """Without the two rules (carry at 0.12 m, the swing straight to the pre-place) the box is below the shelf top
    while over the shelf: the test above would fail without the fix."""
    old = ArmPlanner(box_size=BOX, cfg=GraspConfig(carry_clearance=-1.0))
    pick = old.plan_pick(PICK, 5.0)
    assert pick.T_carry_box[2, 3] == pytest.approx(0.12)
    assert _shelf_clearance(old, pick, [old.plan_place(PLACE, pick, 5.0).preplace]) < -0.02
    # the new carry alone, swung straight to the pre-place, still sweeps the box down the shelf's side
    pick = planner.plan_pick(PICK, 5.0)
    assert _shelf_clearance(planner, pick, [planner.plan_place(PLACE, pick, 5.0).preplace]) < 0.0


def test_a_swing_out_of_reach_names_the_transfer_and_the_pre_place(planner):
    """A target the arms cannot reach at the carry height: the refusal names the transfer and says whether the
    pre-place alone was reachable (the transfer is solved first)."""
    from lalo.task.ik import UnreachableError

    pick = planner.plan_pick(PICK, 5.0)
    with pytest.raises(UnreachableError, match=r"transfer: .*mm from its target.*; the pre-place alone: "):
        planner.plan_place(_T(-0.30, 0.72, 0.05, math.pi / 2), pick, 5.0, swing=True)
