"""Multi-process training on the CPU (gloo): ``lalo-train`` under torchrun with 2 ranks, fresh and resumed
(see dist_worker.py), plus the rank/device checks of lalo.learning.distributed and LaloRunner."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lalo.learning.distributed import (
    DistInfo,
    DistributedConfigError,
    backend_for_device,
    check_device,
    dist_info_from_env,
    init_distributed,
    run_on_main,
)
from lalo.learning.runner import LaloRunner, default_train_cfg

WORKER = Path(__file__).with_name("dist_worker.py")
SMOKE = ("experiment=smoke", "num_envs=2", "export=false")
TORCHRUN_ENV = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


# ---------------------------------------------------------------------------------------------- 2 ranks, end to end
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(cwd: Path, dump_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    dump_dir.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in TORCHRUN_ENV}
    env["OMP_NUM_THREADS"] = "1"  # 2 ranks on a small CPU
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--nnodes=1",
           "--master_addr=127.0.0.1", f"--master_port={_free_port()}", str(WORKER), str(dump_dir), *overrides]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def _dumps(dump_dir: Path) -> list[dict]:
    return [torch.load(dump_dir / f"rank{r}.pt", weights_only=False) for r in (0, 1)]


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def two_rank_runs(tmp_path_factory) -> dict:
    """A fresh 2-rank smoke run (Hydra's default ``runs/${now}_...`` directory) and a 2-rank resume of it into
    ``hydra.run.dir=resumed_rank${oc.env:RANK}`` (a directory that differs per rank unless rank 0's is used)."""
    root = tmp_path_factory.mktemp("dist")
    work = root / "work"
    work.mkdir()
    fresh = _torchrun(work, root / "dump_fresh", *SMOKE)
    assert fresh.returncode == 0, fresh.stdout[-3000:] + fresh.stderr[-5000:]
    (run,) = (work / "runs").iterdir()
    files_after_fresh = _files(run)
    resumed = _torchrun(work, root / "dump_resumed", *SMOKE, f"resume={run}",
                        "hydra.run.dir=resumed_rank${oc.env:RANK}")
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-5000:]
    return {"work": work, "run": run, "files_after_fresh": files_after_fresh, "fresh": _dumps(root / "dump_fresh"),
            "resumed": _dumps(root / "dump_resumed"), "log": fresh.stdout + fresh.stderr}


def _assert_same_state(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for key in a:
        if isinstance(a[key], dict):
            _assert_same_state(a[key], b[key], f"{what}.{key}")
        elif isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), f"{what}.{key} differs between rank 0 and rank 1"
        else:
            assert a[key] == b[key], f"{what}.{key}"


def test_each_rank_has_its_own_seed_and_env_stream(two_rank_runs) -> None:
    r0, r1 = two_rank_runs["fresh"]
    assert (r0["rank"], r1["rank"]) == (0, 1) and r0["world_size"] == r1["world_size"] == 2
    assert (r0["seed"], r1["seed"]) == (1, 2)  # seed + rank
    assert r0["device"] == r1["device"] == "cpu"
    assert not torch.equal(r0["critic_obs"], r1["critic_obs"]), "both ranks simulated the same worlds"
    assert "rank 1/2: device cpu, seed 2" in two_rank_runs["log"]


@pytest.mark.parametrize("run", ["fresh", "resumed"])
def test_policy_and_estimator_identical_on_all_ranks(two_rank_runs, run) -> None:
    r0, r1 = two_rank_runs[run]
    for part in ("actor", "critic", "estimator", "estimator_optimizer"):
        _assert_same_state(r0[part], r1[part], part)
    # ... and equal to what rank 0 checkpointed last
    run_dir = Path(r0["run_dir"])
    ckpt = torch.load(run_dir / f"model_{r0['iteration']}.pt", weights_only=False)
    _assert_same_state(ckpt["estimator_state_dict"], r1["estimator"], "checkpoint estimator")
    _assert_same_state(ckpt["actor_state_dict"], r1["actor"], "checkpoint actor")


def test_curriculum_is_averaged_over_ranks(two_rank_runs) -> None:
    """The workers start rank r at rho = 0.1 (r + 1); after each iteration the ranks hold the mean."""
    r0, r1 = two_rank_runs["fresh"]
    assert r0["rho"] == pytest.approx(r1["rho"], abs=1e-7)
    assert r0["rho"] == pytest.approx(0.15, abs=0.05)  # the mean of 0.1 and 0.2 (plus at most a curriculum step)


def test_ranks_share_rank0_run_dir_and_only_rank0_writes(two_rank_runs) -> None:
    work, run = two_rank_runs["work"], two_rank_runs["run"]
    r0, r1 = two_rank_runs["fresh"]
    assert r0["run_dir"] == r1["run_dir"] == str(run)
    assert sorted(p.name for p in work.iterdir()) == ["resumed_rank0", "runs"]  # nothing from rank 1 anywhere
    files = two_rank_runs["files_after_fresh"]
    assert [f for f in files if f.startswith("model_")] == ["model_0.pt", "model_1.pt"]
    assert len([f for f in files if f.startswith("events.out.tfevents")]) == 1
    assert {"config.yaml", "summary.json", "train.log", ".hydra/config.yaml"} <= set(files)
    assert len([f for f in files if f.startswith("git/")]) == 1  # rsl-rl's git diff of the checkout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["iterations"] == 2
    assert summary["env_steps"] == 2 * 2 * 8 * 2  # iterations x envs per rank x steps per env x ranks
    assert "rank 1" not in (run / "train.log").read_text()


def test_resume_under_two_ranks(two_rank_runs) -> None:
    work, run = two_rank_runs["work"], two_rank_runs["run"]
    r0, r1 = two_rank_runs["resumed"]
    assert r0["checkpoint"] == r1["checkpoint"] == str(run / "model_1.pt")
    assert r0["run_dir"] == r1["run_dir"] == str(work / "resumed_rank0")
    assert r0["iteration"] == r1["iteration"] == 3
    resumed = _files(work / "resumed_rank0")
    assert [f for f in resumed if f.startswith("model_")] == ["model_2.pt", "model_3.pt"]
    assert _files(run) == two_rank_runs["files_after_fresh"], "resume must not touch the old run"


def test_failure_on_rank0_reaches_every_rank(tmp_path) -> None:
    """resume= is resolved on rank 0 and broadcast: a bad path fails all ranks at once instead of hanging."""
    out = _torchrun(tmp_path, tmp_path / "dump", *SMOKE, f"resume={tmp_path / 'missing'}")
    assert out.returncode != 0
    assert (out.stdout + out.stderr).count("no such checkpoint file or run directory") >= 2
    assert not (tmp_path / "dump" / "rank0.pt").exists()


# ---------------------------------------------------------------------------------------------- configuration checks
def test_dist_info_from_env() -> None:
    assert dist_info_from_env({}) == DistInfo() and not DistInfo().is_distributed
    info = dist_info_from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"})
    assert (info.world_size, info.rank, info.local_rank, info.is_main) == (4, 3, 1, False)
    bad = {
        "RANK=2 is outside": {"WORLD_SIZE": "2", "RANK": "2", "LOCAL_RANK": "0"},
        "LOCAL_RANK=2 is outside": {"WORLD_SIZE": "4", "RANK": "2", "LOCAL_RANK": "2", "LOCAL_WORLD_SIZE": "2"},
        "RANK is not set: launch .* torchrun": {"WORLD_SIZE": "2"},
        "WORLD_SIZE='two' is not an integer": {"WORLD_SIZE": "two"},
    }
    for message, environ in bad.items():
        with pytest.raises(DistributedConfigError, match=message):
            dist_info_from_env(environ)


def test_backend_and_device_checks() -> None:
    assert backend_for_device("cpu") == "gloo" and backend_for_device("cuda:3") == "nccl"
    with pytest.raises(DistributedConfigError, match="'meta'"):
        backend_for_device("meta")
    rank1 = DistInfo(world_size=2, rank=1, local_rank=1)
    check_device("cpu", rank1)
    check_device("cuda:0", DistInfo())  # single process: not checked here
    mismatch = r"rank 1 \(LOCAL_RANK=1\) must train on 'cuda:1', got device='cuda:0'"
    with pytest.raises(DistributedConfigError, match=mismatch):
        check_device("cuda:0", rank1)
    with pytest.raises(DistributedConfigError, match="must train on 'cuda:1', got device='cuda'"):
        check_device("cuda", rank1)
    if not torch.cuda.is_available():
        with pytest.raises(DistributedConfigError, match="CUDA is not available"):
            check_device("cuda:1", rank1)


def test_runner_rejects_device_rank_mismatch(make_env, monkeypatch) -> None:
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    with pytest.raises(DistributedConfigError, match="must train on 'cuda:1', got device='cuda:0'"):
        LaloRunner(make_env(num_envs=4), default_train_cfg(), device="cuda:0")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(DistributedConfigError, match="RANK=2 is outside"):
        LaloRunner(make_env(num_envs=4), default_train_cfg(), device="cpu")
    assert not torch.distributed.is_initialized()


def test_existing_process_group_must_match(tmp_path, make_runner) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        with pytest.raises(DistributedConfigError, match=r"existing process group \(world size 1, rank 0"):
            init_distributed("cpu", DistInfo(world_size=2, rank=0, local_rank=0))
        assert init_distributed("cpu", DistInfo()) is False
        runner = make_runner()  # WORLD_SIZE unset: single process even with a group around
        assert runner.cfg["multi_gpu"] is None and runner.is_main_process
    finally:
        dist.destroy_process_group()


def test_run_on_main_single_process() -> None:
    assert run_on_main(lambda: 42, DistInfo()) == 42
    with pytest.raises(FileNotFoundError):
        run_on_main(lambda: open("/nonexistent/x"), DistInfo())


def test_save_is_a_no_op_off_rank0(make_runner, tmp_path) -> None:
    runner = make_runner()
    runner.gpu_global_rank = 1  # as on rank 1 of a torchrun launch
    assert runner.save(str(tmp_path / "model_0.pt")) is None
    assert not list(tmp_path.iterdir())


def test_lalo_train_device_and_multirun_checks(monkeypatch) -> None:
    from lalo.cli import train as train_cli

    assert train_cli.resolve_device("cpu", local_rank=1) == "cpu"
    if torch.cuda.is_available():
        assert train_cli.resolve_device("auto", local_rank=1) == train_cli.resolve_device("cuda", 1) == "cuda:1"
    else:
        assert train_cli.resolve_device("auto", local_rank=1) == "cpu"
    for key, value in {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(sys, "argv", ["lalo-train", "-m", "seed=1,2"])
    with pytest.raises(SystemExit, match="multirun.*torchrun"):
        train_cli.main()


def test_non_main_ranks_get_hydra_file_output_disabled(monkeypatch) -> None:
    from lalo.cli import train as train_cli

    for key, value in {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1"}.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(sys, "argv", ["lalo-train", "seed=3"])
    monkeypatch.setattr(train_cli, "_hydra_main", lambda: None)
    train_cli.main()
    assert sys.argv == ["lalo-train", "seed=3", *train_cli.NON_MAIN_RANK_OVERRIDES]
