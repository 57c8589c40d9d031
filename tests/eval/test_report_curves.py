"""Report figures that need no rollout: training curves read back from TensorBoard (env steps counted over all
ranks) and the by-direction tracking bars."""
import json

from omegaconf import OmegaConf
from torch.utils.tensorboard import SummaryWriter

from lalo.eval.report import read_training_curves


def _run(tmp_path, world_size=None):
    with SummaryWriter(log_dir=str(tmp_path)) as w:
        for it in range(3):
            w.add_scalar("Train/mean_episode_length", 10.0 * it, it)
    if world_size is not None:
        (tmp_path / "launch.json").write_text(json.dumps({"world_size": world_size}))
    cfg = OmegaConf.create({"num_envs": 4, "agent": {"num_steps_per_env": 8}})
    return read_training_curves(tmp_path, cfg)["tags"]["Train/mean_episode_length"]


def test_env_steps_single_process(tmp_path):
    curve = _run(tmp_path)
    assert curve["iteration"] == [0, 1, 2] and curve["value"] == [0.0, 10.0, 20.0]
    assert curve["env_steps"] == [32, 64, 96]


def test_env_steps_count_every_rank(tmp_path):
    assert _run(tmp_path, world_size=2)["env_steps"] == [64, 128, 192]


def test_compare_runs_plots_each_run(tmp_path):
    """experiments/compare_runs.py: one line per run on each panel, env steps from the run's config."""
    import importlib.util
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    spec = importlib.util.spec_from_file_location(
        "compare_runs", Path(__file__).resolve().parents[2] / "experiments" / "compare_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runs = []
    for name, slope in (("a", 1.0), ("b", 2.0)):
        d = tmp_path / name
        with SummaryWriter(log_dir=str(d)) as w:
            for it in range(4):
                w.add_scalar("Metrics/lin_vel_error", 0.5 - 0.1 * slope * it / 4, it)
                w.add_scalar("Curriculum/randomization_level", 0.05 * it, it)
        runs.append(f"{d}={name}")
    out = tmp_path / "cmp.png"
    drawn = mod.main([*runs, "--out", str(out), "--steps-per-iteration", "96"])
    assert drawn["Metrics/lin_vel_error"] == 2 and drawn["Curriculum/randomization_level"] == 2
    assert drawn["Curriculum/rho"] == 0 and out.stat().st_size > 10_000
    drawn = mod.main([*runs, "--out", str(out), "--tags", "directions"])
    assert list(drawn) == list(mod.DIRECTION_TAGS) and drawn["Curriculum/randomization_level"] == 2
    assert drawn["Metrics/speed_ratio_backward"] == 0
    drawn = mod.main([*runs, "--out", str(out), "--tags", "Metrics/lin_vel_error"])
    assert drawn == {"Metrics/lin_vel_error": 2}


def test_direction_plot_draws_groups_with_ratios_and_skips_without(tmp_path):
    from lalo.eval.report import plot_direction_tracking

    def group(**ratios):
        keys = ("speed_ratio_forward", "speed_ratio_backward", "speed_ratio_sideways", "yaw_ratio_turn")
        return {"metrics": {k: {"mean": ratios.get(k), "std": 0.05 if k in ratios else None, "n": 3} for k in keys}}

    walker = group(speed_ratio_forward=0.78, speed_ratio_backward=-0.01, speed_ratio_sideways=0.05, yaw_ratio_turn=0.36)
    path = plot_direction_tracking({"lalo": walker, "stands": group()}, tmp_path / "d.png")
    assert path is not None and (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_direction_tracking({"stands": group()}, tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()
