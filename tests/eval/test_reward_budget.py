"""The reward budget of fixed behaviours (lalo.eval.reward_budget) on the CPU."""
import math

import pytest

from lalo.eval.reward_budget import format_budgets, main, reward_budget


def test_standing_under_a_walk_command_pays_the_tracking_kernel_of_the_command() -> None:
    b = reward_budget("stand", [0.5, 0.0, 0.0, 0.891], num_envs=2, duration=0.3)
    assert b.survived == 1.0 and b.mean_alive_s == pytest.approx(0.3)
    # a stander's speed error is the command: 1.2 exp(-4 * 0.5^2) per second, up to its small drift
    assert b.per_second["lin_vel_tracking"] == pytest.approx(1.2 * math.exp(-1.0), abs=0.1)
    assert b.per_second["low_speed_consistency"] < 0  # |vx| < 0.5 |vx*| is penalised
    assert b.per_second["contact_force"] == 0.0       # two feet share the weight: far below F_max
    assert b.total == pytest.approx(sum(b.per_second.values()))
    assert "| **total** |" in format_budgets([b])


def test_the_reference_behaviour_moves_the_feet() -> None:
    b = reward_budget("reference", [0.5, 0.0, 0.0, 0.891], num_envs=2, duration=0.3)
    s = reward_budget("stand", [0.5, 0.0, 0.0, 0.891], num_envs=2, duration=0.3)
    assert b.per_second["action_smoothness"] < s.per_second["action_smoothness"] == 0.0


def test_the_shipped_policy_walks_for_more_than_standing_pays() -> None:
    from lalo.policies import default_policy

    cmd = [0.5, 0.0, 0.0, 0.85]
    pol = reward_budget("policy", cmd, num_envs=2, duration=2.0, policy_dir=str(default_policy()))
    stand = reward_budget("stand", cmd, num_envs=2, duration=2.0, policy_dir=str(default_policy()))
    assert pol.survived == 1.0
    assert pol.per_second["lin_vel_tracking"] > stand.per_second["lin_vel_tracking"] + 0.2
    assert pol.total > stand.total


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="unknown behaviour 'walk'"):
        reward_budget("walk", [0.5, 0.0, 0.0, 0.891])
    with pytest.raises(ValueError, match="vx, vy, wz"):
        reward_budget("stand", [0.5, 0.0])
    with pytest.raises(ValueError, match="needs policy_dir"):
        reward_budget("policy", [0.5, 0.0, 0.0, 0.891])
    with pytest.raises(SystemExit):
        main(["--behaviours", "dance"])
    with pytest.raises(SystemExit):
        main(["--behaviours", "policy"])
