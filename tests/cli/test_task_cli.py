"""lalo-task: scenario (b) with one box from the command line, with its video and metrics line."""
import json

from lalo.cli.task import TruthWithNoise, main


def test_lalo_task_pallet_one_box_writes_video_and_metrics(tmp_path, capsys):
    rc = main(["pallet", "--boxes", "1", "--out", str(tmp_path), "--max-time", "45", "--video-size", "160", "120"])
    out = capsys.readouterr().out
    line = next(s for s in out.splitlines() if s.startswith("scenario=pallet"))
    assert rc == 0, out
    assert "success=1" in line and "cycles=1/1" in line and "falls=0" in line
    video = next(tmp_path.glob("pallet.*"))
    assert video.suffix in (".mp4", ".gif") and video.stat().st_size > 1000
    res = json.loads((tmp_path / "pallet.json").read_text())
    assert res["success"] and res["trial"]["scenario"] == "pallet"


def test_truth_with_noise_perturbs_by_the_given_std():
    import numpy as np

    from lalo.task.perception import CameraObservation

    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 0.8]
    est = TruthWithNoise(pos_std=0.01, yaw_std_deg=2.0, seed=0)
    obs = CameraObservation(time=0.0, T_world_camera=np.eye(4), intrinsics=np.eye(3), ground_truth=[T])
    errs = np.array([est.estimate(obs)[0].T_world_box[:3, 3] - T[:3, 3] for _ in range(400)])
    assert 0.008 < errs.std() < 0.012
    assert np.allclose(TruthWithNoise().estimate(obs)[0].T_world_box, T)
