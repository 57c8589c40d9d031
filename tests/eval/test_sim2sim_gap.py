"""The shipped default policy gives the same metrics in MuJoCo Warp (LaloEnv) and in the MuJoCo C
deployment loop built from its policy.json alone (experiments/sim2sim_gap.py, short)."""
import importlib.util
from pathlib import Path

import pytest
import torch

from lalo.policies import default_policy

ROOT = Path(__file__).resolve().parents[2]
POLICY = default_policy()


def _gap_module():
    spec = importlib.util.spec_from_file_location("sim2sim_gap", ROOT / "experiments" / "sim2sim_gap.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("command", [[0.0, 0.0, 0.0, 0.891], [0.0, 0.0, 0.0, 0.65]], ids=["stand", "squat"])
def test_warp_and_mujoco_c_agree_on_a_trained_policy(command):
    gap = _gap_module()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        warp = gap.warp_run(str(POLICY), command, episodes=2, duration=1.5, latency_ms=20.0, seed=0)
        mjc = gap.mujoco_run(str(POLICY), command, episodes=2, duration=1.5, latency_ms=20.0, seed=0)
    finally:
        torch.set_num_threads(threads)
    assert warp["survival_rate"] == mjc["survival_rate"] == 1.0
    # equal to a tenth of a millimetre: 0 ms latency in MuJoCo C against 20 ms in Warp already differs by 0.15 mm
    # within the 2 cm target (the shipped policy squats to 0.65 m with 1.2 cm over these 1.5 s), equal to 0.1 mm
    assert warp["height_error"] < 0.02 and abs(warp["height_error"] - mjc["height_error"]) < 1e-4
    assert abs(warp["lin_vel_error"] - mjc["lin_vel_error"]) < 1e-3
    assert abs(warp["yaw_rate_error"] - mjc["yaw_rate_error"]) < 3e-3
