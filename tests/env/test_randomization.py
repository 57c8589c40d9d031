"""Tests of the Table III domain randomization (CPU, Warp "cpu" device, 8 worlds).

One module-scoped Simulator; every test builds its own Randomizer on it (startup() always
rebuilds the model fields from the nominal model). The first MuJoCo Warp step on a fresh
machine compiles kernels (~30 s); the rest takes a few seconds.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from torch.utils._python_dispatch import TorchDispatchMode

import lalo
from lalo.env.randomization import (
    ROW_NAMES,
    LevelCurriculum,
    RandomizationConfig,
    Randomizer,
    damping_ratio_from_restitution,
    restitution_from_damping_ratio,
)
from lalo.sim import DEFAULT_BATCHED_FIELDS, SimConfig, Simulator

REPO = Path(__file__).resolve().parents[2]
LALO_YAML = REPO / "conf" / "randomization" / "lalo.yaml"
NONE_YAML = REPO / "conf" / "randomization" / "none.yaml"
N = 8

# Table III, independent of the code: row -> (range, operator).
TABLE_III = {
    "ground_friction": ((0.1, 3.0), "absolute"),
    "restitution": ((0.0, 1.0), "absolute"),
    "push_lin_vel_xy": ((-0.5, 0.5), "additive"),
    "push_ang_vel": ((0.0, 0.6), "additive"),
    "base_mass_offset": ((-5.0, 10.0), "additive"),
    "hand_mass_offset": ((-0.1, 0.3), "additive"),
    "base_com_offset": ((-0.03, 0.03), "additive"),
    "link_mass_scaling": ((0.8, 1.0), "scaling"),
    "joint_pos_offset": ((-0.05, 0.05), "additive"),
    "joint_friction": ((0.01, 1.15), "absolute"),
    "joint_armature": ((0.008, 0.06), "absolute"),
    "pd_factors": ((0.9, 1.1), "scaling"),
    "torque_scaling": ((0.8, 1.2), "scaling"),
    "action_latency": ((10.0, 50.0), "absolute"),
    "obs_latency": ((10.0, 50.0), "absolute"),
}


@pytest.fixture(scope="module")
def robot():
    return lalo.load_robot()


@pytest.fixture(scope="module")
def sim(robot):
    return Simulator(robot.compile(), SimConfig(num_worlds=N, device="cpu", batched_fields=DEFAULT_BATCHED_FIELDS))


def table_iii() -> RandomizationConfig:
    """conf/randomization/lalo.yaml at the full table (its curriculum off: level 1)."""
    cfg = RandomizationConfig.from_yaml(LALO_YAML)
    cfg.curriculum.enabled = False
    return cfg


def make(sim, robot, cfg=None, seed=0) -> Randomizer:
    cfg = table_iii() if cfg is None else cfg
    if isinstance(cfg, dict):
        cfg = RandomizationConfig.from_dict(cfg)
    rz = Randomizer(cfg, sim, robot, torch.Generator().manual_seed(seed))
    rz.startup()
    return rz


def only(*rows: str, pushes: bool = False) -> RandomizationConfig:
    cfg = RandomizationConfig.disabled()
    for r in rows:
        getattr(cfg, r).enabled = True
    cfg.pushes.enabled = pushes
    return cfg


def in_range(x: torch.Tensor, lo: float, hi: float, tol: float = 1e-6) -> bool:
    return bool((x >= lo - tol).all() and (x <= hi + tol).all())


def varies(x: torch.Tensor) -> bool:
    """Differs across worlds (every column, for [N, k])."""
    x = x.reshape(x.shape[0], -1).to(torch.float64)
    return bool((x.std(0) > 0).all())


def ids(mjm, robot):
    import mujoco

    bid = lambda n: mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    base, hands = bid(robot.base_body), [bid(b) for b in robot.hand_bodies]
    floor = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    feet = [i for i in range(mjm.ngeom) if mjm.geom(i).name.startswith(("left_foot_c", "right_foot_c"))]
    return base, hands, floor, feet


class NoHostSync(TorchDispatchMode):
    """Fails on ops that read device values back to the host (item/bool, nonzero, bool-mask
    indexing, masked_select, unique): the ops that would sync on CUDA."""

    BAD = ("aten._local_scalar_dense", "aten.nonzero", "aten.masked_select", "aten.unique", "aten._unique")

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func.overloadpacket)
        if name.startswith(self.BAD) or (
            name in ("aten.index", "aten.index_put", "aten.index_put_")
            and any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or []) if i is not None)
        ):
            raise AssertionError(f"host sync op {name}")
        return func(*args, **(kwargs or {}))


# ------------------------------------------------------------------------------------------
# config
# ------------------------------------------------------------------------------------------
def test_yaml_is_table_iii():
    raw = yaml.safe_load(LALO_YAML.read_text())
    assert [k for k in raw if k in ROW_NAMES] == list(ROW_NAMES) == list(TABLE_III)
    cfg = RandomizationConfig.from_dict(raw)
    for name, (rng, op) in TABLE_III.items():
        row = getattr(cfg, name)
        assert row.range == rng and row.operator == op and row.enabled, name
    assert cfg.curriculum == LevelCurriculum(enabled=True, level_init=0.0, level_step=0.25, success_ratio=0.7)
    cfg.curriculum.enabled = False
    assert cfg == RandomizationConfig()  # the dataclass defaults are the table too (curriculum off)
    assert cfg.pushes.enabled and cfg.pushes.interval_s == (8.0, 12.0)
    text = LALO_YAML.read_text()
    for title in ("Ground Friction", "Restitution Coefficient", "Motor/IMU Observation Latency", "PD Factors"):
        assert f"# {title}\n" in text


def test_none_yaml_disables_everything():
    cfg = RandomizationConfig.from_yaml(NONE_YAML)
    assert not any(cfg.is_on(r) for r in ROW_NAMES) and not cfg.is_on("pushes")
    assert all(getattr(cfg, r).range == TABLE_III[r][0] for r in ROW_NAMES)
    assert cfg == RandomizationConfig.disabled()


@pytest.mark.parametrize(
    "d, match",
    [
        ({"ground_frction": {}}, r"unknown row 'ground_frction' \(did you mean 'ground_friction'\?\)"),
        ({"ground_friction": {"rnage": [0.1, 1]}}, r"ground_friction: unknown key 'rnage' \(did you mean 'range'\?\)"),
        ({"pushes": {"intervall_s": [1, 2]}}, r"pushes: unknown key 'intervall_s' \(did you mean 'interval_s'\?\)"),
        ({"ground_friction": {"range": [3.0, 0.1]}}, r"ground_friction.*lo 3.0 > hi 0.1"),
        ({"ground_friction": {"range": [-0.1, 1.0]}}, r"ground_friction.*negative friction"),
        ({"link_mass_scaling": {"range": [-0.5, 1.0]}}, r"link_mass_scaling.*mass scaling"),
        ({"joint_armature": {"range": [-0.01, 0.06]}}, r"joint_armature.*>= 0"),
        ({"joint_friction": {"range": [-1.0, 0.06]}}, r"joint_friction.*>= 0"),
        ({"restitution": {"range": [0.0, 1.5]}}, r"restitution.*\[0, 1\]"),
        ({"action_latency": {"range": [-5.0, 20.0]}}, r"action_latency.*>= 0 ms"),
        ({"obs_latency": {"range": [10.0, 80.0]}}, r"obs_latency.*max_latency_ms"),
        ({"pd_factors": {"operator": "additive"}}, r"pd_factors: operator 'additive' not supported"),
        ({"base_mass_offset": {"sampled": "reset"}}, r"base_mass_offset: sampled 'reset' not supported"),
        ({"action_latency": {"unit": "s"}}, r"action_latency: unit is 'ms'"),
        ({"ground_friction": {"range": [0.1]}}, r"ground_friction.*\[lo, hi\]"),
        ({"ground_friction": {"range": ["1e-3", 1.0]}}, r"ground_friction.*finite number.*YAML 1.1 reads"),
        ({"ground_friction": {"enabled": "yes"}}, r"ground_friction.enabled: expected true/false"),
        ({"pushes": {"interval_s": [0.0, 2.0]}}, r"pushes.interval_s must be > 0"),
    ],
)
def test_bad_config_raises(d, match):
    with pytest.raises(ValueError, match=match):
        RandomizationConfig.from_dict(d)


def test_bad_config_needing_the_model(sim, robot):
    with pytest.raises(ValueError, match=r"base_mass_offset.*non-positive"):  # pelvis is 6 kg
        Randomizer({"base_mass_offset": {"range": [-7.0, 1.0]}}, sim, robot, torch.Generator())
    with pytest.raises(ValueError, match=r"hand_mass_offset.*non-positive"):  # paddles are 0.8 kg
        Randomizer({"hand_mass_offset": {"range": [-1.0, 0.0]}}, sim, robot, torch.Generator())


def test_restitution_mapping():
    e = torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0])
    z = damping_ratio_from_restitution(e)
    assert z[0] == 1.0 and z[-1] == 0.0 and bool((z[:-1] > z[1:]).all())
    assert torch.allclose(restitution_from_damping_ratio(z[:-1]), e[:-1], atol=1e-5)
    assert bool((damping_ratio_from_restitution(e, 0.2) >= 0.2).all())


# ------------------------------------------------------------------------------------------
# startup: model fields
# ------------------------------------------------------------------------------------------
def test_startup_values_in_range_and_written(sim, robot):
    rz = make(sim, robot)
    mjm = sim.mjm
    base, hands, floor, feet = ids(mjm, robot)
    for attr, row in [("ground_friction", "ground_friction"), ("restitution", "restitution"),
                      ("base_mass_offset", "base_mass_offset"), ("hand_mass_offset", "hand_mass_offset"),
                      ("base_com_offset", "base_com_offset"), ("link_mass_scale", "link_mass_scaling"),
                      ("joint_friction", "joint_friction"), ("joint_armature", "joint_armature"),
                      ("kp_factor", "pd_factors"), ("kd_factor", "pd_factors"), ("torque_factor", "torque_scaling"),
                      ("joint_pos_offset", "joint_pos_offset")]:
        v = getattr(rz, attr)
        assert in_range(v, *TABLE_III[row][0]), attr
        assert varies(v), attr
    assert bool((rz.contact_damping_ratio >= 0.2).all())
    # contact friction = max of the pair = the sample, for the floor and every foot sphere
    fr = sim.model_field("geom_friction")
    for g in [floor, *feet]:
        assert torch.allclose(fr[:, g, 0], rz.ground_friction)
    sr = sim.model_field("geom_solref")
    for g in [floor, *feet]:
        assert torch.allclose(sr[:, g, 1], rz.contact_damping_ratio)
    assert torch.allclose(restitution_from_damping_ratio(rz.contact_damping_ratio), rz.restitution, atol=1e-5)
    # inertial
    mass, inertia = sim.model_field("body_mass"), sim.model_field("body_inertia")
    assert torch.allclose(mass[:, base], mjm.body_mass[base] + rz.base_mass_offset)
    assert torch.allclose(mass[:, hands], torch.tensor(mjm.body_mass[hands], dtype=torch.float32) + rz.hand_mass_offset)
    ratio = mass / torch.tensor(mjm.body_mass, dtype=torch.float32).clamp(min=1e-9)
    nominal_inertia = torch.tensor(mjm.body_inertia, dtype=torch.float32)
    assert torch.allclose(inertia, nominal_inertia * ratio[..., None], rtol=1e-5, atol=1e-9)
    others = [i for i in range(1, mjm.nbody) if i != base and i not in hands]
    assert in_range(ratio[:, others], 0.8, 1.0, tol=1e-5)
    ipos = sim.model_field("body_ipos")[:, base]
    assert torch.allclose(ipos, torch.tensor(mjm.body_ipos[base], dtype=torch.float32) + rz.base_com_offset)
    dofs = torch.as_tensor(robot.dof_adr(mjm))
    assert torch.equal(sim.model_field("dof_frictionloss")[:, dofs], rz.joint_friction)
    assert torch.equal(sim.model_field("dof_armature")[:, dofs], rz.joint_armature)
    # set_const ran: the total mass seen by mujoco_warp follows
    subtree = sim.model_field("body_subtreemass")[:, base]
    assert torch.allclose(subtree, mass[:, 1:].sum(1), rtol=1e-5)
    assert varies(subtree)


def test_repeated_startup_does_not_compound(sim, robot):
    mjm = sim.mjm
    base, hands, _, _ = ids(mjm, robot)
    rz = make(sim, robot, seed=1)
    nominal = torch.tensor(mjm.body_mass, dtype=torch.float32)
    for _ in range(3):
        rz.startup()
        mass = sim.model_field("body_mass")
        assert in_range(mass[:, base] - nominal[base], -5.0, 10.0, tol=1e-4)
        assert in_range(mass[:, hands] - nominal[hands], -0.1, 0.3, tol=1e-4)
        assert torch.allclose(mass[:, base], nominal[base] + rz.base_mass_offset)
        total = sim.model_field("body_subtreemass")[:, base]
        assert in_range(total, 0.8 * (nominal[1:].sum() - nominal[base] - nominal[hands].sum()) + 1.0 + 1.4,
                        nominal[1:].sum() + 10.0 + 0.6)
    # a disabled config restores the nominal model exactly
    make(sim, robot, RandomizationConfig.disabled())
    assert torch.equal(sim.model_field("body_mass"), nominal.expand(N, -1))
    total = sim.model_field("body_subtreemass")[:, base]
    assert torch.allclose(total, torch.full((N,), float(mjm.body_subtreemass[base])))


def test_disabled_is_nominal(sim, robot):
    mjm = sim.mjm
    rz = make(sim, robot, RandomizationConfig.from_yaml(NONE_YAML))
    for f in ("geom_friction", "geom_solref", "body_mass", "body_inertia", "body_ipos", "dof_frictionloss",
              "dof_armature", "actuator_gainprm", "actuator_biasprm"):
        nominal = torch.tensor(getattr(mjm, f), dtype=torch.float32)
        assert torch.allclose(sim.model_field(f), nominal.expand(N, *nominal.shape)), f
    assert int(rz.action_delay.abs().sum()) == 0 and int(rz.obs_delay.abs().sum()) == 0
    assert float(rz.joint_pos_offset.abs().sum()) == 0.0
    assert bool((rz.kp_factor == 1).all() and (rz.kd_factor == 1).all() and (rz.torque_factor == 1).all())
    qv = sim.qvel.clone()
    for t in range(3):
        rz.step(torch.full((N,), 10_000 + t))
    assert torch.equal(sim.qvel, qv) and float(rz.num_pushes) == 0
    p = rz.privileged()
    assert p.shape == (N, rz.privileged_dim) and bool(torch.isfinite(p).all())


# ------------------------------------------------------------------------------------------
# reset: per-episode values
# ------------------------------------------------------------------------------------------
def test_latency_in_physics_steps(sim, robot):
    rz = make(sim, robot)
    assert sim.physics_dt == pytest.approx(0.002) and rz.max_delay_steps == 25
    for _ in range(4):
        for d in (rz.action_delay, rz.obs_delay):
            assert d.dtype == torch.long and d.shape == (N,)
            assert in_range(d, 5, 25) and varies(d)
        rz.reset()
    # a latency narrower than one physics step rounds to the nearest step
    rz = make(sim, robot, {"action_latency": {"range": [20.0, 20.0]}, "obs_latency": {"range": [0.0, 0.0]}})
    assert bool((rz.action_delay == 10).all()) and bool((rz.obs_delay == 0).all())


def test_reset_mask_only_changes_masked_worlds(sim, robot):
    rz = make(sim, robot, seed=3)
    names = ("kp_factor", "kd_factor", "torque_factor", "joint_pos_offset", "action_delay", "obs_delay")
    before = {n: getattr(rz, n).clone() for n in names}
    gain = sim.model_field("actuator_gainprm").clone()
    model_before = {f: sim.model_field(f).clone() for f in ("geom_friction", "body_mass", "dof_armature")}
    mask = torch.tensor([True, False] * (N // 2))
    with NoHostSync():
        rz.reset(mask)
    for n in names:
        now = getattr(rz, n)
        assert torch.equal(now[~mask], before[n][~mask]), n
    for n in ("kp_factor", "kd_factor", "torque_factor", "joint_pos_offset"):
        assert bool((getattr(rz, n)[mask] != before[n][mask]).all()), n
    g = sim.model_field("actuator_gainprm")
    assert torch.equal(g[~mask], gain[~mask]) and not torch.equal(g[mask], gain[mask])
    for f, v in model_before.items():  # startup-only fields untouched by reset
        assert torch.equal(sim.model_field(f), v), f
    # MuJoCo position actuator: gainprm[0] = kp, biasprm[1] = -kp, biasprm[2] = -kd (scaled)
    kp, kd = torch.tensor(robot.kp, dtype=torch.float32), torch.tensor(robot.kd, dtype=torch.float32)
    b = sim.model_field("actuator_biasprm")
    assert torch.allclose(g[..., 0], kp * rz.kp_factor * rz.torque_factor)
    assert torch.allclose(b[..., 1], -kp * rz.kp_factor * rz.torque_factor)
    assert torch.allclose(b[..., 2], -kd * rz.kd_factor * rz.torque_factor)


def test_pd_and_torque_factors_change_the_actuator_force(sim, robot):
    rz = make(sim, robot, only("pd_factors", "torque_scaling"), seed=4)
    all_ = torch.ones(N, dtype=torch.bool)
    sim.reset_worlds(all_, sim.qpos0.expand(N, -1))
    err = 0.02
    sim.ctrl.copy_(torch.tensor(robot.default_pos, dtype=torch.float32) + err)
    sim.forward()
    legs = slice(0, 12)  # no clipping at the effort limit for a 0.02 rad error
    expected = torch.tensor(robot.kp, dtype=torch.float32) * rz.kp_factor * rz.torque_factor * err
    assert torch.allclose(sim.actuator_force[:, legs], expected[:, legs], rtol=2e-3, atol=1e-3)
    assert varies(sim.actuator_force[:, legs])


# ------------------------------------------------------------------------------------------
# physics: the values change the simulation
# ------------------------------------------------------------------------------------------
def test_friction_and_base_mass_change_the_physics(sim, robot):
    """Worlds 0-3: sideways 1 m/s push at friction 0.1 / 3.0 (feet slip vs. grip).
    Worlds 4-7: standing, base mass offset -5 / +10 kg (heavier sinks deeper)."""
    rz = make(sim, robot, only("ground_friction", "base_mass_offset"))
    rz.set_param("ground_friction", torch.tensor([0.1, 3.0, 0.1, 3.0, 1.0, 1.0, 1.0, 1.0]))
    rz.set_param("base_mass_offset", torch.tensor([0.0, 0.0, 0.0, 0.0, -5.0, 10.0, -5.0, 10.0]))
    base = ids(sim.mjm, robot)[0]
    nominal_total = float(sim.mjm.body_subtreemass[base])
    total = sim.model_field("body_subtreemass")[:, base]
    assert torch.allclose(total[4:], nominal_total + torch.tensor([-5.0, 10.0, -5.0, 10.0]), atol=1e-3)
    qvel = torch.zeros_like(sim.qvel)
    qvel[:4, 1] = 1.0
    sim.reset_worlds(torch.ones(N, dtype=torch.bool), sim.qpos0.expand(N, -1), qvel)
    sim.forward()
    sim.ctrl_substeps[:] = torch.tensor(robot.default_pos, dtype=torch.float32)
    feet0 = torch.stack([sim.sensor("left_foot_pos"), sim.sensor("right_foot_pos")], 1).clone()
    for _ in range(30):
        sim.step()
    feet1 = torch.stack([sim.sensor("left_foot_pos"), sim.sensor("right_foot_pos")], 1)
    slip = (feet1 - feet0)[..., :2].norm(dim=-1).mean(1)  # horizontal foot displacement, m
    assert bool((slip[[0, 2]] > 0.08).all()), slip
    assert bool((slip[[1, 3]] < 0.5 * slip[[0, 2]]).all()), slip
    z = sim.qpos[:, 2]
    assert bool((z[[5, 7]] < z[[4, 6]] - 1e-3).all()), z


# ------------------------------------------------------------------------------------------
# pushes
# ------------------------------------------------------------------------------------------
def test_pushes_change_only_pushed_worlds(sim, robot):
    rz = make(sim, robot, seed=5)
    sim.reset_worlds(torch.ones(N, dtype=torch.bool), sim.qpos0.expand(N, -1))
    assert bool((rz.next_push_step >= 800).all() and (rz.next_push_step <= 1200).all())  # 8-12 s at 10 ms
    ep = torch.tensor([1300] * 4 + [0] * 4)
    qv = sim.qvel.clone()
    with NoHostSync():
        rz.step(ep)
        stats = rz.log_stats()
        priv = rz.privileged()
    d = sim.qvel - qv
    fired = torch.tensor([True] * 4 + [False] * 4)
    assert torch.equal(d[~fired], torch.zeros_like(d[~fired]))
    assert torch.allclose(d[fired, 0:2], rz.push_lin_vel[fired])
    assert torch.allclose(d[fired, 3:6], rz.push_ang_vel[fired])
    assert torch.equal(d[:, 2], torch.zeros(N)) and torch.equal(d[:, 6:], torch.zeros_like(d[:, 6:]))
    assert bool((d[fired, 0:2].abs() > 0).all()) and in_range(d[fired, 0:2], -0.5, 0.5)
    assert in_range(rz.push_ang_vel[fired].norm(dim=-1), 0.0, 0.6) and varies(rz.push_ang_vel[fired])
    assert torch.equal(rz.push_active, fired) and float(stats["randomization/pushes"]) == 4.0
    assert torch.equal(rz.time_since_push[fired], torch.zeros(4))
    i = rz.privileged_names.index("push_lin_vel_x")
    assert torch.allclose(priv[fired, i], rz.push_lin_vel[fired, 0] / 0.5)
    # the next push of each world comes 8-12 s later; the push stays active for active_s = 1 s
    assert bool((rz.next_push_step[fired] >= 1300 + 800).all())
    qv = sim.qvel.clone()
    for k in range(1, 101):
        rz.step(ep + k)
    assert torch.equal(sim.qvel, qv) and float(rz.log_stats()["randomization/pushes"]) == 0.0
    assert not bool(rz.push_active.any()) and torch.allclose(rz.time_since_push[fired], torch.full((4,), 1.0))
    assert torch.equal(rz.pushed_within(1.0), fired) and not bool(rz.pushed_within(0.5).any())
    # reset clears the push state of the reset worlds
    rz.reset(fired)
    assert float(rz.push_lin_vel[fired].abs().sum()) == 0.0 and bool((rz.next_push_step[fired] <= 1200).all())


def test_pushes_disabled(sim, robot):
    cfg = RandomizationConfig.from_dict({"pushes": {"enabled": False}})
    rz = make(sim, robot, cfg)
    qv = sim.qvel.clone()
    rz.step(torch.full((N,), 10_000))
    assert torch.equal(sim.qvel, qv) and not bool(rz.push_active.any())


# ------------------------------------------------------------------------------------------
# critic / logging
# ------------------------------------------------------------------------------------------
def test_privileged_and_log_stats(sim, robot):
    rz = make(sim, robot, seed=6)
    assert rz.privileged_dim == len(rz.privileged_names) == 52
    assert len(set(rz.privileged_names)) == rz.privileged_dim
    with NoHostSync():
        p = rz.privileged()
        stats = rz.log_stats()
    assert p.shape == (N, 52) and bool(torch.isfinite(p).all())
    assert in_range(p, -1.0, 1.0, tol=1e-4)  # Table III ranges map to [-1, 1]
    raw = rz.privileged_raw()
    i = rz.privileged_names.index("action_latency")
    assert torch.allclose(raw[:, i], rz.action_delay.float() * 0.002) and in_range(raw[:, i], 0.01, 0.05)
    assert torch.allclose(raw[:, rz.privileged_names.index("base_mass_offset")], rz.base_mass_offset)
    # same size under the disabled config (one critic for both)
    assert make(sim, robot, RandomizationConfig.disabled()).privileged_dim == 52
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for v in stats.values())
    assert float(stats["randomization/action_delay_ms"]) == pytest.approx(float(rz.action_delay.float().mean()) * 2.0)
    assert 0.1 <= float(stats["randomization/ground_friction"]) <= 3.0


def test_fall_attribution_factors(sim, robot):
    rz = make(sim, robot, seed=6)
    spec = rz.factor_spec()
    names = [f[0] for f in spec]
    assert names[:2] == ["ground_friction", "restitution"] and "action_latency" in names
    with NoHostSync():
        f = rz.factors()
    assert f.shape == (N, len(spec))
    col = dict(zip(names, f.unbind(1)))
    assert torch.allclose(col["ground_friction"], rz.ground_friction)
    assert torch.allclose(col["hand_mass_offset"], rz.hand_mass_offset.sum(1))
    assert torch.allclose(col["kp_factor"], rz.kp_factor.index_select(1, rz._leg_ids).mean(1))
    assert torch.allclose(col["obs_latency"], rz.obs_delay.float() * 0.002)
    for name, _, lo, hi in spec:  # every draw lies in its Table III range
        assert in_range(col[name], lo, hi, tol=1e-5), name
    assert dict((n, (lo, hi)) for n, _, lo, hi in spec)["ground_friction"] == pytest.approx((0.1, 3.0))


def test_per_world_factor_option(sim, robot):
    rz = make(sim, robot, {"pd_factors": {"per_joint": False}, "torque_scaling": {"per_joint": False}})
    for f in (rz.kp_factor, rz.kd_factor, rz.torque_factor):
        assert torch.equal(f, f[:, :1].expand_as(f)) and varies(f[:, 0])
    assert not torch.equal(rz.kp_factor, rz.kd_factor)


def test_no_host_sync_detector_works():
    x = torch.arange(4.0)
    with pytest.raises(AssertionError, match="host sync"), NoHostSync():
        x[x > 1]
    with pytest.raises(AssertionError, match="host sync"), NoHostSync():
        bool(x.sum() > 0)
    with NoHostSync():
        torch.where(x > 1, x, 0.0)


def test_friction_sampled_at_reset(sim, robot):
    rz = make(sim, robot, {"ground_friction": {"sampled": "reset"}, "joint_friction": {"sampled": "reset"}}, seed=7)
    floor = ids(sim.mjm, robot)[2]
    mu, jf, mass = rz.ground_friction.clone(), rz.joint_friction.clone(), sim.model_field("body_mass").clone()
    mask = torch.tensor([False, True] * (N // 2))
    with NoHostSync():
        rz.reset(mask)
    assert torch.equal(rz.ground_friction[~mask], mu[~mask]) and bool((rz.ground_friction[mask] != mu[mask]).all())
    assert torch.equal(rz.joint_friction[~mask], jf[~mask]) and not torch.equal(rz.joint_friction[mask], jf[mask])
    assert torch.allclose(sim.model_field("geom_friction")[:, floor, 0], rz.ground_friction)
    assert torch.equal(sim.model_field("body_mass"), mass)


# ------------------------------------------------------------------------------------------
# randomization curriculum (level l)
# ------------------------------------------------------------------------------------------
PER_EPISODE = ("kp_factor", "kd_factor", "torque_factor", "joint_pos_offset", "action_delay", "obs_delay")


def test_level_zero_is_nominal_and_level_one_is_the_table(sim, robot):
    cur = RandomizationConfig.from_yaml(LALO_YAML)  # curriculum on, level_init 0
    rz = make(sim, robot, cur, seed=11)
    assert rz.level.shape == (N,) and bool((rz.level == 0.0).all())
    for f in (rz.kp_factor, rz.kd_factor, rz.torque_factor):
        assert torch.equal(f, torch.ones_like(f))
    assert torch.equal(rz.joint_pos_offset, torch.zeros_like(rz.joint_pos_offset))
    assert bool((rz.action_delay == 5).all() and (rz.obs_delay == 5).all())  # the table's shortest latency, 10 ms
    assert in_range(rz.ground_friction, 0.1, 3.0) and varies(rz.ground_friction)  # startup rows: full table
    sim.reset_worlds(torch.ones(N, dtype=torch.bool), sim.qpos0.expand(N, -1))
    qv = sim.qvel.clone()
    rz.step(torch.full((N,), 10_000))  # every timer fires, with zero push velocity
    assert bool(rz.push_active.all()) and torch.equal(sim.qvel, qv)
    # half way: every row within half its spread about nominal
    rz.level.fill_(0.5)
    rz.reset()
    assert in_range(rz.kp_factor, 0.95, 1.05) and varies(rz.kp_factor) and in_range(rz.torque_factor, 0.9, 1.1)
    assert in_range(rz.joint_pos_offset, -0.025, 0.025) and in_range(rz.action_delay, 5, 15)
    # level 1 draws exactly what the fixed table draws from the same generator state
    a, b = make(sim, robot, cur, seed=12), make(sim, robot, seed=12)
    a.level.fill_(1.0)
    a.reset(), b.reset()
    for name in PER_EPISODE:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_each_world_draws_at_its_own_level(sim, robot):
    rz = make(sim, robot, RandomizationConfig.from_yaml(LALO_YAML), seed=13)
    rz.level.copy_(torch.tensor([0.0, 1.0]).repeat(N // 2))
    rz.reset()
    nominal, full = rz.level == 0.0, rz.level == 1.0
    assert bool((rz.kp_factor[nominal] == 1.0).all()) and bool((rz.joint_pos_offset[nominal] == 0.0).all())
    assert bool((rz.action_delay[nominal] == 5).all())
    assert varies(rz.kp_factor[full]) and in_range(rz.kp_factor[full], 0.9, 1.1)
    sim.reset_worlds(torch.ones(N, dtype=torch.bool), sim.qpos0.expand(N, -1))
    rz.step(torch.full((N,), 10_000))  # every push timer fires: only the level-1 worlds get a velocity
    assert bool((rz.push_lin_vel[nominal] == 0.0).all()) and bool((rz.push_lin_vel[full].abs() > 0).any())


def test_level_moves_per_world_on_episode_outcomes(sim, robot, caplog):
    rz = make(sim, robot, RandomizationConfig.from_yaml(LALO_YAML))  # level_step 0.25, success_ratio 0.7
    t, f = torch.ones(N, dtype=torch.bool), torch.zeros(N, dtype=torch.bool)
    world = torch.arange(N)
    with NoHostSync():
        # world 0: full episode, good tracking -> up; 1: full episode, standing-like tracking -> stays;
        # 2: fell -> down (clamped at 0); others: still running -> unchanged
        rz.update_level(torch.where(world == 1, 0.66, 0.9), (world <= 1), (world == 2))
    assert rz.level[0] == pytest.approx(0.25) and float(rz.level[1:].abs().max()) == 0.0
    for _ in range(10):
        rz.update_level(torch.full((N,), 0.95), t, f)
    assert bool((rz.level == 1.0).all())  # capped
    rz.update_level(torch.zeros(N), f, world == 3)
    assert rz.level[3] == pytest.approx(0.75) and bool((rz.level[world != 3] == 1.0).all())
    state = rz.state_dict()
    assert state["level"] == pytest.approx(1.0 - 0.25 / N) and torch.equal(state["levels"], rz.level.cpu())
    other = make(sim, robot, RandomizationConfig.from_yaml(LALO_YAML))
    other.load_state_dict(state)
    assert torch.equal(other.level, rz.level)
    other.load_state_dict({"level": 0.35})  # a checkpoint from before the per-world levels
    assert bool((other.level == 0.35).all()) and "one global level" in caplog.text
    other.load_state_dict({"level": 0.5, "levels": torch.full((N + 1,), 0.5)})  # another world count
    assert bool((other.level == 0.5).all()) and f"{N + 1} worlds' levels, this env has {N}" in caplog.text
    fixed = make(sim, robot)  # curriculum off: always the full table, nothing moves it
    fixed.update_level(torch.zeros(N), f, t)
    fixed.load_state_dict({"level": 0.2})
    assert bool((fixed.level == 1.0).all())


@pytest.mark.parametrize("key,val", [("level_init", 1.5), ("level_step", -0.1), ("success_ratio", float("nan"))])
def test_bad_curriculum_is_named(key, val):
    with pytest.raises(ValueError, match=f"randomization.curriculum.{key}"):
        RandomizationConfig.from_dict({"curriculum": {key: val}})
    with pytest.raises(ValueError, match="randomization.curriculum"):
        RandomizationConfig.from_dict({"curriculum": {"levl_step": 0.1}})


def test_set_levels_holds_worlds_unless_a_curriculum_is_live(sim, robot):
    rz = make(sim, robot)  # the full table: curriculum off
    rz.set_levels(torch.tensor([0.0, 1.0]).repeat(N // 2))
    assert torch.equal(rz.level, torch.tensor([0.0, 1.0]).repeat(N // 2))
    rz.set_levels(0.5)
    assert bool((rz.level == 0.5).all())
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        rz.set_levels(1.5)
    live = make(sim, robot, RandomizationConfig.from_yaml(LALO_YAML))  # level_step 0.25
    with pytest.raises(ValueError, match="live"):
        live.set_levels(0.5)


# ------------------------------------------------------------------------------------------
# carried box (ours)
# ------------------------------------------------------------------------------------------
def test_carried_box_hangs_half_on_each_hand_in_a_fraction_of_the_worlds(sim, robot):
    d = {**yaml.safe_load(LALO_YAML.read_text()), "carried_box": {"enabled": True, "fraction": 0.5, "mass": [2.0, 6.0]}}
    rz = make(sim, robot, d, seed=3)
    box = rz.box_mass
    carries = box > 0
    assert 0 < int(carries.sum()) < N, "seed 3 deals boxes to some of the 8 worlds"
    assert in_range(box[carries], 2.0, 6.0)
    _, hands, _, _ = ids(sim.mjm, robot)
    nominal = torch.tensor(sim.mjm.body_mass[hands], dtype=torch.float32)
    mass = sim.model_field("body_mass")[:, hands]
    assert torch.allclose(mass, nominal + rz.hand_mass_offset + 0.5 * box[:, None], atol=1e-5)
    # the critic sees the total extra mass on each hand; the fall attribution sums both hands
    raw = rz.privileged_raw()
    cols = [rz.privileged_names.index(f"hand_mass_offset_{s}") for s in ("left", "right")]
    assert torch.allclose(raw[:, cols], rz.hand_mass_offset + 0.5 * box[:, None])
    assert rz.privileged_dim == 52
    # the box stays over resets (a startup draw) and evaluation's full-table config turns it off
    rz.reset()
    assert torch.equal(rz.box_mass, box)
    from lalo.env.randomization import at_full_table, at_level
    assert at_full_table(d)["carried_box"]["enabled"] is False and at_level(d, 0.5)["carried_box"]["enabled"] is False
    # set_param overrides it per world, as the payload sweep does
    rz.set_param("box_mass", torch.full((N,), 5.0))
    assert torch.allclose(sim.model_field("body_mass")[:, hands], nominal + rz.hand_mass_offset + 2.5, atol=1e-5)


@pytest.mark.parametrize("bad, match", [({"mass": [-1.0, 2.0]}, "carried_box.mass"),
                                        ({"fraction": 1.5}, "carried_box.fraction"),
                                        ({"mas": [0.0, 1.0]}, "did you mean 'mass'")])
def test_carried_box_config_errors_name_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        RandomizationConfig.from_dict({"carried_box": bad})
