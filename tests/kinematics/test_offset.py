"""Height-conditioned offset q_off(z_b*) (paper §III-B)."""
import time

import numpy as np
import pytest
import torch

from lalo.kinematics.leg_ik import LegKinematics
from lalo.kinematics.models import load_pinocchio, mujoco_fk
from lalo.kinematics.offset import Z_MAX, Z_MIN, HeightOffsetTable


@pytest.fixture(scope="module")
def table(robot):
    return HeightOffsetTable.from_robot(robot)


def test_range_and_build(robot, table):
    assert (table.z_min, table.z_max) == (Z_MIN, Z_MAX) == (0.55, 0.97)
    assert table.z_kin_min == pytest.approx(0.4819, abs=1e-3)  # knee at its 2.391 limit
    assert table.z_kin_max == pytest.approx(0.9887, abs=1e-9)  # straight legs
    assert table.q_nodes.shape == (421, 12)
    assert table.info["ik_residual"] < 1e-9 and table.info["pin_vs_analytic_rad"] < 1e-9
    t0 = time.perf_counter()
    HeightOffsetTable.from_robot(robot, z_min=0.6, z_max=0.95, spacing=5e-3)  # not memoised yet
    assert time.perf_counter() - t0 < 5.0   # ~0.2 s alone; loose: the suite runs 2 workers on 2 busy cores
    with pytest.raises(ValueError):
        HeightOffsetTable.from_robot(robot, z_min=0.45)


def test_reproduces_height_flat_feet(robot, table):
    """Pinocchio FK of q_off(z) on a dense grid (including values between nodes)."""
    z = torch.linspace(Z_MIN, Z_MAX, 1237, dtype=torch.float64)  # not aligned with the 1 mm nodes
    q = table(z)
    assert q.shape == (1237, 12) and q.dtype == torch.float64
    pm = load_pinocchio(robot)
    qf = np.tile(robot.default_pos, (len(z), 1))
    qf[:, :12] = q.numpy()
    out = pm.fk(qf, frames=robot.foot_sites)
    for side, s in zip(robot.foot_sites, (1.0, -1.0)):
        pos, rot = out[side]
        assert np.abs(-pos[:, 2] - z.numpy()).max() < 1e-3
        assert np.abs(-pos[:, 2] - z.numpy()).max() < 1e-6  # in fact far below 1 mm
        assert np.abs(pos[:, 0]).max() < 1e-5 and np.abs(pos[:, 1] - s * 0.150).max() < 1e-5
        tilt = np.arcsin(np.clip(np.linalg.norm(rot[:, :2, 2], axis=-1), 0, 1))
        assert tilt.max() < 1e-3
    lo, hi = robot.joint_range[:12].T
    assert bool(((q.numpy() >= lo) & (q.numpy() <= hi)).all())


def test_mujoco_cross_check_nodes(robot, table):
    m = robot.compile()
    q = np.tile(robot.default_pos, (len(table.q_nodes), 1))
    q[:, :12] = table.q_nodes
    out = mujoco_fk(m, robot, q, frames=robot.foot_sites)
    for s in robot.foot_sites:
        np.testing.assert_allclose(-out[s][0][:, 2], table.z_nodes, atol=1e-9)


def test_default_height_gives_default_pose(robot, table):
    legs = robot.default_pos[:12]
    q = table(torch.tensor([0.891])).double().numpy()[0]
    np.testing.assert_allclose(q, legs, atol=0.01)
    q = table(torch.tensor([robot.default_base_height], dtype=torch.float64)).numpy()[0]
    np.testing.assert_allclose(q, legs, atol=1e-6)
    # prior-work check values (Tiangong 2.0 Lite, same leg): 0.80 m <-> knee 1.402, 0.70 m <-> 1.755
    q = table(torch.tensor([0.80, 0.70], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(q[:, 3], [1.402, 1.755], atol=2e-3)
    np.testing.assert_allclose(q[:, 1], -q[:, 3] / 2, atol=1e-9)


def test_batched_device_dtype_and_clamp(table):
    z = torch.tensor([0.3, 0.55, 0.7, 0.97, 1.2, 0.8], dtype=torch.float32)
    q = table(z)
    assert q.dtype == torch.float32 and q.shape == (6, 12)
    torch.testing.assert_close(q[0], q[1])  # clamped to z_min
    torch.testing.assert_close(q[4], q[3])  # clamped to z_max
    assert table.contains(z).tolist() == [False, True, True, True, False, True]
    q2 = table(z.reshape(2, 3))
    assert q2.shape == (2, 3, 12)
    torch.testing.assert_close(q2.reshape(6, 12), q)
    t64 = table.to("cpu", torch.float64)
    assert t64.nodes().dtype == torch.float64
    torch.testing.assert_close(t64(z.double()).float(), q, atol=1e-6, rtol=0)
    # agrees with the analytic IK between nodes
    zz = torch.rand(500, dtype=torch.float64) * (Z_MAX - Z_MIN) + Z_MIN
    sole = torch.stack([torch.stack([0 * zz, s * 0.15 + 0 * zz, -zz], -1) for s in (1.0, -1.0)], -2)
    ana = LegKinematics().ik(sole)
    torch.testing.assert_close(t64(zz), ana.q, atol=1e-7, rtol=0)  # cubic Hermite: ~1e-8


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_cuda(table):
    z = torch.linspace(0.5, 1.0, 64, device="cuda")
    q = table.to("cuda")(z)
    assert q.device.type == "cuda"
    torch.testing.assert_close(q.cpu(), table(z.cpu()))
