"""Sim-to-sim gate (lalo.eval.sim2sim, lalo-play) on the CPU.

The exported policy comes from one smoke training run (untrained: nothing here asserts walking). The
central checks: the observation the deployment loop builds from policy.json alone equals LaloEnv's
noise-free policy frame / history for the same states, and the MuJoCo C closed loop with latency
reproduces the Warp env's observation sequence (same latency semantics).
"""
from __future__ import annotations

import copy
import json
import os

import mujoco
import numpy as np
import pytest
import torch
import yaml

from lalo.eval.sim2sim import DeploymentSpec, MetadataError, ObservationBuilder, Sim2SimRunner, TerminationSpec, metrics

CMD = [0.4, -0.1, 0.3, 0.82]


@pytest.fixture(scope="module")
def policy_dir(smoke_run):
    return os.path.join(smoke_run, "exported")


@pytest.fixture(scope="module")
def runner(policy_dir):
    return Sim2SimRunner(policy_dir, latency_ms=0.0, seed=0)


def _make_env(randomization):
    import lalo

    return lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, observations={"noise": False},
                         randomization=randomization, upper_body_curriculum={"mode": "default"},
                         commands={"step_in_place": True})  # as the smoke run's default recipe (omni)


def _zero_policy(h):
    return np.zeros((h.shape[0], 12))


# ------------------------------------------------------------------------------------------ observation
def test_frame_from_metadata_equals_env_policy_frame(runner):
    """State copied from LaloEnv into MjData -> frame/history from the metadata == the env's (1e-4)."""
    env = _make_env({"enabled": False})
    spec, plant = runner.spec, runner.plant
    m = plant.model
    d = mujoco.MjData(m)
    n, nj = env.num_envs, spec.num_joints
    builder = ObservationBuilder(spec, n, env.reference.phase0.double().numpy())

    def observe() -> np.ndarray:
        s = []
        for i in range(n):
            d.qpos[:] = env.sim.qpos[i].double().numpy()
            d.qvel[:] = env.sim.qvel[i].double().numpy()
            mujoco.mj_forward(m, d)
            s.append(plant.sample(d))  # imu_quat, imu_gyro sensors + joint pos/vel by metadata joint names
        s = np.stack(s)
        return builder.observe(s[:, :4], s[:, 4:7], s[:, 7:7 + nj], s[:, 7 + nj:], env.commands.command.numpy(),
                               env.commands.standing.numpy())

    assert spec.stand_phase == "zero"  # the stand and squat modes observe the phase as (0, 0)
    obs = env.get_observations()
    np.testing.assert_allclose(observe(), obs["history"].numpy(), atol=1e-4)
    env.set_command(torch.tensor(CMD))
    gen = torch.Generator().manual_seed(0)
    for _ in range(8):
        a = 0.5 * torch.randn(n, 12, generator=gen)
        a[0, 0] = 12.0  # beyond action_clip: the last-actions entry must be clipped as in the env
        z_acted = env.commands.command[:, 3].numpy().copy()  # the z_b* the policy saw (it may slew during the step)
        obs, _, dones, _ = env.step(a)
        assert not dones.any()
        builder.act(a.numpy())
        history = observe()
        np.testing.assert_allclose(builder.frame, obs["policy"].numpy(), atol=1e-4)
        np.testing.assert_allclose(history, obs["history"].numpy(), atol=1e-4)
        # PD targets from the metadata (offset table, scale, clip, default pose) == the env's
        targets = spec.joint_targets(a.numpy(), z_acted)
        np.testing.assert_allclose(targets, env.q_target.numpy(), atol=1e-4)
    # the state is not trivial (tilted, moving), so the comparison covered every block
    sl = spec.slices()
    f = builder.frame
    assert np.abs(f[:, sl["projected_gravity"]][:, :2]).max() > 1e-3
    assert np.abs(f[:, sl["ang_vel"]]).max() > 1e-2 and np.abs(f[:, sl["joint_vel"]]).max() > 1e-2


def test_offset_table_interpolation_matches_env_table(runner):
    """The 64 exported nodes, spline-interpolated, reproduce the env's q_off(z) (1e-3 mm-spaced Hermite)."""
    from lalo.kinematics.offset import HeightOffsetTable

    table = HeightOffsetTable.from_robot(dtype=torch.float64)
    z = np.linspace(*runner.spec.height_range, 2001)
    err = np.abs(runner.spec.table_offset(z) - table(torch.tensor(z)).numpy())
    assert err.max() < 2e-4  # measured 6.4e-5 rad at the straight-leg end (linear interpolation: 1.3e-3)
    assert err[z < 0.93].max() < 1e-5


def test_closed_loop_matches_warp_env_with_latency(policy_dir):
    """Same start, same latency (action 7 / observation 11 physics steps, neither a multiple of the
    decimation): the MuJoCo C observations track the Warp env's."""
    import lalo
    from lalo.paths import conf_dir

    none = yaml.safe_load((conf_dir() / "randomization" / "none.yaml").read_text())
    rnd = copy.deepcopy(none)
    rnd["action_latency"].update(range=[14.0, 14.0], enabled=True)
    rnd["obs_latency"].update(range=[22.0, 22.0], enabled=True)
    env = _make_env(rnd)
    assert env.randomizer.action_delay.tolist() == [7, 7] and env.randomizer.obs_delay.tolist() == [11, 11]
    env.set_command(torch.tensor(CMD))
    obs = env.reset()
    policy = lalo.load_exported_policy(policy_dir)
    r = Sim2SimRunner(policy_dir, latency_ms=14.0, obs_latency_ms=22.0, phase0=env.reference.phase0.double().numpy())
    steps = 30
    traj = r.run(CMD, steps * r.spec.policy_dt, num_episodes=2, record_observations=True,
                 initial_state=(env.sim.qpos.double().numpy(), env.sim.qvel.double().numpy()))
    frames = [obs["policy"].numpy()]
    for _ in range(steps - 1):
        obs, _, dones, _ = env.step(policy(obs["history"]))
        assert not dones.any()
        frames.append(obs["policy"].numpy())
    diff = np.abs(np.stack(frames, 1) - traj["observations"])
    assert diff[:, 0].max() < 1e-5
    assert diff.max() < 1e-3, f"MuJoCo C vs Warp observation gap {diff.max():.2e}"  # measured ~2e-5


# ------------------------------------------------------------------------------------------ loop timing
@pytest.mark.parametrize("latency_ms,steps", [(0.0, 0), (6.0, 3), (20.0, 10)])
def test_action_latency_lags_ctrl_by_physics_steps(runner, policy_dir, latency_ms, steps):
    r = Sim2SimRunner(policy_dir, latency_ms=latency_ms, obs_latency_ms=0.0, seed=1)
    assert r.action_delay == steps
    traj = r.run(CMD, 0.1, num_episodes=1, record_physics=True)
    ph = traj["physics"]
    ctrl, targets, dec = ph["ctrl"][0], ph["targets"][0], r.spec.decimation
    spec = r.spec
    initial = spec.default_pos.copy()
    initial[spec.leg_ids] = spec.table_offset(CMD[3])  # the standing pose the episode starts in
    for j in range(ctrl.shape[0]):
        if j < steps:
            np.testing.assert_array_equal(ctrl[j], initial)
        else:
            np.testing.assert_array_equal(ctrl[j], targets[(j - steps) // dec])
    # the standing pose is held until the first target arrives, and targets do change
    assert np.abs(np.diff(targets, axis=0)).max() > 0


@pytest.mark.parametrize("obs_ms,steps", [(0.0, 0), (8.0, 4), (20.0, 10)])
def test_observation_latency(policy_dir, obs_ms, steps):
    r = Sim2SimRunner(policy_dir, latency_ms=0.0, obs_latency_ms=obs_ms, seed=2)
    traj = r.run(CMD, 0.1, record_physics=True, record_observations=True)
    sl, dec = r.spec.slices(), r.spec.decimation
    qj = traj["physics"]["joint_pos"][0]
    for k in range(traj["observations"].shape[1]):
        src = max(k * dec - steps, 0)
        np.testing.assert_allclose(traj["observations"][0, k, sl["joint_pos"]], qj[src] - r.spec.default_pos, atol=1e-6)


def test_loop_rates(runner):
    calls = []

    def counting(h):
        calls.append(h.shape)
        return np.zeros((h.shape[0], 12))

    r = copy.copy(runner)
    r.policy_fn = counting
    traj = r.run(CMD, 0.2, num_episodes=2, record_physics=True)
    info = traj["info"]
    assert len(calls) == 20 and calls[0] == (2, runner.spec.input_dim)  # 100 Hz, batched over episodes
    assert info["policy_steps"] == [20, 20] and info["physics_steps"] == [100, 100]  # 500 Hz PD/physics
    assert info["policy_rate_hz"] == pytest.approx(100.0) and info["physics_rate_hz"] == pytest.approx(500.0)
    assert runner.plant.model.opt.timestep == pytest.approx(0.002)
    np.testing.assert_allclose(traj["physics"]["tick_time"], np.arange(20) * 0.01, atol=1e-9)
    np.testing.assert_allclose(info["sim_time_s"], [0.2, 0.2], atol=1e-9)
    np.testing.assert_allclose(traj["time"], (np.arange(20) + 1) * 0.01)


# ------------------------------------------------------------------------------------------ metrics
def test_metrics_finite(runner, policy_dir):
    traj = runner.run(CMD, 0.5, num_episodes=2)
    res = runner.metrics(traj)
    for k in ("survival_rate", "height_error", "lin_vel_error", "yaw_rate_error"):
        assert np.isfinite(res[k]), k
    assert 0.0 <= res["survival_rate"] <= 1.0 and res["episodes"] == 2
    assert np.isfinite(traj["foot_forces"][traj["valid"]]).all()
    # the plant itself: zero residuals (PD at q_off(z*)) stand, with latency, at a squat height
    stand = Sim2SimRunner(policy_dir, latency_ms=20.0, policy=_zero_policy)
    res = metrics(stand.run([0.0, 0.0, 0.0, 0.75], 1.0, num_episodes=1))
    assert res["survival_rate"] == 1.0 and res["height_error"] < 0.05


def test_command_schedule_segments(runner):
    traj = runner.run([(0.0, [0.0, 0.0, 0.0, 0.85]), (0.05, CMD)], 0.1)
    np.testing.assert_allclose(traj["command"][0, :5], [[0.0, 0.0, 0.0, 0.85]] * 5)
    np.testing.assert_allclose(traj["command"][0, 5:, :3], [CMD[:3]] * 5)  # velocities switch at once
    np.testing.assert_allclose(traj["command"][0, 5:, 3], 0.85 - 0.005 * np.arange(1, 6))  # z_b* slews at 0.5 m/s
    with pytest.raises(ValueError, match="height_range"):
        runner.run([0.0, 0.0, 0.0, 1.2], 0.05)


def test_termination_defaults_match_env():
    from lalo.env.config import TerminationConfig

    t, e = TerminationSpec(), TerminationConfig()
    assert (t.min_base_height, t.max_tilt) == (e.min_base_height, e.max_tilt)
    assert tuple(t.contact_sensors) == tuple(e.contact_sensors)


def test_deployment_loop_does_not_import_env_code(policy_dir):
    """The controller works from policy.json alone: no lalo.env (nor Warp) in a fresh process."""
    import subprocess
    import sys

    code = ("import sys; from lalo.eval.sim2sim import Sim2SimRunner; "
            f"Sim2SimRunner({policy_dir!r}).run([0.0, 0.0, 0.0, 0.85], 0.05); "
            "print(sorted(m for m in sys.modules if m.startswith(('lalo.env', 'lalo.sim', 'warp', 'mujoco_warp'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_missing_or_inconsistent_metadata_is_named(policy_dir):
    meta = json.loads(open(os.path.join(policy_dir, "policy.json")).read())
    DeploymentSpec.from_metadata(meta)
    bad = {k: v for k, v in meta.items() if k != "gait_cycle_time"}
    with pytest.raises(MetadataError, match="gait_cycle_time"):
        DeploymentSpec.from_metadata(bad)
    bad = copy.deepcopy(meta)
    bad["observation_layout"][3][1] = 26
    with pytest.raises(MetadataError, match="'joint_pos' has 26 entries"):
        DeploymentSpec.from_metadata(bad)
    bad = copy.deepcopy(meta)  # the named layouts (lalo.frames) must say what observation_layout says
    bad["frame_layouts"]["policy"][1], bad["frame_layouts"]["policy"][2] = meta["frame_layouts"]["policy"][2:0:-1]
    with pytest.raises(MetadataError, match="frame_layouts.policy .* disagrees with observation_layout"):
        DeploymentSpec.from_metadata(bad)


def test_reset_clearance_is_the_envs(runner):
    """The MuJoCo C loop starts the soles RESET_CLEARANCE above the floor, the one constant LaloEnv uses."""
    from lalo.env.env import LaloEnv
    from lalo.robot import RESET_CLEARANCE

    assert LaloEnv.RESET_CLEARANCE == RESET_CLEARANCE == 0.003
    d = runner._initial_data(np.array(CMD), 0.0)
    mujoco.mj_kinematics(runner.plant.model, d)
    soles = min(d.site_xpos[i][2] for i in runner.plant.foot_sites)
    assert soles == pytest.approx(RESET_CLEARANCE, abs=1e-12)


def test_policy_json_carries_the_armature_the_plant_must_have(policy_dir, tmp_path):
    """env.metadata() gives the PD convention and armature; a plant with another armature is refused."""
    import shutil

    from lalo.robot import load_robot

    meta = json.loads(open(os.path.join(policy_dir, "policy.json")).read())
    assert meta["armature"] == load_robot().armature.tolist() and "implicit damping" in meta["pd_convention"]
    bad_dir = tmp_path / "bad"
    shutil.copytree(policy_dir, bad_dir)
    meta["armature"][17] += 0.01
    (bad_dir / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(MetadataError, match="armature"):
        Sim2SimRunner(str(bad_dir))
    meta["armature"] = meta["armature"][:5]
    with pytest.raises(MetadataError, match="armature has"):
        DeploymentSpec.from_metadata(meta)


# ------------------------------------------------------------------------------------------ frames, CLI
def _gl_available() -> bool:
    from lalo.eval.sim2sim import make_renderer

    try:
        m = mujoco.MjModel.from_xml_string("<mujoco/>")
        make_renderer(m, 16, 16).close()
        return True
    except Exception:
        return False


def test_lalo_play_writes_json_frames_and_gif(policy_dir, tmp_path, capsys):
    if not _gl_available():
        pytest.skip("no OpenGL backend (set MUJOCO_GL=egl or osmesa)")
    from PIL import Image

    from lalo.cli.play import main

    out = tmp_path / "play"
    rc = main([policy_dir, "--command", *map(str, CMD), "--duration", "0.3", "--episodes", "2", "--out", str(out),
               "--gif", "--fps", "25", "--width", "160", "--height", "120"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "survival rate" in text and "yaw rate error" in text
    res = json.loads((out / "metrics.json").read_text())
    assert res["episodes"] == 2 and np.isfinite(res["height_error"])
    traj = json.loads((out / "trajectory.json").read_text())
    assert len(traj["time"]) == 30 and len(traj["base_height"]) == 2
    pngs = sorted((out / "frames").glob("frame_*.png"))
    n_expected = 1 + 30 // 4 if not res["per_episode"][0]["fell"] else None
    assert pngs and (n_expected is None or len(pngs) == n_expected)
    assert Image.open(pngs[0]).size == (160, 120)
    gif = Image.open(out / "play.gif")
    assert gif.n_frames == len(pngs)


def test_commanded_height_slews_at_the_trained_rate(policy_dir):
    """policy.json's command.height_rate (the env's commands.height_rate) is applied by the deployment loop."""
    spec = DeploymentSpec.from_metadata(json.loads(open(os.path.join(policy_dir, "policy.json")).read()))
    assert spec.height_rate == pytest.approx(0.5)
    r = Sim2SimRunner(policy_dir, latency_ms=0.0, seed=0, policy=_zero_policy)
    traj = r.run([(0.0, [0.0, 0.0, 0.0, 0.85]), (0.1, [0.0, 0.0, 0.0, 0.75])], 0.4)
    z = traj["command"][0, :, 3]
    valid = traj["valid"][0]
    dz = np.diff(z[valid])
    assert np.all(dz <= 1e-9) and np.all(dz >= -0.5 * spec.policy_dt - 1e-9)  # down at <= 0.5 m/s
    assert z[valid][0] == pytest.approx(0.85) and z[valid][-1] == pytest.approx(0.75)
    assert np.sum(np.abs(dz) > 1e-9) == 20  # 0.1 m at 0.5 m/s: 20 policy steps in transit
    meta = json.load(open(os.path.join(policy_dir, "policy.json")))
    meta["command"]["height_rate"] = None  # an export trained with steps: the loop steps too
    assert DeploymentSpec.from_metadata(meta).height_rate is None
    meta["command"]["height_rate"] = -1.0
    with pytest.raises(MetadataError, match="height_rate"):
        DeploymentSpec.from_metadata(meta)


def test_lalo_play_default_runs_the_shipped_policy(tmp_path, capsys):
    from lalo.cli.play import main
    from lalo.policies import default_policy

    out = tmp_path / "play"
    assert main(["default", "--duration", "0.2", "--no-frames", "--out", str(out)]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["config"]["policy_dir"] == str(default_policy())
