"""The CUDA-graph contract of LaloEnv.step (lalo.env.step_graph), checked on the CPU, and the
graphed step itself against the eager one on CUDA."""
import pytest
import torch

import lalo
from lalo.env.step_graph import HostSyncError, forbid_host_sync, python_state, tensor_addresses


def test_forbid_host_sync_catches_each_kind_of_sync():
    x = torch.ones(4)
    cases = [
        lambda: x.sum().item(), lambda: bool(x.any()), lambda: float(x.sum()), lambda: x[x > 0],
        lambda: x.nonzero(), lambda: torch.tensor([1.0, 2.0]), lambda: x.tolist(),
        lambda: x[[0, 2]], lambda: x.view(2, 2)[:, [1]], lambda: x.new_tensor([1.0]),
    ]
    for case in cases:
        with forbid_host_sync(), pytest.raises(HostSyncError):
            case()
    with forbid_host_sync():  # device-side ops pass
        y = torch.where(x > 0, x, torch.zeros_like(x)).sum()
        torch.as_tensor(y)
    assert y == 4


@pytest.fixture(scope="module")
def short_env():
    # 50 ms episodes and large actions: resets, falls and log steps within a few steps
    return lalo.make_env(sim={"num_worlds": 6, "device": "cpu"}, terminations={"episode_length_s": 0.05}, seed=3)


def test_step_path_has_no_host_sync(short_env):
    env = short_env
    gen = torch.Generator().manual_seed(0)
    for _ in range(env.GRAPH_WARMUP_STEPS):  # as before a capture: lazy caches fill eagerly
        env.step(torch.zeros(env.num_envs, 12))
    dones, logs = [], []
    with forbid_host_sync():  # resets, time-outs, falls and log steps all happen in here
        for _ in range(3 * env.LOG_INTERVAL_STEPS):
            _, _, d, extras = env.step(3 * torch.randn(env.num_envs, 12, generator=gen))
            dones.append(d)
            logs.append(len(extras["log"]))
    assert int(torch.stack(dones).sum()) >= env.num_envs and max(logs) > 0


def test_step_keeps_every_tensor_at_its_address(short_env):
    """A captured graph reads and writes fixed addresses: no state may be rebound by a step."""
    env = short_env
    for _ in range(env.LOG_INTERVAL_STEPS):  # lazily created log buffers exist after one log step
        env.step(torch.zeros(env.num_envs, 12))
    def state():  # the returned values (extras) are fresh copies by design
        return {k: v for k, v in tensor_addresses(env).items() if not k.startswith("env.extras")}
    before = state()
    for _ in range(2 * env.LOG_INTERVAL_STEPS):
        env.step(torch.randn(env.num_envs, 12))
    after = state()
    moved = sorted(k for k in before if before[k] != after.get(k))
    assert not moved, f"step() rebinds {moved}"
    assert set(after) == set(before), f"step() creates new state {sorted(set(after) - set(before))}"


def test_captured_step_functions_leave_python_state_alone(short_env):
    """What the graphs capture (_pre_physics, _post_physics) may only change tensors: a replay does
    not re-run Python, so a Python counter or flag updated in there would freeze after capture."""
    env = short_env
    for _ in range(env.GRAPH_WARMUP_STEPS):
        env.step(torch.zeros(env.num_envs, 12))
    for with_log in (False, True):
        before = python_state(env)
        env._action_in.copy_(torch.randn(env.num_envs, 12))
        env._pre_physics()
        env.sim.step()
        env._post_physics(with_log)
        after = python_state(env)
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
        assert not changed, f"captured step functions change Python state: {changed}"


def test_returned_observations_do_not_alias_env_state(short_env):
    env = short_env
    obs, *_ = env.step(torch.zeros(env.num_envs, 12))
    hist = obs["history"].clone()
    env.step(torch.zeros(env.num_envs, 12))
    assert torch.equal(obs["history"], hist)


def _cuda_env(graph: bool, episode_s: float = 0.3, deterministic: bool = False):
    return lalo.make_env(sim={"num_worlds": 64, "device": "cuda:0", "graph_step": graph, "deterministic": deterministic},
                         observations={"noise": False}, randomization={"enabled": False}, seed=7,
                         terminations={"episode_length_s": episode_s})


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_graphed_step_matches_eager_step():
    """Same seed, no noise, no randomization, no reset inside the window: graphed and eager steps
    give the same trajectories. GPU physics sums with float atomics in scheduling order, so even
    two eager runs drift apart (on an H100 by more than 1e-3 in rewards within 28 steps); hence
    ``sim.deterministic`` here, and the graphed run is held to the eager-vs-eager difference."""
    envs = [_cuda_env(False, deterministic=True), _cuda_env(False, deterministic=True), _cuda_env(True, deterministic=True)]
    gen = torch.Generator(device="cuda:0").manual_seed(1)
    steps = envs[2].GRAPH_WARMUP_STEPS + 20  # < 30 steps: no time-out yet
    acts = [0.3 * torch.randn(64, 12, device="cuda:0", generator=gen) for _ in range(steps)]
    outs = [[env.step(a) for a in acts] for env in envs]
    assert not envs[0].graphed and envs[2].graphed

    def diff(i: int, key: str) -> list[float]:
        pick = (lambda o: o[1]) if key == "reward" else (lambda o: o[0][key])
        return [float((pick(outs[i][k]) - pick(outs[0][k])).abs().max()) for k in range(steps)]

    for key in ("reward", "policy", "critic"):
        floor, graphed = diff(1, key), diff(2, key)
        assert max(graphed) <= 10 * max(floor) + 1e-5, (
            f"{key}: graphed vs eager differs by up to {max(graphed):.3g} (per step {[f'{d:.1e}' for d in graphed]}); "
            f"eager vs eager by {max(floor):.3g}")
    for k in range(steps):
        assert set(outs[0][k][3]["log"]) == set(outs[2][k][3]["log"])
    last, prev = outs[2][-1][0]["policy"], outs[2][-2][0]["policy"]
    assert not torch.equal(last, prev), "graphed observations do not change from step to step"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_graphed_step_resets_logs_and_stays_finite():
    env = _cuda_env(True, episode_s=0.1)
    dones, keys = [], set()
    for _ in range(env.GRAPH_WARMUP_STEPS + 60):
        obs, rew, d, extras = env.step(torch.zeros(64, 12, device="cuda:0"))
        dones.append(d)
        keys |= set(extras["log"])
    assert env.graphed
    assert int(torch.stack(dones[-30:]).sum()) >= 2 * 64  # time-outs every 10 steps
    assert int(env.episode_length_buf.max()) < env.max_episode_length
    assert all(torch.isfinite(v).all() for v in obs.values())
    assert {"Episode_Reward/lin_vel_tracking", "Curriculum/rho", "Sim/overflow_resets_total"} <= keys
