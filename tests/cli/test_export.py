"""lalo-export: a checkpoint's deployable policy equals the one lalo-train exported for it."""
import json

import pytest
import torch

from lalo.cli.export import export_checkpoint, main
from lalo.learning.export import load_exported_policy


def test_export_of_the_newest_checkpoint_matches_the_training_export(smoke_run, tmp_path):
    paths = export_checkpoint(smoke_run, tmp_path / "exp")
    assert set(paths) == {"torchscript", "onnx", "metadata"}
    ours, trained = load_exported_policy(tmp_path / "exp"), load_exported_policy(smoke_run / "exported")
    history = torch.randn(16, ours.input_dim, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(ours(history), trained(history))
    meta = json.loads((tmp_path / "exp" / "policy.json").read_text())
    newest = max(smoke_run.glob("model_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    assert meta["source_checkpoint"]["path"] == str(newest.resolve())
    ref = json.loads((smoke_run / "exported" / "policy.json").read_text())
    for key in ("joint_names", "default_joint_pos", "kp", "kd", "offset", "offset_table", "observation_layout",
                "observation_scales", "history_length", "action_scale", "policy_dt"):
        assert meta[key] == ref[key], key


def test_default_output_dir_is_next_to_the_checkpoint(smoke_run, tmp_path):
    import shutil

    shutil.copy(smoke_run / "model_0.pt", tmp_path / "model_0.pt")
    shutil.copy(smoke_run / "config.yaml", tmp_path / "config.yaml")
    assert main([str(tmp_path / "model_0.pt")]) == 0
    assert (tmp_path / "exported_model_0" / "policy.pt").is_file()


def test_bad_inputs_are_named(smoke_run, tmp_path, capsys):
    assert main([str(tmp_path / "nope.pt")]) == 2
    assert "nope.pt" in capsys.readouterr().err
    bad = tmp_path / "model_3.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main([str(bad)]) == 2
    assert "model_3.pt" in capsys.readouterr().err
    assert main([str(smoke_run / "exported")]) == 2
    assert "already an exported policy" in capsys.readouterr().err
