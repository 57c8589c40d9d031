"""Simulator options that change how physics runs, not what it computes."""
import torch

from lalo import load_robot
from lalo.sim import SimConfig, Simulator


def _trajectory(deterministic: bool, steps: int = 40) -> torch.Tensor:
    robot = load_robot()
    sim = Simulator(robot.compile(), SimConfig(num_worlds=3, device="cpu", deterministic=deterministic))
    # hold the keyframe pose with a small per-world twist, so feet load, slip and contacts change
    sim.ctrl_substeps.add_(0.05 * torch.arange(3.0).view(1, 3, 1))
    traj = []
    for _ in range(steps):
        sim.step()
        traj.append(sim.qpos.clone())
    return torch.stack(traj)


def test_deterministic_physics_option_reaches_mujoco_warp_and_computes_the_same_physics():
    """``sim.deterministic`` switches MuJoCo Warp's sorted-contact / canonical-row / ordered-atomics
    kernels on. On the CPU both modes are deterministic, so they must give the same trajectory
    (this would catch e.g. contacts lost in the deterministic kernels: the robot would sink)."""
    from mujoco_warp._src.types import DeterminismType

    robot = load_robot()
    sim = Simulator(robot.compile(), SimConfig(num_worlds=1, device="cpu", deterministic=True))
    assert sim.m.opt.deterministic == int(DeterminismType.ALL)
    plain, det = _trajectory(False), _trajectory(True)
    assert torch.isfinite(det).all()
    assert (det[:, :, 2] > 0.5).all(), "base sank: contacts lost in deterministic mode"
    torch.testing.assert_close(det, plain, atol=1e-4, rtol=1e-4)
