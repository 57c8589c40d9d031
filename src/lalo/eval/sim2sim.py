"""Sim-to-sim gate: an exported lalo policy in plain MuJoCo C, in a deployment-style loop.

The loop is split into a **controller** and a **plant**, and the split is the point of the gate:

* controller (what runs on the robot): built ONLY from the export directory -- ``policy.pt`` and
  ``policy.json`` (:class:`DeploymentSpec`, :class:`ObservationBuilder`, in :mod:`lalo.eval.deployment`;
  offscreen rendering in :mod:`lalo.eval.render`). It never imports lalo's
  environment code, so a gap in the metadata shows up here as an error or a mismatch, not as a
  silently shared default.
* plant (the "real robot"): the MJCF of ``metadata["robot"]`` compiled by :meth:`lalo.robot.Robot.compile`
  with its position actuators (PD at the physics rate, 500 Hz), stepped with ``mujoco.mj_step1`` /
  ``mujoco.mj_step2`` on the CPU. The controller reads only what a robot offers: the IMU sensors
  (``imu_quat`` -> projected gravity, ``imu_gyro`` -> angular velocity) and the joint encoders
  (joint positions/velocities); the ground truth (base velocity, height, foot forces) is logged for the
  metrics only.

One physics step j (2 ms) of one world::

    mj_step1                      positions/velocities and the pos/vel sensors of the state at time j
    sample_j = [imu_quat, imu_gyro, q, dq]          -> observation delay line (physics-step resolution)
    if j % decimation == 0:       policy tick k = j / decimation (100 Hz)
        frame_k  = layout(phase_k, g(sample_{j-L_obs}), gyro, q - q0, dq, command_k, a_{k-1})
        a_k      = clip(policy(history of the last H frames, oldest -> newest))
        target_k = [q_off(z*_k) + scale * a_k (legs), q0 (other joints)]   -> action delay line
    ctrl = newest target issued at or before physics step j - L_act
    mj_step2                      actuation (PD), acceleration, integration

Latencies are given in ms and rounded to whole physics steps. With ``L_act = 0`` the target of tick k
acts from physics step 5k on; with ``L_act = L`` it acts from step 5k + L. With ``L_obs = 0`` the frame of
tick k sees the state at time 5k; with ``L_obs = L`` it sees the state at 5k - L (the initial state
before that). Phase, command and last actions are not delayed (they are the controller's own).

Everything the controller derives from the metadata, and where the metadata had to be interpreted,
is listed in ``DeploymentSpec.derived`` and in docs/deployment.md.

Example::

    from lalo.eval.sim2sim import Sim2SimRunner, metrics
    runner = Sim2SimRunner("runs/x/exported", latency_ms=20.0, seed=0)
    traj = runner.run([0.5, 0.0, 0.0, 0.85], duration=10.0, num_episodes=3)
    print(metrics(traj))
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

# the controller (policy.json reader, observation builder) and the renderer, importable from here as before
from lalo.eval.deployment import (KNOWN_BLOCKS, REQUIRED_KEYS, DeploymentSpec, MetadataError,  # noqa: F401
                                  ObservationBuilder, quat_rotate_inverse)
from lalo.eval.render import make_renderer, render_frame, save_frames  # noqa: F401

__all__ = [
    "DeploymentSpec",
    "MetadataError",
    "ObservationBuilder",
    "SampleDelay",
    "Sim2SimRunner",
    "TargetDelay",
    "TerminationSpec",
    "make_renderer",
    "metrics",
    "render_frame",
    "quat_rotate_inverse",
    "save_frames",
    "trajectory_to_jsonable",
]


# ---------------------------------------------------------------------------------------------------
# plant side
# ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TerminationSpec:
    """Fall criteria of the metrics; the defaults equal the training env's (``lalo.env.config.TerminationConfig``)."""

    min_base_height: float = 0.40
    max_tilt: float = 0.8
    contact_sensors: tuple[str, ...] = ("undesired_pelvis", "undesired_torso")


class _Plant:
    """The compiled MuJoCo model and index maps resolved by the metadata's joint names."""

    def __init__(self, spec: DeploymentSpec, scene: str, imu_quat: str, imu_gyro: str, termination: TerminationSpec):
        from lalo.robot import load_robot

        self.robot = load_robot(spec.robot)
        self.model = m = self.robot.compile(scene)
        if abs(m.opt.timestep - spec.physics_dt) > 1e-12:
            raise MetadataError(f"physics_dt {spec.physics_dt} != the scene's timestep {m.opt.timestep}")
        try:
            self.qadr = np.array([m.joint(n).qposadr[0] for n in spec.joint_names])
            self.dadr = np.array([m.joint(n).dofadr[0] for n in spec.joint_names])
            self.act_ids = np.array([m.actuator(n).id for n in spec.joint_names])
        except KeyError as e:
            raise MetadataError(f"joint_names do not match the plant model: {e}") from e
        if m.nu != spec.num_joints:
            raise MetadataError(f"the plant has {m.nu} actuators, metadata lists {spec.num_joints} joints")
        self._check_gains(spec)

        def sl(name: str) -> slice:
            s = m.sensor(name)
            return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

        self.s_quat, self.s_gyro = sl(imu_quat), sl(imu_gyro)
        self.s_foot_force = [sl(f"{s}_force") for s in ("left_foot", "right_foot")]
        self.foot_sites = [m.site(s).id for s in self.robot.foot_sites]
        self.s_contacts = [sl(s) for s in termination.contact_sensors]
        self.termination = termination

    def _check_gains(self, spec: DeploymentSpec) -> None:
        m = self.model
        if spec.kp is not None:
            kp = m.actuator_gainprm[self.act_ids, 0]
            if not np.allclose(kp, spec.kp, rtol=1e-6, atol=1e-9):
                raise MetadataError("metadata kp differs from the plant's actuator gains")
        if spec.kd is not None:
            kd = -m.actuator_biasprm[self.act_ids, 2]
            if not np.allclose(kd, spec.kd, rtol=1e-6, atol=1e-9):
                raise MetadataError("metadata kd differs from the plant's actuator damping")
        if spec.armature is not None:
            armature = m.dof_armature[self.dadr]
            if not np.allclose(armature, spec.armature, rtol=1e-6, atol=1e-9):
                raise MetadataError("metadata armature differs from the plant's joint armature")

    def sample(self, d: mujoco.MjData) -> np.ndarray:
        """What the robot's sensors give: [imu_quat (4), imu_gyro (3), q (nj), dq (nj)]."""
        return np.concatenate([d.sensordata[self.s_quat], d.sensordata[self.s_gyro],
                               d.qpos[self.qadr], d.qvel[self.dadr]])

    def base_height(self, d: mujoco.MjData) -> float:
        return float(d.qpos[2] - min(d.site_xpos[i][2] for i in self.foot_sites))

    def truth(self, d: mujoco.MjData) -> dict[str, np.ndarray]:
        """Ground truth of the state (needs kinematics of the current qpos, e.g. after mj_step1)."""
        quat = d.qpos[3:7] / np.linalg.norm(d.qpos[3:7])
        return {
            "base_pos": d.qpos[0:3].copy(),
            "base_height": np.array(self.base_height(d)),
            "base_lin_vel": quat_rotate_inverse(quat, d.qvel[0:3]),
            "base_ang_vel": d.qvel[3:6].copy(),  # free joint: angular velocity in the body frame
            "projected_gravity": quat_rotate_inverse(quat, np.array([0.0, 0.0, -1.0])),
            "foot_forces": -np.stack([d.sensordata[s] for s in self.s_foot_force]),  # +z: floor pushes up
        }

    def fell(self, truth: dict[str, np.ndarray], d: mujoco.MjData) -> bool:
        t = self.termination
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            return True
        if float(truth["base_height"]) < t.min_base_height:
            return True
        if float(np.linalg.norm(truth["projected_gravity"][:2])) > t.max_tilt:
            return True
        return any(float(d.sensordata[s][0]) > 0 for s in self.s_contacts)


class SampleDelay:
    """Sensor samples of every physics step; ``read(L)`` gives the one L steps before the newest."""

    def __init__(self, delay: int, first: np.ndarray):
        self.size = delay + 1
        self.buf = np.repeat(first[None], self.size, axis=0)  # the first sample (physics step 0) everywhere
        self.newest = 0  # physics step of the newest sample; sample j lives in slot j % size

    def push(self, sample: np.ndarray) -> None:
        self.newest += 1
        self.buf[self.newest % self.size] = sample

    def read(self, delay: int) -> np.ndarray:
        return self.buf[max(self.newest - delay, 0) % self.size]


class TargetDelay:
    """PD targets issued at policy ticks; the one applied at physics step j was issued at or before j - L."""

    def __init__(self, delay: int, decimation: int, initial: np.ndarray):
        self.delay, self.k = delay, decimation
        self.size = delay // decimation + 2
        self.buf = np.repeat(initial[None], self.size, axis=0)
        self.initial = initial.copy()
        self.issued = -1  # newest tick index

    def push(self, tick: int, target: np.ndarray) -> None:
        self.issued = tick
        self.buf[tick % self.size] = target

    def at(self, j: int) -> np.ndarray:
        tick = (j - self.delay) // self.k  # newest tick issued at physics step <= j - delay
        if tick < 0:
            return self.initial
        assert tick <= self.issued and self.issued - tick < self.size
        return self.buf[tick % self.size]


def _command_fn(schedule: Any) -> Callable[[float], np.ndarray]:
    """A constant [4], a list of (t_start, [4]) segments, or a callable t -> [4]."""
    if callable(schedule):
        return lambda t: np.asarray(schedule(t), dtype=np.float64).reshape(4)
    try:
        const = np.asarray(schedule, dtype=np.float64)
    except (TypeError, ValueError):
        const = None
    if const is not None and const.shape == (4,):
        return lambda t: const
    segs = sorted(((float(t0), np.asarray(c, dtype=np.float64).reshape(4)) for t0, c in schedule), key=lambda s: s[0])
    if not segs:
        raise ValueError("empty command schedule")
    starts = [s[0] for s in segs]

    def f(t: float) -> np.ndarray:
        i = max(int(np.searchsorted(starts, t + 1e-9, side="right")) - 1, 0)
        return segs[i][1]

    return f


class Sim2SimRunner:
    """Runs an exported policy in MuJoCo C: PD at the physics rate, policy at ``policy_dt``, latencies.

    Args:
        policy_dir: export directory (``policy.pt`` + ``policy.json``).
        scene: scene of the robot description (``"flat"``, ``"warehouse"``).
        latency_ms: action latency (ms, rounded to physics steps).
        obs_latency_ms: motor/IMU observation latency (ms); ``None`` = ``latency_ms``.
        seed: seeds the initial phase φ0 and yaw of the episodes.
        num_episodes: default number of episodes (worlds) per :meth:`run`.
        phase0: fixed initial phase(s) instead of random ones.
        random_yaw: random initial heading (as in training) or 0.
        imu_quat_sensor / imu_gyro_sensor: plant sensor names.
        termination: fall criteria for the metrics.
        step_in_place: a zero velocity command is the walk mode's (stepping in place) instead of the stand mode
            (policies whose ``phase.in_stand_modes`` is "zero"; others stand at any zero command).
        policy: optional stand-in for the exported network (``history [B, H·F] float32 -> actions [B, A]``),
            e.g. a zero policy or a call counter; the metadata still comes from ``policy_dir``.
        torch_threads: torch intra-op threads during :meth:`run` (restored afterwards); ``None`` leaves
            torch's setting. One thread suits a small MLP on a batch of a few histories, as on a robot's
            CPU: on the 2-core CPU with a second busy process, 2 threads made each call ~30 ms instead
            of ~0.25 ms.
    """

    def __init__(self, policy_dir: str | os.PathLike, scene: str = "flat", latency_ms: float = 20.0, seed: int = 0,
                 obs_latency_ms: float | None = None, num_episodes: int = 1,
                 phase0: float | Sequence[float] | None = None,
                 random_yaw: bool = True, imu_quat_sensor: str = "imu_quat", imu_gyro_sensor: str = "imu_gyro",
                 termination: TerminationSpec | None = None, device: str = "cpu",
                 policy: Callable[[np.ndarray], Any] | None = None, torch_threads: int | None = 1,
                 step_in_place: bool = False):
        from lalo.learning.export import load_exported_policy

        self.policy_dir = Path(policy_dir)
        self.policy = load_exported_policy(self.policy_dir, device=device)
        self.spec = DeploymentSpec.from_metadata(self.policy.metadata)
        self.policy_fn = policy if policy is not None else self.policy
        if self.policy.input_dim != self.spec.input_dim or self.policy.num_actions != self.spec.num_actions:
            raise MetadataError("policy input/output dims disagree with the metadata")
        self.scene = scene
        self.plant = _Plant(self.spec, scene, imu_quat_sensor, imu_gyro_sensor, termination or TerminationSpec())
        self.latency_ms = float(latency_ms)
        self.obs_latency_ms = float(latency_ms if obs_latency_ms is None else obs_latency_ms)
        for v in (self.latency_ms, self.obs_latency_ms):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"latency must be a finite number of ms >= 0, got {v}")
        self.action_delay = self.ms_to_steps(self.latency_ms)
        self.obs_delay = self.ms_to_steps(self.obs_latency_ms)
        self.seed = int(seed)
        self.num_episodes = int(num_episodes)
        self.phase0 = phase0
        self.random_yaw = random_yaw
        self.torch_threads = torch_threads
        if step_in_place and self.spec.stand_phase != "zero":
            raise ValueError("step_in_place needs a policy trained with stepping in place (policy.json "
                             "phase.in_stand_modes = 'zero'); this one stands at any zero command")
        self.step_in_place = bool(step_in_place)

    def ms_to_steps(self, ms: float) -> int:
        """Latency in whole physics steps (rounded)."""
        return int(round(ms * 1e-3 / self.spec.physics_dt + 1e-9))

    # -- episode setup ---------------------------------------------------------------------------
    def _initial_data(self, command: np.ndarray, yaw: float) -> mujoco.MjData:
        """Standing at the offset-table pose of z* (soles ``RESET_CLEARANCE`` = 3 mm above the floor), zero velocity,
        PD target = that pose (with either offset mode, as the training env resets)."""
        from lalo.robot import RESET_CLEARANCE

        m, p, spec = self.plant.model, self.plant, self.spec
        d = mujoco.MjData(m)
        q = spec.default_pos.copy()
        q[spec.leg_ids] = spec.table_offset(command[3])
        d.qpos[:] = m.qpos0
        d.qpos[p.qadr] = q
        d.qpos[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        mujoco.mj_kinematics(m, d)
        d.qpos[2] += RESET_CLEARANCE - min(d.site_xpos[i][2] for i in p.foot_sites)
        d.ctrl[p.act_ids] = q  # held until the first issued target arrives (action latency)
        mujoco.mj_forward(m, d)
        return d

    def _check_command(self, c: np.ndarray) -> np.ndarray:
        lo, hi = self.spec.height_range
        if not np.isfinite(c).all():
            raise ValueError(f"non-finite command {c}")
        if not lo - 1e-9 <= c[3] <= hi + 1e-9:
            raise ValueError(f"commanded base height {c[3]} outside the policy's height_range [{lo}, {hi}] m")
        return c

    # -- the loop --------------------------------------------------------------------------------
    def run(self, command_schedule: Any, duration: float, num_episodes: int | None = None, render: bool = False,
            render_every: int = 4, width: int = 640, height: int = 480, camera: str = "side",
            shadows: bool = False, record_physics: bool = False, record_observations: bool = False,
            initial_state: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
        """Run ``num_episodes`` episodes of ``duration`` s under ``command_schedule``.

        Args:
            command_schedule: [vx, vy, wz, z] (constant), a list of ``(t_start, [vx, vy, wz, z])`` segments
                or a callable ``t -> [4]``; heights outside the metadata's ``height_range`` raise.
            duration: seconds per episode (rounded to policy steps).
            num_episodes: episodes E (one MjData each; the policy runs batched over them).
            render: render episode 0 from ``camera``: the initial state, then one image every
                ``render_every`` policy steps until it falls (no shadows/reflections unless ``shadows``).
            record_physics: also return ``physics``: ``ctrl`` [E,P,nj] applied at each physics step,
                ``targets`` [E,T,nj] issued at each tick, ``joint_pos`` [E,P+1,nj] at each physics step,
                ``tick_time`` [T] (MuJoCo time at each tick).
            record_observations: also return ``observations`` [E,T,F], the frame built at each tick.
            initial_state: (qpos [E, nq], qvel [E, nv]) instead of the standing start (the PD targets
                still start at the standing pose of the first command).

        Returns:
            numpy arrays over E episodes and T policy steps; row k is the state at the end of step k
            (t = (k+1)·policy_dt) with the command and actions of step k: ``time`` [T], ``base_height``
            [E,T] (pelvis above the lower sole), ``base_pos``/``base_lin_vel``/``base_ang_vel``/
            ``projected_gravity`` [E,T,3] (velocities in the base frame), ``command`` [E,T,4], ``actions``
            [E,T,12] (clipped raw), ``foot_forces`` [E,T,2,3] (N, world frame, +z up: the floor on the
            left/right foot during the last physics step), ``valid`` [E,T], ``fell`` [E], ``fall_time``
            [E] (NaN if none), ``info`` (rates, latencies, seeds, counts), and the optional ``frames``,
            ``physics``, ``observations``. An episode stops at its fall; its later rows are NaN.
        """
        import torch

        prev = torch.get_num_threads()
        if self.torch_threads is not None:
            torch.set_num_threads(self.torch_threads)
        try:
            return self._run(command_schedule, duration, num_episodes, render, render_every, width, height, camera,
                             shadows, record_physics, record_observations, initial_state)
        finally:
            if self.torch_threads is not None:
                torch.set_num_threads(prev)

    def _run(self, command_schedule: Any, duration: float, num_episodes: int | None, render: bool,
             render_every: int, width: int, height: int, camera: str, shadows: bool, record_physics: bool,
             record_observations: bool, initial_state: tuple[np.ndarray, np.ndarray] | None) -> dict[str, Any]:
        spec, plant, m = self.spec, self.plant, self.plant.model
        E = int(num_episodes or self.num_episodes)
        T = int(round(duration / spec.policy_dt))
        if T < 1:
            raise ValueError(f"duration {duration} s is shorter than one policy step ({spec.policy_dt} s)")
        dec, La, Lo = spec.decimation, self.action_delay, self.obs_delay
        P = T * dec
        cmd_fn = _command_fn(command_schedule)
        rng = np.random.default_rng(self.seed)
        phase0 = rng.uniform(0.0, 1.0, E) if self.phase0 is None else np.broadcast_to(
            np.asarray(self.phase0, dtype=np.float64), (E,)).copy()
        yaw0 = rng.uniform(-math.pi, math.pi, E) if self.random_yaw else np.zeros(E)
        c0 = self._check_command(cmd_fn(0.0))
        datas = [self._initial_data(c0, float(y)) for y in yaw0]
        if initial_state is not None:  # (qpos [E, nq], qvel [E, nv]) of the plant, e.g. copied from LaloEnv
            qpos0, qvel0 = (np.broadcast_to(np.asarray(x, dtype=np.float64), (E, n)) for x, n in
                            zip(initial_state, (m.nq, m.nv)))
            for e, d in enumerate(datas):
                d.qpos[:], d.qvel[:] = qpos0[e], qvel0[e]
                mujoco.mj_forward(m, d)
        for d in datas:
            mujoco.mj_step1(m, d)
        obs = ObservationBuilder(spec, E, phase0)
        samples = np.stack([plant.sample(d) for d in datas])
        obs_line = SampleDelay(Lo, samples)
        act_line = TargetDelay(La, dec, np.stack([d.ctrl[plant.act_ids].copy() for d in datas]))
        nj = spec.num_joints
        nan = np.nan
        out: dict[str, Any] = {
            "time": (np.arange(T) + 1) * spec.policy_dt,
            "base_height": np.full((E, T), nan), "base_pos": np.full((E, T, 3), nan),
            "base_lin_vel": np.full((E, T, 3), nan), "base_ang_vel": np.full((E, T, 3), nan),
            "projected_gravity": np.full((E, T, 3), nan), "command": np.full((E, T, 4), nan),
            "actions": np.full((E, T, spec.num_actions), nan), "foot_forces": np.full((E, T, 2, 3), nan),
            "valid": np.zeros((E, T), dtype=bool),
        }
        if record_observations:
            out["observations"] = np.full((E, T, spec.frame_dim), nan, dtype=np.float32)
        phys = None
        if record_physics:
            phys = {"ctrl": np.full((E, P, nj), nan), "targets": np.full((E, T, nj), nan),
                    "joint_pos": np.full((E, P + 1, nj), nan), "tick_time": np.full(T, nan)}
        alive = np.ones(E, dtype=bool)
        fall_time = np.full(E, nan)
        ticks = np.zeros(E, dtype=np.int64)
        phys_steps = np.zeros(E, dtype=np.int64)
        frames: list[np.ndarray] = []
        renderer = make_renderer(m, height, width) if render else None
        cmd = np.repeat(c0[None], E, axis=0)
        actions = np.zeros((E, spec.num_actions))
        n_calls = 0
        try:
            if renderer is not None:
                frames.append(render_frame(renderer, datas[0], camera, shadows))
            for j in range(P + 1):
                # state at time j: kinematics + pos/vel sensors valid (mj_step1 ran for every live world)
                if j > 0:
                    samples = np.stack([plant.sample(d) for d in datas])
                    obs_line.push(samples)
                if record_physics:
                    phys["joint_pos"][:, j] = samples[:, 7:7 + nj]
                if j % dec == 0 and j > 0:  # end of policy step k-1: log the row
                    k = j // dec - 1
                    for e, d in enumerate(datas):
                        if not alive[e]:
                            continue
                        tr = plant.truth(d)
                        for key, v in tr.items():
                            out[key][e, k] = v
                        out["command"][e, k] = cmd[e]
                        out["actions"][e, k] = actions[e]
                        out["valid"][e, k] = True
                        if plant.fell(tr, d):
                            alive[e] = False
                            fall_time[e] = out["time"][k]
                    if renderer is not None and (k + 1) % render_every == 0 and alive[0]:
                        frames.append(render_frame(renderer, datas[0], camera, shadows))
                if j == P or not alive.any():
                    break
                if j % dec == 0:  # policy tick
                    k = j // dec
                    t = k * spec.policy_dt
                    c = self._check_command(cmd_fn(t))
                    if spec.height_rate is not None and k > 0:  # z_b* slews as in training (the start is at c0)
                        step = spec.height_rate * spec.policy_dt
                        c = c.copy()
                        c[3] = cmd[0, 3] + np.clip(c[3] - cmd[0, 3], -step, step)
                    cmd = np.repeat(c[None], E, axis=0)
                    prop = obs_line.read(Lo)
                    standing = np.zeros(E, dtype=bool) if self.step_in_place else None  # None: a zero command stands
                    hist = obs.observe(prop[:, 0:4], prop[:, 4:7], prop[:, 7:7 + nj], prop[:, 7 + nj:7 + 2 * nj], cmd,
                                       standing)
                    if record_observations:
                        out["observations"][:, k] = obs.frame
                    raw = self.policy_fn(hist)
                    raw = (raw.detach().cpu().numpy() if hasattr(raw, "detach") else np.asarray(raw)).astype(np.float64)
                    if raw.shape != (E, spec.num_actions):
                        raise ValueError(f"policy returned shape {raw.shape}, expected {(E, spec.num_actions)}")
                    n_calls += 1
                    actions = obs.act(raw)
                    targets = spec.joint_targets(actions, cmd[:, 3])
                    act_line.push(k, targets)
                    ticks[alive] += 1
                    if record_physics:
                        phys["targets"][:, k] = targets
                        phys["tick_time"][k] = datas[0].time
                ctrl = act_line.at(j)
                if record_physics:
                    phys["ctrl"][:, j] = ctrl
                for e, d in enumerate(datas):
                    if not alive[e]:
                        continue
                    d.ctrl[plant.act_ids] = ctrl[e]
                    mujoco.mj_step2(m, d)
                    mujoco.mj_step1(m, d)
                    phys_steps[e] += 1
        finally:
            if renderer is not None:
                renderer.close()
        out["fell"] = ~alive
        out["fall_time"] = fall_time
        out["info"] = {
            "policy_dir": str(self.policy_dir), "scene": self.scene, "robot": spec.robot, "episodes": E,
            "duration_s": float(T * spec.policy_dt), "policy_dt": spec.policy_dt, "physics_dt": spec.physics_dt,
            "decimation": dec, "policy_rate_hz": 1.0 / spec.policy_dt, "physics_rate_hz": 1.0 / spec.physics_dt,
            "action_latency_ms": La * spec.physics_dt * 1e3, "obs_latency_ms": Lo * spec.physics_dt * 1e3,
            "action_latency_steps": La, "obs_latency_steps": Lo, "seed": self.seed,
            "phase0": phase0.tolist(), "yaw0": yaw0.tolist(), "policy_calls": n_calls,
            "policy_steps": ticks.tolist(), "physics_steps": phys_steps.tolist(),
            "sim_time_s": [float(d.time) for d in datas],
        }
        if phys is not None:
            out["physics"] = phys
        if render:
            out["frames"] = frames
            out["info"]["frame_dt"] = render_every * spec.policy_dt
        return out

    def metrics(self, traj: Mapping[str, Any], **kwargs: Any) -> dict[str, Any]:
        return metrics(traj, **kwargs)


# ---------------------------------------------------------------------------------------------------
# metrics, output
# ---------------------------------------------------------------------------------------------------
def metrics(traj: Mapping[str, Any], skip_s: float = 0.0) -> dict[str, Any]:
    """Core metrics of a trajectory, named and defined as in the Warp evaluation (``lalo.eval.metrics.METRICS``).

    * ``survival_rate``: fraction of episodes without a fall over the whole duration;
    * ``mean_episode_length``: mean time to the fall, or the duration (s);
    * ``height_error``: mean |h_b - z_b*| (m), h_b = pelvis height above the lower sole;
    * ``lin_vel_error``: mean ‖v_b,xy - (v_x*, v_y*)‖ (m/s), base-frame velocity;
    * ``yaw_rate_error``: mean |ω_b,z - ω_z*| (rad/s), base-frame yaw rate.

    Means are over the valid rows (policy steps before and at a fall) of all episodes pooled,
    excluding the first ``skip_s`` seconds; ``per_episode`` gives each episode's values.
    """
    valid = np.asarray(traj["valid"], dtype=bool) & (np.asarray(traj["time"]) > skip_s + 1e-12)[None]
    h_err = np.abs(traj["base_height"] - traj["command"][..., 3])
    v_err = np.linalg.norm(traj["base_lin_vel"][..., :2] - traj["command"][..., :2], axis=-1)
    w_err = np.abs(traj["base_ang_vel"][..., 2] - traj["command"][..., 2])
    fell = np.asarray(traj["fell"], dtype=bool)

    def mean(x: np.ndarray, mask: np.ndarray) -> float:
        return float(x[mask].mean()) if mask.any() else float("nan")

    per = [{"fell": bool(fell[e]), "fall_time": None if not fell[e] else float(traj["fall_time"][e]),
            "height_error": mean(h_err[e], valid[e]), "lin_vel_error": mean(v_err[e], valid[e]),
            "yaw_rate_error": mean(w_err[e], valid[e])} for e in range(len(fell))]
    return {
        "episodes": int(len(fell)), "duration_s": float(np.asarray(traj["time"])[-1]),
        "survival_rate": float(1.0 - fell.mean()),
        "mean_episode_length": float(np.where(fell, traj["fall_time"], np.asarray(traj["time"])[-1]).mean()),
        "height_error": mean(h_err, valid),
        "lin_vel_error": mean(v_err, valid), "yaw_rate_error": mean(w_err, valid), "per_episode": per,
    }


def trajectory_to_jsonable(traj: Mapping[str, Any]) -> dict[str, Any]:
    """The trajectory as JSON-ready lists (NaN -> None); frames are left out."""

    def conv(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            if v.dtype.kind == "f":
                o = v.astype(object)
                o[~np.isfinite(v)] = None
                return o.tolist()
            return v.tolist()
        if isinstance(v, Mapping):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, np.generic):
            return v.item()
        return v

    return {k: conv(v) for k, v in traj.items() if k != "frames"}
