"""torchrun worker for test_distributed.py: runs ``lalo-train`` (its real ``main``) and dumps what this rank holds.

    torchrun --nproc_per_node=2 tests/learning/dist_worker.py DUMP_DIR [Hydra overrides ...]

The dump (``DUMP_DIR/rank<R>.pt``) is written by this test helper, outside the run directory, so the test can
still check that only rank 0 of ``lalo-train`` writes files.
"""
from __future__ import annotations

import os
import sys

import torch

import lalo.cli.train as train_cli


def main() -> None:
    dump_dir = sys.argv.pop(1)
    real_run_training = train_cli.run_training
    import lalo

    real_make_env = lalo.make_env

    def make_env_with_rank_rho(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        env = real_make_env(*args, **kwargs)
        env.upper_body.rho.fill_(0.1 * (1 + int(os.environ["RANK"])))  # ranks start apart: 0.1, 0.2
        return env

    lalo.make_env = make_env_with_rank_rho

    def run_and_dump(cfg, run_dir, info, device):  # noqa: ANN001, ANN202 (same signature as run_training)
        result = real_run_training(cfg, run_dir, info, device)
        alg = result.runner.alg
        torch.save(
            {
                "rank": info.rank,
                "world_size": info.world_size,
                "seed": result.seed,
                "device": result.device,
                "run_dir": result.run_dir,
                "checkpoint": result.checkpoint,
                "iteration": result.runner.current_learning_iteration,
                "actor": alg.actor.state_dict(),
                "critic": alg.critic.state_dict(),
                "estimator": alg.estimator.state_dict(),
                "estimator_optimizer": alg.estimator.optimizer.state_dict(),
                "critic_obs": result.env.get_observations()["critic"].clone(),  # this rank's env stream
                "rho": float(result.env.upper_body.rho),
            },
            os.path.join(dump_dir, f"rank{info.rank}.pt"),
        )
        return result

    train_cli.run_training = run_and_dump
    train_cli.main()


if __name__ == "__main__":
    main()
