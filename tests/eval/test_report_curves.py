"""Training curves read back from TensorBoard, with env steps counted over all ranks."""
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
