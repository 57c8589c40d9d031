"""The named frame layouts (lalo.frames): the env assembles its groups from them, bitwise as before, and
policy.json carries them."""
from __future__ import annotations

import pytest
import torch

import lalo
from lalo.env.observations import projected_gravity, quat_rotate_inverse
from lalo.frames import EST_TARGET_LAYOUT, POLICY_LAYOUT, Field, FrameLayout, frame_layouts

N = 4


def _old_policy_frame(env, proprio: torch.Tensor) -> torch.Tensor:
    """The policy frame as the env assembled it before the layouts (noise off), hard-coded order."""
    nj = env.robot.num_joints
    qj, vj = proprio[:, 7:7 + nj] - env.default_pos, proprio[:, 7 + nj:7 + 2 * nj]
    phi = 2 * torch.pi * env.reference.phase
    phase = torch.stack([torch.sin(phi), torch.cos(phi)], dim=1)
    if env.cfg.commands.step_in_place:
        phase = phase * (~env.commands.standing).unsqueeze(1)
    return torch.cat([phase, projected_gravity(proprio[:, 0:4]), proprio[:, 4:7], qj, vj, env.commands.command,
                      env.actions], dim=1)


def _old_critic(env, fresh_reset: torch.Tensor) -> torch.Tensor:
    """The privileged frame as the env assembled it before the layouts."""
    sim = env.sim
    clean = _old_policy_frame(env, env._proprio_now())
    lin_vel = quat_rotate_inverse(env.base_quat, sim.qvel[:, 0:3])
    height = env._base_height(env._sensor_stack(env._foot_pos_s)).unsqueeze(1)
    force = -env._sensor_stack(env._foot_force_s)
    m = fresh_reset.view(-1, 1)
    height = torch.where(m, sim.qpos[:, 2:3] - env.RESET_CLEARANCE, height)
    force = torch.where(m.unsqueeze(2), torch.zeros_like(force), force)
    contact = (force[:, :, 2] > 5.0).float()
    return torch.cat([clean, lin_vel, height, contact, force[:, :, 2] / 500.0, env.randomizer.privileged(),
                      env.upper_body.rho.expand(env.num_envs, 1)], dim=1)


def test_groups_are_bitwise_those_of_the_old_assembly():
    """Seeded CPU steps with resets (0.06 s episodes) and random actions: every group equals, bit for bit,
    the same group assembled the old way (hard-coded column order) from the env's state."""
    env = lalo.make_env(sim={"num_worlds": N, "device": "cpu"}, seed=11, observations={"noise": False},
                        terminations={"episode_length_s": 0.06})
    gen = torch.Generator().manual_seed(2)
    obs, resets = env.get_observations(), 0
    assert torch.equal(obs["critic"], _old_critic(env, torch.ones(N, dtype=torch.bool)))
    for _ in range(6):
        obs, _, dones, _ = env.step(0.3 * torch.randn(N, 12, generator=gen))
        resets += int(dones.sum())
        old_policy = _old_policy_frame(env, env.proprio.read(env.randomizer.obs_delay))
        old_critic = _old_critic(env, dones)
        assert torch.equal(obs["policy"], old_policy)
        assert torch.equal(obs["history"][:, -old_policy.shape[1]:], old_policy)
        assert torch.equal(obs["critic"], old_critic)
        assert torch.equal(obs["est_target"], old_critic[:, 78:82])
        assert obs["successor"].shape == old_critic.shape
    assert resets > 0, "the episodes must end within the test so that the reset branch is covered"


def test_named_columns_are_the_documented_indices():
    """The columns consumers used to hard-code (docs/environment.md) are what the names give now."""
    env = lalo.make_env(sim={"num_worlds": 1, "device": "cpu"})
    pol, crit, succ, est = (env.frames[k] for k in ("policy", "critic", "successor", "est_target"))
    assert pol.dim == 78 and pol.slice("command") == slice(62, 66) and pol.index("ang_vel", 2) == 7
    assert crit.dim == 139 and crit.slice("lin_vel") == slice(78, 81) and crit.index("height") == 81
    assert crit.slice("foot_contact") == slice(82, 84) and crit.slice("randomization") == slice(86, 138)
    assert crit.index("rho") == 138 and succ.fields == crit.fields
    assert crit.span(est.names) == slice(78, 82) and est is EST_TARGET_LAYOUT
    assert crit.field("randomization").columns == env.randomizer.privileged_names
    assert pol.fields == POLICY_LAYOUT.fields
    obs = env.get_observations()
    for group, lay in env.frames.items():
        assert obs[group].shape[1] == lay.dim, group


def test_policy_json_carries_every_layout():
    env = lalo.make_env(sim={"num_worlds": 1, "device": "cpu"})
    meta = env.metadata()
    layouts = meta["frame_layouts"]
    assert sorted(layouts) == ["critic", "est_target", "policy", "successor"]
    for group, lay in env.frames.items():
        assert [f["name"] for f in layouts[group]] == list(lay.names)
        assert sum(f["size"] for f in layouts[group]) == lay.dim
        assert all(f["unit"] and f["source"] for f in layouts[group])
    assert meta["observation_layout"] == [[f["name"], f["size"]] for f in layouts["policy"]]
    rand = next(f for f in layouts["critic"] if f["name"] == "randomization")
    assert rand["columns"] == list(env.randomizer.privileged_names)


def test_bad_layout_use_names_what_is_wrong():
    lay = frame_layouts(27, 12, [f"p{i}" for i in range(3)])["critic"]
    with pytest.raises(KeyError, match="no field 'velocity'.*lin_vel"):
        lay.slice("velocity")
    with pytest.raises(IndexError, match="'height' has 1 columns"):
        lay.index("height", 1)
    with pytest.raises(ValueError, match="not adjacent"):
        lay.span(["height", "lin_vel"])
    with pytest.raises(KeyError, match=r"missing fields \['height'\], unknown fields \['z'\]"):
        EST_TARGET_LAYOUT.ordered({"lin_vel": torch.zeros(2, 3), "z": torch.zeros(2, 1)})
    with pytest.raises(ValueError, match="'height' has 2 columns, expected 1"):
        EST_TARGET_LAYOUT.ordered({"lin_vel": torch.zeros(2, 3), "height": torch.zeros(2, 2)})
    with pytest.raises(ValueError, match="lists a field twice"):
        FrameLayout("x", (Field("a", 1, "-", "s"), Field("a", 2, "-", "s")))
    with pytest.raises(ValueError, match="size must be positive"):
        Field("a", 0, "-", "s")
