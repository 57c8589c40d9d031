"""Promise test (docs/reliability.md): a CPU training run is bitwise repeatable from its seeds.

Two real 2-world LaloEnv + LaloRunner runs of 2 iterations with the same seeds give identical weights, normaliser
statistics and estimator; a third with another env seed differs (so the comparison can fail).
"""
from __future__ import annotations

import torch

import lalo
from lalo.learning.runner import LaloRunner, default_train_cfg


def _train(env_seed: int) -> dict[str, torch.Tensor]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(1)
        env = lalo.make_env(sim={"num_worlds": 2, "device": "cpu"}, seed=env_seed)
        runner = LaloRunner(env, default_train_cfg(num_steps_per_env=8, num_mini_batches=2, console="none"))
        runner.learn(2, init_at_random_ep_len=True)
        saved = runner.alg.save()
    finally:
        torch.set_num_threads(threads)
    return {f"{part}.{k}": v.clone() for part in ("actor_state_dict", "critic_state_dict", "estimator_state_dict")
            for k, v in saved[part].items()}


def test_the_same_seeds_give_bitwise_the_same_training():
    a, b, other = _train(3), _train(3), _train(4)
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"not repeatable: {different[:5]}"
    assert any(not torch.equal(a[k], other[k]) for k in a), "another env seed gave the same weights"
