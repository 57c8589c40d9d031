"""The box task's motions in the upper-body curriculum (lalo.env.task_motions, issue #18 item 5), on the CPU:
the motion table against the task's own planner, the targets' limits and smoothness, the command it gives,
the box load on the paddles exactly while a motion holds the box, and the env's step under the CUDA-graph
contract with it."""
from __future__ import annotations

import copy
import dataclasses

import mujoco
import numpy as np
import pytest
import torch

import lalo
from lalo.env.config import EnvConfigError, TaskMotionConfig, env_config_from_dict
from lalo.env.randomization import load_config
from lalo.env.step_graph import forbid_host_sync, python_state, tensor_addresses
from lalo.env.task_motions import TaskMotions, _sample, build_motion_table
from lalo.robot import load_robot

# a small catalogue: a pallet box and a rack box, both carries (waist to the left / right table, walk)
# blend_s 0.2 s: short blends, so the joint-speed bound of the blend decides their length
MOTIONS = {"probability": 1.0, "pick_heights": [0.65, 0.95], "place_heights": [0.93, 0.80], "blend_s": 0.2}
DT, HEIGHT_RATE = 0.01, 0.5


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def table(robot):
    return build_motion_table(robot, TaskMotionConfig(**MOTIONS), DT, HEIGHT_RATE)


def _box_env(**kw):
    rand = load_config()
    rand["carried_box"] = {"enabled": True, "fraction": 0.5, "mass": [2.0, 10.0]}
    return lalo.make_env(sim={"num_worlds": 6, "device": "cpu"}, seed=2, randomization=rand,
                         upper_body_curriculum={"task_motion": MOTIONS}, **kw)


# ---------------------------------------------------------------------------------------------- the table ----
def test_the_table_reproduces_the_task_planners_poses(robot, table):
    """Every waypoint of every motion is the pose lalo.task's ArmPlanner gives for that box (a fresh planner),
    reached exactly at its mark; the reach happens while squatting at the phase machine's height for the box."""
    from lalo.task.manipulation import ArmPlanner
    from lalo.task.phases import MachineConfig

    planner, mc = ArmPlanner(robot), MachineConfig()
    assert len(table.clips) == 6 and not table.refused
    for c in table.clips:
        pick = planner.plan_pick(c.pick_box, mc.nominal_mass, q_now=planner.ready)
        place = planner.plan_place(c.place_box, pick, mc.nominal_mass, q_now=pick.carry)
        expected = {"pregrasp": pick.pregrasp, "grasp": pick.grasp, "lift": pick.lift, "carry": pick.carry,
                    "preplace": place.preplace, "place": place.place, "release": place.release,
                    "clear": place.clear, "ready": planner.ready}
        if pick.approach is not None:
            expected["approach"] = pick.approach
        assert set(c.marks) == set(expected), c.name
        for name, q in expected.items():
            err = np.abs(c.q[c.marks[name]] - q).max()
            assert err < 1e-3, f"{c.name}: {name} off the planner's pose by {err:.2e} rad"
        # the squat: z_b* at the machine's height for this box, held (slew + settle) before the arms leave ready
        z_pick = float(np.clip(c.pick_height - mc.box_above_pelvis, mc.min_height, mc.max_height))
        assert c.z[c.marks["grasp"]] == pytest.approx(z_pick) and c.override[c.marks["grasp"]]
        assert c.pick_box[2, 3] == pytest.approx(c.pick_height - z_pick)  # the box, seen from the squatting pelvis
        moves = np.flatnonzero(np.abs(c.q - c.q[0]).max(axis=1) > 1e-9)[0]
        settle = int(round(mc.settle_time / DT))
        assert np.all(c.z[moves - settle:moves] == c.z[c.marks["grasp"]]), c.name
        assert np.all(c.override[moves - settle:moves]), c.name


def test_the_table_samples_the_task_trajectory(robot):
    """The clips are the phase machine's JointTrajectory sampled at the policy rate (one vectorised call)."""
    from lalo.task.manipulation import JointTrajectory

    ids = robot.ids("upper_body")
    rng = np.random.default_rng(0)
    traj = JointTrajectory(robot.default_pos[ids], robot.velocity_limit[ids], speed_fraction=0.25)
    lo, hi = robot.joint_range[ids].T
    for t in (0.3, 1.0, 1.0, 4.2):
        traj.go_to(t, lo + (hi - lo) * rng.uniform(0.3, 0.7, len(ids)))
    ts = np.arange(0.0, traj.t_end + 0.5, DT)
    assert np.abs(_sample(traj, ts) - np.stack([traj.sample(t) for t in ts])).max() < 1e-12


def test_the_box_is_held_from_the_lift_to_the_place(table):
    for c in table.clips:
        k = np.arange(c.length)
        a, b = c.held
        assert np.array_equal(c.load > 0, (k >= a) & (k < b)), c.name
        assert c.marks["grasp"] < a <= c.marks["lift"] and b == c.marks["place"]  # after the grasp, put down
        assert np.all(c.load[c.marks["lift"]:c.marks["preplace"]] == 1.0)         # all of it while carrying
        assert a < c.entries[1] < b  # the second entry holds the box
        assert np.all(np.abs(c.gravity_kg[a:b]).max(axis=1) > 0)  # the targets lead the pose by its weight


# ------------------------------------------------------------------------------------------ in the step ----
@pytest.fixture(scope="module")
def played():
    """The upper-body, command and load path of the env's step (without physics: targets, commands and loads do
    not depend on it) for 3000 steps at rho = 1, recorded per step: ``q`` and ``active`` as the step plays them,
    the rest after the step's advance (``next``: who is in a motion in the coming step)."""
    env = _box_env()
    ub, tm, cmd, R = env.upper_body, env.task_motions, env.commands, env.randomizer
    ub.rho.fill_(1.0)  # the random targets at their widest: the blends into the motions are the largest
    hands = torch.tensor([mujoco.mj_name2id(env.sim.mjm, mujoco.mjtObj.mjOBJ_BODY, b) for b in env.robot.hand_bodies])
    rec = {k: [] for k in ("q", "active", "next", "clip", "step", "entry", "load", "mass", "subtree", "cmd", "mode",
                           "height_target", "over")}
    for _ in range(3000):
        rec["q"].append(ub.step().clone())
        rec["active"].append(tm.active.clone())
        cmd.tick()
        ub.advance_task_motions()
        rec["next"].append(tm.active.clone())  # after advance: the state of the coming step
        for k in ("clip", "step", "entry", "load"):
            rec[k].append(getattr(tm, k).clone())
        rec["mass"].append(R._fields["body_mass"][:, hands].clone())
        rec["subtree"].append(env.sim.model_field("body_subtreemass").clone())
        rec["cmd"].append(cmd.command.clone())
        rec["mode"].append(cmd.mode.clone())
        rec["height_target"].append(cmd.height_target.clone())
        rec["over"].append(tm.overriding.clone())
    return env, {k: torch.stack(v) for k, v in rec.items()}


def test_motions_start_from_both_entries_and_end(played):
    env, r = played
    starts = r["active"][1:] & ~r["active"][:-1]
    assert int(starts.sum()) >= env.num_envs
    entry = r["entry"][:-1][starts]
    assert (entry == 0).any() and (entry > 0).any()
    assert (r["active"][:-1] & ~r["active"][1:]).any(), "no motion ran to its end"


def test_targets_stay_within_the_joint_limits_and_move_smoothly(played):
    env, r = played
    ids = env.upper_ids
    lo, hi, vmax = env.joint_lower[ids], env.joint_upper[ids], torch.as_tensor(env.robot.velocity_limit)[ids].float()
    q = r["q"]
    assert bool(((q >= lo - 1e-6) & (q <= hi + 1e-6)).all())
    in_motion = r["active"][1:]  # steps played from a motion (their first one continues the previous targets)
    dq = (q[1:] - q[:-1]).abs()
    worst = (dq / (vmax * env.dt))[in_motion].max()
    assert worst <= 1.0, f"a motion moves a joint at {float(worst):.2f} x its velocity limit"
    # the motions move (not a frozen pose) and reach far from the random targets' default
    assert float(dq[in_motion].max()) > 1e-3


def test_the_box_load_is_on_the_hands_exactly_while_the_motion_holds_it(played, table):
    env, r = played
    R, t = env.randomizer, env.task_motions.table
    load, active = r["load"], r["next"]
    clip, step, entry = r["clip"], r["step"], r["entry"]
    a = torch.tensor([c.held[0] for c in t.clips])[clip]
    b = torch.tensor([c.held[1] for c in t.clips])[clip]
    holds = active & (step >= a) & (step < b)
    assert bool((load[~active] == 0).all())
    assert bool(((load > 0) == (holds & (step > entry))).all())  # the entry step of a start-while-held blends in
    assert bool(holds.any()) and bool((load == 1).any())
    # the paddles: nominal + Hand Mass Offset + half the box times the share held, every step
    m_hand = torch.as_tensor(env.sim.mjm.body_mass[[mujoco.mj_name2id(env.sim.mjm, mujoco.mjtObj.mjOBJ_BODY, h)
                                                   for h in env.robot.hand_bodies]], dtype=torch.float32)
    want = m_hand + R.hand_mass_offset + 0.5 * (R.box_mass * load).unsqueeze(-1)
    assert torch.allclose(r["mass"], want, atol=1e-5)
    assert bool((R.box_mass > 0).any() & (R.box_mass == 0).any())
    # body_subtreemass as MuJoCo's set_const gives it for the world's masses (at the end of the run)
    m = copy.copy(env.sim.mjm)
    d = mujoco.MjData(m)
    for w in range(env.num_envs):
        m.body_mass[:] = R._fields["body_mass"][w].double().numpy()
        mujoco.mj_setConst(m, d)
        assert np.allclose(r["subtree"][-1, w].numpy(), m.body_subtreemass, atol=1e-4)
    # the critic sees the hands' extra mass now held
    cols = [env.randomizer.privileged_names.index(f"hand_mass_offset_{s}") for s in ("left", "right")]
    assert torch.allclose(R.privileged_raw()[:, cols], R.hand_mass_offset + 0.5 * (R.box_mass * load[-1]).unsqueeze(1))


def test_the_motion_commands_the_stops_and_squats(played):
    """While a motion overrides the command: zero velocity in the squat mode, z_b* slewing to the motion's height;
    the free stretches (the walks to the box and with it) keep the sampler's commands."""
    env, r = played
    t = env.task_motions.table
    over = r["over"]
    i = r["clip"] * t.steps + r["step"].clamp(max=t.steps - 1)
    assert bool(over.any()) and bool((r["next"] & ~over).any())
    assert bool((r["cmd"][..., :3][over] == 0).all()) and bool((r["mode"][over] == 2).all())
    assert torch.allclose(r["height_target"][over], t.z[i][over])
    assert bool((over == (r["next"] & t.override[i])).all())
    z = r["cmd"][..., 3]
    assert float((z[1:] - z[:-1]).abs().max()) <= HEIGHT_RATE * env.dt + 1e-6  # the env's slew, no jumps
    lo, hi = env.offsets.z_min, env.offsets.z_max
    assert bool(((z >= lo) & (z <= hi)).all())


def test_the_env_steps_with_task_motions_under_the_graph_contract():
    """Resets every 5 steps (a motion starts right after each), log steps, a box on the hands: no host sync, no
    tensor rebound, no Python state changed by the captured step functions, finite observations."""
    env = _box_env(terminations={"episode_length_s": 0.05})
    gen = torch.Generator().manual_seed(0)
    for _ in range(env.GRAPH_WARMUP_STEPS):
        env.step(torch.zeros(env.num_envs, 12))
    before = {k: v for k, v in tensor_addresses(env).items() if not k.startswith("env.extras")}
    active, logs = [], {}
    with forbid_host_sync():
        for _ in range(3 * env.LOG_INTERVAL_STEPS):
            obs, rew, dones, extras = env.step(0.3 * torch.randn(env.num_envs, 12, generator=gen))
            active.append(env.task_motions.active.clone())
            logs.update(extras["log"])
    after = {k: v for k, v in tensor_addresses(env).items() if not k.startswith("env.extras")}
    assert before == after
    assert torch.stack(active).any() and all(torch.isfinite(v).all() for v in obs.values())
    assert {"Curriculum/task_motion_fraction", "Curriculum/box_held_fraction", "randomization/box_held_kg"} <= set(logs)
    for with_log in (False, True):
        state = python_state(env)
        env._action_in.copy_(torch.zeros(env.num_envs, 12))
        env._pre_physics()
        env.sim.step()
        env._post_physics(with_log)
        assert python_state(env) == state


# ------------------------------------------------------------------------------------------ configuration ----
def test_the_default_recipe_trains_with_the_task_and_omni_and_paper_do_not():
    from lalo.learning.launch import compose_train_config, env_config

    default = compose_train_config([])
    assert default.recipe.name == "omni_task"
    task = env_config(default)
    tm = task["upper_body_curriculum"]["task_motion"]
    assert tm["probability"] > 0 and set(tm["carries"]) == {"waist", "walk"}
    box = task["randomization"]["carried_box"]
    assert box["enabled"] and box["mass"][1] >= 10.0  # the 10 kg
    env_config_from_dict(task)  # a valid env config
    omni_cfg = compose_train_config(["recipe=omni"])
    omni = env_config(omni_cfg)
    # omni_task is omni + the task: only the task motions and the carried box differ
    assert default.agent == omni_cfg.agent
    assert {k: v for k, v in task.items() if k not in ("upper_body_curriculum", "randomization")} == \
        {k: v for k, v in omni.items() if k not in ("upper_body_curriculum", "randomization")}
    for key, part in (("upper_body_curriculum", "task_motion"), ("randomization", "carried_box")):
        assert {k: v for k, v in task[key].items() if k != part} == {k: v for k, v in omni[key].items() if k != part}
    for other in (omni, env_config(compose_train_config(["recipe=paper"]))):
        assert other["upper_body_curriculum"]["task_motion"]["probability"] == 0.0
        assert not other["randomization"]["carried_box"]["enabled"]


def test_task_motion_overrides_are_typed_at_composition_and_checked_by_name():
    from hydra.errors import ConfigCompositionException

    from lalo.learning.launch import compose_train_config, env_config

    cfg = compose_train_config(["env.upper_body_curriculum.task_motion.probability=0.1",
                                "env.upper_body_curriculum.task_motion.carries=[walk]"])
    tm = env_config_from_dict(env_config(cfg)).upper_body_curriculum.task_motion
    assert tm.probability == 0.1 and tm.carries == ("walk",) and tm.min_rho == 0.3  # the recipe's min_rho stays
    with pytest.raises(ConfigCompositionException, match=r"env\.curriculum\.task_motion\.probability"):
        compose_train_config(["env.curriculum.task_motion.probability=0.1"])  # the key before the rename
    out_of_range = env_config(compose_train_config(["env.upper_body_curriculum.task_motion.probability=2.0"]))
    with pytest.raises(EnvConfigError, match=r"upper_body_curriculum\.task_motion\.probability must lie in"):
        env_config_from_dict(out_of_range)


def test_task_motions_are_off_outside_the_curriculum_mode():
    for mode, p in (("external", 1.0), ("default", 1.0), ("curriculum", 0.0)):
        cfg = env_config_from_dict(upper_body_curriculum={"mode": mode, "task_motion": {"probability": p}})
        assert TaskMotions.create(cfg, None, None, None, DT, None, (0.6, 0.93)) is None


@pytest.mark.parametrize("bad, match", [({"probability": 1.5}, "task_motion.probability"),
                                        ({"carries": ["crawl"]}, "task_motion.carries"),
                                        ({"pick_heights": [3.0]}, "task_motion.pick_heights"),
                                        ({"pick_offset": [0.0, 0.0]}, "task_motion.pick_offset"),
                                        ({"speed_scale": 0.0}, "task_motion.speed_scale"),
                                        ({"probabilty": 0.1}, "did you mean")])
def test_bad_task_motion_config_is_named(bad, match):
    with pytest.raises(EnvConfigError, match=match):
        env_config_from_dict(upper_body_curriculum={"task_motion": bad})


def test_motions_the_arms_cannot_do_are_refused_by_name(robot):
    cfg = dataclasses.replace(TaskMotionConfig(**MOTIONS), pick_heights=(0.95,), carries=("walk",), nominal_mass=40.0)
    with pytest.raises(EnvConfigError, match=r"refuses every motion.*Nm to hold 40\.0 kg"):
        build_motion_table(robot, cfg, DT, HEIGHT_RATE)
