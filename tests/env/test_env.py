"""LaloEnv end to end on Warp's CPU device: observation groups, actions, latency, terminations,
resets, NaN recovery, commands, curriculum and the external upper-body interface."""
from __future__ import annotations

import pytest
import torch

import lalo
from lalo.env.config import EnvConfigError, env_config_from_dict
from lalo.env.observations import POLICY_DIM, ActionDelay, ProprioceptionDelay
from lalo.frames import POLICY_LAYOUT

N = 4


@pytest.fixture(scope="module")
def env():
    return lalo.make_env(sim={"num_worlds": N, "device": "cpu"}, seed=3)


def test_observation_groups(env):
    obs = env.get_observations()
    assert obs["policy"].shape == (N, 78) == (N, POLICY_DIM)
    assert obs["history"].shape == (N, 6 * 78)
    assert torch.equal(obs["history"][:, -78:], obs["policy"])
    assert obs["est_target"].shape == (N, 4)
    assert obs["critic"].shape[1] > 78 + 4 and obs["successor"].shape == obs["critic"].shape
    # est_target = true base velocity (3) and true base height (1)
    h = env.frames["critic"].index("height")
    assert torch.allclose(obs["est_target"][:, env.frames["est_target"].index("height")], obs["critic"][:, h])
    assert (obs["est_target"][:, 3] > 0.5).all()


def test_step_rewards_and_logs(env):
    log = {}
    for _ in range(env.LOG_INTERVAL_STEPS):  # the log is filled every LOG_INTERVAL_STEPS steps
        obs, rew, dones, extras = env.step(torch.zeros(N, 12))
        log = extras["log"] or log
    assert rew.shape == (N,) and torch.isfinite(rew).all()
    assert dones.dtype == torch.bool and extras["time_outs"].shape == (N,)
    for term in env.rewards.active_terms:
        assert f"Episode_Reward/{term}" in log
    assert "Curriculum/rho" in log and "Sim/nonfinite_resets_total" in log
    # command in the observation, phase features on the unit circle
    assert torch.allclose(obs["policy"][:, POLICY_LAYOUT.slice("command")], env.commands.command)
    assert torch.allclose(obs["policy"][:, POLICY_LAYOUT.slice("phase")].norm(dim=1), torch.ones(N), atol=1e-5)


def test_direction_ratios_log_a_standing_robot_as_zero():
    """Metrics/speed_ratio_*: zero actions hold the stand pose, so under forward, backward and sideways commands
    the robot goes ~0 of the commanded velocity; a direction no world has keeps its last value."""
    env = lalo.make_env(sim={"num_worlds": N, "device": "cpu"}, seed=5)  # its commands stay held: not the shared env
    cmd = torch.tensor([[0.6, 0.0, 0.0, 0.85], [-0.5, 0.0, 0.0, 0.85], [0.0, 0.4, 0.0, 0.85], [0.0, 0.0, 0.0, 0.85]])
    for _ in range(env.LOG_INTERVAL_STEPS):
        env.set_command(cmd)
        _, _, _, extras = env.step(torch.zeros(N, 12))
        log = extras["log"] or {}
    for d in ("forward", "backward", "sideways"):
        assert abs(float(log[f"Metrics/speed_ratio_{d}"])) < 0.2, d
    assert float(log["Metrics/yaw_ratio_turn"]) == 0.0  # no world turned in place yet: the initial value held
    held = env._dir_held.clone()
    env.set_command(torch.tensor([0.0, 0.0, 0.0, 0.85]).repeat(N, 1))
    env.step(torch.zeros(N, 12))
    assert torch.equal(env._dir_held, held)  # every world still: nothing to update


def test_ik_offset_is_the_pd_target_for_zero_action(env):
    env.step(torch.zeros(N, 12))
    q_off = env.offsets(env.commands.command[:, 3])
    assert torch.allclose(env.q_target[:, :12], q_off, atol=1e-6)
    a = torch.full((N, 12), 0.4)
    env.step(a)
    assert torch.allclose(env.q_target[:, :12], env.offsets(env.commands.command[:, 3]) + env.cfg.actions.scale * a, atol=1e-6)


def test_fixed_offset_variant():
    e = lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, actions={"offset": "fixed"})
    e.step(torch.zeros(2, 12))
    assert torch.allclose(e.q_target[:, :12], e.default_pos[:12].expand(2, -1))


def test_action_delay_resolves_physics_steps():
    d = ActionDelay(num_envs=3, nu=1, decimation=5, max_delay=25, device=torch.device("cpu"))
    d.fill(torch.ones(3, dtype=torch.bool), torch.zeros(3, 1))
    d.push(torch.ones(3, 1))          # step t: new target 1 (old one 0)
    ctrl = d.substep_targets(torch.tensor([0, 2, 5]))[:, :, 0]  # [5 substeps, 3 worlds]
    assert ctrl[:, 0].tolist() == [1, 1, 1, 1, 1]   # no delay
    assert ctrl[:, 1].tolist() == [0, 0, 1, 1, 1]   # 2 physics steps = 4 ms
    assert ctrl[:, 2].tolist() == [0, 0, 0, 0, 0]   # 5 physics steps = one policy step
    d.push(2 * torch.ones(3, 1))
    assert d.substep_targets(torch.tensor([0, 2, 5]))[:, 2, 0].tolist() == [1, 1, 1, 1, 1]


def test_observation_delay_reads_older_samples():
    p = ProprioceptionDelay(num_envs=2, dim=1, max_delay=30, device=torch.device("cpu"))
    p.push(torch.arange(5.0).view(5, 1, 1).expand(5, 2, 1))
    p.push(torch.arange(5.0, 10.0).view(5, 1, 1).expand(5, 2, 1))
    assert p.read(torch.tensor([0, 7]))[:, 0].tolist() == [9.0, 2.0]


def test_latency_changes_the_applied_control(env):
    env.randomizer.action_delay.fill_(10)   # 20 ms
    env.step(torch.zeros(N, 12))
    env.step(torch.ones(N, 12))
    # 10 physics steps = 2 policy steps back: all substeps still apply the target from before the ones
    assert not torch.allclose(env.sim.ctrl_substeps[:, :, :12], env.q_target[:, :12].expand(5, -1, -1))
    env.randomizer.action_delay.fill_(0)
    env.step(torch.ones(N, 12))
    assert torch.allclose(env.sim.ctrl_substeps[-1, :, :12], (env.q_target + env.randomizer.joint_pos_offset)[:, :12])


def test_fall_terminates_and_resets(env):
    q = env.sim.qpos.clone()
    q[0, 3:7] = torch.tensor([0.7071, 0.7071, 0.0, 0.0])  # rolled over by 90 degrees
    env.sim.qpos.copy_(q)
    obs, rew, dones, extras = env.step(torch.zeros(N, 12))
    assert dones[0] and not extras["time_outs"][0]
    assert env.termination_reason[0] == env.FALL
    assert env.episode_length_buf[0] == 0
    assert env.sim.qpos[0, 2] > 0.5       # reset to a standing pose
    # the successor observation was taken before the reset (the fallen state): gravity sideways
    g = [env.frames["critic"].index("projected_gravity", i) for i in (0, 1)]  # its x, y components
    assert obs["successor"][0, g].norm() > 0.8 > obs["critic"][0, g].norm()


def test_nan_state_is_counted_and_reset(env):
    before = int(env.nonfinite_count)
    v = env.sim.qvel.clone()
    v[1, 10] = float("nan")
    env.sim.qvel.copy_(v)
    obs, rew, dones, _ = env.step(torch.zeros(N, 12))
    assert int(env.nonfinite_count) >= before + 1
    assert dones[1] and torch.isfinite(rew).all()
    assert env.termination_reason[1] == env.NUMERICAL
    assert torch.isfinite(env.sim.qvel).all() and torch.isfinite(obs["policy"]).all()


def test_time_out():
    e = lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, terminations={"episode_length_s": 0.05})
    outs = [e.step(torch.zeros(2, 12))[3]["time_outs"] for _ in range(5)]
    assert outs[-1].all() and not outs[0].any()


def test_commands_and_height_range(env):
    c = env.commands.command
    assert ((c[:, 3] >= 0.6) & (c[:, 3] <= 0.93)).all()
    env.set_command(torch.tensor([0.5, 0.0, 0.0, 0.85]))
    assert torch.allclose(env.commands.command[:, :3], torch.tensor([0.5, 0.0, 0.0]).expand(N, 3))  # at once
    dz = 0.5 * env.dt  # commands.height_rate: z_b* slews to the new height
    for _ in range(int(0.35 / dz) + 1):
        before = env.commands.command[:, 3].clone()
        _, _, dones, _ = env.step(torch.zeros(N, 12))
        moved = (env.commands.command[:, 3] - before).abs()
        assert ((moved <= dz + 1e-6) | dones).all()  # a reset snaps z_b* to the commanded height
    assert torch.allclose(env.commands.command, torch.tensor([0.5, 0.0, 0.0, 0.85]).expand(N, 4))
    with pytest.raises(ValueError, match="feasible"):
        env.set_command(torch.tensor([0.0, 0.0, 0.0, 0.30]))
    env.commands.release()


def test_height_command_slews_and_resets_snap():
    from lalo.env.commands import CommandSampler
    from lalo.env.config import CommandConfig

    g = torch.Generator().manual_seed(0)
    cs = CommandSampler(CommandConfig(mode_probs={"squat": 1.0}), 64, 0.01, torch.device("cpu"), g, (0.55, 0.97))
    every = torch.ones(64, dtype=torch.bool)
    cs.resample(every, snap=every)
    assert torch.equal(cs.command[:, 3], cs.height_target)  # a reset starts at the commanded height
    start = cs.command[:, 3].clone()
    cs.resample(every)  # a timer resample: new targets, z_b* follows at 0.5 m/s
    assert torch.equal(cs.command[:, 3], start)
    for k in range(1, 80):
        cs.tick()
        dist = (cs.height_target - start).abs()
        expect = start + torch.sign(cs.height_target - start) * torch.minimum(dist, torch.tensor(0.005 * k))
        torch.testing.assert_close(cs.command[:, 3], expect, atol=1e-5, rtol=0)
    assert torch.allclose(cs.command[:, 3], cs.height_target)
    steps = CommandSampler(CommandConfig(mode_probs={"squat": 1.0}, height_rate=None), 64, 0.01, torch.device("cpu"), g,
                           (0.55, 0.97))
    steps.resample(every)
    assert torch.equal(steps.command[:, 3], steps.height_target)  # height_rate null: steps as sampled


def test_bad_height_rate_is_named():
    with pytest.raises(Exception, match="height_rate"):
        lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, commands={"height_rate": -1.0})


def test_upper_body_curriculum_intensity():
    from lalo.env.config import UpperBodyCurriculumConfig
    from lalo.env.curriculum import UpperBodyTargets

    g = torch.Generator().manual_seed(0)
    lo, hi, q0 = -torch.ones(15), torch.ones(15), torch.zeros(15)
    ub = UpperBodyTargets(UpperBodyCurriculumConfig(), q0, lo, hi, 512, 0.01, g)
    small = ub._sample_goal().abs().mean()
    ub.rho.fill_(1.0)
    large = ub._sample_goal().abs().mean()
    assert small < 0.05 < 0.2 < large < 1.0
    ub.rho.fill_(0.0)
    ub.update_rho(torch.tensor(0.9), torch.tensor(True))
    assert float(ub.rho) == pytest.approx(0.05)
    ub.update_rho(torch.tensor(0.5), torch.tensor(True))
    assert float(ub.rho) == pytest.approx(0.05)


def test_curriculum_statistic_counts_early_falls_against_rho():
    """HOMIE normalises the finished episodes' tracking sum by a full-length episode: perfect
    tracking until a fall half-way gives 0.5, below the 0.8 success ratio (rho stays)."""
    from lalo.env.curriculum import tracking_success_ratio

    w, steps = 0.01, 2000  # per-step maximum (weight x dt), 20 s episodes at 100 Hz
    full = tracking_success_ratio(torch.tensor(w * steps), steps, w)
    half = tracking_success_ratio(torch.tensor(w * steps / 2), steps, w)
    assert float(full) == pytest.approx(1.0) and float(half) == pytest.approx(0.5)
    env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, terminations={"episode_length_s": 0.08},
                        randomization={"enabled": False}, seed=1)
    for _ in range(3 * env.LOG_INTERVAL_STEPS):  # zero actions and commands: episodes time out, ratio -> ~1
        env.step(torch.zeros(4, 12))
    assert 0.0 < float(env._rho_ratio) <= 1.0 + 1e-5


def test_randomization_level_in_the_env_state_and_logs():
    """The env's randomization curriculum: level in the checkpoint state, the log, and multi-GPU averaging;
    lalo-eval's env config turns it off (level 1, the full Table III)."""
    from lalo.cli.eval import EvalOptions, Source, env_config

    env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, seed=2)  # conf/randomization/lalo.yaml: on, l = 0
    assert bool((env.randomizer.level == 0.0).all()) and env._level_update_on
    assert not any(t is env.randomizer.level for t in env.curriculum_tensors())  # per rank, not averaged
    env.randomizer.level.fill_(0.4)
    state = env.get_state_dict()
    assert state["randomization"]["level"] == pytest.approx(0.4)
    fresh = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, seed=2)
    fresh.load_state_dict(state)
    assert torch.allclose(fresh.randomizer.level, torch.full((4,), 0.4))
    log = {}
    for _ in range(env.LOG_INTERVAL_STEPS):
        log = env.step(torch.zeros(4, 12))[3]["log"] or log
    assert float(log["Curriculum/randomization_level"]) == pytest.approx(0.4)
    cfg = env_config(Source(path="x", kind="exported", policy_path="x", run_dir=None, metadata={}), EvalOptions(num_envs=2), 0, "cpu", "default")
    assert cfg["randomization"]["curriculum"]["enabled"] is False
    assert bool((lalo.make_env(cfg).randomizer.level == 1.0).all())


def test_external_upper_body_targets():
    e = lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, upper_body_curriculum={"mode": "external"},
                      randomization={"enabled": False})
    carry = torch.tensor(e.robot.pose("carry"), dtype=torch.float32)[e.upper_ids]
    e.set_upper_body_targets(carry)
    e.step(torch.zeros(2, 12))
    assert torch.allclose(e.sim.ctrl_substeps[-1, :, e.upper_ids], carry.expand(2, -1), atol=1e-6)
    with pytest.raises(RuntimeError, match="external"):
        lalo.make_env(sim={"num_worlds": 1, "device": "cpu"}).set_upper_body_targets(carry)


@pytest.mark.parametrize("override, message", [
    ({"commands": {"lin_vel_x": [1.0, -1.0]}}, "lin_vel_x"),
    ({"actions": {"offst": "ik"}}, "offset"),
    ({"actions": {"offset": "learned"}}, "offset"),
    ({"comands": {}}, "commands"),
    ({"commands": {"mode_probs": {"run": 1.0}}}, "run"),
])
def test_bad_config_is_named(override, message):
    with pytest.raises(EnvConfigError, match=message):
        env_config_from_dict(override)


def test_overflow_is_counted_once_and_cleared_by_the_reset(env):
    before = int(env.overflow_count)
    env.sim.overflow[0] = 1   # a dropped-contact overflow in world 0
    _, rew, dones, _ = env.step(torch.zeros(N, 12))
    assert dones[0] and int(env.overflow_count) == before + 1 and rew[0] == 0
    _, _, dones, _ = env.step(torch.zeros(N, 12))
    assert int(env.overflow_count) == before + 1, "overflow bits must be cleared on reset"


def test_critic_frame_of_a_fresh_reset_is_the_reset_pose():
    """Right after a reset the sensors still hold the pre-reset state: the critic/estimator frame
    must give the reset pose's height (the commanded z_b*) and no foot contact instead."""
    env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, terminations={"episode_length_s": 0.05})
    lay = env.frames["critic"]
    h, feet = lay.index("height"), slice(lay.slice("foot_contact").start, lay.slice("foot_force").stop)
    for _ in range(3):
        env.step(torch.zeros(4, 12))
    obs = env.get_observations()
    assert (obs["critic"][:, feet] > 0).any(), "feet should be loaded while standing"
    for _ in range(2):
        obs, _, dones, _ = env.step(torch.zeros(4, 12))  # step 5 times out every world
    assert dones.all()
    critic = obs["critic"]
    torch.testing.assert_close(critic[:, h], env.commands.command[:, 3], atol=1e-5, rtol=0)
    assert torch.all(critic[:, feet] == 0)
    # the estimator's label of the frame is the same (est_target = [v_b, z_b])
    torch.testing.assert_close(obs["est_target"][:, env.frames["est_target"].index("height")],
                               env.commands.command[:, 3], atol=1e-5, rtol=0)


def test_randomization_levels_follow_each_worlds_episodes():
    """Full episodes that track the command raise a world's level; falls lower it (conf/randomization/lalo.yaml:
    level_step 0.25). Standing still under a zero command tracks it."""
    env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, seed=3, terminations={"episode_length_s": 0.2})
    steps = env.max_episode_length
    cmd = torch.tensor([[0.0, 0.0, 0.0, 0.891]]).repeat(4, 1)
    for _ in range(3 * steps):
        env.set_command(cmd)
        env.step(torch.zeros(4, 12))
    assert torch.allclose(env.randomizer.level, torch.full((4,), 0.75))
    falling = lalo.make_env(sim={"num_worlds": 4, "device": "cpu"}, seed=3,
                            terminations={"episode_length_s": 0.2, "min_base_height": 2.0})  # every step is a fall
    falling.randomizer.level.fill_(0.5)
    falling.step(torch.zeros(4, 12))
    assert torch.allclose(falling.randomizer.level, torch.full((4,), 0.25))
