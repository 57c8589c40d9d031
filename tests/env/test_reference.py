"""Kinematic gait reference of §III-B (lalo.env.reference)."""
import math

import numpy as np
import pytest
import torch

import lalo
from lalo.env.reference import GaitReference, GaitReferenceConfig, swing_height, swing_xy_profile
from lalo.kinematics.models import mujoco_fk
from lalo.kinematics.offset import HeightOffsetTable

T_C, DT = 0.64, 0.01


@pytest.fixture(scope="module")
def robot():
    return lalo.load_robot("tiangong2pro")


def _ref(robot, n, seed=0, dtype=torch.float64, **cfg):
    g = torch.Generator().manual_seed(seed)
    return GaitReference(n, GaitReferenceConfig(**cfg), robot=robot, dtype=dtype, generator=g)


def test_swing_cubic_boundary_conditions():
    H = 0.08
    tau = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    h = swing_height(tau, H)
    (dh,) = torch.autograd.grad(h.sum(), tau)
    torch.testing.assert_close(h.detach(), torch.tensor([0.0, H, 0.0], dtype=torch.float64))
    torch.testing.assert_close(dh, torch.zeros(3, dtype=torch.float64))
    t = torch.linspace(0, 1, 10001, dtype=torch.float64)
    h = swing_height(t, H)
    assert h.max().item() == pytest.approx(H) and h.min().item() >= 0.0
    assert (h[1:5000] > 0).all() and (h[5001:-1] > 0).all()
    # one-sided finite-difference slopes vanish at lift-off and touch-down, C1 at the apex
    e = 1e-6
    for t0, sgn in ((0.0, 1), (1.0, -1)):
        assert abs((swing_height(torch.tensor(t0 + sgn * e, dtype=torch.float64), H).item()) / e) < 1e-5
    assert abs(swing_height(torch.tensor(0.5 + e, dtype=torch.float64), H) - H) < 1e-10
    s = swing_xy_profile(torch.tensor([0.0, 1.0], dtype=torch.float64), -1.0)
    torch.testing.assert_close(s, torch.tensor([0.0, 1.0], dtype=torch.float64))


def test_phase_randomisation_and_reset_mask(robot):
    n = 256
    ref = _ref(robot, n, seed=1)
    p0 = ref.phase0.clone()
    assert ((p0 >= 0) & (p0 < 1)).all() and p0.std() > 0.2  # ~U[0,1)
    torch.testing.assert_close(p0, _ref(robot, n, seed=1).phase0)  # reproducible via the generator
    for _ in range(7):
        ref.advance()
    expect = torch.remainder(p0 + 7 * DT / T_C, 1.0)
    torch.testing.assert_close(ref.phase, expect)
    mask = torch.zeros(n, dtype=torch.bool)
    mask[::3] = True
    ref.reset(mask)
    assert (ref.steps[mask] == 0).all() and (ref.steps[~mask] == 7).all()
    torch.testing.assert_close(ref.phase0[~mask], p0[~mask])
    assert (ref.phase0[mask] != p0[mask]).all()
    torch.testing.assert_close(ref.phase[~mask], expect[~mask])
    torch.testing.assert_close(ref.phase[mask], ref.phase0[mask])
    # index form
    ref.advance(torch.arange(n))
    ref.reset(torch.tensor([5, 6]))
    assert ref.steps[5] == 0 and ref.steps[6] == 0 and ref.steps[7] > 0
    # deterministic phase
    ref0 = _ref(robot, 4, randomize_phase=False)
    assert (ref0.phase == 0).all()
    out = ref0.update(torch.zeros(4, 4).add_(torch.tensor([0.5, 0, 0, 0.85])), dt_steps=16)
    torch.testing.assert_close(out.phase, torch.full((4,), 0.25, dtype=torch.float64))
    torch.testing.assert_close(out.phase_obs, torch.tensor([[1.0, 0.0]] * 4, dtype=torch.float64), atol=1e-12, rtol=0)


def _cycle(robot, cmd, m=64, **cfg):
    """Reference over one cycle (m phases) for each command row: outputs stacked [m, N, ...]."""
    n = cmd.shape[0]
    ref = _ref(robot, n, **cfg)
    outs = [ref.compute(cmd, phase=torch.full((n,), k / m, dtype=torch.float64)) for k in range(m)]
    return outs


def test_stance_swing_alternation(robot):
    cmd = torch.tensor([[0.6, 0.1, 0.3, 0.85]], dtype=torch.float64)
    m = 400
    outs = _cycle(robot, cmd, m=m)
    st = torch.stack([o.stance_mask[0] for o in outs])  # [m, 2]
    h = torch.stack([o.foot_height_ref[0] for o in outs])
    s = torch.sin(2 * math.pi * torch.arange(m, dtype=torch.float64) / m)
    left_rule = (s >= 0) | (s.abs() < 0.1)
    right_rule = (s < 0) | (s.abs() < 0.1)
    away = (s.abs() - 0.1).abs() > 1e-9  # exact switching instants are rounding-dependent
    assert (st[away, 0] == left_rule[away]).all() and (st[away, 1] == right_rule[away]).all()
    assert st.any(-1).all()  # never both feet in the air
    assert (st.all(-1) == (s.abs() < 0.1))[away].all()  # double support only in the band
    assert (h[st] == 0).all() and (h[~st] > 0).all()
    assert h[:, 0].max() == pytest.approx(0.08, abs=1e-4) and h[:, 1].max() == pytest.approx(0.08, abs=1e-4)
    # left swings in the second half of the cycle, right in the first
    assert (~st[: m // 2, 0]).sum() == 0 and (~st[m // 2:, 1]).sum() == 0
    # no band: exactly the sin rule, one foot in stance at a time
    st0 = torch.stack([o.stance_mask[0] for o in _cycle(robot, cmd, m=m, double_support=0.0)])
    assert (st0[:, 0] != st0[:, 1]).all()


def test_foot_trajectories(robot):
    """Stance feet move at -(v + ω × r0); touch-down/lift-off at ±D/2 (±v T/4 without band)."""
    v, w = 0.5, 0.4
    cmd = torch.tensor([[v, 0.0, 0.0, 0.85], [0.0, 0.0, w, 0.85]], dtype=torch.float64)
    m = 640
    outs = _cycle(robot, cmd, m=m, double_support=0.0)
    pos = torch.stack([o.foot_pos_ref for o in outs])  # [m, N, 2, 3]
    st = torch.stack([o.stance_mask for o in outs])
    vel = (pos.roll(-1, 0) - pos) / (T_C / m)
    both = st & st.roll(-1, 0)
    # forward walking: stance feet move backwards at v
    torch.testing.assert_close(vel[:, 0, :, 0][both[:, 0]], torch.full_like(vel[:, 0, :, 0][both[:, 0]], -v))
    # turning in place: left foot (y > 0) moves forward, right backwards: -(ω × r0)_x = ω r0_y
    fy = 0.15
    assert torch.allclose(vel[:, 1, 0, 0][both[:, 1, 0]], torch.tensor(w * fy, dtype=torch.float64))
    assert torch.allclose(vel[:, 1, 1, 0][both[:, 1, 1]], torch.tensor(-w * fy, dtype=torch.float64))
    # symmetric footstep about the hip: x in [-v T/4, v T/4] (touch-down ahead, lift-off behind)
    x = pos[:, 0, 0, 0]
    lift = x[m // 2]  # left lift-off at φ = 1/2
    assert lift.item() == pytest.approx(-v * T_C / 4, abs=1e-9)
    assert x[0].item() == pytest.approx(v * T_C / 4, abs=1e-9)  # touch-down at φ = 0
    assert x[st[:, 0, 0]].max() <= v * T_C / 4 + 1e-12 and x[st[:, 0, 0]].min() >= -v * T_C / 4 - 1e-12
    # continuous trajectories (no jump at the switches), lateral position nominal
    step = (pos.roll(-1, 0) - pos).norm(dim=-1).max()
    assert step < 3 * v * (T_C / m) * 3
    torch.testing.assert_close(pos[..., 1].abs(), torch.full_like(pos[..., 1], fy))
    # swing foot: zero velocity relative to the ground at lift-off and touch-down (= stance vel)
    swing_vel = vel[:, 0, 0, 0][~st[:, 0, 0]]
    assert swing_vel[0].item() == pytest.approx(-v, abs=0.05) and swing_vel[-1].item() == pytest.approx(-v, abs=0.05)
    # pelvis at the commanded height: stance soles at -z*, swing soles at h - z*
    torch.testing.assert_close(pos[..., 2], torch.stack([o.foot_height_ref for o in outs]) - 0.85)


def test_fk_of_q_ref_reproduces_reference(robot):
    rng = np.random.default_rng(0)
    n = 24
    cmd = torch.as_tensor(
        np.c_[rng.uniform(-0.6, 1.0, n), rng.uniform(-0.4, 0.4, n), rng.uniform(-1.0, 1.0, n),
              rng.uniform(0.75, 0.92, n)]
    )  # inside the reachable walking envelope (see test_low_heights_reduce_the_clearance)
    outs = _cycle(robot, cmd, m=32)
    pos = torch.cat([o.foot_pos_ref for o in outs]).numpy()
    q_ref = torch.cat([o.q_ref for o in outs]).numpy()
    reach = torch.cat([o.reachable for o in outs]).numpy()
    assert reach.all()
    q = np.tile(robot.default_pos, (len(q_ref), 1))
    q[:, :12] = q_ref
    fk = mujoco_fk(robot.compile(), robot, q, frames=robot.foot_sites)
    for i, s in enumerate(robot.foot_sites):
        assert np.abs(fk[s][0] - pos[:, i]).max() < 1e-3
        assert np.abs(fk[s][0] - pos[:, i]).max() < 1e-8  # exact in fact
        assert np.abs(fk[s][1][:, 2, 2] - 1).max() < 1e-9  # soles flat


def test_float32_matches_float64(robot):
    cmd = torch.tensor([[0.7, -0.2, 0.3, 0.8]] * 8, dtype=torch.float64)
    r64 = _ref(robot, 8, seed=3)
    r32 = _ref(robot, 8, seed=3, dtype=torch.float32)
    phase = torch.linspace(0, 1, 8, dtype=torch.float64)
    a = r64.compute(cmd, phase=phase)
    b = r32.compute(cmd.float(), phase=phase.float())
    assert b.q_ref.dtype == torch.float32
    torch.testing.assert_close(b.q_ref.double(), a.q_ref, atol=1e-4, rtol=0)
    torch.testing.assert_close(b.foot_pos_ref.double(), a.foot_pos_ref, atol=1e-5, rtol=0)


def test_zero_command_stands_on_the_offset_pose(robot):
    n = 50
    z = torch.linspace(0.55, 0.97, n, dtype=torch.float64)
    cmd = torch.zeros(n, 4, dtype=torch.float64)
    cmd[:, 3] = z
    ref = _ref(robot, n)
    table = HeightOffsetTable.from_robot(robot)
    for k in range(5):
        out = ref.update(cmd, dt_steps=7)
        assert out.standing.all() and out.stance_mask.all() and (out.foot_height_ref == 0).all()
        torch.testing.assert_close(out.q_ref, table(z), atol=1e-7, rtol=0)
    # explicit standing mask overrides a non-zero command
    cmd[:, 0] = 0.5
    standing = torch.arange(n) % 2 == 0
    out = ref.compute(cmd, standing=standing)
    assert (out.standing == standing).all() and out.stance_mask[standing].all()
    torch.testing.assert_close(out.q_ref[standing], table(z[standing]), atol=1e-7, rtol=0)
    assert not out.stance_mask[~standing].all()


def test_low_heights_reduce_the_clearance(robot):
    cmd = torch.tensor([[0.0, 0.0, 0.3, 0.55], [0.0, 0.0, 0.3, 0.60]], dtype=torch.float64)
    outs = _cycle(robot, cmd, m=64)
    h = torch.stack([o.foot_height_ref for o in outs])
    assert h[:, 0].max().item() == pytest.approx(0.05, abs=1e-3)  # z* - min_leg_height (0.50)
    assert h[:, 1].max().item() == pytest.approx(0.08, abs=1e-3)
    assert torch.stack([o.reachable for o in outs]).all()


def test_unreachable_reference_is_flagged_and_clamped(robot):
    # deep squat + long steps: the rear foot needs more ankle dorsiflexion than -1.222 rad
    cmd = torch.tensor([[0.5, 0.0, 0.0, 0.55]], dtype=torch.float64)
    outs = _cycle(robot, cmd, m=64)
    reach = torch.stack([o.reachable for o in outs])
    q = torch.stack([o.q_ref for o in outs])
    assert not reach.all() and reach.any()
    lo, hi = torch.as_tensor(robot.joint_range[:12].T)
    assert ((q >= lo) & (q <= hi)).all() and torch.isfinite(q).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_cuda(robot):
    g = torch.Generator(device="cuda").manual_seed(0)
    ref = GaitReference(1024, robot=robot, device="cuda", generator=g)
    cmd = torch.tensor([0.5, 0.0, 0.2, 0.85], device="cuda").expand(1024, 4)
    out = ref.update(cmd)
    assert out.q_ref.device.type == "cuda" and out.q_ref.shape == (1024, 12)


def test_turning_soles_keep_their_heading_in_stance(robot):
    """turn_with_hip_yaw: while the pelvis turns at ω, a stance sole's yaw relative to the pelvis falls at -ω (it
    keeps its heading in the world), from +ω β T_c / 2 at touch-down to -ω β T_c / 2 at lift-off; the soles stay
    flat and where the reference puts them. Checked with MuJoCo's FK of q_ref (the robot's own joint axes)."""
    w = 0.6
    cmd = torch.tensor([[0.0, 0.0, w, 0.85], [0.3, 0.1, -w, 0.80], [0.5, 0.0, 0.0, 0.85]], dtype=torch.float64)
    m = 64
    # the whole walking command range is reachable with the yaw (float64 tolerance; the fastest turn, both heights)
    fast = torch.tensor([[0.0, 0.0, 0.8, 0.80], [1.0, 0.4, -0.8, 0.93], [-0.6, -0.4, 0.8, 0.80]], dtype=torch.float64)
    assert torch.stack([o.reachable for o in _cycle(robot, fast, m=m, turn_with_hip_yaw=True)]).all()
    outs = _cycle(robot, cmd, m=m, turn_with_hip_yaw=True)
    pos = torch.cat([o.foot_pos_ref for o in outs]).numpy()
    q_ref = torch.cat([o.q_ref for o in outs]).numpy()
    assert torch.cat([o.reachable for o in outs]).all()
    q = np.tile(robot.default_pos, (len(q_ref), 1))
    q[:, :12] = q_ref
    fk = mujoco_fk(robot.compile(), robot, q, frames=robot.foot_sites)
    stance = torch.stack([o.stance_mask for o in outs]).numpy()  # [m, N, 2]
    beta = 0.5 + 2 * math.asin(0.1) / (2 * math.pi)  # the stance fraction with the default double support
    amp = w * beta * T_C / 2
    for i, s in enumerate(robot.foot_sites):
        p, R = fk[s]
        assert np.abs(p - pos[:, i]).max() < 2e-3  # where the reference puts the sole
        assert np.abs(R[:, 2, 2] - 1).max() < 1e-6  # flat
        yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0]).reshape(m, 3)
        assert np.abs(yaw[:, 2]).max() < 1e-9  # no yaw command: no sole yaw
        for k, sign in ((0, 1.0), (1, -1.0)):
            st = stance[:, k, i]
            rate = (np.roll(yaw[:, k], -1) - yaw[:, k]) / (T_C / m)
            both = st & np.roll(st, -1)
            np.testing.assert_allclose(rate[both], -sign * w, rtol=0.08)  # the sole keeps its world heading
            assert np.abs(yaw[st, k]).max() == pytest.approx(amp, rel=0.08)  # ±ω β T_c / 2 over the stance
