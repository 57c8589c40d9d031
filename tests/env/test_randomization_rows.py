"""Adding a randomization row is one declaration (issue #21 item 2): a test-local row, declared here and registered
only in a config class of its own (``RandomizationConfig.with_rows``), goes end to end through the config
(YAML-style overrides, named errors), sampling (startup and masked resets, at the curriculum level), its own model
field (``dof_damping``, rebuilt from the nominal model), the critic columns, the fall-attribution factors and the
log keys, while the global Table III stays untouched. Also the declarations' own consistency checks."""
from __future__ import annotations

import pytest
import torch

import lalo
from lalo.env.randomization import ROW_NAMES, RandomizationConfig, Randomizer
from lalo.env.randomization_rows import ADDITIVE, RESET_OR_STARTUP, Columns, Factor, Row, State, TableRow, Target
from lalo.sim import DEFAULT_BATCHED_FIELDS, SimConfig, Simulator

N = 8


class JointDamping(TableRow):
    """Test-local row (not in Table III): dof damping of the 27 joints + U[lo, hi] (Nm s/rad), blended at the
    curriculum level like the joint offsets; its own model target ``dof_damping``."""

    name, title = "joint_damping", "Joint Damping (test)"
    config = Row(range=(0.0, 2.0), unit="Nm s/rad", operator="additive", sampled="reset")
    operators, timings = ADDITIVE, RESET_OR_STARTUP
    state = {"joint_damping_offset": State(("joints",))}
    targets = {"dof_damping": Target(("dof_damping",), lambda rz: {"dof_damping": rz.nominal("dof_damping")},
                                     lambda rz, w: w)}
    writes = ("dof_damping",)
    privileged = (Columns(("joint_damping_offset",), lambda rz: rz.joint_damping_offset.mean(1, keepdim=True)),)
    factors = (Factor("joint_damping", "Nm s/rad", ("joint_damping_offset",)),)
    log = {"joint_damping": lambda rz: rz.joint_damping_offset.mean()}

    def limits(self, need, row, max_latency_ms):
        need(row.lo >= 0, "must be >= 0 (damping)")

    def draw(self, d):
        return {"joint_damping_offset": d.at_level(d.uniform(d.rz.num_joints), 0.0)}

    def write(self, w, rz):
        w["dof_damping"][:, rz._dofs] += rz.joint_damping_offset


@pytest.fixture(scope="module")
def robot():
    return lalo.load_robot()


@pytest.fixture(scope="module")
def sim(robot):
    fields = (*DEFAULT_BATCHED_FIELDS, "dof_damping")
    return Simulator(robot.compile(), SimConfig(num_worlds=N, device="cpu", batched_fields=fields))


def test_a_row_is_one_declaration_end_to_end(sim, robot):
    Config = RandomizationConfig.with_rows(JointDamping())
    cfg = Config.from_dict({"curriculum": {"enabled": False}, "joint_damping": {"range": [0.5, 1.5]}})
    assert cfg.joint_damping.range == (0.5, 1.5) and cfg.is_on("joint_damping")
    rz = Randomizer(cfg, sim, robot, torch.Generator().manual_seed(0))
    rz.startup()
    dofs = torch.as_tensor(robot.dof_adr(sim.mjm))
    nominal = torch.tensor(sim.mjm.dof_damping, dtype=torch.float32)
    # sampled per world and joint, written into the model on top of the nominal model (never compounded)
    off = rz.joint_damping_offset
    assert off.shape == (N, robot.num_joints) and bool(((off >= 0.5) & (off <= 1.5)).all()) and bool(off.std(0).all())
    damping = sim.model_field("dof_damping")
    assert torch.allclose(damping[:, dofs], nominal[dofs] + off)
    rz.startup()
    assert torch.allclose(sim.model_field("dof_damping")[:, dofs], nominal[dofs] + rz.joint_damping_offset)
    # a masked reset redraws only the masked worlds and rewrites the field
    before, mask = off.clone(), torch.tensor([True, False] * (N // 2))
    rz.reset(mask)
    assert torch.equal(off[~mask], before[~mask]) and bool((off[mask] != before[mask]).all())
    assert torch.allclose(sim.model_field("dof_damping")[:, dofs], nominal[dofs] + off)
    # critic column appended after the shipped 52 (whose layout is unchanged), normalized to the row's range
    default = Randomizer(RandomizationConfig(), sim, robot, torch.Generator())
    assert rz.privileged_names == (*default.privileged_names, "joint_damping_offset") and rz.privileged_dim == 53
    assert torch.allclose(rz.privileged()[:, -1], (off.mean(1) - 1.0) / 1.0)
    # fall-attribution factor and log key
    spec = {name: (unit, lo, hi) for name, unit, lo, hi in rz.factor_spec()}
    assert spec["joint_damping"] == ("Nm s/rad", 0.0, 2.0)
    assert torch.allclose(rz.factors()[:, list(spec).index("joint_damping")], off.mean(1))
    assert torch.allclose(rz.log_stats()["randomization/joint_damping"], off.mean())
    # at level 0 the row is nominal, like the other per-episode rows
    rz.level.zero_()
    rz.reset()
    assert float(off.abs().sum()) == 0.0 and torch.allclose(sim.model_field("dof_damping"), nominal.expand(N, -1))
    # set_param overrides it per world for a sweep
    rz.set_param("joint_damping_offset", torch.arange(N, dtype=torch.float32))
    per_world = torch.arange(N, dtype=torch.float32)[:, None]
    assert torch.allclose(sim.model_field("dof_damping")[:, dofs], nominal[dofs] + per_world)
    # disabled: the nominal model
    Randomizer(Config.disabled(), sim, robot, torch.Generator()).startup()
    assert torch.equal(sim.model_field("dof_damping"), nominal.expand(N, -1))


def test_the_row_stays_local_and_is_checked(sim, robot):
    Config = RandomizationConfig.with_rows(JointDamping())
    assert "joint_damping" not in {r.name for r in RandomizationConfig.TABLE} and "joint_damping" not in ROW_NAMES
    with pytest.raises(ValueError, match=r"unknown row 'joint_damping'"):
        RandomizationConfig.from_dict({"joint_damping": {"range": [0.5, 1.5]}})
    with pytest.raises(ValueError, match=r"joint_damping: range \[-1.0, 1.0\] must be >= 0 \(damping\)"):
        Config.from_dict({"joint_damping": {"range": [-1.0, 1.0]}})
    with pytest.raises(ValueError, match=r"joint_damping: unknown key 'rnage' \(did you mean 'range'\?\)"):
        Config.from_dict({"joint_damping": {"rnage": [0.0, 1.0]}})
    with pytest.raises(ValueError, match=r"joint_damping: sampled 'interval' not supported"):
        Config.from_dict({"joint_damping": {"sampled": "interval"}})
    # its model field must be batched per world (named), unless the row is off
    plain = Simulator(robot.compile(), SimConfig(num_worlds=2, device="cpu", batched_fields=DEFAULT_BATCHED_FIELDS))
    with pytest.raises(ValueError, match=r"randomization.joint_damping: model field 'dof_damping' is not batched"):
        Randomizer(Config(), plain, robot, torch.Generator())
    Randomizer(Config.from_dict({"joint_damping": {"enabled": False}}), plain, robot, torch.Generator()).startup()


class Clashing(JointDamping):
    name = "clashing"
    state = {"kp_factor": State(("joints",))}
    privileged = (Columns(("clash",), lambda rz: rz.kp_factor[:, :1], at=3),)


def test_declaration_mistakes_are_named(sim, robot):
    with pytest.raises(ValueError, match=r"randomization.clashing: state 'kp_factor' is already taken"):
        Randomizer(RandomizationConfig.with_rows(Clashing())(), sim, robot, torch.Generator())

    class Overlap(Clashing):
        state = {"clash": State()}

    with pytest.raises(ValueError, match=r"privileged columns declared at 3, but the columns before them end at"):
        Randomizer(RandomizationConfig.with_rows(Overlap())(), sim, robot, torch.Generator())

    class Repeated(JointDamping):
        pass

    with pytest.raises(ValueError, match="row names repeat"):
        RandomizationConfig.with_rows(JointDamping(), Repeated())
