"""The robot description: validation, physical figures, standing under PD (issue: foundation)."""
from __future__ import annotations

import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

import lalo
from lalo.robot import RobotConfigError, load_robot

ROBOT_DIR = Path(lalo.robot.robots_dir()) / "tiangong2pro"


def test_loads_27_joints_in_tiangong_order():
    r = load_robot()
    assert r.num_joints == 27
    assert r.joint_names[:6] == ("left_hip_roll", "left_hip_pitch", "left_hip_yaw", "left_knee_pitch",
                                 "left_ankle_pitch", "left_ankle_roll")
    assert r.joint_names[12] == "waist_yaw"
    assert list(r.ids("legs")) == list(range(12))
    assert len(r.ids("arms")) == 14 and len(r.ids("upper_body")) == 15
    m = r.compile("flat")
    assert m.nu == 27 and m.nq == 7 + 27
    # actuators follow robot.yaml
    i = r.joint_names.index("left_knee_pitch")
    assert m.actuator_gainprm[i, 0] == pytest.approx(r.kp[i])
    assert m.actuator_biasprm[i, 2] == pytest.approx(-r.kd[i])
    assert m.actuator_forcerange[i, 1] == pytest.approx(r.effort_limit[i])
    assert m.dof_armature[m.joint("left_knee_pitch").dofadr[0]] == pytest.approx(r.armature[i])


def test_mass_and_height_match_the_paper():
    r = load_robot()
    assert r.total_mass == pytest.approx(74.0, abs=1.0)
    m = mujoco.MjModel.from_xml_path(str(r.mjcf))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # straight legs
    height = d.site("head_top").xpos[2] - d.site("left_foot").xpos[2]
    assert height == pytest.approx(1.73, abs=0.01)
    assert r.default_base_height == pytest.approx(0.891, abs=0.002)


def test_mjcf_is_generated_from_build_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_mjcf", ROBOT_DIR / "build_mjcf.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert (ROBOT_DIR / "robot.xml").read_text() == mod.robot_xml(), "run robots/tiangong2pro/build_mjcf.py"


def test_scenes_compile_with_sensors():
    r = load_robot()
    for scene in ("flat", "warehouse"):
        m = r.compile(scene)
        names = {m.sensor(i).name for i in range(m.nsensor)}
        assert {"imu_gyro", "imu_acc", "imu_quat", "left_foot_force", "right_foot_force", "left_hand_pos"} <= names
    m = r.compile("warehouse")
    assert m.body("box").mass[0] == pytest.approx(5.0)
    assert np.allclose(m.geom("box").size * 2, [0.30, 0.40, 0.30])


def test_only_primitive_collisions_with_the_floor():
    m = load_robot().compile("flat")
    floor = m.geom("floor").id
    for g in range(m.ngeom):
        if g == floor:
            continue
        collides = (m.geom_contype[g] & m.geom_conaffinity[floor]) or (m.geom_contype[floor] & m.geom_conaffinity[g])
        if collides:
            assert int(m.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_BOX))
    # no robot self-collisions
    robot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
    for a in robot_geoms:
        for b in robot_geoms:
            assert not ((m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a]))


def _broken_copy(tmp_path, edit) -> Path:
    dst = tmp_path / "robot"
    shutil.copytree(ROBOT_DIR, dst)
    cfg = yaml.safe_load((dst / "robot.yaml").read_text())
    edit(cfg)
    (dst / "robot.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["joints"].update({"left_elbow_twist": dict(c["joints"]["waist_yaw"])}), "left_elbow_twist"),
    (lambda c: c["joints"].pop("right_wrist_roll"), "right_wrist_roll"),
    (lambda c: c["groups"].pop("legs"), "legs"),
    (lambda c: c["groups"]["arms"].append("tail"), "tail"),
    (lambda c: c["joints"]["left_knee_pitch"].update(kp=-1), "kp"),
    (lambda c: c["joints"]["left_knee_pitch"].update(default=3.0), "left_knee_pitch"),
    (lambda c: c["joints"]["left_knee_pitch"].update(stiffness=3.0), "stiffness"),
    (lambda c: c["poses"]["carry"].update(left_elbow_pitch=-9.0), "left_elbow_pitch"),
])
def test_validation_names_what_is_wrong(tmp_path, edit, message):
    with pytest.raises(RobotConfigError, match=message):
        load_robot(_broken_copy(tmp_path, edit))


def test_limits_out_of_order_in_mjcf(tmp_path):
    dst = _broken_copy(tmp_path, lambda c: None)
    xml = (dst / "robot.xml").read_text().replace('name="left_knee_pitch" axis="0 1 0" range="0 2.391"',
                                                  'name="left_knee_pitch" axis="0 1 0" range="2.391 0"')
    (dst / "robot.xml").write_text(xml)
    with pytest.raises((RobotConfigError, ValueError), match="range|left_knee_pitch"):
        load_robot(dst)


def test_unknown_robot():
    with pytest.raises(FileNotFoundError, match="tiangong2pro"):
        load_robot("no_such_robot")


# ------------------------------------------------------------------ robot.xml is the complete plant (issue 21 item 6)
def test_robot_xml_alone_has_robot_yaml_actuation():
    """MuJoCo tools that open only robot.xml get the 27 position actuators and the armature of robot.yaml."""
    r = load_robot()
    m = mujoco.MjModel.from_xml_path(str(r.mjcf))
    assert [m.actuator(i).name for i in range(m.nu)] == list(r.joint_names)
    dofs = [m.joint(n).dofadr[0] for n in r.joint_names]
    assert np.array_equal(m.actuator_gainprm[:, 0], r.kp)
    assert np.array_equal(m.actuator_biasprm[:, 1], -r.kp) and np.array_equal(m.actuator_biasprm[:, 2], -r.kd)
    assert np.array_equal(m.actuator_forcerange, np.stack([-r.effort_limit, r.effort_limit], 1))
    assert np.array_equal(m.dof_armature[dofs], r.armature) and r.armature.min() > 0
    lalo.robot.check_actuation(m, r, "robot.xml")


def _legacy_compile(robot, scene: str) -> mujoco.MjModel:
    """The pre-issue-21 code path: a robot.xml without actuation, actuators and armature added from robot.yaml."""
    spec = mujoco.MjSpec.from_file(str(robot.scenes[scene]))
    for act in list(spec.actuators):
        spec.delete(act)
    for name in robot.joint_names:
        spec.joint(name).armature = 0.0
    for i, name in enumerate(robot.joint_names):
        spec.joint(name).armature = float(robot.armature[i])
        act = spec.add_actuator()
        act.name, act.target, act.trntype = name, name, mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=float(robot.kp[i]), kv=float(robot.kd[i]))
        act.forcelimited = True
        act.forcerange = [-float(robot.effort_limit[i]), float(robot.effort_limit[i])]
        act.ctrllimited = False
    model = spec.compile()
    qpos = model.qpos0.copy()
    qpos[robot.qpos_adr(model)] = robot.default_pos
    qpos[2] = robot.default_base_height
    spec.add_key(name="default", qpos=qpos, ctrl=robot.default_pos)
    return spec.compile()


def _model_bytes(m: mujoco.MjModel) -> bytes:
    buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    return buf.tobytes()


@pytest.mark.parametrize("scene", ["flat", "warehouse", "harness"])
def test_compiled_model_is_bitwise_the_legacy_one(scene):
    """The env's model is unchanged: actuator/joint parameters equal bit for bit, and so does the whole .mjb."""
    r = load_robot()
    new, old = r.compile(scene), _legacy_compile(r, scene)
    for field in ("actuator_gainprm", "actuator_biasprm", "actuator_forcerange", "actuator_forcelimited",
                  "actuator_ctrllimited", "actuator_gaintype", "actuator_biastype", "actuator_dyntype",
                  "actuator_trnid", "actuator_gear", "dof_armature", "dof_invweight0", "dof_M0", "key_qpos",
                  "key_ctrl"):
        assert np.array_equal(getattr(new, field), getattr(old, field)), field
    assert _model_bytes(new) == _model_bytes(old)


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["joints"]["left_knee_pitch"].update(kp=1400), "kp of left_knee_pitch"),
    (lambda c: c["joints"]["right_elbow_yaw"].update(kd=2.0), "kd .kv. of right_elbow_yaw"),
    (lambda c: c["joints"]["waist_yaw"].update(effort=90), "forcerange of waist_yaw"),
    (lambda c: c["joints"]["left_elbow_yaw"].update(armature=0.02), "armature of left_elbow_yaw"),
])
def test_robot_yaml_edited_without_regenerating_robot_xml(tmp_path, edit, message):
    with pytest.raises(RobotConfigError, match=f"{message}.*build_mjcf"):
        load_robot(_broken_copy(tmp_path, edit))


def test_robot_xml_without_actuators_is_refused(tmp_path):
    dst = _broken_copy(tmp_path, lambda c: None)
    xml = (dst / "robot.xml").read_text()
    start, end = xml.index("  <actuator>"), xml.index("</actuator>") + len("</actuator>")
    (dst / "robot.xml").write_text(xml[:start] + xml[end:])
    with pytest.raises(RobotConfigError, match="actuators .* one per joint"):
        load_robot(dst)


def test_policy_json_states_the_pd_convention_and_armature():
    import json

    r = load_robot()
    meta = r.actuation_metadata()
    assert meta["armature"] == r.armature.tolist()
    assert "implicit" in meta["pd_convention"] and "kv" in meta["pd_convention"]
    shipped = json.loads((lalo.default_policy() / "policy.json").read_text())
    assert shipped["armature"] == meta["armature"] and shipped["pd_convention"] == meta["pd_convention"]
