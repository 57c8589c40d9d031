"""LaloLogger: rsl-rl's Logger subclassed (no method of it patched on the instance), its after-log hooks run in
order after every logged iteration with the iteration's extras, and a hook that raises stops training."""
from __future__ import annotations

import math

import pytest
from rsl_rl.utils.logger import Logger

from lalo.learning.logger import LaloLogger


def test_the_runner_logs_through_a_logger_subclass_without_patching(make_runner, tmp_path) -> None:
    runner = make_runner(log_dir=str(tmp_path), console="none")
    assert isinstance(runner.logger, LaloLogger) and isinstance(runner.logger, Logger)
    assert not {"log", "process_env_step"} & set(vars(runner.logger))  # methods of the class, not the instance
    assert runner.progress is runner.logger.progress


def test_after_log_hooks_get_the_iterations_extras_in_order(make_runner, tmp_path) -> None:
    runner = make_runner(log_dir=str(tmp_path), console="none")
    calls: list[tuple[str, int, float | None]] = []
    runner.logger.add_after_log(lambda a, m: calls.append(("first", a["it"], m["Estimator/vx_mse"])),
                                extras=["Estimator/vx_mse"])
    runner.logger.add_after_log(lambda a, m: calls.append(("second", a["it"], m.get("Nothing/logged", -1.0))),
                                extras=["Nothing/logged"])
    runner.learn(2)
    assert [c[:2] for c in calls] == [("first", 0), ("second", 0), ("first", 1), ("second", 1)]
    assert all(v is not None and math.isfinite(v) and v >= 0 for name, _, v in calls if name == "first")
    assert all(v is None for name, _, v in calls if name == "second")  # asked for, never logged
    assert runner.logger.ep_extras == []  # rsl-rl's log still clears the extras after the hooks read them


def test_a_hook_that_raises_stops_training(make_runner, tmp_path) -> None:
    runner = make_runner(log_dir=str(tmp_path), console="none")

    def stop(log_args, means):
        if log_args["it"] == 1:
            raise KeyboardInterrupt

    runner.logger.add_after_log(stop)
    with pytest.raises(KeyboardInterrupt):
        runner.learn(5)
    assert runner.current_learning_iteration == 1
