"""lalo-train's console display: one line per iteration (console=line), rsl-rl's block (full), or nothing."""
import io
import re

import pytest

from lalo.learning.progress import ProgressLine

LINE = re.compile(r"^it +\d+/\d+ \| \d+k? steps/s \(collect \d+\.\d\d s, learn \d+\.\d\d s\) \|.* \| ETA \d+:\d\d:\d\d$")


def test_one_line_per_iteration(make_runner, tmp_path, capsys):
    runner = make_runner(log_dir=str(tmp_path / "run"))
    runner.learn(3)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("it ")]
    assert len(lines) == 3, lines
    assert all(LINE.match(ln) for ln in lines), lines
    assert [int(re.match(r"it +(\d+)", ln).group(1)) for ln in lines] == [0, 1, 2]
    assert "est vx" in lines[-1]  # the estimator's MSE from the logged extras
    assert "Learning iteration" not in capsys.readouterr().out


@pytest.mark.parametrize("mode, block, line", [("full", True, False), ("none", False, False)])
def test_full_and_none(make_runner, tmp_path, capsys, mode, block, line):
    runner = make_runner(log_dir=str(tmp_path / "run"), console=mode)
    runner.learn(1)
    out = capsys.readouterr().out
    assert ("Learning iteration" in out) == block
    assert any(ln.startswith("it ") for ln in out.splitlines()) == line


def test_terminal_rewrites_the_line_in_place(make_runner, tmp_path):
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    runner = make_runner(log_dir=str(tmp_path / "run"), console="full")  # logger left unwrapped ...
    tty = Tty()
    runner.progress = ProgressLine(runner.logger, "line", dt=0.01, stream=tty)  # ... then wrapped onto a terminal
    runner.learn(2)
    text = tty.getvalue()
    assert text.count("\r\033[K") == 2 and text.endswith("\n") and text.count("\n") == 1


def test_unknown_console_mode_is_named(make_runner):
    with pytest.raises(ValueError, match="console must be one of"):
        make_runner(console="fancy")


def test_line_shows_both_curricula(make_runner):
    """rho and the randomization level ("dr") appear when the env logs them."""
    from lalo.learning.progress import ProgressLine

    runner = make_runner(console="none")
    line = ProgressLine(runner.logger, mode="none", dt=0.01)
    kw = {"it": 3, "start_it": 0, "total_it": 10, "collect_time": 0.4, "learn_time": 0.4}
    extras = {"Metrics/base_height_error": None, "Metrics/lin_vel_error": 0.3, "Curriculum/rho": 0.1,
              "Curriculum/randomization_level": 0.45, "Estimator/vx_mse": None}
    text = line.format(kw, extras)
    assert "rho 0.10" in text and "dr 0.45" in text and "v-err 0.30 m/s" in text
    assert "go " not in text  # no direction ratios logged
    extras.update({"Metrics/speed_ratio_forward": 0.78, "Metrics/speed_ratio_backward": -0.01,
                   "Metrics/speed_ratio_sideways": 0.05, "Metrics/yaw_ratio_turn": 0.36})
    assert "go 0.78/-0.01/0.05/0.36" in line.format(kw, extras)
