"""It stands: under PD at q_off(z) for 5 s, upright, pelvis within 2 cm of z (MuJoCo C and Warp)."""
from __future__ import annotations

import pytest

from lalo import load_robot
from lalo.eval.stand import stand

# heights across the range where the passive PD stance holds 2 cm (below ~0.72 m the knee's
# PD compliance alone sags more than 2 cm; the policy corrects that, see docs/robot.md)
HEIGHTS = [0.95, 0.891, 0.82, 0.75]


@pytest.mark.parametrize("engine", ["mujoco", "warp"])
def test_stands_for_5_s_at_several_heights(engine):
    results = stand(load_robot(), HEIGHTS, duration=5.0, engine=engine)
    for r in results:
        assert r.upright, f"{engine}: fell at z*={r.height_cmd} (tilt {r.tilt_max_deg:.1f} deg)"
        assert r.height_max_err < 0.02, f"{engine}: z*={r.height_cmd}: pelvis off by {100 * r.height_max_err:.2f} cm"


def test_low_squat_stays_upright():
    (r,) = stand(load_robot(), [0.62], duration=5.0)
    assert r.upright and r.height_max_err < 0.05


def _rise_under_pd(z0: float, z1: float, ramp_s: float) -> tuple[float, float]:
    """PD at q_off(z(t)) in MuJoCo C: z0 for 1 s, then to z1 as a step (ramp_s = 0) or a linear ramp;
    returns (final pelvis height above the soles, max tilt in degrees) after 4 s."""
    import mujoco
    import numpy as np
    import torch

    from lalo.eval.stand import _initial_qpos
    from lalo.kinematics.offset import HeightOffsetTable

    robot = load_robot()
    table, model = HeightOffsetTable.for_robot(robot), robot.compile("flat")
    legs = robot.ids("legs")
    d = mujoco.MjData(model)
    d.qpos[:], d.ctrl[:] = _initial_qpos(robot, model, table, z0)
    mujoco.mj_forward(model, d)
    tilt = 0.0
    for i in range(int(4.0 / model.opt.timestep)):
        t = i * model.opt.timestep
        z = z0 if t < 1.0 else (z1 if ramp_s == 0 else z0 + (z1 - z0) * min(1.0, (t - 1.0) / ramp_s))
        d.ctrl[legs] = table(torch.tensor([z], dtype=torch.float64)).numpy()[0]
        mujoco.mj_step(model, d)
        w = d.qpos[3:7]
        tilt = max(tilt, float(np.degrees(2 * np.arcsin(min(1.0, np.hypot(w[1], w[2]))))))
    return float(d.qpos[2] - min(d.site(s).xpos[2] for s in robot.foot_sites)), tilt


def test_a_step_up_in_q_off_topples_a_ramp_does_not():
    """Why commands.height_rate exists (docs/environment.md): a step of z_b* is a step of the PD targets."""
    h, tilt = _rise_under_pd(0.65, 0.891, ramp_s=0.0)
    assert tilt > 60, f"step 0.65 -> 0.891 m stayed upright (tilt {tilt:.1f} deg)"
    h, tilt = _rise_under_pd(0.65, 0.891, ramp_s=0.5)
    assert tilt < 20 and abs(h - 0.891) < 0.02, f"0.5 s ramp: h {h:.3f} m, tilt {tilt:.1f} deg"
