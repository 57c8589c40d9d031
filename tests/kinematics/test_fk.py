"""FK of pinocchio and pytorch-kinematics agrees with MuJoCo on the same MJCF."""
import numpy as np
import pytest
import torch

from lalo.kinematics.models import fk_frames, load_pinocchio, load_pk, mujoco_fk

N = 50
TOL = 1e-5


@pytest.fixture(scope="module")
def samples(robot):
    rng = np.random.default_rng(0)
    lo, hi = robot.joint_range.T
    q = rng.uniform(lo, hi, size=(N, robot.num_joints))
    pos = rng.uniform(-2, 2, size=(N, 3))
    quat = rng.normal(size=(N, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return q, pos, quat


@pytest.fixture(scope="module")
def mj_model(robot):
    return robot.compile()


def test_index_maps_by_name(robot):
    pm = load_pinocchio(robot)
    for i, name in enumerate(robot.joint_names):
        j = pm.model.joints[pm.model.getJointId(name)]
        assert pm.q_index[i] == j.idx_q and pm.v_index[i] == j.idx_v
    assert pm.model.joints[1].shortname() == "JointModelFreeFlyer"
    km = load_pk(robot)
    names = km.chain.get_joint_parameter_names()
    assert [robot.joint_names[int(k)] for k in km.perm] == names
    q = torch.arange(27, dtype=torch.float64)[None]
    assert km.pk_q(q)[0].tolist() == [float(robot.joint_names.index(n)) for n in names]


def test_pinocchio_matches_mujoco(robot, mj_model, samples):
    q, pos, quat = samples
    ref = mujoco_fk(mj_model, robot, q, pos, quat)
    out = load_pinocchio(robot).fk(q, pos, quat)
    for f in fk_frames(robot):
        np.testing.assert_allclose(out[f][0], ref[f][0], atol=TOL, rtol=0, err_msg=f)
        np.testing.assert_allclose(out[f][1], ref[f][1], atol=TOL, rtol=0, err_msg=f)


def test_pk_matches_mujoco(robot, mj_model, samples):
    q, pos, quat = samples
    ref = mujoco_fk(mj_model, robot, q, pos, quat)
    km = load_pk(robot)
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    out = km.fk(t(q), t(pos), t(quat))
    for f in fk_frames(robot):
        assert out[f][0].dtype == torch.float64 and out[f][0].shape == (N, 3)
        np.testing.assert_allclose(out[f][0].numpy(), ref[f][0], atol=TOL, rtol=0, err_msg=f)
        np.testing.assert_allclose(out[f][1].numpy(), ref[f][1], atol=TOL, rtol=0, err_msg=f)
    # base omitted = pelvis at identity
    out0 = km.fk(t(q))
    ref0 = mujoco_fk(mj_model, robot, q)
    for f in fk_frames(robot):
        np.testing.assert_allclose(out0[f][0].numpy(), ref0[f][0], atol=TOL, rtol=0, err_msg=f)
