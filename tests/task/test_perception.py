"""Box perception: head camera, box scenes, the depth estimator on rendered scenes, the ground-truth estimators."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from lalo.task.boxes import (BOX_SIZE, PalletConfig, RackConfig, box_names, box_poses, box_symmetries,
                             build_box_scene, canonical_box_pose, pallet_stack, pose_from_xyz_yaw, rack_row)
from lalo.task.camera import HeadCamera, HeadCameraConfig, select_gl_backend
from lalo.task.depth_perception import DepthBoxEstimator, DepthBoxEstimatorConfig
from lalo.task.perception import (BatchedGroundTruthBoxEstimator, BoxDetection, BoxPoseEstimator, CameraObservation,
                                  GroundTruthBoxEstimator, GroundTruthEstimatorConfig, box_pose_error, order_by_rule)

CAM = HeadCameraConfig(width=160, height=120)   # small images keep the tests fast
SUPPORT_X = 2.0


@pytest.fixture(scope="module")
def gl():
    try:
        return select_gl_backend()
    except RuntimeError as e:
        pytest.skip(f"no headless OpenGL: {e}")


class Scene:
    def __init__(self, spec, cam_cfg=CAM):
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.cam = HeadCamera(self.model, cam_cfg)
        self.reset()

    def reset(self, robot_x=0.0, robot_y=0.0, poses=None):
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key("default").id)
        self.data.qpos[0:2] = robot_x, robot_y
        if poses is not None:
            for i, T in enumerate(poses):
                adr = self.model.joint(f"box_{i}_root").qposadr[0]
                self.data.qpos[adr:adr + 3] = T[:3, 3]
                q = np.empty(4)
                mujoco.mju_mat2Quat(q, T[:3, :3].reshape(-1))
                self.data.qpos[adr + 3:adr + 7] = q
        mujoco.mj_forward(self.model, self.data)

    def observe(self):
        return self.cam.observe(self.data, ground_truth=box_poses(self.model, self.data))


@pytest.fixture(scope="module")
def rack_scene(gl):
    rack = RackConfig(pos=(SUPPORT_X, 0.0), shelf_height=0.8)
    s = Scene(build_box_scene(rack_row(rack, n=3, spacing=0.12), racks=[rack], camera=CAM))
    yield s
    s.cam.close()


@pytest.fixture(scope="module")
def pallet_scene(gl):
    pal = PalletConfig(pos=(SUPPORT_X, 0.0))
    s = Scene(build_box_scene(pallet_stack(pal, rows=2, cols=2, layers=2), pallets=[pal], camera=CAM))
    yield s
    s.cam.close()


def _match(dets, truth):
    """For each true box, the error (m, deg) of the nearest detection."""
    out = []
    for T in truth:
        errs = [box_pose_error(d.T_world_box, T, BOX_SIZE, size_est=d.size) for d in dets]
        out.append(min(errs, key=lambda e: e[0]) if errs else (np.inf, np.inf))
    return out


# ---------------------------------------------------------------- camera and scene


def test_scene_has_named_boxes_at_their_poses(rack_scene):
    m, d = rack_scene.model, rack_scene.data
    assert box_names(m) == ["box_0", "box_1", "box_2"]
    truth = box_poses(m, d)
    want = rack_row(RackConfig(pos=(SUPPORT_X, 0.0), shelf_height=0.8), n=3, spacing=0.12)
    for T, W in zip(truth, want):
        np.testing.assert_allclose(T, W, atol=1e-9)
    assert truth[0][2, 3] == pytest.approx(0.8 + BOX_SIZE[2] / 2)
    assert m.body("box_0").mass[0] == pytest.approx(5.0)
    assert np.isclose(d.qpos[2], 0.891, atol=0.01)  # the robot stands at the default pose


def test_layout_helpers_refuse_what_does_not_fit():
    with pytest.raises(ValueError, match="do not fit"):
        rack_row(RackConfig(width=1.0), n=3, spacing=0.1)
    with pytest.raises(ValueError, match="does not fit"):
        pallet_stack(PalletConfig(), rows=3, cols=2)
    with pytest.raises(ValueError, match="4x4"):
        build_box_scene([np.eye(3)])
    with pytest.raises(ValueError, match="'rack' is already in scene 'warehouse'"):
        build_box_scene([], racks=[RackConfig()], base_scene="warehouse")
    stack = pallet_stack(PalletConfig(pos=(0.0, 0.0)), rows=2, cols=2, layers=2)
    assert len(stack) == 8
    c = np.array([T[:3, 3] for T in stack])
    assert np.isclose(abs(c[0, 1] - c[1, 1]), BOX_SIZE[1])                   # touching along the pallet's y
    assert np.isclose(c[4, 2] - c[0, 2], BOX_SIZE[2])                        # the second layer on the first


def test_camera_depth_and_pose_follow_the_opencv_pinhole(rack_scene):
    obs = rack_scene.observe()
    T = obs.T_world_camera
    assert 1.4 < T[2, 3] < 1.7                       # on the head, ~1.54 m up
    fwd = T[:3, 2]
    assert fwd[0] > 0.7 and fwd[2] < -0.4            # looks forward and down (35 deg)
    assert obs.depth.shape == (CAM.height, CAM.width) and obs.rgb.shape == (CAM.height, CAM.width, 3)
    # the centre of the middle box's front face projects to a pixel whose depth is that point's z
    Tb = obs.ground_truth[1]
    p = Tb[:3, 3] - Tb[:3, 0] * BOX_SIZE[0] / 2
    pc = T[:3, :3].T @ (p - T[:3, 3])
    uv = obs.intrinsics @ pc
    u, v = uv[:2] / uv[2]
    assert 0 <= u < CAM.width and 0 <= v < CAM.height
    assert obs.depth[int(round(v)), int(round(u))] == pytest.approx(pc[2], abs=0.01)
    assert (obs.depth == 0).any()                    # the sky above the horizon: no return
    with HeadCamera(rack_scene.model, HeadCameraConfig(width=CAM.width, height=CAM.height,
                                                       depth_noise_at_1m=0.002)) as noisy:
        z = noisy.render_depth(rack_scene.data)
    both = (z > 0) & (obs.depth > 0)
    rel = (z[both] - obs.depth[both]) / (0.002 * obs.depth[both] ** 2)   # noise std grows as z^2
    assert abs(rel.mean()) < 0.05 and rel.std() == pytest.approx(1.0, rel=0.05)


# ---------------------------------------------------------------- the depth estimator


@pytest.mark.parametrize("distance,yaw_deg,noise", [(1.0, 0.0, 0.0), (1.5, 25.0, 0.0), (2.0, -15.0, 0.002)])
def test_depth_estimator_finds_every_rack_box_within_bounds(gl, rack_scene, distance, yaw_deg, noise):
    rack_scene.reset(robot_x=SUPPORT_X - distance - 0.1)
    poses = [T @ pose_from_xyz_yaw(0, 0, 0, math.radians(yaw_deg)) for T in box_poses(rack_scene.model,
                                                                                      rack_scene.data)]
    rack_scene.reset(robot_x=SUPPORT_X - distance - 0.1, poses=poses)
    cam_cfg = HeadCameraConfig(width=CAM.width, height=CAM.height, depth_noise_at_1m=noise)
    with HeadCamera(rack_scene.model, cam_cfg) as cam:
        obs = cam.observe(rack_scene.data, ground_truth=poses)
    rack_scene.reset()
    est = DepthBoxEstimator()
    assert isinstance(est, BoxPoseEstimator)
    dets = est.estimate(obs)
    assert len(dets) == 3
    for te, re in _match(dets, obs.ground_truth):
        assert te < 0.02 and re < 5.0, (te, re)
    for d in dets:
        assert 0.5 <= d.score <= 1.0 and d.size == pytest.approx(BOX_SIZE)
        assert d.T_world_box[:3, 2] @ [0, 0, 1] > 0.99            # canonical frame: z up


def test_depth_estimator_separates_touching_boxes_of_a_pallet_stack(pallet_scene):
    pallet_scene.reset(robot_x=SUPPORT_X - 1.5 - 0.1)
    obs = pallet_scene.observe()
    dets = DepthBoxEstimator(DepthBoxEstimatorConfig(target="topmost")).estimate(obs)
    top = obs.ground_truth[4:]                       # the upper layer: all four visible (tops), touching
    errs = _match(dets, top)
    assert all(te < 0.02 and re < 5.0 for te, re in errs), errs
    assert dets[0].T_world_box[2, 3] == pytest.approx(top[0][2, 3], abs=0.02)   # topmost: an upper box
    assert len(dets) <= 8 and len({tuple(np.round(d.T_world_box[:3, 3], 2)) for d in dets}) == len(dets)


def test_close_up_boxes_cut_by_the_image_border_give_no_wrong_pose(rack_scene):
    poses = [T @ pose_from_xyz_yaw(0, 0, 0, math.radians(30)) for T in box_poses(rack_scene.model, rack_scene.data)]
    rack_scene.reset(robot_x=SUPPORT_X - 0.7 - 0.1, poses=poses)   # 0.7 m: the outer boxes leave the image
    obs = rack_scene.observe()
    rack_scene.reset()
    dets = DepthBoxEstimator().estimate(obs)
    assert dets, "the middle box is fully in view"
    for d in dets:                                  # every detection is a right one (no box from a cut face)
        te, re = min((box_pose_error(d.T_world_box, T, BOX_SIZE, d.size) for T in obs.ground_truth),
                     key=lambda e: e[0])
        assert te < 0.02 and re < 5.0, (te, re)
    assert np.linalg.norm(dets[0].T_world_box[:3, 3] - obs.ground_truth[1][:3, 3]) < 0.02


def test_target_rules_pick_the_right_box(rack_scene):
    rack_scene.reset(robot_x=SUPPORT_X - 1.5 - 0.1, robot_y=0.1)   # the middle box is nearest
    obs = rack_scene.observe()
    truth = obs.ground_truth                        # box_0 at y = -0.52 (the robot's right), box_2 at +0.52
    picked = {}
    for rule in ("nearest", "leftmost", "rightmost"):
        dets = DepthBoxEstimator(DepthBoxEstimatorConfig(target=rule)).estimate(obs)
        picked[rule] = int(np.argmin([np.linalg.norm(dets[0].T_world_box[:3, 3] - T[:3, 3]) for T in truth]))
    assert picked == {"nearest": 1, "leftmost": 2, "rightmost": 0}


def test_tracking_keeps_the_target_while_the_robot_moves(rack_scene):
    est = DepthBoxEstimator(DepthBoxEstimatorConfig(target="nearest", track=True))
    rack_scene.reset(robot_x=SUPPORT_X - 1.6, robot_y=0.0)
    first = est.estimate(rack_scene.observe())[0].T_world_box[:3, 3]
    assert abs(first[1]) < 0.05                     # the middle box
    rack_scene.reset(robot_x=SUPPORT_X - 1.6, robot_y=-0.45)    # now box_0 is nearest ...
    obs = rack_scene.observe()
    assert np.linalg.norm(DepthBoxEstimator().estimate(obs)[0].T_world_box[:3, 3] - obs.ground_truth[0][:3, 3]) < 0.05
    tracked = est.estimate(obs)[0].T_world_box[:3, 3]        # ... but the tracker keeps the middle one
    assert np.linalg.norm(tracked - first) < 0.03
    moved = box_poses(rack_scene.model, rack_scene.data)       # the middle box slides 8 cm and turns 10 deg
    moved[1] = moved[1] @ pose_from_xyz_yaw(0.0, 0.08, 0.0, math.radians(10))
    rack_scene.reset(robot_x=SUPPORT_X - 1.6, robot_y=-0.45, poses=moved)
    obs = rack_scene.observe()
    te, re = box_pose_error(est.estimate(obs)[0].T_world_box, obs.ground_truth[1], BOX_SIZE)
    assert te < 0.02 and re < 5.0                              # re-estimated where it went
    est.reset()
    assert np.linalg.norm(est.estimate(obs)[0].T_world_box[:3, 3] - obs.ground_truth[0][:3, 3]) < 0.05
    rack_scene.reset()


def _obs(depth=np.ones((4, 4)), K=None, T=None, truth=None, t=0.0):
    return CameraObservation(time=t, T_world_camera=np.eye(4) if T is None else T,
                             intrinsics=np.array([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]]) if K is None else K,
                             depth=depth, ground_truth=truth)


@pytest.mark.parametrize("kw,match", [
    (dict(depth=None), "depth is None"),
    (dict(depth=np.zeros((0, 0))), "non-empty"),
    (dict(depth=np.ones((4, 4, 1))), r"\[H, W\]"),
    (dict(depth=np.full((4, 4), np.nan)), "NaN"),
    (dict(depth=-np.ones((4, 4))), "negative"),
    (dict(depth=np.ones((4, 4), dtype=np.int32)), "float"),
    (dict(K=np.array([[2.0, 0, 50], [0, 2.0, 50], [0, 0, 1]])), "principal point"),
    (dict(K=np.eye(2)), "3x3"),
    (dict(T=np.eye(3)), "4x4"),
    (dict(T=np.diag([1.0, 1.0, -1.0, 1.0])), "not a rotation"),
])
def test_depth_estimator_names_bad_input(kw, match):
    with pytest.raises(ValueError, match=match):
        DepthBoxEstimator().estimate(_obs(**kw))


def test_depth_estimator_sees_nothing_in_an_empty_frame():
    assert DepthBoxEstimator().estimate(_obs(depth=np.zeros((120, 160)),
                                             K=np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]]))) == []
    with pytest.raises(ValueError, match="target rule"):
        DepthBoxEstimatorConfig(target="biggest")


# ---------------------------------------------------------------- geometry helpers


def test_pose_error_is_modulo_the_box_symmetries():
    T = pose_from_xyz_yaw(1.0, 2.0, 0.5, 0.3)
    for S in box_symmetries(BOX_SIZE):
        Ts = T.copy()
        Ts[:3, :3] = T[:3, :3] @ S
        assert box_pose_error(Ts, T, BOX_SIZE) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert len(box_symmetries(BOX_SIZE)) == 8 and len(box_symmetries((0.2, 0.3, 0.4))) == 4
    T2 = pose_from_xyz_yaw(1.0, 2.03, 0.5, 0.3 + math.radians(10))
    te, re = box_pose_error(T2, T, BOX_SIZE)
    assert te == pytest.approx(0.03) and re == pytest.approx(10.0, abs=1e-6)


def test_canonical_pose_is_z_up_x_away_from_the_viewer():
    T = pose_from_xyz_yaw(2.0, 0.0, 1.0, math.pi)       # x points back at a viewer at the origin
    R_tilt = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])  # and the box's z edge lies along -y
    T[:3, :3] = T[:3, :3] @ R_tilt
    Tc, size = canonical_box_pose(T, (0.3, 0.4, 0.3), view_from=np.zeros(3))
    assert Tc[:3, 2] @ [0, 0, 1] == pytest.approx(1.0) and Tc[:3, 0] @ [1, 0, 0] == pytest.approx(1.0)
    assert size == pytest.approx((0.3, 0.3, 0.4))      # the 0.4 edge is now vertical
    assert box_pose_error(Tc, T, (0.3, 0.4, 0.3), size_est=size) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert box_pose_error(Tc, T, (0.3, 0.4, 0.3))[1] == pytest.approx(90.0)   # as if the 0.4 edge were x


def test_order_by_rule_on_synthetic_detections():
    cam = np.eye(4)
    cam[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]   # OpenCV camera looking along world +x, x right = -y
    dets = [BoxDetection(pose_from_xyz_yaw(x, y, z), s) for x, y, z, s in
            [(2.0, 0.5, 0.3, 0.9), (1.5, 0.0, 0.3, 0.5), (2.5, -0.6, 0.9, 0.7)]]
    first = {r: order_by_rule(dets, r, cam)[0] for r in ("nearest", "leftmost", "rightmost", "topmost", "score")}
    assert first == {"nearest": dets[1], "leftmost": dets[0], "rightmost": dets[2], "topmost": dets[2],
                     "score": dets[0]}
    with pytest.raises(ValueError, match="unknown target rule"):
        order_by_rule(dets, "middle", cam)


# ---------------------------------------------------------------- ground-truth estimators


def _truth_obs(t, x=1.0):
    return _obs(depth=None, truth=[pose_from_xyz_yaw(x, 0.0, 0.5), pose_from_xyz_yaw(x, 1.0, 0.5)], t=t)


def test_ground_truth_estimator_latency_noise_dropout():
    exact = GroundTruthBoxEstimator().estimate(_truth_obs(0.0))
    assert len(exact) == 2 and np.allclose(exact[0].T_world_box[:3, 3], [1.0, 0.0, 0.5])

    lat = GroundTruthBoxEstimator(GroundTruthEstimatorConfig(latency=0.1))
    seen = [lat.estimate(_truth_obs(0.02 * k, x=float(k))) for k in range(12)]
    assert all(s == [] for s in seen[:5])                         # nothing 0.1 s old yet
    for k in range(5, 12):                                        # the pose of 0.1 s (5 frames) ago
        assert seen[k][0].T_world_box[0, 3] == pytest.approx(k - 5)
    with pytest.raises(ValueError, match="reset"):
        lat.estimate(_truth_obs(0.0))

    cfg = GroundTruthEstimatorConfig(translation_std=0.01, rotation_std_deg=2.0, dropout=0.3, seed=3)
    est, est2 = GroundTruthBoxEstimator(cfg), GroundTruthBoxEstimator(cfg)
    dt, dr, drops = [], [], 0
    for k in range(800):
        a, b = est.estimate(_truth_obs(0.01 * k)), est2.estimate(_truth_obs(0.01 * k))
        assert len(a) == len(b) and all(np.array_equal(x.T_world_box, y.T_world_box) for x, y in zip(a, b))  # seeded
        if not a:
            drops += 1
            continue
        T0 = pose_from_xyz_yaw(1.0, 0.0, 0.5)
        near = min(a, key=lambda d: np.linalg.norm(d.T_world_box[:3, 3] - T0[:3, 3]))
        dt.append(near.T_world_box[:3, 3] - T0[:3, 3])
        dr.append(box_pose_error(near.T_world_box, T0, BOX_SIZE)[1])
    assert 0.3 * 800 - 55 < drops < 0.3 * 800 + 55                 # ~4 sigma of a binomial
    assert np.std(np.array(dt), axis=0) == pytest.approx([0.01] * 3, rel=0.1)
    # |rotation vector| of a 3-D Gaussian with sigma 2 deg: mean 2 * sqrt(8 / pi) deg = 3.19 deg
    assert np.mean(dr) == pytest.approx(2.0 * math.sqrt(8 / math.pi), rel=0.1)
    with pytest.raises(ValueError, match="ground_truth is None"):
        est.estimate(_obs(depth=None, t=100.0))
    with pytest.raises(ValueError, match="dropout"):
        GroundTruthEstimatorConfig(dropout=1.5)


def test_batched_ground_truth_estimator():
    torch = pytest.importorskip("torch")
    B, N = 64, 3
    est = BatchedGroundTruthBoxEstimator(B, N, dt=0.02, cfg=GroundTruthEstimatorConfig(latency=0.04, dropout=0.25))
    quat = torch.zeros(B, N, 4)
    quat[..., 0] = 1
    outs = []
    for k in range(40):
        pos = torch.full((B, N, 3), float(k))
        outs.append(est.update(pos, quat))
    assert not outs[0][2].any() and not outs[1][2].any()            # history shorter than the latency
    assert torch.all(outs[10][0] == 8.0)                            # 2 steps ago
    valid_rate = torch.stack([o[2][:, 0] for o in outs[2:]]).float().mean().item()
    assert valid_rate == pytest.approx(0.75, abs=0.05)
    assert torch.equal(outs[20][2][:, 0], outs[20][2][:, 2])        # a dropout takes a world's whole frame
    est.reset(torch.tensor([0, 1]))
    _, _, valid = est.update(torch.zeros(B, N, 3), quat)
    assert not valid[:2].any()
    noisy = BatchedGroundTruthBoxEstimator(B, N, dt=0.02, cfg=GroundTruthEstimatorConfig(translation_std=0.01,
                                                                                          rotation_std_deg=3.0))
    p, q, _ = noisy.update(torch.zeros(B, N, 3), quat)
    assert p.std().item() == pytest.approx(0.01, rel=0.15)
    assert torch.allclose(q.norm(dim=-1), torch.ones(B, N), atol=1e-6)
    assert 0 < (2 * torch.acos(q[..., 0].clamp(max=1))).rad2deg().mean().item() < 10
    with pytest.raises(ValueError, match="expected pos"):
        noisy.update(torch.zeros(B, 3), quat)


def test_perception_eval_measures_a_small_grid(gl):
    from lalo.task.perception_eval import evaluate, markdown

    cells = evaluate(scenes=("rack",), distances=(1.5,), yaws_deg=(20.0,), noises=(0.0,), trials=1,
                     width=CAM.width, height=CAM.height)
    (c,) = cells
    assert c.visible == 3 and c.matched == 3 and c.false_pos == 0 and c.target_ok == 1
    assert max(c.t_err) < 0.02 and max(c.r_err) < 5.0
    md = markdown(cells, "python -m lalo.task.perception_eval", CAM.width, CAM.height)
    assert "| rack | 1.5 | 20 | 0 | 1 | 3 | 1.00 | 0.00 |" in md and "detection rate 1.000 (3/3)" in md
