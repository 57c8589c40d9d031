"""UpperBodyIK / ArmPlanner: reachable paddle poses within 5 mm, unreachable or overloading ones refused."""
import numpy as np
import pytest

from lalo.task.ik import UnreachableError, UpperBodyIK
from lalo.task.manipulation import ArmPlanner, BoxGrasp, GraspConfig, JointTrajectory


@pytest.fixture(scope="module")
def ik():
    return UpperBodyIK()


def _box(x, y=0.0, z=0.0, yaw_deg=0.0):
    T = np.eye(4)
    a = np.radians(yaw_deg)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def test_fk_targets_of_random_reachable_poses_are_met_within_5mm(ik):
    """Targets made by FK of random joint vectors (so they are reachable) are solved to < 5 mm from the default seed."""
    rng = np.random.default_rng(0)
    lo, hi = ik.lower, ik.upper
    solved = 0
    for _ in range(6):
        q = ik.q_default + rng.uniform(-0.4, 0.4, 15)
        q = np.clip(q, lo, hi)
        TL, TR = ik.fk(q)
        res = ik.solve(TL, TR)
        assert res.ok, res.reason
        assert res.pos_err.max() < 0.005
        TL2, TR2 = ik.fk(res.q)
        assert np.linalg.norm(TL2[:3, 3] - TL[:3, 3]) < 0.005 and np.linalg.norm(TR2[:3, 3] - TR[:3, 3]) < 0.005
        assert np.all(res.q >= lo - 1e-9) and np.all(res.q <= hi + 1e-9)
        solved += 1
    assert solved == 6


def test_box_grasp_in_front_is_planned_and_paddles_land_on_the_faces(ik):
    planner = ArmPlanner(ik=ik)
    T = _box(0.42, 0.0, 0.05)
    plan = planner.plan_pick(T, mass_kg=5.0)
    TL, TR = ik.fk(plan.grasp)
    # faces pressed squeeze_depth into the 0.40 m wide box: |y| = 0.2 - 0.015
    assert TL[1, 3] == pytest.approx(0.185, abs=0.005) and TR[1, 3] == pytest.approx(-0.185, abs=0.005)
    assert np.linalg.norm(TL[[0, 2], 3] - T[[0, 2], 3]) < 0.005
    for res in plan.results.values():
        assert res.ok and res.pos_err.max() < 0.005 and res.torque_ratio <= ik.cfg.torque_margin


def test_yawed_and_offset_box_uses_the_waist(ik):
    planner = ArmPlanner(ik=ik)
    plan = planner.plan_pick(_box(0.42, 0.05, 0.05, yaw_deg=10.0), mass_kg=5.0)
    waist = plan.grasp[0]
    assert abs(waist) > 0.02  # the waist turns toward the yawed box


def test_out_of_reach_box_is_refused_with_a_reason(ik):
    planner = ArmPlanner(ik=ik)
    with pytest.raises(UnreachableError, match="mm from its target"):
        planner.plan_pick(_box(0.9, 0.0, 0.0), mass_kg=5.0)
    with pytest.raises(UnreachableError, match="mm from its target"):
        planner.plan_pick(_box(0.45, 0.0, -0.45), mass_kg=5.0)  # below the knees: no waist pitch


def test_overload_is_refused_naming_the_joint(ik):
    """20 kg is beyond the 6.3 Nm wrists at every grasp tried; the refusal names the joint and the least torque."""
    planner = ArmPlanner(ik=ik)
    with pytest.raises(UnreachableError, match=r"least static torque reached: 1\.\d\d x .*wrist_(pitch|roll) needs .* Nm "
                                               r"to hold 20.0 kg"):
        planner.plan_pick(_box(0.42, 0.0, 0.05), mass_kg=20.0)


def test_bad_targets_are_refused(ik):
    T = np.eye(4)
    T[0, 3] = np.nan
    res = ik.solve(T, np.eye(4))
    assert not res.ok and "not a finite" in res.reason
    R = np.eye(4)
    R[:3, :3] *= 2.0
    res = ik.solve(R, np.eye(4))
    assert not res.ok and "not a rotation" in res.reason
    with pytest.raises(ValueError, match="positive edge"):
        BoxGrasp(np.array([0.3, -0.4, 0.3]), GraspConfig(), 0.0)


def test_tilted_box_is_refused(ik):
    planner = ArmPlanner(ik=ik)
    T = _box(0.42)
    a = np.radians(45)
    T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    with pytest.raises(ValueError, match="no face is horizontal"):
        planner.plan_pick(T, mass_kg=5.0)


def test_gravity_compensation_leads_the_pose_by_the_sag(ik):
    q = ik.q_default
    tgt = ik.gravity_compensated_targets(q, payload_kg=5.0)
    tau = ik.static_torque(q, 5.0)
    np.testing.assert_allclose((tgt - q) * ik.kp, tau, atol=1e-9)


def test_joint_trajectory_is_smooth_and_within_speed():
    v = np.full(15, 10.0)
    tr = JointTrajectory(np.zeros(15), v, speed_fraction=0.25, min_duration=0.5)
    goal = np.linspace(-1.0, 1.0, 15)
    t_end = tr.go_to(0.0, goal)
    ts = np.arange(0.0, t_end + 0.5, 0.01)
    qs = np.stack([tr.sample(t) for t in ts])
    np.testing.assert_allclose(qs[0], 0.0)
    np.testing.assert_allclose(qs[-1], goal)
    speed = np.abs(np.diff(qs, axis=0)) / 0.01
    assert speed.max() <= 0.25 * 10.0 + 1e-6
    assert tr.done(t_end) and not tr.done(0.5 * t_end)
