"""The configured recipe pays the wanted gait best for every command class (issue #17, deliverable 1).

Runs the real env (MuJoCo Warp on the CPU) with the Hydra config lalo-train uses: one world per
(class, behaviour), the follower harnessed on its commanded path (lalo.eval.reward_landscape)."""
import pytest

from lalo.eval.reward_landscape import COMMAND_CLASSES, fallbacks, main, reward_landscape

MARGIN = 0.4
"""reward/s by which following the reference must beat the best fallback (about 5 % of the total)."""
DURATION, WARMUP = 1.28, 0.5  # two gait cycles after the start from the stand pose


@pytest.fixture(scope="module")
def omni():
    return reward_landscape([], duration=DURATION, warmup=WARMUP)  # the default recipe (omni_task: omni's reward)


@pytest.fixture(scope="module")
def paper():
    return reward_landscape(["recipe=paper"], duration=DURATION, warmup=WARMUP)


@pytest.mark.parametrize("cc", [c.name for c in COMMAND_CLASSES])
def test_the_default_recipe_pays_the_reference_gait_best(omni, cc: str) -> None:
    margin, best = omni.margin(cc)
    assert margin >= MARGIN, f"{cc}: following the reference beats {best} by only {margin:+.2f}/s\n{omni.table()}"


def test_the_follower_walks_and_the_harness_does_not_carry_it(omni) -> None:
    for cc in COMMAND_CLASSES:
        follow = omni.cell(cc.name, "follow")
        assert follow.mean_alive_s == pytest.approx(DURATION, abs=0.02), cc.name
        assert follow.assist_N < 0.75 * omni.body_weight_N, f"{cc.name}: the harness carries the robot"
        assert omni.cell(cc.name, "stand").assist_N == 0.0  # the stander is free
    fwd = omni.cell("forward", "follow").per_second
    assert fwd["lin_vel_tracking"] > 0.95 * 1.2  # it moves at the command
    assert fwd["feet_contact_consistency"] > 0.6 * 1.2  # on the reference's stance schedule
    # stepping in place in the stand mode is charged: contacts off the stand schedule, the stand pose left
    stand = omni.cell("stand", "in_place").per_second
    assert stand["feet_contact_consistency"] < omni.cell("stand", "follow").per_second["feet_contact_consistency"] - 0.3


def test_a_turn_made_with_the_hips_is_not_charged(omni) -> None:
    """The default recipe's reference turns its soles with the yaw command (env.reference.turn_with_hip_yaw) and
    hip_deviation measures the hip yaw from it (yaw_from_reference): the turning follower keeps the whole term,
    and a robot that does not turn its hips under a turn command pays for it. With hip yaw 0 in q_ref the same
    physical turn lost 0.17/s of it (2.56 s landscape, 2026-12-25; docs/recipes.md)."""
    weight = 0.5
    follow = omni.cell("turn", "follow").per_second
    assert follow["hip_deviation"] > 0.97 * weight
    for fallback in ("stand", "in_place"):
        assert omni.cell("turn", fallback).per_second["hip_deviation"] < follow["hip_deviation"] - 0.1, fallback
    assert omni.cell("forward", "follow").per_second["hip_deviation"] > 0.97 * weight  # no yaw command, no yaw


def test_the_paper_recipe_stands_at_a_zero_walk_command_and_half_speed_pays(paper) -> None:
    """What the 2026-12-14 policy learnt from: no stepping in place, and walking at half speed nearly as good."""
    in_place = paper.cell("in_place", "follow").per_second
    assert in_place["feet_contact_consistency"] == pytest.approx(1.2, abs=0.01)  # both feet down: it stands
    weak = [cc.name for cc in COMMAND_CLASSES if cc.mode == "walk" and any(cc.command[:3]) and paper.margin(cc.name)[0] < MARGIN]
    assert {"lateral", "slow_forward"} <= set(weak), paper.table()


def test_fallbacks_are_the_distinct_motions() -> None:
    by = {c.name: c for c in COMMAND_CLASSES}
    assert fallbacks(by["forward"]) == ("stand", "in_place", "half")
    assert fallbacks(by["in_place"]) == ("stand",)
    assert fallbacks(by["squat"]) == ("in_place",)


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="duration"):
        reward_landscape([], duration=0.0)
    with pytest.raises(SystemExit):
        main(["--classes", "moonwalk"])
