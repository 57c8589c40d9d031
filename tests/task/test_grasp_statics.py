"""Heavy boxes: the arm planner's grasps hold 7 and 10 kg within every joint's effort x margin at the task's pick
poses, and its static torques are what MuJoCo's actuators deliver holding the welded box in the task scene."""
import mujoco
import numpy as np
import pytest

from lalo.task.grasp import WeldGrasp
from lalo.task.ik import GRAVITY, UnreachableError
from lalo.task.manipulation import BoxGrasp
from lalo.task.scene import TrialConfig, build_task_model


def _box(x, y=0.0, z=0.0):
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


# box centres in the pelvis frame where the machine plans the pallet picks: 0.44 m ahead (the stand-off), squatted
# so the box is 0.08 m above the pelvis (top box, stack 0.40-0.50 m: +0.08..+0.10 once the squat settles) or to
# the lowest squat (lower box: -0.05..+0.05)
PALLET_PICKS = {"top box": _box(0.44, 0.0, 0.08), "top box, high stack": _box(0.44, 0.0, 0.10),
                "lower box": _box(0.44, 0.0, 0.0), "lower box, low stack": _box(0.44, 0.0, -0.05)}


@pytest.mark.parametrize("mass", [7.0, 10.0])
@pytest.mark.parametrize("where", list(PALLET_PICKS))
def test_heavy_pallet_pick_is_planned_within_every_effort_limit(planner, where, mass):
    plan = planner.plan_pick(PALLET_PICKS[where], mass_kg=mass)
    ik = planner.ik
    for name, res in plan.results.items():
        assert res.ok and res.pos_err.max() < ik.cfg.pos_tol, (name, res.reason)
        assert np.all(np.abs(res.torque) <= ik.cfg.torque_margin * ik.effort + 1e-9), name
    # the held stages squeeze at least the friction the box needs (safety factor included) within the patch
    st = ik.holding_statics(plan.grasp, mass, planner.squeeze_force(mass), PALLET_PICKS[where][:3, 3])
    assert np.all(st.normal >= planner.squeeze_force(mass) - 1e-6)
    assert np.all(np.abs(st.cop) <= ik.cfg.cop_fraction * ik.face_half + 1e-9)
    np.testing.assert_allclose(st.wrench[:, :3].sum(axis=0), [0.0, 0.0, -mass * GRAVITY], atol=1e-6)


def test_five_kg_keeps_the_centred_grasp(planner):
    """The slid grasps are only for loads the centred ones cannot hold: a 5 kg pick is what it was."""
    plan = planner.plan_pick(PALLET_PICKS["top box"], mass_kg=5.0)
    assert plan.pitch_deg == 0.0 and plan.grasp_offset == (0.0, 0.0)


def test_face_centre_force_overstates_the_wrist_roll(planner):
    """The old model (the squeeze at the face centre, 0.14 m from the wrist-roll axis) needs > 6.3 Nm for a 10 kg
    box at any pitch; the flat patch can move its centre of pressure toward the wrist and needs much less."""
    ik = planner.ik
    T = PALLET_PICKS["lower box"]
    squeeze = planner.squeeze_force(10.0)
    g = BoxGrasp(planner.box_size, planner.cfg, 50.0, (0.03, 0.0))
    res = ik.solve(*g.targets(T, -planner.cfg.squeeze_depth), payload_kg=10.0, squeeze_n=squeeze, box_com=T[:3, 3])
    roll = [ik.names.index(n) for n in ("left_wrist_roll", "right_wrist_roll")]
    old = ik.static_torque(res.q, 10.0, squeeze)
    assert np.all(np.abs(old[roll]) > 0.95 * 0.14 * squeeze)          # 8.6 Nm: beyond the 6.3 Nm motor
    assert res.ok and np.all(np.abs(res.torque[roll]) < 0.9 * 6.3)


def test_rack_pick_above_the_reach_of_a_heavy_grasp_is_refused_with_the_bound(planner):
    """A 10 kg box 0.20 m above the pelvis (a 0.90 m shelf): the grasps that hold it are out of the wrists' range;
    the refusal says so and gives the least static torque reached."""
    with pytest.raises(UnreachableError, match=r"least static torque reached: \d\.\d\d x the effort limit"):
        planner.plan_pick(_box(0.44, 0.0, 0.20), mass_kg=10.0)


class _FixedBaseRobot:
    """The robot with its pelvis fixed 1.2 m above the origin (no free joint, no keyframe): a static hold."""

    def __init__(self, robot):
        self._robot = robot

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def spec(self, scene="flat"):
        spec = self._robot.spec(scene)
        for key in list(spec.keys):
            spec.delete(key)
        pelvis = spec.body(self._robot.base_body)
        spec.delete(pelvis.first_joint())
        pelvis.pos = [0.0, 0.0, 1.2]
        return spec


def _held_box_scene(planner, plan, mass):
    """The pallet task scene with the robot's pelvis fixed 1.2 m up at the origin, the arms at the plan's lift pose
    and the box welded between the paddles (no paddle-box contact: only the welds hold it)."""
    robot = planner.robot
    model, layout = build_task_model(_FixedBaseRobot(robot), TrialConfig(scenario="pallet", box_mass=mass, num_boxes=1))
    data = mujoco.MjData(model)
    qadr, dadr = robot.qpos_adr(model), robot.dof_adr(model)
    q = robot.default_pos.copy()
    q[planner.ik.upper_ids] = plan.lift
    data.qpos[qadr] = q
    mujoco.mj_kinematics(model, data)
    sites = [data.site_xpos[model.site(s).id].copy() for s in robot.hand_sites]
    R_site = data.site_xmat[model.site(robot.hand_sites[0]).id].reshape(3, 3)
    T_box = np.eye(4)
    T_box[:3, :3] = R_site @ np.linalg.inv(plan.T_box_left)[:3, :3]
    # the box centred between the faces as held (the targets were squeeze_depth inside its faces), the grasp's
    # slide along / up the faces kept: the centre is where the planned box centre is relative to the paddles
    offset = (np.linalg.inv(plan.T_box_left)[:3, 3] + np.linalg.inv(plan.T_box_right)[:3, 3]) / 2.0
    T_box[:3, 3] = 0.5 * (sites[0] + sites[1]) + R_site @ offset
    jb = model.joint(f"{layout.box_names[0]}_root")
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, T_box[:3, :3].flatten())
    data.qpos[jb.qposadr[0]:jb.qposadr[0] + 7] = np.concatenate([T_box[:3, 3], quat])
    paddles = [model.body(b).id for b in robot.hand_bodies]
    for g in range(model.ngeom):
        if model.geom_bodyid[g] in paddles:
            model.geom_conaffinity[g] = model.geom_contype[g] = 0
    mujoco.mj_forward(model, data)
    WeldGrasp(model, layout.weld_names, robot.hand_bodies).weld(data, layout.box_names[0])
    return model, data, qadr, dadr, T_box


def _hold(planner, plan, mass, tau, stiff_welds=True):
    """Joint angles [15] and actuator forces [15] after holding the welded box 3 s with PD targets q + tau / kp."""
    ik = planner.ik
    model, data, qadr, _, _ = _held_box_scene(planner, plan, mass)
    if stiff_welds:  # the stiffest MuJoCo advises (2 x timestep): the squeeze then barely bends the welds
        model.eq_solref[:, 0] = 2.0 * model.opt.timestep
    ctrl = planner.robot.default_pos.copy()
    ctrl[ik.upper_ids] = plan.lift + tau / ik.kp
    for _ in range(1500):
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
    return data.qpos[qadr][ik.upper_ids], data.actuator_force[ik.upper_ids].copy()


def test_planned_static_torques_are_mujocos_holding_the_welded_box(planner):
    """A 10 kg box held at the planned lift pose (the slid grasp) in the task scene, welded to both paddles, the
    pelvis fixed, the PD targets leading the pose by the planned torques: the arms stay within 5 mm rad of the
    pose and the actuators deliver the planned contact-wrench torques within 0.15 Nm; the arms' own gravity is
    pinocchio's."""
    mass = 10.0
    ik = planner.ik
    plan = planner.plan_pick(PALLET_PICKS["lower box"], mass_kg=mass)
    assert plan.grasp_offset != (0.0, 0.0)
    model, data, qadr, dadr, T_box = _held_box_scene(planner, plan, mass)
    com = T_box[:3, 3] - np.array([0.0, 0.0, 1.2])   # pelvis frame (the pelvis is level at (0, 0, 1.2))
    st = ik.holding_statics(plan.lift, mass, planner.squeeze_force(mass), com)
    q_sim, force = _hold(planner, plan, mass, st.torque)
    assert np.abs(q_sim - plan.lift).max() < 0.005
    np.testing.assert_allclose(force, st.torque, atol=0.15)
    np.testing.assert_allclose(data.qfrc_bias[dadr[ik.upper_ids]], ik.static_torque(plan.lift, 0.0), atol=1e-3)


def test_face_centre_weight_is_mujocos_only_for_a_centred_grasp(planner):
    """``static_torque`` (half the weight at each face centre, the episode's gravity compensation) is a valid hold of
    a box whose centre lies between the face centres (5 kg, centred grasp: within 0.3 Nm), not of a slid grasp
    (10 kg): there the box's weight has a moment about the faces and the wrists bend to carry it."""
    ik = planner.ik
    plan5 = planner.plan_pick(PALLET_PICKS["lower box"], mass_kg=5.0)
    tau5 = ik.static_torque(plan5.lift, 5.0)
    q5, f5 = _hold(planner, plan5, 5.0, tau5)
    assert np.abs(q5 - plan5.lift).max() < 0.01
    np.testing.assert_allclose(f5, tau5, atol=0.3)
    plan10 = planner.plan_pick(PALLET_PICKS["lower box"], mass_kg=10.0)
    q10, _ = _hold(planner, plan10, 10.0, ik.static_torque(plan10.lift, 10.0))
    assert np.abs(q10 - plan10.lift).max() > 0.03


def test_bad_payload_is_rejected_naming_it(planner):
    with pytest.raises(ValueError, match="payload -1.0 kg"):
        planner.ik.holding_statics(planner.ik.q_default, -1.0)
