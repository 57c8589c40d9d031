"""The batched MuJoCo Warp trial runner (CPU Warp, 3 worlds, 1 s) against the MuJoCo C deployment loop."""
import numpy as np
import pytest
import torch

import lalo
from lalo.task.batched import BatchedTrials, canonical_box_rotations
from lalo.task.boxes import canonical_box_pose
from lalo.task.episode import TaskEpisode
from lalo.task.perception import GroundTruthBoxEstimator, GroundTruthEstimatorConfig
from lalo.task.phases import MachineConfig
from lalo.task.scene import TrialConfig
from lalo.task.trials import summarize

# world 0 is replayed in MuJoCo C: its box is off and turned and the robot faces the box (pick_heading="box"), so it
# turns first, then walks
MACHINE = MachineConfig(pick_heading="box")
TRIALS = [TrialConfig(scenario="pallet", seed=4, pallet_height=0.42, box_mass=8.0, box_offset=(0.03, -0.02),
                      box_yaw_deg=7.0, box_friction=0.9),
          TrialConfig(scenario="pallet", seed=5, pallet_height=0.50, box_mass=2.0, box_offset=(-0.04, 0.05),
                      box_yaw_deg=-9.0, box_friction=0.6),
          TrialConfig(scenario="pallet", seed=6, pallet_height=0.40, box_mass=10.0, box_friction=1.0,
                      perception_pos_std=0.01, perception_yaw_std_deg=2.0)]
T_MAX = 1.0


@pytest.fixture(scope="module")
def runs():
    batched = BatchedTrials(lalo.default_policy(), TRIALS, machine=MACHINE)
    results = batched.run(max_time=T_MAX)
    ep = TaskEpisode(lalo.default_policy(), TRIALS[0], GroundTruthBoxEstimator(GroundTruthEstimatorConfig(
        target="topmost", box_size=TRIALS[0].box_size)), perception_period=0.1, machine=MACHINE)
    c = ep.run(max_time=T_MAX)
    return batched, results, ep, c


def test_batched_world_follows_the_mujoco_c_loop(runs):
    batched, results, ep, c = runs
    r = results[0]
    assert [(a, b) for _, a, b, _ in r.transitions] == [(a, b) for _, a, b, _ in c.transitions]
    assert [a for a, _, _, _ in r.transitions] == pytest.approx([a for a, _, _, _ in c.transitions], abs=0.02)
    assert [b for _, _, b, _ in r.transitions][-1] == "nav_walk"   # it turned and walks
    q_w = batched.sim.qpos[0].double().numpy()
    q_c = ep._data.qpos
    assert np.abs(q_w[:3] - q_c[:3]).max() < 2e-3, (q_w[:3], q_c[:3])          # pelvis within 2 mm after 1 s
    assert np.abs(q_w[ep.qadr] - q_c[ep.qadr]).max() < 0.02                      # joints
    assert r.frames == c.frames and r.duration == pytest.approx(c.duration)
    assert r.height_error["walk"] == pytest.approx(c.height_error["walk"], abs=1e-3)
    assert len(r.estimate_error) == len(c.estimate_error) > 0
    assert np.mean(r.estimate_error) < 1e-5 and np.mean(c.estimate_error) < 1e-5


def test_each_world_gets_its_own_trial(runs):
    batched, results, _, _ = runs
    sim, m = batched.sim, batched.model
    boxes = batched.box_bodies
    masses = sim.model_field("body_mass")[:, boxes].numpy()
    assert masses == pytest.approx(np.array([[t.box_mass] * 2 for t in TRIALS]), rel=1e-6)
    fr = sim.model_field("geom_friction")[:, [m.geom(f"box_{i}").id for i in range(2)], 0].numpy()
    assert fr == pytest.approx(np.array([[t.box_friction] * 2 for t in TRIALS]), rel=1e-6)
    # after 1 s the boxes rest on each world's own pallet stack, at its offset and yaw
    pos = sim.xpos[:, boxes].double().numpy()
    for w, t in enumerate(TRIALS):
        top_box = pos[w, 0]
        assert top_box[2] == pytest.approx(t.pallet_height + 0.15 + 0.30, abs=5e-3), w
        assert top_box[:2] == pytest.approx(np.array([2.0, 0.0]) + np.array(t.box_offset), abs=5e-3), w
        quat = sim.xquat[w, boxes[0]].double().numpy()
        yaw = np.degrees(2 * np.arctan2(quat[3], quat[0]))
        assert yaw == pytest.approx(t.box_yaw_deg, abs=0.5), w
    # perception noise per trial: none for worlds 0 and 1, 1 cm / 2 deg for world 2
    assert np.mean(results[2].estimate_error) > 2e-3 and np.mean(results[1].estimate_error) < 1e-5


def test_results_make_the_report(runs):
    _, results, _, _ = runs
    assert [r.trial for r in results] == TRIALS
    s = summarize(results)["pallet"]
    for key in ("trials", "success_rate", "cycles_done", "cycle_time_s", "drops", "falls", "placement_error_m",
                "pose_error_m", "estimate_error_m", "height_error_m", "failures", "success_by_mass"):
        assert key in s
    assert s["trials"] == 3 and s["falls"] == 0 and s["success_rate"] == 0.0   # 1 s: still walking to the box
    assert sum(s["failures"].values()) == 3 and all(k.startswith("stopped in phase nav_") for k in s["failures"])
    assert set(s["height_error_m"]) == {"walk"} and s["success_by_mass"]["8-10 kg"]["trials"] == 2


def test_canonical_frame_matches_the_c_estimator():
    rng = np.random.default_rng(0)
    size = np.array([0.30, 0.40, 0.30])
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.uniform(-2, 2, 3)
        view = rng.uniform(-2, 2, 3)
        want, _ = canonical_box_pose(T, size, view_from=view)
        got, _ = canonical_box_rotations(torch.tensor(R), torch.tensor(T[:3, 3]), size, torch.tensor(view))
        assert got.numpy() == pytest.approx(want[:3, :3], abs=1e-9)


def test_bad_batches_are_refused():
    with pytest.raises(ValueError, match="same scenario"):
        BatchedTrials(lalo.default_policy(), [TrialConfig(scenario="pallet"), TrialConfig(scenario="rack")])
    with pytest.raises(ValueError, match="carry='waist'"):
        BatchedTrials(lalo.default_policy(), [TrialConfig(carry="walk")])


def test_rack_worlds_get_their_shelf_heights():
    trials = [TrialConfig(scenario="rack", rack_height=0.72, seed=1), TrialConfig(scenario="rack", rack_height=0.88,
                                                                                   seed=2, box_offset=(0.0, 0.04))]
    bt = BatchedTrials(lalo.default_policy(), trials)
    res = bt.run(max_time=0.3)
    pos = bt.sim.xpos[:, bt.box_bodies].double().numpy()
    for w, t in enumerate(trials):
        assert pos[w, :, 2] == pytest.approx(t.rack_height + 0.15, abs=5e-3), w   # every box on its own shelf
        assert pos[w, :, 1].mean() == pytest.approx(t.box_offset[1], abs=5e-3)
    assert all(r.transitions and r.transitions[0][1] == "seek" for r in res)
