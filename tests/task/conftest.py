"""Fixtures shared by the task tests."""
import pytest

from lalo.task.manipulation import ArmPlanner


@pytest.fixture(scope="module")
def planner():
    """The default arm planner (pinocchio IK of the shipped robot); one per test module."""
    return ArmPlanner()


@pytest.fixture(scope="module")
def scene_after_cycle_1():
    """Factory ``make(trial) -> (model, data, layout, planner, cam)``: the task scene of ``trial`` with the head depth
    camera, the robot at the walk height and box_0 on its place slot, as cycle 1 leaves it (the rendered SEEK
    tests); skips without headless OpenGL; the cameras are closed at the module's end."""
    import json

    import mujoco

    from lalo.eval.deployment import DeploymentSpec
    from lalo.policies import default_policy
    from lalo.robot import load_robot
    from lalo.task.camera import HeadCamera, select_gl_backend
    from lalo.task.episode import TASK_HEAD_CAMERA, initial_data
    from lalo.task.phases import MachineConfig
    from lalo.task.scene import build_task_model

    try:
        select_gl_backend()
    except RuntimeError as e:
        pytest.skip(f"no headless OpenGL: {e}")
    cams = []

    def make(trial):
        spec = DeploymentSpec.from_metadata(json.loads((default_policy() / "policy.json").read_text()))
        robot = load_robot(spec.robot)
        model, layout = build_task_model(robot, trial, camera=TASK_HEAD_CAMERA)
        planner = ArmPlanner(robot, box_size=trial.box_size)
        data = initial_data(model, spec, MachineConfig().walk_height, planner.ready,
                            [model.site(s).id for s in robot.foot_sites])
        adr = model.joint("box_0_root").qposadr[0]
        data.qpos[adr:adr + 3] = layout.place_targets[0][:3, 3]
        mujoco.mju_mat2Quat(data.qpos[adr + 3:adr + 7], layout.place_targets[0][:3, :3].reshape(-1))
        cams.append(HeadCamera(model, TASK_HEAD_CAMERA, seed=0))
        return model, data, layout, planner, cams[-1]

    yield make
    for cam in cams:
        cam.close()
