"""Analytic batched leg IK (torch) against MuJoCo FK."""
import numpy as np
import pytest
import torch

from lalo.kinematics.leg_ik import LegGeometry, LegKinematics
from lalo.kinematics.models import mujoco_fk


@pytest.fixture(scope="module")
def lk(robot):
    return LegKinematics(robot=robot)


@pytest.fixture(scope="module")
def mj_model(robot):
    return robot.compile()


def _mj_soles(mj_model, robot, q_leg):
    q = np.tile(robot.default_pos, (len(q_leg), 1))
    q[:, :12] = q_leg
    out = mujoco_fk(mj_model, robot, q, frames=robot.foot_sites)
    pos = np.stack([out[s][0] for s in robot.foot_sites], 1)
    rot = np.stack([out[s][1] for s in robot.foot_sites], 1)
    return pos, rot


def _tilt(rot):
    """Angle between the sole normal and the pelvis z axis (rad), accurate near 0."""
    r = torch.as_tensor(rot)
    return torch.asin(r[..., :2, 2].norm(dim=-1).clamp(max=1.0))


def _random_flat_poses(rng, robot, n, yaw=False):
    """Random leg poses (hip_yaw = 0 unless ``yaw``) with flat soles and ankles in range."""
    lo, hi = robot.joint_range[:12].T
    q = np.zeros((4 * n, 12))
    for s in (0, 6):
        q[:, s + 0] = rng.uniform(-0.4, 0.4, 4 * n)
        q[:, s + 1] = rng.uniform(-1.2, 0.6, 4 * n)
        q[:, s + 2] = rng.uniform(-0.6, 0.6, 4 * n) if yaw else 0.0
        q[:, s + 3] = rng.uniform(0.3, 2.3, 4 * n)
        q[:, s + 4] = -(q[:, s + 1] + q[:, s + 3])
        q[:, s + 5] = -q[:, s + 0]
    if not yaw:
        keep = np.all((q >= lo) & (q <= hi), axis=1)
        return q[keep][:n]
    return q[:n]


def test_geometry_from_mjcf(robot):
    g = LegGeometry.from_robot(robot)
    assert g.hip_roll_pos == pytest.approx((0.0, 0.028, -0.0857))
    assert g.hip_pitch_pos == pytest.approx((0.0, 0.122, -0.046))
    assert (g.thigh, g.shank, g.sole) == pytest.approx((0.4, 0.4, 0.057))
    assert g.foot_y == pytest.approx(0.150)
    assert g.max_height == pytest.approx(0.9887)
    assert g.height_at_knee(1.0) == pytest.approx(robot.default_base_height, abs=1e-9)


def test_fk_matches_mujoco(robot, lk, mj_model):
    rng = np.random.default_rng(1)
    lo, hi = robot.joint_range[:12].T
    q = rng.uniform(lo, hi, (100, 12))
    pos, rot = lk.fk(torch.as_tensor(q))
    mp, mr = _mj_soles(mj_model, robot, q)
    np.testing.assert_allclose(pos.numpy(), mp, atol=1e-12)
    np.testing.assert_allclose(rot.numpy(), mr, atol=1e-12)


def test_ik_recovers_flat_poses_float64(robot, lk, mj_model):
    rng = np.random.default_rng(2)
    q = _random_flat_poses(rng, robot, 300)
    assert len(q) == 300
    target, _ = _mj_soles(mj_model, robot, q)
    res = lk.ik(torch.as_tensor(target))
    assert bool(res.reachable.all())
    np.testing.assert_allclose(res.q.numpy(), q, atol=1e-9)  # the unique knee-forward branch
    pos, rot = _mj_soles(mj_model, robot, res.q.numpy())
    assert np.abs(pos - target).max() < 1e-9
    assert _tilt(rot).max() < 1e-9


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_ik_random_targets(robot, lk, mj_model, dtype, tol):
    """Random sole targets (from FK of random legs); reachable ones are reproduced exactly."""
    rng = np.random.default_rng(3)
    lo, hi = robot.joint_range[:12].T
    q = rng.uniform(lo, hi, (2000, 12))
    q[:, [0, 6]] *= 0.5
    q[:, [2, 8]] = 0.0
    target, _ = _mj_soles(mj_model, robot, q)
    res = lk.ik(torch.as_tensor(target, dtype=dtype))
    assert res.q.dtype == dtype and res.q.shape == (2000, 12) and res.reachable.shape == (2000, 2)
    ok = res.reachable.numpy()
    assert 0.2 < ok.mean() < 1.0  # some targets need ankles beyond their limits
    lo_t, hi_t = torch.as_tensor(lo, dtype=dtype), torch.as_tensor(hi, dtype=dtype)
    assert bool(((res.q >= lo_t - 1e-6) & (res.q <= hi_t + 1e-6)).all())
    pos, rot = _mj_soles(mj_model, robot, res.q.double().numpy())
    err = np.linalg.norm(pos - target, axis=-1)
    assert err[ok].max() < tol
    assert _tilt(rot)[torch.as_tensor(ok)].max() < 1e-6
    # torch FK agrees with MuJoCo on the IK output too
    tpos, _ = lk.fk(res.q)
    assert np.abs(tpos.double().numpy() - pos).max() < (1e-12 if dtype == torch.float64 else 1e-5)


def test_ik_with_hip_yaw(robot, lk, mj_model):
    rng = np.random.default_rng(4)
    q = _random_flat_poses(rng, robot, 500, yaw=True)
    target, _ = _mj_soles(mj_model, robot, q)  # ankles not flat for yaw != 0: just targets
    yaw = torch.as_tensor(q[:, [2, 8]])
    res = lk.ik(torch.as_tensor(target), hip_yaw=yaw)
    ok = res.reachable.numpy()
    assert ok.mean() > 0.3
    torch.testing.assert_close(res.q[:, [2, 8]][res.reachable], yaw[res.reachable])
    pos, rot = _mj_soles(mj_model, robot, res.q.numpy())
    assert np.linalg.norm(pos - target, axis=-1)[ok].max() < 1e-9
    assert _tilt(rot)[torch.as_tensor(ok)].max() < 1e-9


def test_unreachable_targets_are_clamped(robot, lk):
    fy = lk.geom.foot_y
    target = torch.tensor(
        [
            [[0.0, fy, -1.3], [0.0, -fy, -0.89]],  # left too far (straight leg), right fine
            [[0.0, fy, -0.30], [0.0, -fy, -0.70]],  # left too close (knee limit)
            [[0.0, 0.60, -0.70], [0.0, -fy, -0.70]],  # left needs more hip/ankle roll than allowed
        ],
        dtype=torch.float64,
    )
    res = lk.ik(target)
    assert res.reachable.tolist() == [[False, True], [False, True], [False, True]]
    lo, hi = torch.as_tensor(robot.joint_range[:12].T)
    assert bool(torch.isfinite(res.q).all() and (res.q >= lo).all() and (res.q <= hi).all())
    assert res.q[0, 3].item() == pytest.approx(0.0, abs=1e-6)  # stretched toward the target
    assert res.q[1, 3].item() == pytest.approx(robot.joint_range[3, 1])  # folded to the knee limit
    pos, rot = lk.fk(res.q)
    assert pos[0, 0, 2].item() == pytest.approx(-lk.geom.max_height, abs=1e-6)
    assert _tilt(rot)[:2].max() < 1e-9  # clamped to the workspace, still flat


def test_batch_shapes_and_right_leg_mirror(lk):
    fy = lk.geom.foot_y
    p = torch.tensor([0.05, fy + 0.02, -0.8], dtype=torch.float64)
    target = torch.stack([p, p * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)])  # mirror image
    res = lk.ik(target.expand(3, 4, 2, 3))
    assert res.q.shape == (3, 4, 12) and res.reachable.shape == (3, 4, 2)
    left, right = res.q[0, 0, :6], res.q[0, 0, 6:]
    torch.testing.assert_close(right, left * torch.tensor([-1.0, 1, -1, 1, 1, -1], dtype=torch.float64))
