"""One short scenario (b) episode end to end in MuJoCo C with the shipped policy and the rendered depth camera:
find the top box in the depth image, walk to the pallet, squat, grasp (weld on contact), lift 5 kg, back off, turn,
walk it 3 m to the place station, squat and put it down (the paper's carry; about 40 s simulated)."""
import json

import numpy as np
import pytest

import lalo
from lalo.task.depth_perception import DepthBoxEstimator, DepthBoxEstimatorConfig
from lalo.task.episode import TASK_HEAD_CAMERA, TaskEpisode, _VideoSink
from lalo.task.perception import GroundTruthBoxEstimator, GroundTruthEstimatorConfig
from lalo.task.scene import TrialConfig
from lalo.task.trials import sample_trials

LOOKING = ("seek", "nav_turn", "nav_walk", "nav_align", "nav_approach", "nav_stop", "squat")


class RecordingDepthEstimator(DepthBoxEstimator):
    """DepthBoxEstimator that records the frames it gets."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.frames = []

    def estimate(self, obs):
        self.frames.append((obs.time, None if obs.depth is None else obs.depth.shape, int((obs.depth > 0).sum())))
        return super().estimate(obs)


def test_scenario_b_one_box_end_to_end_with_depth_perception():
    # the paper's carry: the shipped policy (iteration 1796 of 2026-12-25) walks with the box. With carry="waist" it
    # walked 0.6 m off during this episode's waist swing (the 2-box `lalo-task pallet` and 10 seed-17 trials did not)
    trial = TrialConfig(scenario="pallet", num_boxes=1, carry="walk", box_mass=5.0)
    est = RecordingDepthEstimator(DepthBoxEstimatorConfig(target="topmost", track=True))
    period = 0.25
    ep = TaskEpisode(lalo.default_policy(), trial, est, camera=TASK_HEAD_CAMERA, perception_period=period)
    box = ep.model.body("box_0").id
    lifted = []
    orig = ep.machine.step

    def step(obs):  # record how high the box is while the machine says it is carried
        act = orig(obs)
        if act.phase.value in ("lift", "back_off", "nav_turn", "nav_walk"):
            lifted.append(float(ep._data.xpos[box][2]))
        return act

    ep.machine.step = step
    res = ep.run(max_time=60.0)
    assert res.success, (res.reason, res.transitions[-3:])
    assert res.cycles_done == 1 and not res.fell and res.drops == 0
    assert res.placement_error[0] < 0.10
    assert max(lifted) > 0.75 + 0.04  # the box left the pallet top (centre 0.75): it was carried, not pushed
    phases = [b for _, _, b, _ in res.transitions]
    assert phases[-1] == "done" and "grasp" in phases and "back_off" in phases and "nav_walk" in phases
    line = res.metrics_line()
    assert "success=1" in line and "placement_err_cm=" in line and "est_err_cm/deg=" in line
    json.dumps(res.to_json(), default=str)
    # the estimator saw rendered depth images, at the perception rate, only while the machine looked for the box
    assert est.frames and all(shape == (TASK_HEAD_CAMERA.height, TASK_HEAD_CAMERA.width) and valid > 1000
                              for _, shape, valid in est.frames)
    t_planned = next(t for t, a, b, _ in res.transitions if a == "squat" and b == "reach")
    assert res.frames == len(est.frames)
    assert 0.6 * t_planned / period <= res.frames <= t_planned / period + 2
    assert max(t for t, _, _ in est.frames) <= t_planned + 1e-6
    # the estimates it used, against the true box
    assert res.estimate_error and max(res.estimate_error) < 0.03 and max(res.estimate_rot_error_deg) < 5.0
    assert res.pose_error[0] < 0.03


def test_the_papers_carry_with_a_stand_mode_policy():
    """Scenario (b) with the paper's carry (``carry="walk"``): pick the top box, back off, turn, walk it 3 m to the
    place station, stop, squat and put it down. The policy is iteration 514 of 2026-12-25, which has a stand mode,
    so the machine's "auto" rules resolve to its set: no stand correction, sidestep, the slow loaded approach, the
    back-off. Trial 4 of ``lalo-task trials pallet -n 10 --seed 17 --carry walk`` (5 kg). Without the loaded
    approach this policy fell 0.7 m past the place pose, and without the back-off its turn at the pallet swept the
    lower box onto the floor. First cycle only (~42 s simulated, ~15 s wall)."""
    from lalo.cli.task import make_estimator

    trial = sample_trials("pallet", 10, seed=17, mass=(5.0, 5.0), num_boxes=2, carry="walk")[3]
    policy = lalo.default_policy("lalo-2026-12-25-h200-omni_task-iter514")
    ep = TaskEpisode(policy, trial, make_estimator(trial, "truth"))   # the true poses with the trial's noise
    cfg = ep.machine.cfg
    assert (cfg.loaded_approach, cfg.back_off, cfg.loaded_stand_vx) == ("on", "on", 0.0)
    lower = ep.model.body("box_1").id
    z0 = float(ep.model.body_pos[lower][2])
    res = ep.run(max_time=48.0)
    assert res.cycles_done >= 1 and not res.fell and res.drops == 0, (res.reason, res.transitions[-4:])
    assert res.placement_error[0] < 0.10
    assert abs(float(ep._data.xpos[lower][2]) - z0) < 0.01   # the lower box is still on the pallet
    phases = [b for _, _, b, _ in res.transitions]
    after_lift = phases[phases.index("lift"):]
    assert after_lift[1] == "back_off" and "nav_walk" in after_lift  # backed off, then walked with the box
    assert "swing" not in phases


def test_box_mass_loads_the_hands():
    """With the weld active, the box weight reaches the arms: shoulder torque rises by about the box's moment."""
    # the paper's carry: the shipped policy (iteration 1796 of 2026-12-25) walks with the box. With carry="waist" it
    # walked 0.6 m off during this episode's waist swing (the 2-box `lalo-task pallet` and 10 seed-17 trials did not)
    trial = TrialConfig(scenario="pallet", num_boxes=1, carry="walk", box_mass=5.0)
    ep = TaskEpisode(lalo.default_policy(), trial, GroundTruthBoxEstimator(GroundTruthEstimatorConfig(target="topmost")))
    res = ep.run(max_time=12.0)  # up to the lift
    assert any(b == "lift" for _, _, b, _ in res.transitions), res.transitions
    d = ep._data
    assert ep.grasp.held == "box_0"
    # weld constraint force on the box (world z) carries its weight
    import mujoco
    total = 0.0
    for eq in ep.grasp.boxes["box_0"][1]:
        rows = [i for i in range(d.nefc) if d.efc_type[i] == mujoco.mjtConstraint.mjCNSTR_EQUALITY and d.efc_id[i] == eq]
        total += float(np.abs(d.efc_force[rows]).sum())
    assert total > 0.5 * 5.0 * 9.81


def test_bad_trial_config_is_rejected():
    with pytest.raises(ValueError, match="scenario"):
        TrialConfig(scenario="shelf")
    with pytest.raises(ValueError, match="box_mass"):
        TrialConfig(box_mass=0.0)
    with pytest.raises(ValueError, match="carry"):
        TrialConfig(carry="fly")


def test_video_sink_writes_a_file(tmp_path):
    sink = _VideoSink(tmp_path / "v.mp4", fps=10.0, size=(64, 48))
    for k in range(5):
        sink.add(np.full((48, 64, 3), 40 * k, dtype=np.uint8))
    sink.close()
    assert sink.path.exists() and sink.path.stat().st_size > 0
