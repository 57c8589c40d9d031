"""One box-handling episode in MuJoCo C with an exported locomotion policy (the deployment loop).

The loop is :mod:`lalo.eval.sim2sim`'s (policy at 100 Hz from ``policy.json`` only, PD at 500 Hz,
action and observation latency at physics-step resolution), with the task around it: every policy
step the :class:`lalo.task.phases.BoxTaskMachine` turns the robot's state and the estimator's box
detections into the command ``[vx, vy, wz, z_b*]`` (observed by the policy) and the 15 upper-body
targets (gravity-compensated, then sent to the PD with the policy's leg targets); the
:class:`lalo.task.grasp.WeldGrasp` closes and opens the grasp. The head camera gives a
:class:`lalo.task.perception.CameraObservation` every ``perception_period`` s while the machine looks for
the box (:attr:`BoxTaskMachine.needs_box_pose`: SEEK, the walk to the pick pose, SQUAT); with ``camera``
set it is the rendered depth camera (:class:`lalo.task.camera.HeadCamera`, :data:`TASK_HEAD_CAMERA`).

What the controller reads from the plant: IMU and joint encoders (policy), the pelvis pose (the
task's odometry; taken from the simulator -- a real robot would use its state estimator), the
paddle contacts (the grasp's touch check) and the camera frames (through the estimator). The box
poses themselves reach the controller only through the estimator.

Example::

    from lalo.task.episode import TaskEpisode
    from lalo.task.scene import TrialConfig
    ep = TaskEpisode(lalo.default_policy(), TrialConfig(scenario="pallet"), estimator=my_estimator)
    result = ep.run(max_time=120.0, video="outputs/task/pallet.mp4")
    print(result.metrics_line())
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from lalo.task.camera import HeadCamera, HeadCameraConfig
from lalo.task.grasp import WeldGrasp
from lalo.task.manipulation import ArmPlanner, GraspConfig
from lalo.task.perception import BoxPoseEstimator, CameraObservation, box_pose_error
from lalo.task.phases import (NAV_PHASES, BoxTaskMachine, MachineConfig, Phase, TaskGoal, TaskObservation,
                              resolve_for_policy)
from lalo.task.scene import VIEW_CAMERA, TaskLayout, TrialConfig, build_task_model

__all__ = ["EpisodeResult", "TASK_HEAD_CAMERA", "TaskEpisode", "head_camera_observation", "initial_data"]

# The task's head camera: a D435-like depth stream (87 x 58 deg) mounted in portrait and pitched 45 deg down,
# so that it sees the pallet's top box from the start (2 m, ~15 deg below the horizontal) and the next box
# from the pick pose (0.34 m ahead, ~75 deg below); the landscape default sees only one of the two.
TASK_HEAD_CAMERA = HeadCameraConfig(width=192, height=320, fovy_deg=87.0, pitch_deg=45.0, depth_noise_at_1m=0.002)

CAMERA_PITCH_DEG = 35.0          # the head camera looks this far down (stand-in pose until the perception's camera)
CAMERA_SIZE = (640, 480)
CAMERA_FOVY_DEG = 58.0


def head_camera_observation(model: mujoco.MjModel, data: mujoco.MjData, box_ids: list[int],
                            time: float) -> CameraObservation:
    """A frame of the head camera without images: its pose (the ``head_top`` site, pitched down
    ``CAMERA_PITCH_DEG``), the pinhole intrinsics and the true box poses for reference estimators.
    An image-based estimator gets its frames from a renderer instead (``observe=`` of :class:`TaskEpisode`)."""
    sid = model.site("head_top").id
    R_site = data.site_xmat[sid].reshape(3, 3)
    p = math.radians(CAMERA_PITCH_DEG)
    # OpenCV camera axes in the head frame: z forward-down, x right (-y of the robot), y down
    fwd = np.array([math.cos(p), 0.0, -math.sin(p)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = R_site @ np.stack([right, down, fwd], axis=1)
    T[:3, 3] = data.site_xpos[sid] + R_site @ np.array([0.08, 0.0, -0.05])
    w, h = CAMERA_SIZE
    f = 0.5 * h / math.tan(0.5 * math.radians(CAMERA_FOVY_DEG))
    K = np.array([[f, 0.0, 0.5 * w], [0.0, f, 0.5 * h], [0.0, 0.0, 1.0]])
    truth = []
    for b in box_ids:
        Tb = np.eye(4)
        Tb[:3, :3] = data.xmat[b].reshape(3, 3)
        Tb[:3, 3] = data.xpos[b]
        truth.append(Tb)
    return CameraObservation(time=time, T_world_camera=T, intrinsics=K, ground_truth=truth)


def initial_data(model: mujoco.MjModel, spec: Any, walk_height: float, q_upper: np.ndarray,
                 foot_sites: list[int]) -> mujoco.MjData:
    """The episode's first state: the robot standing at ``walk_height`` (legs from the policy's offset table),
    the arms at ``q_upper`` (the phase machine's ready pose), the soles 3 mm above the floor, ``ctrl`` = that
    pose; everything else at ``qpos0``. ``spec``: :class:`lalo.eval.sim2sim.DeploymentSpec`."""
    d = mujoco.MjData(model)
    qadr = np.array([model.joint(n).qposadr[0] for n in spec.joint_names])
    act_ids = np.array([model.actuator(n).id for n in spec.joint_names])
    q = spec.default_pos.copy()
    q[spec.leg_ids] = spec.table_offset(walk_height)
    q[spec.other_ids] = q_upper  # the arms start where the phase machine holds them
    d.qpos[:] = model.qpos0
    d.qpos[qadr] = q
    mujoco.mj_kinematics(model, d)
    d.qpos[2] += 0.003 - min(d.site_xpos[i][2] for i in foot_sites)
    d.ctrl[act_ids] = q
    mujoco.mj_forward(model, d)
    return d


@dataclasses.dataclass
class EpisodeResult:
    """Outcome and metrics of one episode (SI units)."""

    scenario: str
    success: bool
    reason: str
    cycles_done: int
    cycles: int
    cycle_times: list[float]
    fell: bool
    drops: int
    placement_error: list[float]       # m, xy distance of each placed box from its target
    placement_yaw_error_deg: list[float]
    pose_error: list[float]            # m, estimated vs true box position when the pick was planned
    pose_yaw_error_deg: list[float]
    estimate_error: list[float]        # m, every estimate the machine used (a frame's target) vs the true box
    estimate_rot_error_deg: list[float]
    frames: int                        # camera frames given to the estimator
    height_error: dict[str, float]     # phase group -> mean |h - z*| (m)
    duration: float
    transitions: list[tuple[float, str, str, str]]
    trial: TrialConfig
    video: str | None = None

    def metrics_line(self, max_reason: int = 400) -> str:
        """One line of metrics; a failure reason longer than ``max_reason`` characters (a refused plan lists every
        candidate grasp) keeps its first candidates and says how many it leaves out (the record has them all)."""
        ct = f"{np.mean(self.cycle_times):.1f}" if self.cycle_times else "n/a"
        pe = f"{100 * np.mean(self.placement_error):.1f}" if self.placement_error else "n/a"
        po = f"{100 * np.mean(self.pose_error):.1f}" if self.pose_error else "n/a"
        he = " ".join(f"{k}={100 * v:.1f}" for k, v in self.height_error.items())
        ee = (f"{100 * np.mean(self.estimate_error):.1f}/{np.mean(self.estimate_rot_error_deg):.1f}"
              if self.estimate_error else "n/a")
        return (f"scenario={self.scenario} success={int(self.success)} cycles={self.cycles_done}/{self.cycles} "
                f"cycle_time_s={ct} drops={self.drops} falls={int(self.fell)} placement_err_cm={pe} "
                f"pose_err_cm={po} est_err_cm/deg={ee} frames={self.frames} height_err_cm[{he}] "
                f"t={self.duration:.1f}s"
                + ("" if self.success else f" reason=\"{_shorten_reason(self.reason, max_reason)}\""))

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["trial"] = dataclasses.asdict(self.trial)
        return d


def _shorten_reason(reason: str, limit: int) -> str:
    """``reason`` cut after the last whole ``" | "``-separated candidate that fits ``limit`` characters."""
    if len(reason) <= limit:
        return reason
    parts = reason.split(" | ")
    kept, size = [], 0
    for p in parts:
        if kept and size + len(p) + 3 > limit:
            break
        kept.append(p)
        size += len(p) + 3
    left = len(parts) - len(kept)
    return " | ".join(kept) + (f" | ... {left} more (the JSON record has the whole reason)" if left else "")


HEIGHT_GROUPS = {"walk": NAV_PHASES + (Phase.SEEK, Phase.BACK_OFF),
                 "pick": (Phase.SQUAT, Phase.REACH, Phase.GRASP, Phase.LIFT),
                 "place": (Phase.SWING, Phase.PLACE_SQUAT, Phase.LOWER, Phase.RELEASE, Phase.RETRACT)}


class TaskEpisode:
    """A scenario episode: task scene, exported policy, estimator, phase machine, grasp, in MuJoCo C.

    Args:
        policy_dir: exported policy (``policy.pt`` + ``policy.json``), e.g. ``lalo.default_policy()``.
        trial: the scene and its randomization (:class:`lalo.task.scene.TrialConfig`).
        estimator: any :class:`lalo.task.perception.BoxPoseEstimator`.
        observe: ``(model, data, box_body_ids, time) -> CameraObservation``; default: the rendered head
            camera when ``camera`` is set, else :func:`head_camera_observation` (camera pose + ground truth,
            no images).
        camera: the head depth camera to add to the scene and render (e.g. :data:`TASK_HEAD_CAMERA`);
            ``None``: no camera (ground-truth estimators only).
        latency_ms: action and observation latency of the deployment loop.
        perception_period: seconds between camera frames (only while the machine needs the box pose).
        machine: the phase machine's rules (default :class:`MachineConfig`); its ``nominal_mass`` is replaced by
            the trial's box mass, as :class:`lalo.task.batched_machine.BatchedTaskMachine` does.
    """

    def __init__(self, policy_dir: str | os.PathLike, trial: TrialConfig, estimator: BoxPoseEstimator,
                 observe: Callable[..., CameraObservation] | None = None, latency_ms: float = 20.0,
                 perception_period: float = 0.1, machine: MachineConfig | None = None,
                 grasp: GraspConfig | None = None, planner: ArmPlanner | None = None,
                 camera: HeadCameraConfig | None = None):
        from lalo.eval.sim2sim import DeploymentSpec
        from lalo.learning.export import load_exported_policy
        from lalo.robot import load_robot

        if not isinstance(estimator, BoxPoseEstimator):
            raise TypeError(f"estimator {type(estimator).__name__} has no estimate(obs) method")
        self.policy = load_exported_policy(Path(policy_dir), device="cpu")
        self.spec = DeploymentSpec.from_metadata(self.policy.metadata)
        self.robot = load_robot(self.spec.robot)
        self.trial = trial
        if not perception_period > 0:
            raise ValueError(f"perception_period must be > 0 s, got {perception_period}")
        self.camera_cfg = camera
        self.model, self.layout = build_task_model(self.robot, trial, camera=camera)
        m = self.model
        if abs(m.opt.timestep - self.spec.physics_dt) > 1e-12:
            raise ValueError(f"policy physics_dt {self.spec.physics_dt} != scene timestep {m.opt.timestep}")
        self.qadr = np.array([m.joint(n).qposadr[0] for n in self.spec.joint_names])
        self.dadr = np.array([m.joint(n).dofadr[0] for n in self.spec.joint_names])
        self.act_ids = np.array([m.actuator(n).id for n in self.spec.joint_names])
        upper = [self.robot.joint_names[i] for i in self.robot.ids("upper_body")]
        if [self.spec.joint_names[i] for i in self.spec.other_ids] != upper:
            raise ValueError("the policy's non-leg joints are not the robot's upper body (waist + arms) in order")
        self.estimator = estimator
        self.observe = observe
        self.latency_ms = float(latency_ms)
        self.perception_period = float(perception_period)
        mcfg = dataclasses.replace(machine or MachineConfig(), nominal_mass=trial.box_mass)   # plans for this box
        mcfg = resolve_for_policy(mcfg, self.spec.stand_phase)
        self.planner = planner or ArmPlanner(self.robot, box_size=trial.box_size, cfg=grasp)
        L: TaskLayout = self.layout
        goal = TaskGoal(source_center=L.source_center, source_yaw=L.source_yaw, place_targets=L.place_targets,
                        place_yaw=L.place_yaw, cycles=trial.num_boxes,
                        pick_rule="highest" if trial.scenario == "pallet" else "nearest", carry=trial.carry)
        self.machine = BoxTaskMachine(goal, self.planner, mcfg)
        self.grasp = WeldGrasp(m, L.weld_names, self.robot.hand_bodies)
        self.box_ids = [m.body(b).id for b in L.box_names]
        self.foot_sites = [m.site(s).id for s in self.robot.foot_sites]
        self.s_quat = self._sensor("imu_quat")
        self.s_gyro = self._sensor("imu_gyro")
        self.s_contacts = [self._sensor(s) for s in ("undesired_pelvis", "undesired_torso")]

    def _sensor(self, name: str) -> slice:
        s = self.model.sensor(name)
        return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

    # -- plant helpers ---------------------------------------------------------------------------
    def _initial_data(self) -> mujoco.MjData:
        return initial_data(self.model, self.spec, self.machine.cfg.walk_height, self.planner.ready, self.foot_sites)

    def _base_height(self, d: mujoco.MjData) -> float:
        return float(d.qpos[2] - min(d.site_xpos[i][2] for i in self.foot_sites))

    def _fell(self, d: mujoco.MjData) -> bool:
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            return True
        if self._base_height(d) < 0.40:
            return True
        quat = d.qpos[3:7] / np.linalg.norm(d.qpos[3:7])
        from lalo.eval.sim2sim import quat_rotate_inverse

        g = quat_rotate_inverse(quat, np.array([0.0, 0.0, -1.0]))
        if float(np.linalg.norm(g[:2])) > 0.8:
            return True
        return any(float(d.sensordata[s][0]) > 0 for s in self.s_contacts)

    def _pelvis(self, d: mujoco.MjData) -> tuple[np.ndarray, float, np.ndarray]:
        T = np.eye(4)
        T[:3, :3] = d.xmat[1].reshape(3, 3)
        T[:3, 3] = d.xpos[1]
        yaw = math.atan2(T[1, 0], T[0, 0])
        return T[:2, 3].copy(), yaw, T

    def _box_pose(self, d: mujoco.MjData, b: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = d.xmat[b].reshape(3, 3)
        T[:3, 3] = d.xpos[b]
        return T

    def _held_box_name(self) -> str | None:
        """The scene box the machine tracks (nearest true box to its estimate) -- for the grasp's contact check."""
        tr = self.machine.tracked
        if tr is None:
            return None
        return self._nearest_box(tr[:3, 3])

    def _nearest_box(self, p: np.ndarray) -> str:
        d = self._data
        dists = [np.linalg.norm(d.xpos[b] - p) for b in self.box_ids]
        return self.layout.box_names[int(np.argmin(dists))]

    # -- the loop --------------------------------------------------------------------------------
    def run(self, max_time: float = 150.0, video: str | os.PathLike | None = None, fps: int = 25,
            size: tuple[int, int] = (480, 360), camera: str = VIEW_CAMERA) -> EpisodeResult:
        """Run until the machine is done or failed, the robot falls, or ``max_time`` s; optionally film it with
        ``camera`` (default: the scene's fixed view of the workspace; ``"side"`` follows the robot)."""
        import torch

        from lalo.eval.sim2sim import ObservationBuilder, SampleDelay, TargetDelay, make_renderer, render_frame

        spec, m, mach = self.spec, self.model, self.machine
        prev_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        d = self._data = self._initial_data()
        dec = spec.decimation
        La = int(round(self.latency_ms * 1e-3 / spec.physics_dt))
        rng = np.random.default_rng(self.trial.seed)
        obs_b = ObservationBuilder(spec, 1, rng.uniform())
        mujoco.mj_step1(m, d)
        sample = lambda: np.concatenate([d.sensordata[self.s_quat], d.sensordata[self.s_gyro], d.qpos[self.qadr],
                                         d.qvel[self.dadr]])
        obs_line = SampleDelay(La, sample()[None])
        act_line = TargetDelay(La, dec, d.ctrl[self.act_ids].copy()[None])
        cmd = np.array([0.0, 0.0, 0.0, mach.cfg.walk_height])
        perception_every = max(1, int(round(self.perception_period / spec.policy_dt)))
        renderer, frames, writer = None, [], None
        render_every = max(1, int(round(1.0 / (fps * spec.policy_dt))))
        if video is not None:
            renderer = make_renderer(m, size[1], size[0])
            writer = _VideoSink(Path(video), fps=1.0 / (render_every * spec.policy_dt), size=size)
        fell, drops = False, 0
        h_err: dict[str, list[float]] = {k: [] for k in HEIGHT_GROUPS}
        pose_err, pose_yaw_err = [], []
        est_err, est_rot_err, frames = [], [], 0
        placed: list[tuple[str, np.ndarray]] = []
        T = int(round(max_time / spec.policy_dt))
        head = None
        observe = self.observe
        if observe is None and self.camera_cfg is not None:
            head = HeadCamera(m, self.camera_cfg, seed=self.trial.seed)
            observe = lambda m_, d_, ids, t_: head.observe(d_, ground_truth=[self._box_pose(d_, b) for b in ids],
                                                           rgb=False)
        observe = observe or head_camera_observation
        reset = getattr(self.estimator, "reset", None)
        if reset is not None:
            reset()
        seeking = True
        try:
            for k in range(T):
                t = k * spec.policy_dt
                # ---- task controller (policy rate) ----
                xy, yaw, T_wp = self._pelvis(d)
                dets = None
                if mach.phase == Phase.SEEK and not seeking and reset is not None:
                    reset()  # a new cycle: forget the previous target (the estimator's track)
                seeking = mach.phase == Phase.SEEK
                if mach.needs_box_pose and k % perception_every == 0:
                    cam = observe(m, d, self.box_ids, t)
                    dets = self.estimator.estimate(cam)
                    frames += 1
                name = self._held_box_name()
                contact = self.grasp.contact(d, name) if name is not None else (False, False)
                q_meas = d.qpos[self.qadr][spec.other_ids]
                h = self._base_height(d)
                act = mach.step(TaskObservation(time=t, base_xy=xy, base_yaw=yaw, base_height=h, T_world_pelvis=T_wp,
                                                q_upper=q_meas, detections=dets, contact=contact,
                                                holding=self.grasp.held is not None))
                used = [e for e in dets or () if mach.tracked is not None and np.array_equal(e.T_world_box, mach.tracked)]
                if used:  # the estimate the machine took from this frame, against the true box nearest to it
                    b = m.body(self._nearest_box(used[0].T_world_box[:3, 3])).id
                    et, er = box_pose_error(used[0].T_world_box, self._box_pose(d, b), self.trial.box_size,
                                            used[0].size)
                    est_err.append(et)
                    est_rot_err.append(er)
                if act.attach and name is not None and self.grasp.attach(d, name):
                    true_T = self._box_pose(d, m.body(name).id)
                    est = mach.tracked_at_pick
                    pose_err.append(float(np.linalg.norm(est[:3, 3] - true_T[:3, 3])))
                    pose_yaw_err.append(abs(math.degrees(_yaw_diff(est, true_T))))
                if act.release and self.grasp.held is not None:
                    placed.append((self.grasp.held, mach.place_target))
                    self.grasp.release(d)
                for g, phases in HEIGHT_GROUPS.items():
                    if act.phase in phases:
                        h_err[g].append(abs(h - cmd[3]))
                # z_b* slews at the trained rate, like the deployment loop
                c = act.command.copy()
                if spec.height_rate is not None:
                    step = spec.height_rate * spec.policy_dt
                    c[3] = cmd[3] + np.clip(c[3] - cmd[3], -step, step)
                lo, hi = spec.height_range
                c[3] = float(np.clip(c[3], lo, hi))
                cmd = c
                q_up = self.planner.ik.gravity_compensated_targets(act.q_upper, act.payload_kg)
                # ---- policy ----
                prop = obs_line.read(La)
                nj = spec.num_joints
                hist = obs_b.observe(prop[:, 0:4], prop[:, 4:7], prop[:, 7:7 + nj], prop[:, 7 + nj:7 + 2 * nj],
                                     cmd[None])
                with torch.no_grad():
                    raw = self.policy(hist)
                raw = (raw.detach().cpu().numpy() if hasattr(raw, "detach") else np.asarray(raw)).astype(np.float64)
                actions = obs_b.act(raw)
                targets = spec.joint_targets(actions, cmd[None, 3], other=q_up[None])
                act_line.push(k, targets)
                # ---- physics (PD at 500 Hz) ----
                for j in range(k * dec, (k + 1) * dec):
                    d.ctrl[self.act_ids] = act_line.at(j)[0]
                    mujoco.mj_step2(m, d)
                    mujoco.mj_step1(m, d)
                    obs_line.push(sample()[None])
                if renderer is not None and k % render_every == 0:
                    writer.add(render_frame(renderer, d, camera, shadows=False))  # shadows: ~8x the time on a CPU
                if self._fell(d):
                    fell = True
                    if not mach.finished:
                        mach.fail(t, "robot fell")
                    break
                # a held box that left both paddles, or a released box off its support, is a drop
                if self.grasp.held is not None and not any(self.grasp.contact(d, self.grasp.held)) and \
                        np.linalg.norm(d.xpos[m.body(self.grasp.held).id] - d.xpos[self.grasp.paddle_bodies[0]]) > 0.6:
                    drops += 1
                    self.grasp.release(d)
                if mach.finished:
                    # let the scene settle a little so the placement is measured on a resting box
                    for _ in range(50 * dec):
                        mujoco.mj_step(m, d)
                    break
        finally:
            torch.set_num_threads(prev_threads)
            if renderer is not None:
                renderer.close()
            if head is not None:
                head.close()
            if writer is not None:
                writer.close()
        place_err, place_yaw = [], []
        top = self.trial.place_top
        for name, target in placed:
            Tb = self._box_pose(d, m.body(name).id)
            place_err.append(float(np.linalg.norm(Tb[:2, 3] - target[:2, 3])))
            place_yaw.append(abs(math.degrees(_yaw_diff(Tb, target, symmetric=True))))
            if Tb[2, 3] < top + 0.5 * self.trial.box_size[2] - 0.05:  # fell off the platform
                drops += 1
        success = (mach.phase == Phase.DONE and not fell and drops == 0
                   and all(e < 0.10 for e in place_err))
        reason = mach.reason or ("" if success else ("placement error over 10 cm" if mach.phase == Phase.DONE
                                                     else f"stopped in phase {mach.phase.value} at {max_time:.0f} s"))
        if drops and not mach.reason:
            reason = f"{drops} box(es) dropped"
        return EpisodeResult(
            scenario=self.trial.scenario, success=bool(success), reason=reason, cycles_done=mach.cycle,
            cycles=mach.goal.cycles, cycle_times=list(mach.cycle_times), fell=fell, drops=drops,
            placement_error=place_err, placement_yaw_error_deg=place_yaw, pose_error=pose_err,
            pose_yaw_error_deg=pose_yaw_err, estimate_error=est_err, estimate_rot_error_deg=est_rot_err,
            frames=frames,
            height_error={g: float(np.mean(v)) for g, v in h_err.items() if v}, duration=float(d.time),
            transitions=list(mach.history), trial=self.trial,
            video=None if writer is None else str(writer.path))


def _yaw_diff(A: np.ndarray, B: np.ndarray, symmetric: bool = True) -> float:
    """Yaw difference of two box poses (rad); with ``symmetric`` modulo the box's 180° symmetry."""
    a = math.atan2(A[1, 0], A[0, 0])
    b = math.atan2(B[1, 0], B[0, 0])
    e = (a - b + math.pi) % (2 * math.pi) - math.pi
    if symmetric:
        e = (e + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    return e


class _VideoSink:
    """mp4 through imageio-ffmpeg when it is installed, else an animated GIF (Pillow) next to it."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.fps, self.size = fps, size
        self.frames: list[np.ndarray] = []
        self._gen = None
        try:
            import imageio_ffmpeg

            self.path = path.with_suffix(".mp4")
            self._gen = imageio_ffmpeg.write_frames(str(self.path), size, fps=fps, quality=6, macro_block_size=8)
            self._gen.send(None)
        except ImportError:
            self.path = path.with_suffix(".gif")

    def add(self, frame: np.ndarray) -> None:
        if self._gen is not None:
            self._gen.send(np.ascontiguousarray(frame))
        else:
            self.frames.append(frame[::2, ::2].copy())

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
        elif self.frames:
            from PIL import Image

            ims = [Image.fromarray(f) for f in self.frames[::2]]
            ims[0].save(self.path, save_all=True, append_images=ims[1:], duration=int(2000 / self.fps), loop=0)
