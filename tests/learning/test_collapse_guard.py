"""Collapse guard: when a run's episodes collapse, LaloRunner returns to its last healthy checkpoint."""
import glob
import json
import os

import numpy as np
import pytest
import torch

from lalo.learning.collapse_guard import CollapseGuard, CollapseGuardConfig, TrainingCollapsedError
from lalo.learning.runner import LaloRunner, default_train_cfg, load_checkpoint


def _feed(guard: CollapseGuard, lengths, start: int = 0, save_every: int = 25, snapshots: bool = False):
    """Observe one length per iteration, 'saving' every ``save_every`` (and keeping the snapshots the guard asks
    for with ``snapshots``); returns (iteration, target) of the first rollback decision."""
    for i, n in enumerate(lengths):
        it = start + i
        target = guard.observe(it, n)
        if target is not None:
            return it, target
        if snapshots and guard.wants_snapshot(it, n):
            guard.record_snapshot(it, n)
        if it % save_every == 0:
            guard.record_save(it, f"model_{it}.pt", n)
    return None, None


# Train/mean_episode_length of iterations 0-199 of the H100 run of 2026-12-25 (8192 worlds, omni_task recipe,
# save_interval 50): the length peaks at 1916 at iteration 174 and falls to 84 by iteration 184.
H100_2026_12_25 = [
    13, 48, 71, 70, 67, 67, 72, 74, 69, 69, 75, 67, 69, 69, 65, 64, 63, 61, 61, 61, 60, 56, 56, 51, 50, 51, 48, 47,
    45, 43, 42, 41, 41, 42, 45, 45, 44, 44, 45, 46, 47, 47, 46, 47, 49, 50, 54, 56, 57, 58, 63, 65, 71, 76, 75, 79,
    89, 91, 94, 108, 103, 112, 115, 116, 128, 132, 129, 128, 134, 151, 136, 140, 152, 155, 146, 151, 158, 167, 177,
    174, 173, 169, 175, 190, 199, 191, 205, 216, 232, 220, 252, 260, 253, 269, 258, 299, 270, 308, 309, 312, 308,
    319, 334, 363, 366, 381, 398, 424, 404, 437, 456, 455, 479, 504, 509, 545, 490, 542, 544, 531, 568, 621, 659,
    650, 643, 684, 692, 713, 710, 647, 647, 716, 751, 812, 874, 841, 805, 839, 803, 794, 831, 886, 887, 905, 931,
    981, 960, 942, 990, 1056, 1154, 1231, 1383, 1520, 1671, 1640, 1629, 1406, 1338, 1357, 1494, 1609, 1618, 1579,
    1745, 1789, 1745, 1816, 1887, 1808, 1879, 1909, 1857, 1831, 1916, 1692, 908, 599, 758, 461, 352, 208, 111, 125,
    84, 102, 205, 310, 277, 279, 267, 265, 289, 264, 301, 288, 290, 331, 379, 370]


def test_the_2026_12_25_collapse_has_no_checkpoint_on_disk_but_a_snapshot():
    """Checkpoints every 50 iterations: the last before the drop (150, length 1154) is not healthy against the
    peak of 1916, so only the in-memory snapshots give the guard somewhere to go."""
    cfg = CollapseGuardConfig()
    guard = CollapseGuard(cfg, max_episode_length=2000, steps_per_iteration=24)
    assert _feed(guard, H100_2026_12_25, save_every=50) == (None, None)
    assert guard.no_target_warnings == 1  # reported once, not every `patience` iterations
    guard = CollapseGuard(cfg, max_episode_length=2000, steps_per_iteration=24)
    it, target = _feed(guard, H100_2026_12_25, save_every=50, snapshots=True)
    assert it == 178 and target.in_memory and 160 <= target.iteration < 176 - cfg.onset_margin
    assert target.mean_episode_length >= cfg.healthy_ratio * 1916
    assert len([c for c in guard.saved if c.in_memory]) <= cfg.snapshots
    off = CollapseGuard(CollapseGuardConfig(snapshot_interval=0), max_episode_length=2000, steps_per_iteration=24)
    assert not any(off.wants_snapshot(i, 1800.0) for i in range(300) if off.observe(i, 1800.0) is None)


def test_the_2026_12_14_collapse_returns_to_the_checkpoint_before_it():
    """Iterations 2126-2450 of the H100 run, as logged: the length climbs after the resume, holds ~1800, then
    falls to 41 within 16 iterations (2420-2436)."""
    rng = np.random.default_rng(0)
    guard = CollapseGuard(CollapseGuardConfig(), max_episode_length=2000, steps_per_iteration=24)
    assert guard.warmup == 84  # one full episode
    lengths = list(np.linspace(13, 1750, 40)) + list(1800 + 40 * rng.standard_normal(254))  # 2126..2419
    lengths += [1774, 1764, 1500, 1311, 1200, 1045, 1020, 1002, 1100, 1119, 1000, 1081, 800, 656, 300, 133, 80, 41]
    it, target = _feed(guard, lengths, start=2126)
    assert it is not None and 2434 <= it <= 2440
    assert target.iteration == 2400 and target.path == "model_2400.pt"


def test_a_slow_decline_as_the_curriculum_hardens_is_not_a_collapse():
    guard = CollapseGuard(CollapseGuardConfig(), max_episode_length=2000)
    it, _ = _feed(guard, list(np.linspace(1900, 700, 800)))  # -60 % over 800 iterations, beyond the 200-it window
    assert it is None


def test_short_first_episodes_do_not_arm_it():
    """A fresh or resumed run starts with short episodes; a run that never gets long is not guarded."""
    guard = CollapseGuard(CollapseGuardConfig(), max_episode_length=2000)
    assert _feed(guard, [400.0] * 100 + [10.0] * 50)[0] is None  # peak 400 < 0.25 x 2000
    guard = CollapseGuard(CollapseGuardConfig(warmup=50), max_episode_length=2000, steps_per_iteration=2000)
    assert _feed(guard, [1800.0] * 10 + [20.0] * 40)[0] is None  # within the warm-up


def test_no_healthy_checkpoint_means_no_rollback():
    guard = CollapseGuard(CollapseGuardConfig(warmup=0), max_episode_length=2000, steps_per_iteration=2000)
    for it in range(60):
        assert guard.observe(it, 1800.0 if it < 50 else 50.0) is None
    assert guard.no_target_warnings >= 1


@pytest.mark.parametrize("bad, match", [({"drop_ratio": 1.5}, "drop_ratio"), ({"patience": 0}, "patience"),
                                        ({"windows": 3}, "unknown key 'windows'"), ({"enabled": "yes"}, "enabled"),
                                        ({"drop_ratio": 0.9, "healthy_ratio": 0.8}, "healthy_ratio")])
def test_bad_config_names_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        CollapseGuardConfig.from_dict(bad)


GUARD = {"warmup": 3, "patience": 2, "window": 50, "arm_fraction": 0.25}


@pytest.fixture
def make(make_env, tmp_path):
    """A runner on the toy env (conftest.py) whose every world terminates at every step while ``env.collapsed()``."""

    class CollapsingToyEnv(make_env):
        collapsed = staticmethod(lambda: False)

        def step(self, actions):
            obs, rewards, dones, extras = super().step(actions)
            if self.collapsed():
                dones = torch.ones_like(dones)
                extras["time_outs"] = torch.zeros_like(extras["time_outs"])
                self.episode_length_buf.zero_()
            return obs, rewards, dones, extras

    def _make(graph_update=False, save_interval=1, **guard):
        torch.manual_seed(0)
        env = CollapsingToyEnv(num_envs=16, max_episode_length=30, seed=0)
        cfg = default_train_cfg(num_steps_per_env=8, save_interval=save_interval, console="none",
                                collapse_guard={**GUARD, **guard})
        cfg["algorithm"]["graph_update"] = graph_update
        return LaloRunner(env, cfg, log_dir=str(tmp_path), device="cpu"), env

    return _make


@pytest.mark.parametrize("graph_update", [False, True], ids=["rsl_rl_update", "graph_update"])
def test_a_collapsed_run_is_rolled_back_and_goes_on(make, tmp_path, graph_update):
    r, env = make(graph_update=graph_update)
    r.learn(12)  # healthy: episodes of ~30 steps (the toy's time-out)
    healthy = r.logger.mean_episode_length()
    assert healthy is not None and healthy > 20
    graphed_before = r.alg._graphed
    env.collapsed = lambda: r.collapse_guard.rollbacks == 0  # until the guard acts, every episode lasts one step
    r.learn(8)  # rolled back after `patience` iterations; the restored policy's episodes last again
    events = [json.loads(line) for line in open(tmp_path / "rollbacks.jsonl")]
    assert len(events) == 1 and r.collapse_guard.rollbacks == 1
    ev = events[0]
    assert 12 <= ev["iteration"] <= 15 and ev["restored_iteration"] < 12
    assert ev["restored_mean_episode_length"] >= 0.8 * ev["peak_mean_episode_length"] and ev["mean_episode_length"] < 5
    # the run kept counting: one checkpoint per iteration, none overwritten, env steps as run
    assert sorted(int(os.path.basename(p)[6:-3]) for p in glob.glob(str(tmp_path / "model_*.pt"))) == list(range(20))
    assert r.current_learning_iteration == 19
    assert r.logger.tot_timesteps == 20 * 16 * 8
    ck = load_checkpoint(str(tmp_path / "model_19.pt"))
    assert ck["progress"]["env_steps"] == 20 * 16 * 8
    assert all(bool(torch.isfinite(p).all()) for p in r.alg.actor.parameters())
    if graph_update:  # rebuilt on the loaded optimiser state, and stepping it
        assert graphed_before is not None and r.alg._graphed is not None and r.alg._graphed is not graphed_before


def test_roll_back_restores_weights_and_lowers_the_learning_rate(make):
    r, env = make()
    r.learn(6)
    target = r.collapse_guard.saved[2]
    lr = load_checkpoint(target.path)["optimizer_state_dict"]["param_groups"][0]["lr"]
    with torch.no_grad():
        for p in r.alg.actor.parameters():
            p.add_(1.0)
    r.alg.learning_rate = 1e-9  # what the adaptive schedule does during a collapse
    wall = r.run_wall_s()
    r.roll_back(target, it=5)
    assert r.run_wall_s() >= wall  # the run's clock goes on: not the checkpoint's
    saved = load_checkpoint(target.path)["actor_state_dict"]
    for k, v in r.alg.actor.state_dict().items():
        assert torch.equal(v, saved[k]), k
    assert r.current_learning_iteration == 5
    assert float(r.alg.learning_rate) == pytest.approx(0.5 * lr)  # half the checkpoint's, not the collapsed run's
    assert all(g["lr"] == r.alg.learning_rate for g in r.alg.optimizer.param_groups)


def test_too_many_collapses_stop_the_run_naming_the_checkpoint(make, tmp_path):
    r, env = make(max_rollbacks=0)
    r.learn(12)
    env.collapsed = lambda: True
    with pytest.raises(TrainingCollapsedError, match=r"last healthy checkpoint is .*model_\d+\.pt"):
        r.learn(6)
    assert len(glob.glob(str(tmp_path / "model_*.pt"))) >= 12  # nothing deleted


def test_a_collapse_between_checkpoints_rolls_back_to_a_snapshot(make, tmp_path):
    """save_interval 1000: checkpoints only where learn() ends; the collapse comes after newer in-memory snapshots,
    and the guard restores the newest healthy one (weights as they were, and still intact after training went
    on from it: the optimiser does not alias it)."""
    import copy

    r, env = make(save_interval=1000, snapshot_interval=2, snapshots=4)
    r.learn(12)  # healthy; its end writes model_11.pt
    taken = {}
    snapshot = r.snapshot

    def recorded():
        state = snapshot()
        taken[r.current_learning_iteration] = copy.deepcopy(state["actor_state_dict"])
        return state

    r.snapshot = recorded
    env.collapsed = lambda: r.current_learning_iteration >= 18 and r.collapse_guard.rollbacks == 0
    r.learn(12)
    ev = [json.loads(line) for line in open(tmp_path / "rollbacks.jsonl")]
    assert len(ev) == 1 and ev[0]["restored"].startswith("the in-memory snapshot of iteration")
    restored_it = ev[0]["restored_iteration"]
    assert 11 < restored_it < 18 and restored_it in taken
    assert len(r.run_guard._snapshots) <= 4
    # nothing kept between the restored state and the rollback (the abandoned branch) is a target any more
    rolled = ev[0]["iteration"]
    assert all(c.iteration <= restored_it or c.iteration > rolled for c in r.collapse_guard.saved)
    assert all(k <= restored_it or k > rolled for k in r.run_guard._snapshots)
    kept = r.run_guard._snapshots.get(restored_it)
    if kept is not None:
        for k, v in kept["actor_state_dict"].items():
            assert torch.equal(v, taken[restored_it][k]), k
    assert r.current_learning_iteration == 23 and r.logger.tot_timesteps == 24 * 16 * 8
    assert all(bool(torch.isfinite(p).all()) for p in r.alg.actor.parameters())


# Train/mean_episode_length of iterations 242-519 of the `raw` H100 run of 2026-12-25 (8192 worlds, omni_task,
# save_interval 25), after its rollback at 241 to model_175 (length 1835): the length swings between ~1000 and ~1900
# with the task-motion curriculum, peaks at 1935 at 420, and collapses to 17 at 519.
H100_2026_12_25_RAW_242 = [
    956, 875, 1023, 1045, 915, 1016, 1123, 1243, 1231, 1289, 1250, 899, 891, 1057, 1361, 1503, 1573, 1508, 1594,
    1678, 1725, 1604, 1547, 1546, 1593, 1631, 1661, 1911, 1923, 1759, 1212, 1273, 1221, 1307, 1061, 1054, 1080,
    1009, 1065, 1060, 931, 853, 868, 887, 931, 1071, 1134, 1077, 1113, 1141, 1222, 1112, 1225, 1140, 1047, 1238,
    1738, 1591, 1535, 1398, 1389, 1409, 1269, 1230, 1282, 1353, 1344, 1181, 1312, 1320, 1821, 1788, 1518, 1394,
    1413, 1201, 1295, 1421, 1299, 1246, 1033, 1008, 1375, 1390, 1333, 1026, 1009, 915, 985, 1079, 1077, 1287, 1220,
    1110, 1362, 1574, 1375, 1260, 1210, 1051, 1155, 1114, 1120, 1081, 1119, 1155, 1033, 1103, 1080, 1108, 1148,
    1428, 1596, 1440, 1268, 1231, 1244, 1205, 1200, 1323, 1203, 1255, 1303, 1356, 1390, 1738, 1512, 1296, 1220,
    1213, 1295, 1328, 1382, 1327, 1123, 1160, 1172, 1665, 1509, 1313, 1267, 978, 908, 956, 1164, 1107, 1310, 1291,
    1305, 1339, 1284, 1304, 1097, 1114, 1332, 1232, 1232, 1307, 1321, 1329, 1310, 1297, 1334, 1615, 1895, 1672,
    1572, 1577, 1696, 1727, 1783, 1626, 1602, 1589, 1486, 1567, 1531, 1555, 1935, 1641, 1488, 1397, 1353, 1464,
    1494, 1449, 1449, 1486, 1515, 1267, 1390, 1315, 1305, 1349, 1433, 1567, 1662, 1587, 1624, 1639, 1483, 1523,
    1505, 1531, 1526, 1485, 1509, 1547, 1556, 1326, 1329, 1370, 1396, 1298, 1355, 1399, 1379, 1901, 1865, 1819,
    1678, 1577, 1335, 1305, 1439, 1617, 1527, 1541, 1313, 1327, 1236, 1098, 1086, 1039, 1134, 1356, 1513, 1595,
    1477, 1276, 1210, 1313, 1255, 1231, 1351, 1222, 1287, 1842, 1440, 1358, 1311, 1346, 1341, 1575, 1569, 1475,
    1448, 1184, 1067, 1123, 1284, 1404, 1298, 1144, 1164, 1179, 1243, 1202, 1104, 1012, 901, 976, 1086, 1030, 1062,
    740, 520, 17]


def test_a_dip_the_run_recovered_from_does_not_date_the_collapse():
    """The collapse at 519 began after the last healthy length (496), not at the first dip after the peak (430):
    the guard returns to the snapshot of 489, where it used to return to model_175, 344 iterations back."""
    cfg = CollapseGuardConfig()
    guard = CollapseGuard(cfg, max_episode_length=2000, steps_per_iteration=24)
    guard.record_save(175, "model_175.pt", 1835.0)
    guard.restart(seed=(241, 1835.0))
    it, target = _feed(guard, H100_2026_12_25_RAW_242, start=242, snapshots=True)
    assert it == 519 and guard.peak() == (420, 1935.0)
    assert target.in_memory and target.iteration == 489 and target.mean_episode_length >= cfg.healthy_ratio * 1935
