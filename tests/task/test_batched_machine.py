"""BatchedTaskMachine (torch, N worlds) against BoxTaskMachine (one world, Python) on a kinematic stand-in of the
robot: the same observations give the same transitions at the same times, through whole cycles."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from lalo.robot import load_robot
from lalo.task.batched_machine import PHASES, BatchedTaskMachine
from lalo.task.manipulation import ArmPlanner
from lalo.task.perception import BoxDetection
from lalo.task.phases import BoxTaskMachine, MachineConfig, Phase, TaskGoal, TaskObservation
from lalo.task.scene import TrialConfig, build_task_model

DT = 0.01


@pytest.fixture(scope="module")
def planner():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors on a shared CPU: one thread is much faster
    yield ArmPlanner()
    torch.set_num_threads(threads)


class Plant:
    """Unicycle base (a backward command stands; the policy turns at about half the commanded rate), pelvis
    height following z* at 0.5 m/s, arms tracking exactly; boxes static until held, a released box on its slot."""

    def __init__(self, boxes: list[np.ndarray], q0: np.ndarray, start: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 turn_gain: float = 0.5, lateral: bool = False):
        self.x, self.y, self.yaw = start
        self.turn_gain, self.lateral = turn_gain, lateral   # lateral: it steps sideways at vy (an omni policy)
        self.h = 0.85
        self.q = q0.copy()
        self.boxes = [b.copy() for b in boxes]
        self.held: int | None = None

    def T_pelvis(self) -> np.ndarray:
        T = np.eye(4)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = [self.x, self.y, self.h]
        return T

    def apply(self, cmd: np.ndarray, q: np.ndarray) -> None:
        vx, vy, wz, z = cmd
        vx, vy = max(vx, 0.0), (vy if self.lateral else 0.0)
        self.x += (vx * math.cos(self.yaw) - vy * math.sin(self.yaw)) * DT
        self.y += (vx * math.sin(self.yaw) + vy * math.cos(self.yaw)) * DT
        self.yaw += self.turn_gain * wz * DT
        self.h += float(np.clip(z - self.h, -0.005, 0.005))
        self.q = np.asarray(q, dtype=np.float64).copy()

    def nearest(self, p: np.ndarray) -> int:
        return int(np.argmin([np.linalg.norm(b[:3, 3] - p) for b in self.boxes]))


def _layout(trial):
    model, L = build_task_model(load_robot(), trial)
    boxes = []
    for name in L.box_names:
        T = np.eye(4)
        b = model.body(name)
        w, x, y, z = b.quat
        T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
        T[:3, 3] = b.pos
        boxes.append(T)
    return L, boxes


def _run_both(planner, trials, starts=None, t_max=90.0, cfg=None, cycles=2, hide_top_until=None, lateral=False):
    """Step the Python machines and the batched machine on kinematic plants of ``trials`` (the same observations);
    assert equal transitions, times, reasons, cycle times and plant poses; return both. ``hide_top_until[i]``: world
    i's frames miss box 0 (the pallet's top box) before this time (s)."""
    cfg = cfg or MachineConfig()
    hide = hide_top_until or [0.0] * len(trials)
    starts = starts or [(0.0, 0.0, 0.0)] * len(trials)
    layouts = [_layout(t) for t in trials]
    L = layouts[0][0]
    goal = TaskGoal(source_center=L.source_center, source_yaw=L.source_yaw, place_targets=L.place_targets,
                    place_yaw=L.place_yaw, cycles=cycles, pick_rule="highest", carry="waist")
    singles = [BoxTaskMachine(TaskGoal(**{**goal.__dict__, "source_center": lay.source_center}), planner,
                              dataclasses.replace(cfg, nominal_mass=t.box_mass))
               for t, (lay, _) in zip(trials, layouts)]
    batched = BatchedTaskMachine(goal, planner, [t.box_mass for t in trials], cfg,
                                 source_centers=torch.tensor(np.stack([lay.source_center for lay, _ in layouts])))
    plants_s = [Plant(b, planner.ready, st, lateral=lateral) for (_, b), st in zip(layouts, starts)]
    plants_b = [Plant(b, planner.ready, st, lateral=lateral) for (_, b), st in zip(layouts, starts)]
    N, B = len(trials), len(layouts[0][1])
    t, k = 0.0, 0
    comp_checked = 0
    while t < t_max and not (all(m.finished for m in singles) and bool(batched.finished.all())):
        frame = k % 10 == 0
        # the Python machines
        for i, (m, p) in enumerate(zip(singles, plants_s)):
            if m.finished:
                continue
            dets = ([BoxDetection(T, 1.0) for j, T in enumerate(p.boxes) if j or t >= hide[i]]
                    if (frame and m.needs_box_pose) else None)
            tracked = None if m.tracked is None else p.nearest(m.tracked[:3, 3])
            contact = (m.phase == Phase.GRASP, m.phase == Phase.GRASP) if tracked is not None else (False, False)
            act = m.step(TaskObservation(t, np.array([p.x, p.y]), p.yaw, p.h, p.T_pelvis(), p.q, dets, contact,
                                         p.held is not None))
            if act.attach and p.held is None and all(contact):
                p.held = tracked
            if act.release and p.held is not None:
                p.boxes[p.held] = m.place_target.copy()
                p.held = None
            p.apply(act.command, act.q_upper)
        # the batched machine
        need = batched.needs_box_pose
        det_T = torch.tensor(np.stack([np.stack(p.boxes) for p in plants_b]))
        has_frame = need & frame
        det_ok = has_frame[:, None].expand(N, B).clone()
        det_ok[:, 0] &= torch.tensor([t >= h for h in hide])
        tracked = [p.nearest(batched.tracked[i, :3, 3].numpy()) if batched.has_tracked[i] else None
                   for i, p in enumerate(plants_b)]
        grasp = batched.phase_is(Phase.GRASP)
        contact = torch.stack([grasp & torch.tensor([tr is not None for tr in tracked])] * 2, 1)
        holding = torch.tensor([p.held is not None for p in plants_b])
        q_now = torch.tensor(np.stack([p.q for p in plants_b]))
        T_wp = torch.tensor(np.stack([p.T_pelvis() for p in plants_b]))
        active = ~batched.finished
        cmd, q_comp = batched.step(t, T_wp[:, :2, 3].clone(), torch.tensor([p.yaw for p in plants_b]),
                                   torch.tensor([p.h for p in plants_b]), T_wp, q_now, det_T, det_ok, has_frame,
                                   contact, holding, active)
        q_plain = batched.arm_targets(t, compensated=False)
        if k % 250 == 0:  # the tabulated gravity compensation is the IK's, between the waypoints too
            for i in range(N):
                want = planner.ik.gravity_compensated_targets(q_plain[i].numpy(), float(batched.payload[i]))
                assert np.abs(q_comp[i].numpy() - want).max() < 2e-3
                comp_checked += 1
        for i, p in enumerate(plants_b):
            if not bool(active[i]):
                continue
            if bool(batched.attach[i]) and p.held is None and bool(contact[i].all()):
                p.held = tracked[i]
            if bool(batched.release[i]) and p.held is not None:
                p.boxes[p.held] = batched.place_target[i].numpy().copy()
                p.held = None
            p.apply(cmd[i].numpy(), q_plain[i].numpy())
        t += DT
        k += 1
    assert comp_checked >= t // (250 * DT)
    for i, m in enumerate(singles):
        assert PHASES[int(batched.phase[i])] == m.phase, (i, batched.history[i][-3:], m.history[-3:])
        assert batched.reason[i] == m.reason
        seq_s = [(a, b) for _, a, b, _ in m.history]
        seq_b = [(a, b) for _, a, b, _ in batched.history[i]]
        assert seq_b == seq_s
        times_s = np.array([x[0] for x in m.history])
        times_b = np.array([x[0] for x in batched.history[i]])
        assert np.abs(times_b - times_s).max() < 0.025
        assert [x[3] for x in batched.history[i]] == [x[3] for x in m.history]
        assert np.allclose(batched.cycle_times[i], m.cycle_times, atol=0.025)
        assert abs(plants_b[i].x - plants_s[i].x) < 1e-6 and abs(plants_b[i].yaw - plants_s[i].yaw) < 1e-6
        assert len(batched.placed[i]) == len(m.placed)
        for (sb, Tb), (ss, Ts) in zip(batched.placed[i], m.placed):
            assert sb == ss and np.allclose(Tb, Ts)
    return singles, batched


def test_batched_machine_matches_the_python_machine_through_two_cycles(planner):
    trials = [TrialConfig(scenario="pallet", box_mass=5.0),
              TrialConfig(scenario="pallet", box_mass=4.0, box_offset=(0.04, -0.05), box_yaw_deg=8.0)]
    singles, batched = _run_both(planner, trials)
    # world 0 runs both cycles; world 1 (box 4-5 cm off, turned 8 deg) too, its far slot moved toward the robot
    assert singles[0].phase == Phase.DONE, (singles[0].reason, singles[0].history[-3:])
    phases = [b for _, _, b, _ in batched.history[0]]
    for p in ("squat", "reach", "grasp", "lift", "swing", "place_squat", "lower", "release", "retract", "done"):
        assert p in phases
    assert phases.count("release") == 2 and len(batched.cycle_times[0]) == 2


def test_batched_machine_mirrors_the_realignment_and_the_place_shift(planner):
    """A robot starting at the pick pose 7 deg off the box (re-aligned before the squat, in both machines alike), one
    10 cm right of it (its far slot is moved toward it), and the same without the shift (refused alike)."""
    trials = [TrialConfig(scenario="pallet", num_boxes=1), TrialConfig(scenario="pallet", num_boxes=1,
                                                                      box_offset=(0.0, -0.10))]
    starts = [(2.0 - 0.44, 0.0, math.radians(7.0)), (2.0 - 0.44, -0.10, 0.0)]
    singles, batched = _run_both(planner, trials, starts, t_max=40.0, cycles=1,
                                 cfg=MachineConfig(max_realigns=3, pick_heading="box"))   # "box": the other default
    assert any("before the squat: turn again" in h[3] for h in batched.history[0])
    assert all(m.phase == Phase.DONE for m in singles), [m.reason for m in singles]
    # one slot only (num_boxes=1): the left one, 0.66 m from the second robot
    assert batched.placed[1][0][1][1, 3] < singles[0].placed[0][1][1, 3] - 0.04
    singles, batched = _run_both(planner, trials[1:], starts[1:], t_max=40.0, cfg=MachineConfig(place_shift_max=0.0),
                                 cycles=1)
    assert singles[0].phase == Phase.FAILED and singles[0].reason.startswith("place refused: slot 0")


def test_batched_machine_mirrors_the_pick_heading(planner):
    """A rack box turned 9 deg: with ``pick_heading="source"`` both machines stand facing the source, in line with the
    box, and run the cycle alike, the swing through the transfer at the carry height (the shelf box is picked above
    it)."""
    trials = [TrialConfig(scenario="rack", num_boxes=1, box_yaw_deg=9.0, box_offset=(0.0, 0.04))]
    singles, batched = _run_both(planner, trials, t_max=40.0, cycles=1, cfg=MachineConfig(pick_heading="source"))
    assert singles[0].phase == Phase.DONE, singles[0].reason
    assert float(batched.nav_yaw[0]) == pytest.approx(0.0, abs=1e-9) and singles[0].nav_goal[1] == 0.0
    swing = [h[3] for h in singles[0].history if h[2] == "swing"]
    assert len(swing) == 1 and "at the carry height" in swing[0]   # the batched history equals it (_run_both)


def test_batched_machine_refuses_carry_walk(planner):
    goal = TaskGoal(np.zeros(3), 0.0, [np.eye(4)], 0.0, cycles=1, carry="walk")
    with pytest.raises(ValueError, match="carry='waist'"):
        BatchedTaskMachine(goal, planner, [5.0])


def _blind_seek_in_both(single, batched, ps, pb, boxes, seconds):
    """Step both machines on their plants (``ps``, ``pb``) with camera frames at 4 Hz that see no box, until the
    single one finishes or ``seconds`` pass; asserts equal commands each step and yields ``(t, single's action)``
    before the plants move."""
    B = len(boxes)
    for k in range(int(seconds / DT)):
        if single.finished:
            return
        t = k * DT
        frame = k % 25 == 0
        act = single.step(TaskObservation(t, np.array([ps.x, ps.y]), ps.yaw, ps.h, ps.T_pelvis(), ps.q,
                                          [] if frame else None))
        T_wp = torch.tensor(pb.T_pelvis())[None]
        cmd, _ = batched.step(t, T_wp[:, :2, 3].clone(), torch.tensor([pb.yaw]), torch.tensor([pb.h]), T_wp,
                              torch.tensor(pb.q)[None], torch.tensor(np.stack(boxes))[None],
                              torch.zeros(1, B, dtype=torch.bool), torch.tensor([frame]),
                              torch.zeros(1, 2, dtype=torch.bool), torch.zeros(1, dtype=torch.bool),
                              torch.ones(1, dtype=torch.bool))
        assert np.allclose(cmd[0].numpy(), act.command), (t, cmd, act.command)
        yield t, act
        ps.apply(act.command, act.q_upper)
        pb.apply(cmd[0].numpy(), act.q_upper)


@pytest.mark.parametrize("turn_gain", [0.5, 0.015])
def test_batched_machine_turns_toward_the_source_while_seek_sees_no_box(planner, turn_gain):
    """No box in view (cut by the image border): both machines turn in place toward the source centre alike, and
    stand once the heading is within ``heading_tolerance``; with no detection for 3 s after the turn, both fail
    alike. A robot that turns slowly (``turn_gain``) is not failed while it turns."""
    L, boxes = _layout(TrialConfig(scenario="rack", box_offset=(0.01, 0.01)))
    goal = TaskGoal(source_center=L.source_center, source_yaw=L.source_yaw, place_targets=L.place_targets,
                    place_yaw=L.place_yaw, cycles=2, pick_rule="nearest", carry="waist")
    cfg = MachineConfig()
    single = BoxTaskMachine(goal, planner, cfg)
    batched = BatchedTaskMachine(goal, planner, [cfg.nominal_mass], cfg)
    ps, pb = (Plant(boxes, planner.ready, (1.44, -0.01, math.radians(-11.0)), turn_gain) for _ in range(2))
    turned, last_turn = 0, 0.0
    for t, act in _blind_seek_in_both(single, batched, ps, pb, boxes, 15.0):
        turned += act.command[2] > 0
        last_turn = t if act.command[2] > 0 else last_turn
    d = L.source_center[:2] - np.array([ps.x, ps.y])
    err = math.atan2(d[1], d[0]) - ps.yaw
    assert turned > 0 and abs(err) <= cfg.heading_tolerance + 0.05, math.degrees(err)   # turned left, to the source
    assert single.phase == Phase.FAILED and batched.reason[0] == single.reason
    assert "no box detected" in single.reason
    t_fail = single.history[-1][0]
    assert t_fail == pytest.approx(last_turn + cfg.perception_timeout, abs=2 * DT)   # 3 s after the turn ended
    if turn_gain < 0.5:
        assert last_turn > cfg.perception_timeout     # the turn alone took longer than the timeout


def test_heavy_box_stands_up_slowly_and_stands_back_harder(planner):
    """A 10 kg box (``MachineConfig.heavy_mass`` 6 kg or more): after the grasp z* rises at ``heavy_rise_rate`` from
    the squat and the stand command is ``heavy_stand_vx``, in both machines alike; a 5 kg box stands up at once."""
    cfg = MachineConfig()
    trials = [TrialConfig(scenario="pallet", num_boxes=1, box_mass=5.0),
              TrialConfig(scenario="pallet", num_boxes=1, box_mass=10.0)]
    singles, batched = _run_both(planner, trials, t_max=40.0, cycles=1, cfg=cfg)

    def lift_time(m):
        t_in = next(t for t, _, b, _ in m.history if b == "lift")
        t_out = next(t for t, a, _, _ in m.history if a == "lift")
        return t_out - t_in

    light, heavy = singles
    assert [b for _, _, b, _ in heavy.history].count("lift") == 1
    squat = next(float(w.split("squat to ")[1].split(" m")[0]) for _, _, b, w in heavy.history if b == "squat")
    rise = (cfg.walk_height - squat) / cfg.heavy_rise_rate
    assert rise > 0.5 and lift_time(heavy) >= rise + cfg.settle_time - 0.02
    # the rule itself: z* and the stand command with a box of each mass
    for m, mass in ((light, 5.0), (heavy, 10.0)):
        m.payload, m._rise_from = mass, (0.62, 3.0)
        m._rise(4.0)
        assert m.z_target == pytest.approx(0.72 if mass >= cfg.heavy_mass else cfg.walk_height)
        m._rise(10.0)
        assert m.z_target == cfg.walk_height
    assert heavy._stand(0.8)[0] == cfg.heavy_stand_vx and light._stand(0.8)[0] == cfg.loaded_stand_vx


def test_a_box_seen_on_top_of_the_tracked_one_takes_the_track_in_both_machines(planner):
    """The depth estimator can miss the top box of the stack in the first frames: world 0's frames miss it for the
    first 3 s (the walk), world 1's (starting at the pick pose) until it has squatted for the box below. Both
    machines switch to the top box when it is seen (``higher_box_margin``), world 1 re-aims its squat at it, and
    both pick the top box, alike."""
    trials = [TrialConfig(scenario="pallet", num_boxes=2)] * 2
    starts = [(0.0, 0.0, 0.0), (2.0 - 0.44, 0.0, 0.0)]
    singles, batched = _run_both(planner, trials, starts, t_max=40.0, cycles=1, hide_top_until=[3.0, 2.0])
    top_z = _layout(trials[0])[1][0][2, 3]
    for i, m in enumerate(singles):
        assert m.phase == Phase.DONE, (i, m.reason)
        assert m.tracked_at_pick[2, 3] == pytest.approx(top_z, abs=1e-6), i      # the top box was picked
    squat = [h[3] for h in singles[0].history if h[2] == "squat"]
    assert f"squat to {top_z - 0.08:.2f} m" in squat[0], squat
    squat = [h[3] for h in singles[1].history if h[2] == "squat"]
    assert "squat to 0.60 m" in squat[0], squat          # squatted for the lower box, then re-aimed at the top one
    assert len(squat) == 2 and squat[1].startswith(f"a higher box seen: squat to {top_z - 0.08:.2f} m"), squat
    assert next(t for t, a, b, _ in singles[1].history if b == "reach") > 2.0   # planned after the top box was seen
    # without the rule (a margin no box clears), both worlds pick the box under the top one
    singles, _ = _run_both(planner, trials, starts, t_max=40.0, cycles=1, hide_top_until=[3.0, 2.0],
                           cfg=MachineConfig(higher_box_margin=10.0))
    assert [m.tracked_at_pick[2, 3] for m in singles] == pytest.approx([top_z - 0.30] * 2, abs=1e-6)


def test_sidestep_on_the_final_line_in_both_machines(planner):
    """``sidestep: on`` (what "auto" resolves to for a policy with a stand mode): on the final line the command
    carries vy toward it, the same in both machines; a plant that steps sideways then gets there with it."""
    trials = [TrialConfig(scenario="pallet", box_mass=5.0, box_offset=(0.0, 0.06)),
              TrialConfig(scenario="pallet", box_mass=5.0, box_offset=(0.03, -0.07), box_yaw_deg=5.0)]
    cfg = MachineConfig(sidestep="on")
    singles, batched = _run_both(planner, trials, cfg=cfg, cycles=1, lateral=True)
    assert all(m.phase == Phase.DONE for m in singles)
    single = BoxTaskMachine(TaskGoal(source_center=np.zeros(3), source_yaw=0.0, place_targets=[np.eye(4)],
                                     place_yaw=0.0, cycles=1), planner, cfg)
    single.phase, single.nav_kind, single.nav_goal = Phase.NAV_APPROACH, "pick", (np.array([1.0, 0.1]), 0.0)
    cmd = single._nav_step(0.0, TaskObservation(0.0, np.zeros(2), 0.0, 0.85, np.eye(4), planner.ready))
    assert cmd[1] == pytest.approx(cfg.sidestep_gain * 0.1)   # the line 0.1 m to the left: step left
    off = dataclasses.replace(cfg, sidestep="off")
    single.cfg = off
    assert single._nav_step(0.0, TaskObservation(0.0, np.zeros(2), 0.0, 0.85, np.eye(4), planner.ready))[1] == 0.0


def test_batched_machine_walks_toward_a_far_source_while_seek_sees_no_box(planner):
    """No box seen from 3.1 m, facing away (after a walk-carry place): both machines turn toward the source, walk
    toward it to ``seek_distance`` with the same commands, and fail alike ``perception_timeout`` after the walk."""
    L, boxes = _layout(TrialConfig(scenario="pallet", box_offset=(0.01, 0.01)))
    goal = TaskGoal(source_center=L.source_center, source_yaw=L.source_yaw, place_targets=L.place_targets,
                    place_yaw=L.place_yaw, cycles=2, pick_rule="highest", carry="waist")
    cfg = MachineConfig()
    single = BoxTaskMachine(goal, planner, cfg)
    batched = BatchedTaskMachine(goal, planner, [cfg.nominal_mass], cfg)
    ps, pb = (Plant(boxes, planner.ready, (-1.12, -0.22, math.radians(-177.0))) for _ in range(2))
    walked = 0
    for _, act in _blind_seek_in_both(single, batched, ps, pb, boxes, 30.0):
        walked += act.command[0] > 0
    dist = float(np.linalg.norm(L.source_center[:2] - np.array([ps.x, ps.y])))
    assert walked > 0 and cfg.seek_distance - 0.05 < dist <= cfg.seek_distance
    assert single.phase == Phase.FAILED and batched.reason[0] == single.reason and "no box detected" in single.reason
