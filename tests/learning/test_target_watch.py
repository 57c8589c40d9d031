"""Time to policy: first passes of the targets during training, and the wall-clock budget (issue #17)."""
import json

import pytest

from lalo.learning.target_watch import EXTRA_TARGETS, TRAINING_PROXIES, TargetWatch


class Writer:
    def __init__(self):
        self.scalars = []

    def add_scalar(self, key, value, it):
        self.scalars.append((key, value, it))


def test_the_first_pass_of_each_target_is_recorded_once(tmp_path) -> None:
    watch = TargetWatch(str(tmp_path), [("lin_vel_error", "Metrics/lin_vel_error", "max", 0.15),
                                        ("speed_ratio_backward", "Metrics/speed_ratio_backward", "min", 0.8)], t0=0.0)
    w = Writer()
    up = {"Train/mean_episode_length_fraction": 0.9}
    assert watch.observe(1, 100, {"Metrics/lin_vel_error": 0.3, "Metrics/speed_ratio_backward": None, **up}, w) == []
    # met, but the episodes are short (a robot falling from its start pose): not yet
    assert watch.observe(2, 150, {"Metrics/lin_vel_error": 0.1, "Train/mean_episode_length_fraction": 0.1}, w) == []
    new = watch.observe(2, 200, {"Metrics/lin_vel_error": 0.14, "Metrics/speed_ratio_backward": 0.5, **up}, w)
    assert [p.metric for p in new] == ["lin_vel_error"] and new[0].env_steps == 200 and new[0].iteration == 2
    assert watch.observe(3, 300, {"Metrics/lin_vel_error": 0.10, "Metrics/speed_ratio_backward": 0.85, **up},
                         w)[0].metric == "speed_ratio_backward"
    saved = json.loads((tmp_path / "first_pass.json").read_text())
    assert {r["metric"]: r["env_steps"] for r in saved["first_pass"]} == {"lin_vel_error": 200, "speed_ratio_backward": 300}
    assert saved["pending"] == []
    assert ("TimeToTarget/lin_vel_error_env_steps", 200, 2) in w.scalars
    # a resumed run keeps them
    again = TargetWatch(str(tmp_path), watch.targets)
    assert set(again.passed) == {"lin_vel_error", "speed_ratio_backward"}


def test_the_watch_reads_the_targets_file() -> None:
    watch = TargetWatch.from_targets_file(None)
    metrics = {m for m, *_ in watch.targets}
    assert {"lin_vel_error", "speed_ratio_backward", "yaw_ratio_turn", "est_mse_vx"} <= metrics
    assert all(m in TRAINING_PROXIES or m in {e[0] for e in EXTRA_TARGETS} for m in metrics)


def test_training_stops_at_the_wall_clock_budget_with_a_checkpoint(make_runner, tmp_path) -> None:
    runner = make_runner(log_dir=str(tmp_path), num_envs=8, save_interval=100, max_wall_s=1e-6)  # over at once
    runner.learn(50)
    assert runner.current_learning_iteration == 0
    assert (tmp_path / "model_0.pt").exists()
    with pytest.raises(ValueError, match="max_wall_s"):
        make_runner(num_envs=8, max_wall_s=-1.0)


def test_sigterm_stops_training_after_the_iteration_with_its_checkpoint(make_runner, tmp_path) -> None:
    """A SIGTERM (what `kill`, a scheduler or a GPU script sends) ends the run after the iteration in progress and
    writes that iteration's checkpoint; the handlers are restored afterwards."""
    import os
    import signal

    runner = make_runner(log_dir=str(tmp_path), num_envs=8, save_interval=100)
    before = signal.getsignal(signal.SIGTERM)
    runner.logger.add_after_log(lambda log_args, means: os.kill(os.getpid(), signal.SIGTERM)
                                if int(log_args["it"]) == 1 else None)
    runner.learn(50)
    assert runner.current_learning_iteration == 2 and runner.stop_signal == signal.SIGTERM
    assert (tmp_path / "model_2.pt").exists()
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_second_signal_stops_at_once(make_runner, tmp_path) -> None:
    import os
    import signal

    runner = make_runner(log_dir=str(tmp_path), num_envs=8, save_interval=100)
    before = signal.getsignal(signal.SIGTERM)

    def twice(log_args, means):
        if int(log_args["it"]) == 1:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)

    runner.logger.add_after_log(twice)
    with pytest.raises(KeyboardInterrupt, match="second SIGTERM"):
        runner.learn(50)
    assert signal.getsignal(signal.SIGTERM) is before
