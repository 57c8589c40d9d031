"""Many randomized trials at once: N task episodes in N MuJoCo Warp worlds (issue #18 item 4).

:class:`BatchedTrials` runs the trials of one scenario together and returns one
:class:`lalo.task.episode.EpisodeResult` per trial, so :func:`lalo.task.trials.summarize` reports them like
the MuJoCo C runner's. It is the deployment loop of :class:`lalo.task.episode.TaskEpisode`, batched:

* **plant**: one MuJoCo Warp model of the task scene (``build_task_model`` of the trial with the highest
  source, so every world's furniture can be lowered onto its own height); per world, from that trial's own
  compiled scene: the box poses (initial ``qpos``), box mass and inertia (``body_mass``, ``body_inertia``,
  then ``set_const``), box friction (``geom_friction``), and the rack shelf or pallet stack height (the
  furniture's static geoms lowered in ``geom_xpos``, which MuJoCo Warp computes once for static geoms; the
  furniture collides only with boxes and paddles). Physics is stepped as the C loop
  does it: ``step2`` with this physics step's PD targets, then ``step1``, and the sensors sampled there, so the
  action and observation latencies are resolved at physics-step resolution by the same
  :class:`lalo.eval.sim2sim.TargetDelay` / :class:`~lalo.eval.sim2sim.SampleDelay`.
* **policy**: the exported policy on the batch of observations built by the C loop's own
  :class:`lalo.eval.sim2sim.ObservationBuilder` and :meth:`~lalo.eval.sim2sim.DeploymentSpec.joint_targets`
  (numpy, [N, ...]; one host copy of the sensor samples and of the targets per control step), per-world gait
  phase offsets drawn as the C loop draws them from the trial seed.
* **task**: :class:`lalo.task.batched_machine.BatchedTaskMachine` (the phase machine in torch), the weld
  grasp by per-world ``eq_active`` and ``eq_data`` (closed when both paddles touch the box, as
  :class:`lalo.task.grasp.WeldGrasp`), the paddle contacts from the Warp contact list, drops and falls by
  masked tensor ops.
* **perception**: :class:`lalo.task.perception.BatchedGroundTruthBoxEstimator` (the true box poses with the
  trial's noise, the latency and the dropout), put in the canonical box frame of the C estimator
  (:func:`lalo.task.boxes.canonical_box_pose`, seen from the head). The depth camera is the MuJoCo C path.

Differences to the C runner: the estimator takes a frame of every world at each perception tick (the C one
only while its machine looks for a box), so a latency counts in perception periods; the noise is drawn by
torch, not numpy; Warp integrates in float32; ``pose_error`` has one entry per grasp (the C loop appends the
same error twice, on the step that welds and on the next).

Per control step there is no Python loop over worlds. Python runs per world only at events: the arm planning
of the machine, a grasp closing or opening (its pose error, the placed box), a transition's log line. The
host is synced a few times per control step (the sensor samples and PD targets of the numpy observation
code, and ``any()`` before the event handlers); physics is stepped eagerly (no CUDA graph).

Example::

    from lalo.task.batched import BatchedTrials
    from lalo.task.trials import sample_trials, summarize
    results = BatchedTrials(lalo.default_policy(), sample_trials("pallet", 100), device="cuda:0").run(120.0)
    print(summarize(results))
"""
from __future__ import annotations

import dataclasses
import math
import os
import time as _time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from lalo.task.batched_machine import BatchedTaskMachine, Phase
from lalo.task.boxes import _CUBE_GROUP
from lalo.task.episode import HEIGHT_GROUPS, EpisodeResult, _yaw_diff, initial_data
from lalo.task.manipulation import ArmPlanner, GraspConfig
from lalo.task.perception import BatchedGroundTruthBoxEstimator, GroundTruthEstimatorConfig
from lalo.task.phases import MachineConfig, TaskGoal, resolve_for_policy
from lalo.task.scene import TrialConfig, build_task_model

__all__ = ["BatchedTrials"]

# model fields written per world (lalo.sim's defaults + the weld relpose)
BATCHED_FIELDS = ("eq_data",)


def _quat_conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([q[..., :1], -q[..., 1:]], -1)


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    qv = torch.cat([torch.zeros_like(v[..., :1]), v], -1)
    return _quat_mul(_quat_mul(q, qv), _quat_conj(q))[..., 1:]


def _quat_matrix(q: torch.Tensor) -> torch.Tensor:
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1
                       ).reshape(q.shape[:-1] + (3, 3))


def canonical_box_rotations(R: torch.Tensor, p: torch.Tensor, size: np.ndarray, view_from: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lalo.task.boxes.canonical_box_pose` for [..., 3, 3] rotations at [..., 3] (view point [..., 3]):
    the relabelled rotations and the index of the relabelling in ``_CUBE_GROUP``."""
    G = torch.as_tensor(_CUBE_GROUP, dtype=R.dtype, device=R.device)               # [24, 3, 3]
    s = torch.as_tensor(size, dtype=R.dtype, device=R.device)
    away = p - view_from
    away = torch.cat([away[..., :2], torch.zeros_like(away[..., :1])], -1)
    Rn = R[..., None, :, :] @ G                                                     # [..., 24, 3, 3]
    sn = torch.abs(G.transpose(1, 2)) @ s                                           # [24, 3]
    up = torch.round(Rn[..., 2, 2] * 100.0) / 100.0
    keeps = torch.all(torch.abs(sn - s) < 1e-3, dim=-1).to(R.dtype).expand_as(up)
    ahead = (Rn[..., :, 0] * away[..., None, :]).sum(-1)
    leftv = torch.stack([-away[..., 1], away[..., 0], torch.zeros_like(away[..., 0])], -1)
    left = (Rn[..., :, 1] * leftv[..., None, :]).sum(-1)
    ok = torch.ones_like(up, dtype=torch.bool)
    for key in (up, keeps, ahead, left):  # lexicographic: primary key first (np.lexsort's last)
        k = torch.where(ok, key, -math.inf)
        ok = ok & (k >= k.max(-1, keepdim=True).values)
    i = torch.argmax(ok.to(torch.int8), dim=-1)
    return torch.gather(Rn, -3, i[..., None, None, None].expand(i.shape + (1, 3, 3)))[..., 0, :, :], i


def _rotation_error_deg(R_est: torch.Tensor, R_true: torch.Tensor, g_idx: torch.Tensor, size: np.ndarray
                        ) -> torch.Tensor:
    """:func:`lalo.task.perception.box_pose_error`'s rotation error (deg) for estimates relabelled by ``g_idx``."""
    G = torch.as_tensor(_CUBE_GROUP, dtype=R_est.dtype, device=R_est.device)
    s = torch.as_tensor(size, dtype=R_est.dtype, device=R_est.device)
    sn = torch.abs(G.transpose(1, 2)) @ s                                            # [24, 3]
    se = sn[g_idx]                                                                   # [..., 3]
    allowed = torch.all(torch.abs(sn - se[..., None, :]) < 1e-3, dim=-1)             # [..., 24]
    Rs = R_true[..., None, :, :] @ G
    cos = ((Rs * R_est[..., None, :, :]).sum((-1, -2)) - 1.0) / 2.0
    cos = torch.where(allowed, cos, -math.inf).max(-1).values
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


@dataclasses.dataclass
class _World:
    """Host-side metrics of one world (event rate)."""

    pose_err: list[float] = dataclasses.field(default_factory=list)
    pose_yaw_err: list[float] = dataclasses.field(default_factory=list)
    est_err: list[float] = dataclasses.field(default_factory=list)
    est_rot_err: list[float] = dataclasses.field(default_factory=list)
    placed: list[tuple[int, np.ndarray]] = dataclasses.field(default_factory=list)   # (box, world target it was put at)


class BatchedTrials:
    """The trials of one scenario in one batch of MuJoCo Warp worlds (see the module docstring).

    Args:
        policy_dir: exported policy (``policy.pt`` + ``policy.json``).
        trials: one :class:`TrialConfig` per world; same scenario, box count, box size, carry and place height.
        device: Warp / torch device of the worlds and the phase machine (``"cpu"``, ``"cuda:0"``).
        latency_ms: action and observation latency of the deployment loop.
        perception_period: seconds between estimator frames.
        perception_latency / dropout: of the ground-truth estimator (s, probability per frame).
        nconmax / njmax: Warp contact and constraint pool sizes per world.
    """

    def __init__(self, policy_dir: str | os.PathLike, trials: Sequence[TrialConfig], device: str = "cpu",
                 latency_ms: float = 20.0, perception_period: float = 0.1, perception_latency: float = 0.0,
                 dropout: float = 0.0, machine: MachineConfig | None = None, grasp: GraspConfig | None = None,
                 nconmax: int = 96, njmax: int = 600):
        from lalo.eval.sim2sim import DeploymentSpec
        from lalo.learning.export import load_exported_policy
        from lalo.robot import load_robot
        from lalo.sim import DEFAULT_BATCHED_FIELDS, SimConfig, Simulator

        trials = list(trials)
        if not trials:
            raise ValueError("BatchedTrials needs at least one trial")
        for name in ("scenario", "num_boxes", "box_size", "carry", "place_top"):
            vals = {getattr(t, name) for t in trials}
            if len(vals) > 1:
                raise ValueError(f"all trials of a batch must have the same {name}; got {sorted(map(str, vals))}")
        if trials[0].carry != "waist":
            raise ValueError("the batched runner runs carry='waist' only (its machine has no walk carry yet); use "
                             "the MuJoCo C runner (lalo-task trials without --batched) for carry='walk'")
        if not perception_period > 0:
            raise ValueError(f"perception_period must be > 0 s, got {perception_period}")
        self.trials = trials
        self.torch_device = torch.device(device)
        self.policy = load_exported_policy(Path(policy_dir), device=self.torch_device)
        self.spec = spec = DeploymentSpec.from_metadata(self.policy.metadata)
        self.robot = load_robot(spec.robot)
        self.latency_ms, self.perception_period = float(latency_ms), float(perception_period)
        self.perception_latency, self.dropout = float(perception_latency), float(dropout)
        self.mcfg = resolve_for_policy(machine or MachineConfig(), spec.stand_phase)
        self.planner = ArmPlanner(self.robot, box_size=trials[0].box_size, cfg=grasp)
        # one compiled scene per trial (the reference of the per-world fields), the batch model from the highest
        scenes = [build_task_model(self.robot, t) for t in trials]
        furniture = "pallet" if trials[0].scenario == "pallet" else "rack"
        heights = np.array([t.pallet_height if furniture == "pallet" else t.rack_height for t in trials])
        ref = int(np.argmax(heights))
        self.model, self.layout = model, L = scenes[ref]
        for m_i, L_i in scenes:
            if (m_i.nq, m_i.nbody, m_i.ngeom, m_i.neq) != (model.nq, model.nbody, model.ngeom, model.neq):
                raise ValueError("the trials' scenes differ in structure; they cannot share one Warp model")
            if not all(np.allclose(a, b) for a, b in zip(L_i.place_targets, L.place_targets)):
                raise ValueError("the trials' place targets differ; they cannot share one batch")
        if abs(model.opt.timestep - spec.physics_dt) > 1e-12:
            raise ValueError(f"policy physics_dt {spec.physics_dt} != scene timestep {model.opt.timestep}")
        self.qadr = np.array([model.joint(n).qposadr[0] for n in spec.joint_names])
        self.dadr = np.array([model.joint(n).dofadr[0] for n in spec.joint_names])
        self.act_ids = np.array([model.actuator(n).id for n in spec.joint_names])
        upper = [self.robot.joint_names[i] for i in self.robot.ids("upper_body")]
        if [spec.joint_names[i] for i in spec.other_ids] != upper:
            raise ValueError("the policy's non-leg joints are not the robot's upper body (waist + arms) in order")
        N = self.num_worlds = len(trials)
        self.sim = sim = Simulator(model, SimConfig(num_worlds=N, device=device, decimation=spec.decimation,
                                                    nconmax=nconmax, njmax=njmax, use_graph=False,
                                                    batched_fields=DEFAULT_BATCHED_FIELDS + BATCHED_FIELDS),
                                   keyframe=None)
        dev = sim.device
        self.box_bodies = [model.body(b).id for b in L.box_names]
        box_geoms = [model.geom(b).id for b in L.box_names]
        fb = model.body(furniture).id
        fields = {f: sim.model_field(f) for f in ("body_mass", "body_inertia", "geom_friction")}
        for w, (m_i, _) in enumerate(scenes):
            for b in self.box_bodies:
                fields["body_mass"][w, b] = float(m_i.body_mass[b])
                fields["body_inertia"][w, b] = torch.as_tensor(m_i.body_inertia[b], dtype=torch.float32)
            for g in box_geoms:
                fields["geom_friction"][w, g] = torch.as_tensor(m_i.geom_friction[g], dtype=torch.float32)
        sim.set_const()
        # the furniture is static: MuJoCo Warp places static geoms once (make_data), so lower them per world there
        import warp as wp

        self._furniture_geoms = torch.as_tensor(np.flatnonzero(model.geom_bodyid == fb), device=dev)
        dz = torch.as_tensor(heights - heights[ref], dtype=torch.float32, device=dev)
        self._furniture_z = wp.to_torch(sim.d.geom_xpos)[:, self._furniture_geoms, 2] + dz[:, None]
        # first states: each trial's own scene (boxes) with the robot standing (the C episode's initial_data)
        self.foot_sites = [model.site(s).id for s in self.robot.foot_sites]
        qpos, ctrl = [], []
        for m_i, _ in scenes:
            d_i = initial_data(m_i, spec, self.mcfg.walk_height, self.planner.ready, self.foot_sites)
            qpos.append(d_i.qpos.copy())
            ctrl.append(d_i.ctrl.copy())
        self._qpos0 = torch.as_tensor(np.stack(qpos), dtype=torch.float32, device=dev)
        self._ctrl0 = np.stack(ctrl)
        # index maps
        self.paddle_bodies = [model.body(b).id for b in self.robot.hand_bodies]
        side = np.full(model.ngeom, -1)
        boxi = np.full(model.ngeom, -1)
        for k, pb in enumerate(self.paddle_bodies):
            side[model.geom_bodyid == pb] = k
        for k, bb in enumerate(self.box_bodies):
            boxi[model.geom_bodyid == bb] = k
        self._geom_side = torch.as_tensor(side, device=dev)
        self._geom_box = torch.as_tensor(boxi, device=dev)
        self._welds = torch.as_tensor([[model.equality(w).id for w in L.weld_names[b]] for b in L.box_names],
                                      device=dev)                                 # [B, 2] (left, right)
        self._sens = {n: sim._sensor_slices[n] for n in ("imu_quat", "imu_gyro", "undesired_pelvis",
                                                         "undesired_torso")}
        self._head_site = model.site("head_top").id
        self.source_centers = torch.as_tensor(np.stack([Li.source_center for _, Li in scenes]), dtype=torch.float64,
                                              device=dev)

    # -- plant views -----------------------------------------------------------------------------
    def _sample(self) -> torch.Tensor:
        """What the robot's sensors give (``_Plant.sample``): [N, imu_quat 4 + gyro 3 + q nj + dq nj]."""
        s, q, v = self.sim.sensordata, self.sim.qpos, self.sim.qvel
        return torch.cat([s[:, self._sens["imu_quat"]], s[:, self._sens["imu_gyro"]], q[:, self.qadr],
                          v[:, self.dadr]], 1)

    def _base_height(self) -> torch.Tensor:
        return (self.sim.qpos[:, 2] - self._site_xpos[:, self.foot_sites, 2].min(1).values).double()

    def _fell(self) -> torch.Tensor:
        q, v = self.sim.qpos, self.sim.qvel
        bad = ~(torch.isfinite(q).all(1) & torch.isfinite(v).all(1))
        quat = q[:, 3:7] / torch.linalg.norm(q[:, 3:7], dim=1, keepdim=True)
        g = _quat_rotate(_quat_conj(quat), torch.tensor([0.0, 0.0, -1.0], device=q.device).expand(len(q), 3))
        tilt = torch.linalg.norm(g[:, :2], dim=1) > 0.8
        s = self.sim.sensordata
        touch = (s[:, self._sens["undesired_pelvis"]][:, 0] > 0) | (s[:, self._sens["undesired_torso"]][:, 0] > 0)
        return bad | (self._base_height() < 0.40) | tilt | touch

    def _contacts(self) -> torch.Tensor:
        """[N, 2, B] paddle (left, right) touches box (a contact with distance <= 0), from the Warp contact list."""
        import warp as wp

        c = self.sim.d.contact
        geom = wp.to_torch(c.geom).long()
        world = wp.to_torch(c.worldid).long()
        dist = wp.to_torch(c.dist)
        n = wp.to_torch(self.sim.d.nacon)[0]
        valid = (torch.arange(len(geom), device=geom.device) < n) & (dist <= 0)
        B = len(self.box_bodies)
        out = torch.zeros(self.num_worlds * 2 * B, device=geom.device)
        for a, b in ((0, 1), (1, 0)):
            s, k = self._geom_side[geom[:, a]], self._geom_box[geom[:, b]]
            ok = valid & (s >= 0) & (k >= 0)
            idx = (world * 2 + s.clamp(min=0)) * B + k.clamp(min=0)
            out.index_put_((idx[ok],), torch.ones_like(idx[ok], dtype=out.dtype), accumulate=True)
        return (out > 0).view(self.num_worlds, 2, B)

    def _weld(self, mask: torch.Tensor, box: torch.Tensor) -> None:
        """Close the grasp of the worlds of ``mask`` on box ``box`` [N] at the current relative poses."""
        import warp as wp

        eq_data = self.sim.model_field("eq_data")
        eq_active = wp.to_torch(self.sim.d.eq_active)
        xpos, xquat = self.sim.xpos, self.sim.xquat
        ar = torch.arange(self.num_worlds, device=mask.device)
        bb = torch.as_tensor(self.box_bodies, device=mask.device)[box]
        for k, pb in enumerate(self.paddle_bodies):
            qi = _quat_conj(xquat[:, pb])
            pos = _quat_rotate(qi, xpos[ar, bb] - xpos[:, pb])
            quat = _quat_mul(qi, xquat[ar, bb])
            eq = self._welds[box, k]
            row = torch.cat([torch.zeros_like(pos), pos, quat], 1)
            cur = eq_data[ar, eq]
            new = torch.cat([row, cur[:, 10:]], 1)
            eq_data[ar, eq] = torch.where(mask[:, None], new, cur)
            eq_active[ar, eq] = torch.where(mask, torch.ones_like(eq_active[ar, eq]), eq_active[ar, eq])

    def _unweld(self, mask: torch.Tensor, box: torch.Tensor) -> None:
        import warp as wp

        eq_active = wp.to_torch(self.sim.d.eq_active)
        ar = torch.arange(self.num_worlds, device=mask.device)
        for k in range(2):
            eq = self._welds[box.clamp(min=0), k]
            eq_active[ar, eq] = torch.where(mask, torch.zeros_like(eq_active[ar, eq]), eq_active[ar, eq])

    # -- the loop --------------------------------------------------------------------------------
    def run(self, max_time: float = 120.0, progress: Callable[[float, int], None] | None = None
            ) -> list[EpisodeResult]:
        """Run every world until its machine is done or failed, its robot falls, or ``max_time`` s."""
        import warp as wp
        import mujoco_warp as mjw

        from lalo.eval.sim2sim import ObservationBuilder, SampleDelay, TargetDelay
        from lalo.sim import FATAL_OVERFLOW

        spec, sim, N, L = self.spec, self.sim, self.num_worlds, self.layout
        dev = sim.device
        f64 = dict(dtype=torch.float64, device=dev)
        B = len(self.box_bodies)
        trials = self.trials
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        goal = TaskGoal(source_center=L.source_center, source_yaw=L.source_yaw, place_targets=L.place_targets,
                        place_yaw=L.place_yaw, cycles=trials[0].num_boxes,
                        pick_rule="highest" if trials[0].scenario == "pallet" else "nearest", carry="waist")
        mach = BatchedTaskMachine(goal, self.planner, [t.box_mass for t in trials], self.mcfg, device=dev,
                                  source_centers=self.source_centers)
        est = BatchedGroundTruthBoxEstimator(N, B, self.perception_period, GroundTruthEstimatorConfig(
            latency=self.perception_latency, dropout=self.dropout, seed=trials[0].seed + 1), device=dev)
        pos_std = torch.tensor([t.perception_pos_std for t in trials], device=dev)
        rot_std = torch.tensor([t.perception_yaw_std_deg for t in trials], device=dev)
        # reset the worlds to their first states
        with wp.ScopedDevice(sim.wp_device):
            wp.to_torch(sim.d.geom_xpos)[:, self._furniture_geoms, 2] = self._furniture_z
            sim.qpos.copy_(self._qpos0)
            sim.qvel.zero_()
            sim.qacc_warmstart.zero_()
            sim.ctrl.copy_(torch.as_tensor(self._ctrl0, dtype=torch.float32, device=dev))
            wp.to_torch(sim.d.eq_active).zero_()
            wp.to_torch(sim.d.time).zero_()
            mjw.step1(sim.m, sim.d)
        self._site_xpos = wp.to_torch(sim.d.site_xpos)
        self._site_xmat = wp.to_torch(sim.d.site_xmat)
        xmat = wp.to_torch(sim.d.xmat)
        dec = spec.decimation
        La = int(round(self.latency_ms * 1e-3 / spec.physics_dt))
        obs_b = ObservationBuilder(spec, N, np.array([np.random.default_rng(t.seed).uniform() for t in trials]))
        obs_line = SampleDelay(La, self._sample().double().cpu().numpy())
        act_line = TargetDelay(La, dec, self._ctrl0[:, self.act_ids].copy())
        cmd = torch.tensor([0.0, 0.0, 0.0, self.mcfg.walk_height], **f64).repeat(N, 1)
        every = max(1, int(round(self.perception_period / spec.policy_dt)))
        T = int(round(max_time / spec.policy_dt))
        groups = list(HEIGHT_GROUPS)
        from lalo.task.batched_machine import P as PIDX
        group_of = torch.full((len(PIDX),), -1, dtype=torch.long, device=dev)
        for gi, g in enumerate(groups):
            for ph in HEIGHT_GROUPS[g]:
                group_of[PIDX[ph]] = gi
        h_sum = torch.zeros(N, len(groups), **f64)
        h_cnt = torch.zeros(N, len(groups), **f64)
        frames = torch.zeros(N, dtype=torch.long, device=dev)
        held = torch.full((N,), -1, dtype=torch.long, device=dev)
        drops = torch.zeros(N, dtype=torch.long, device=dev)
        fell = torch.zeros(N, dtype=torch.bool, device=dev)
        active = torch.ones(N, dtype=torch.bool, device=dev)       # the machine runs
        settle_left = torch.full((N,), -1, dtype=torch.long, device=dev)  # ticks of settling after the machine ended
        frozen_ctrl = torch.zeros(N, len(self.act_ids), dtype=torch.float32, device=dev)
        ended = torch.zeros(N, dtype=torch.bool, device=dev)
        end_time = torch.full((N,), float("nan"), **f64)
        final_box = torch.zeros(N, B, 7, **f64)
        seeking = torch.ones(N, dtype=torch.bool, device=dev)
        worlds = [_World() for _ in range(N)]
        est_buf = torch.zeros(N, T // every + 2, 2, **f64)    # every estimate taken: (translation m, rotation deg)
        est_n = torch.zeros(N, dtype=torch.long, device=dev)
        size = np.asarray(trials[0].box_size, dtype=np.float64)
        ar = torch.arange(N, device=dev)
        act_t = torch.as_tensor(self.act_ids, device=dev)
        wall0 = _time.time()
        k_last = 0
        try:
            for k in range(T):
                t = k * spec.policy_dt
                k_last = k
                # ---- task controller (policy rate) ----
                T_wp = torch.eye(4, **f64).repeat(N, 1, 1)
                T_wp[:, :3, :3] = xmat[:, 1].double()
                T_wp[:, :3, 3] = sim.xpos[:, 1].double()
                base_xy = T_wp[:, :2, 3].clone()
                base_yaw = torch.atan2(T_wp[:, 1, 0], T_wp[:, 0, 0])
                now_seek = mach.phase_is(Phase.SEEK)
                est.reset(now_seek & ~seeking & active)  # a new cycle: forget the previous frames
                seeking = now_seek
                box_p = sim.xpos[:, self.box_bodies].double()
                box_q = sim.xquat[:, self.box_bodies].double()
                take = mach.needs_box_pose & active & (k % every == 0)
                det_T = torch.eye(4, **f64).repeat(N, B, 1, 1)
                det_ok = torch.zeros(N, B, dtype=torch.bool, device=dev)
                g_idx = torch.zeros(N, B, dtype=torch.long, device=dev)
                if k % every == 0:
                    p, q, valid = est.update(box_p.float(), box_q.float(), pos_std, rot_std)
                    head = self._site_xpos[:, self._head_site].double()
                    Rh = self._site_xmat[:, self._head_site].double()
                    cam = head + Rh @ torch.tensor([0.08, 0.0, -0.05], **f64)  # head_camera_observation's mount
                    Rc, g_idx = canonical_box_rotations(_quat_matrix(q.double()), p.double(), size, cam[:, None])
                    det_T[..., :3, :3] = Rc
                    det_T[..., :3, 3] = p.double()
                    det_ok = valid & take[:, None]
                frames += take.long()
                # the box the machine tracks (nearest true box to its estimate) and the paddle contacts with it
                contacts = self._contacts()                                         # [N, 2, B]
                near = torch.argmin(torch.linalg.norm(box_p - mach.tracked[:, None, :3, 3], dim=-1), dim=1)
                tracked_box = torch.where(mach.has_tracked, near, -1)
                contact = contacts[ar, :, tracked_box.clamp(min=0)] & (tracked_box >= 0)[:, None]
                q_meas = sim.qpos[:, self.qadr[spec.other_ids]].double()
                h = self._base_height()
                cmd_new, q_up = mach.step(t, base_xy, base_yaw, h, T_wp, q_meas, det_T, det_ok, take, contact,
                                          held >= 0, active)
                # metrics of the estimates the machine took from this frame (against the nearest true box)
                took = mach.took_estimate & active
                if k % every == 0:
                    tr = mach.tracked
                    d_all = torch.linalg.norm(tr[:, None, :3, 3] - box_p, dim=-1)
                    nb = torch.argmin(d_all, dim=1)
                    et = d_all[ar, nb]
                    # which detection was taken: the one equal to the tracked pose
                    which = torch.argmin(torch.linalg.norm(det_T[..., :3, 3] - tr[:, None, :3, 3], dim=-1), dim=1)
                    er = _rotation_error_deg(tr[:, :3, :3], _quat_matrix(box_q[ar, nb]), g_idx[ar, which], size)
                    slot = est_n.clamp(max=est_buf.shape[1] - 1)          # the world's next entry
                    est_buf[ar, slot] = torch.where(took[:, None], torch.stack([et, er], -1), est_buf[ar, slot])
                    est_n += took.long()
                # grasp: close on the tracked box when both paddles touch it
                attach = mach.attach & active & (tracked_box >= 0) & (held < 0) & contact.all(1)
                if bool(attach.any()):
                    self._weld(attach, tracked_box.clamp(min=0))
                    held = torch.where(attach, tracked_box, held)
                    for i in attach.nonzero().flatten().cpu().tolist():
                        b = int(held[i])
                        Tt = np.eye(4)
                        Tt[:3, :3] = _quat_matrix(box_q[i, b]).cpu().numpy()
                        Tt[:3, 3] = box_p[i, b].cpu().numpy()
                        Te = mach.tracked_at_pick[i].cpu().numpy()
                        worlds[i].pose_err.append(float(np.linalg.norm(Te[:3, 3] - Tt[:3, 3])))
                        worlds[i].pose_yaw_err.append(abs(math.degrees(_yaw_diff(Te, Tt))))
                rel = mach.release & active & (held >= 0)
                if bool(rel.any()):
                    target = mach.place_target.cpu().numpy()
                    for i in rel.nonzero().flatten().cpu().tolist():
                        worlds[i].placed.append((int(held[i]), target[i]))
                    self._unweld(rel, held)
                    held = torch.where(rel, -1, held)
                # height error per phase group, against the command the policy observes
                gi = group_of[mach.phase]
                sel = (gi >= 0) & active
                err = (h - cmd[:, 3]).abs()
                h_sum[ar[sel], gi[sel]] += err[sel]
                h_cnt[ar[sel], gi[sel]] += 1
                # z_b* slews at the trained rate, then is clipped to the trained range
                c = cmd_new.clone()
                if spec.height_rate is not None:
                    step = spec.height_rate * spec.policy_dt
                    c[:, 3] = cmd[:, 3] + (c[:, 3] - cmd[:, 3]).clamp(-step, step)
                lo, hi = spec.height_range
                c[:, 3] = c[:, 3].clamp(lo, hi)
                cmd = torch.where(active[:, None], c, cmd)
                # ---- policy (the C loop's observation and target code, batched) ----
                prop = obs_line.read(La)
                nj = spec.num_joints
                hist = obs_b.observe(prop[:, 0:4], prop[:, 4:7], prop[:, 7:7 + nj], prop[:, 7 + nj:7 + 2 * nj],
                                     cmd.cpu().numpy())
                raw = self.policy(hist).detach().cpu().numpy().astype(np.float64)
                actions = obs_b.act(raw)
                targets = spec.joint_targets(actions, cmd[:, 3].cpu().numpy(), other=q_up.cpu().numpy())
                act_line.push(k, targets)
                # ---- physics (PD at 500 Hz) ----
                ctrl = torch.as_tensor(np.stack([act_line.at(j) for j in range(k * dec, (k + 1) * dec)]),
                                       dtype=torch.float32, device=dev)
                samples = []
                with wp.ScopedDevice(sim.wp_device):
                    for j in range(dec):
                        cj = torch.where(ended[:, None] | (settle_left >= 0)[:, None], frozen_ctrl, ctrl[j])
                        sim.ctrl[:, act_t] = cj
                        mjw.step2(sim.m, sim.d)
                        mjw.step1(sim.m, sim.d)
                        samples.append(self._sample())
                frozen_ctrl = torch.where((settle_left >= 0)[:, None] | ended[:, None], frozen_ctrl,
                                          sim.ctrl[:, act_t])
                for s_ in torch.stack(samples).double().cpu().numpy():
                    obs_line.push(s_)
                # ---- falls, drops, ends ----
                f = self._fell() & active
                if bool(f.any()):
                    mach.fail(t, f, "robot fell")
                fell |= f
                bad = ((sim.overflow & FATAL_OVERFLOW) != 0) & active & ~f   # dropped contacts: physics is wrong
                if bool(bad.any()):
                    mach.fail(t, bad, f"physics overflow: Warp dropped contacts or constraint rows (nconmax "
                                      f"{sim.cfg.nconmax}, njmax {sim.cfg.njmax} per world are too small)")
                f = f | bad
                if bool((held >= 0).any()):
                    cts = self._contacts()
                    hb = held.clamp(min=0)
                    touching = cts[ar, :, hb].any(1)
                    far = torch.linalg.norm(sim.xpos[ar, torch.as_tensor(self.box_bodies, device=dev)[hb]]
                                            - sim.xpos[:, self.paddle_bodies[0]], dim=1) > 0.6
                    dropped = active & (held >= 0) & ~touching & far
                    if bool(dropped.any()):
                        drops += dropped.long()
                        self._unweld(dropped, held)
                        held = torch.where(dropped, -1, held)
                # a finished machine: let the scene settle 50 ticks so placement is measured on a resting box
                fin = mach.finished & active & ~f
                settle_left = torch.where(fin, 50, settle_left)
                active = active & ~mach.finished & ~f
                stop_now = f | (settle_left == 0)
                settle_left = torch.where(settle_left > 0, settle_left - 1, settle_left)
                if bool(stop_now.any()):
                    snap = torch.cat([sim.xpos[:, self.box_bodies], sim.xquat[:, self.box_bodies]], -1).double()
                    final_box = torch.where(stop_now[:, None, None], snap, final_box)
                    end_time = torch.where(stop_now & ~ended, (k + 1) * spec.policy_dt, end_time)
                    ended |= stop_now
                    settle_left = torch.where(stop_now, -1, settle_left)
                if progress is not None and k % 100 == 0:
                    progress(t, int(ended.sum()))
                if bool(ended.all()):
                    break
        finally:
            torch.set_num_threads(threads)
        self.wall_time = _time.time() - wall0
        self.sim_steps = k_last + 1
        open_ = ~ended
        snap = torch.cat([sim.xpos[:, self.box_bodies], sim.xquat[:, self.box_bodies]], -1).double()
        final_box = torch.where(open_[:, None, None], snap, final_box)
        end_time = torch.where(open_, (k_last + 1) * spec.policy_dt, end_time)
        est_np = est_buf.cpu().numpy()
        for i, n in enumerate(est_n.cpu().tolist()):
            worlds[i].est_err, worlds[i].est_rot_err = est_np[i, :n, 0].tolist(), est_np[i, :n, 1].tolist()
        return self._results(mach, worlds, final_box.cpu().numpy(), end_time.cpu().numpy(), fell.cpu().numpy(),
                             drops.cpu().numpy(), frames.cpu().numpy(), (h_sum / h_cnt.clamp(min=1)).cpu().numpy(),
                             h_cnt.cpu().numpy(), groups, max_time)

    def _results(self, mach, worlds, final_box, end_time, fell, drops, frames, h_mean, h_cnt, groups, max_time
                 ) -> list[EpisodeResult]:
        out = []
        phase = mach.phase.cpu().numpy()
        from lalo.task.batched_machine import PHASES

        for i, trial in enumerate(self.trials):
            place_err, place_yaw = [], []
            n_drops = int(drops[i])
            top = trial.place_top
            for b, target in worlds[i].placed:
                Tb = np.eye(4)
                Tb[:3, :3] = _quat_matrix(torch.as_tensor(final_box[i, b, 3:])).numpy()
                Tb[:3, 3] = final_box[i, b, :3]
                place_err.append(float(np.linalg.norm(Tb[:2, 3] - target[:2, 3])))
                place_yaw.append(abs(math.degrees(_yaw_diff(Tb, target, symmetric=True))))
                if Tb[2, 3] < top + 0.5 * trial.box_size[2] - 0.05:  # fell off the platform
                    n_drops += 1
            ph = PHASES[int(phase[i])]
            success = ph == Phase.DONE and not fell[i] and n_drops == 0 and all(e < 0.10 for e in place_err)
            reason = mach.reason[i] or ("" if success else ("placement error over 10 cm" if ph == Phase.DONE
                                                            else f"stopped in phase {ph.value} at {max_time:.0f} s"))
            if n_drops and not mach.reason[i]:
                reason = f"{n_drops} box(es) dropped"
            out.append(EpisodeResult(
                scenario=trial.scenario, success=bool(success), reason=reason, cycles_done=int(mach.cycle[i]),
                cycles=mach.goal.cycles, cycle_times=list(mach.cycle_times[i]), fell=bool(fell[i]), drops=n_drops,
                placement_error=place_err, placement_yaw_error_deg=place_yaw, pose_error=worlds[i].pose_err,
                pose_yaw_error_deg=worlds[i].pose_yaw_err, estimate_error=worlds[i].est_err,
                estimate_rot_error_deg=worlds[i].est_rot_err, frames=int(frames[i]),
                height_error={g: float(h_mean[i, j]) for j, g in enumerate(groups) if h_cnt[i, j] > 0},
                duration=float(end_time[i]), transitions=list(mach.history[i]), trial=trial))
        return out
