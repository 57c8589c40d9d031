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
