"""LaloEnv: the paper's locomotion environment (§III) as an rsl-rl ``VecEnv`` on MuJoCo Warp.

Data flow of one ``step(actions)`` (one policy step, 100 Hz):

    actions -> q_cmd = offset(z_b*) + scale * a  (+ upper-body targets)     actions (§III-B)
            -> ActionDelay -> ctrl of each of the 5 physics substeps       latency (Table III)
            -> Simulator.step() (one CUDA graph: 5 x 2 ms PD + physics)    sim
            -> RewardState -> RewardManager (Table II)                     rewards
            -> terminations, successor observation (before reset)         terminations
            -> reset finished worlds, resample commands, curriculum       commands, curriculum
            -> observation groups with noise and latency (Table I)        observations
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from lalo.env.commands import CommandSampler
from lalo.env.config import EnvConfig, EnvConfigError, env_config_from_dict
from lalo.env.curriculum import UpperBodyTargets
from lalo.env.episode_log import EpisodeLog
from lalo.env.metadata import env_metadata
from lalo.env.observations import ActionDelay, ProprioceptionDelay, projected_gravity, quat_rotate_inverse
from lalo.env.randomization import RandomizationConfig, Randomizer
from lalo.env.randomization import load_config as load_randomization_config
from lalo.env.reference import GaitReference, GaitReferenceConfig
from lalo.env.reward_state import RewardState
from lalo.env.step_graph import StepGraphs
from lalo.env.task_motions import TaskMotions
from lalo.env.rewards import REFERENCE_TERMS, RewardManager
from lalo.env.rewards import load_config as load_reward_config
from lalo.frames import frame_layouts
from lalo.kinematics.offset import HeightOffsetTable
from lalo.robot import RESET_CLEARANCE, load_robot
from lalo.sim import FATAL_OVERFLOW, SimConfig, Simulator

log = logging.getLogger(__name__)


class LaloEnv(EpisodeLog, VecEnv):
    """N humanoids carrying loads; see the module docstring for the data flow."""

    RUNNING, TIME_OUT, FALL, NUMERICAL = 0, 1, 2, 3  # values of ``termination_reason``
    LOG_INTERVAL_STEPS = 4  # extras["log"] is filled every 4th policy step (fewer kernels per step)
    RESET_CLEARANCE = RESET_CLEARANCE  # m: the soles start this far above the floor after a reset (lalo.robot)
    GRAPH_WARMUP_STEPS = 8  # eager steps before the step graphs are captured (lazy buffers, caches)

    def __init__(self, cfg: EnvConfig):
        cfg.validate()
        self.cfg = cfg
        self.robot = robot = load_robot(cfg.robot)
        self.sim = sim = Simulator(robot.compile(cfg.scene), cfg.sim)
        self.device = dev = sim.device
        self.num_envs = n = sim.num_worlds
        self.num_actions = 12
        self.dt = sim.dt
        self.max_episode_length = int(round(cfg.terminations.episode_length_s / self.dt))
        self._episode_length = torch.zeros(n, dtype=torch.long, device=dev)
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(int(cfg.seed))
        f32 = dict(dtype=torch.float32, device=dev)
        # robot tables
        self.default_pos = torch.tensor(robot.default_pos, **f32)
        self.joint_lower = torch.tensor(robot.joint_range[:, 0], **f32)
        self.joint_upper = torch.tensor(robot.joint_range[:, 1], **f32)
        self.leg_ids = torch.tensor(robot.ids("legs"), device=dev)
        self.upper_ids = torch.tensor(robot.ids("upper_body"), device=dev)
        mjm = sim.mjm
        self._qadr = torch.tensor(robot.qpos_adr(mjm), device=dev)
        self._vadr = torch.tensor(robot.dof_adr(mjm), device=dev)
        self._default_legs = self.default_pos[self.leg_ids].expand(n, -1)
        self._pos_limits = torch.stack([self.joint_lower, self.joint_upper], dim=1)
        self._vel_limits = torch.tensor(robot.velocity_limit, **f32)
        self._torque_limits = torch.tensor(robot.effort_limit, **f32)
        self._hip_ids = torch.tensor([robot.joint_names.index(f"{s}_hip_{j}") for s in ("left", "right") for j in ("roll", "yaw")], device=dev)
        self.offsets = HeightOffsetTable.from_robot(robot, device=dev)  # q_off(z) ("ik") and the feasible z range
        # parts
        self.commands = CommandSampler(cfg.commands, n, self.dt, dev, self.gen, (self.offsets.z_min, self.offsets.z_max))
        rc = cfg.reference
        self.reference = GaitReference(n, GaitReferenceConfig(cycle_time=rc.cycle_time, clearance=rc.clearance,
                                                              double_support=rc.double_support, dt=self.dt,
                                                              turn_with_hip_yaw=rc.turn_with_hip_yaw,
                                                              stand_when_still=not cfg.commands.step_in_place,
                                                              height_range=(self.offsets.z_min, self.offsets.z_max)),
                                       robot=robot, device=dev, generator=self.gen)
        self.upper_body = UpperBodyTargets(cfg.upper_body_curriculum, self.default_pos[self.upper_ids], self.joint_lower[self.upper_ids],
                                           self.joint_upper[self.upper_ids], n, self.dt, self.gen)
        rand_cfg = cfg.randomization if cfg.randomization is not None else load_randomization_config()
        self.randomizer = Randomizer(RandomizationConfig.from_dict(rand_cfg), sim, robot, generator=self.gen)
        self.task_motions = TaskMotions.create(cfg, robot, self.commands, self.randomizer, self.dt, self.gen,
                                               (self.offsets.z_min, self.offsets.z_max))  # None unless configured
        self.upper_body.use_task_motions(self.task_motions)
        reward_cfg = cfg.reward if cfg.reward is not None else load_reward_config()
        self.rewards = RewardManager.from_config(reward_cfg, dt=self.dt)
        _check_variant(cfg, self.rewards)
        max_delay = self.randomizer.max_delay_steps
        self.action_delay = ActionDelay(n, mjm.nu, sim.decimation, max_delay, dev)
        self.proprio = ProprioceptionDelay(n, 7 + 2 * robot.num_joints, max_delay + sim.decimation, dev)
        # sensors
        self._foot_force_s = ["left_foot_force", "right_foot_force"]
        self._foot_pos_s = ["left_foot_pos", "right_foot_pos"]
        self._foot_vel_s = ["left_foot_vel", "right_foot_vel"]
        self._undesired_s = sim.sensor_names("undesired_")
        unknown = [s for s in cfg.terminations.contact_sensors if s not in self._undesired_s]
        if unknown:
            raise ValueError(f"terminations.contact_sensors: unknown sensor(s) {unknown}; known: {self._undesired_s}")
        self._term_contact_idx = torch.tensor([self._undesired_s.index(s) for s in cfg.terminations.contact_sensors],
                                              dtype=torch.long, device=dev)
        # buffers
        z = torch.zeros
        self.actions = z(n, 12, **f32)
        self.last_actions = z(n, 12, **f32)
        self.last_last_actions = z(n, 12, **f32)
        self.joint_vel_prev = z(n, robot.num_joints, **f32)
        self.root_vel_prev = z(n, 3, **f32)
        self.frames = frame_layouts(robot.num_joints, 12, self.randomizer.privileged_names)
        """The observation groups' column layouts (:mod:`lalo.frames`), by group name."""
        self.history = z(n, cfg.observations.history_length, self.frames["policy"].dim, **f32)
        self.nonfinite_count = torch.zeros((), dtype=torch.long, device=dev)
        self.overflow_count = torch.zeros((), dtype=torch.long, device=dev)
        self.nonphysical_count = torch.zeros((), dtype=torch.long, device=dev)
        self._failed = torch.zeros(n, dtype=torch.bool, device=dev)  # worlds whose state was garbage this step
        self.q_target = self.default_pos.expand(n, -1).clone()
        self.termination_reason = torch.zeros(n, dtype=torch.long, device=dev)  # of the last step, see RUNNING..
        self.extras: dict[str, Any] = {"log": {}}
        self._ep_held = torch.zeros(len(self.rewards.weights), **f32)  # latest finished-episode means per term (per second)
        self._dir_held = torch.zeros(4, **f32)  # latest speed ratios forward/backward/sideways, yaw ratio turn
        self._dir_index = torch.arange(4, device=dev)  # DIRECTIONS[:4]
        self._step_count = 0
        self._steps_since_rho = 0
        self._action_in = z(n, 12, **f32)          # step()'s input, a fixed address for the graphs
        self._q_stand = z(n, 12, **f32)            # q_off of this step (leg_offset(z_b*))
        self._no_stance = torch.zeros(n, 2, dtype=torch.bool, device=dev)  # reward-state placeholders without
        self._no_foot_ref = z(n, 2, **f32)                                  # a reference (never read: _check_variant)
        self._rho_ratio = torch.zeros((), **f32)   # curriculum statistic of the last log step
        self._rho_any = torch.zeros((), dtype=torch.bool, device=dev)
        tracks = bool(self.rewards.weights.get("lin_vel_tracking"))
        self._rho_update_on = tracks and cfg.upper_body_curriculum.mode == "curriculum"
        self._level_update_on = tracks and self.randomizer.cfg.curriculum.enabled
        self._graph_wanted = dev.type == "cuda" and cfg.sim.use_graph and cfg.sim.graph_step
        self._graphs: StepGraphs | None = None
        self._graphs_generation = -1
        self._eager_steps = 0
        # start
        self.randomizer.startup()
        all_envs = torch.ones(n, dtype=torch.bool, device=dev)
        self._reset(all_envs)
        self._obs = self._wrap(self._observations(self._proprio_now(), self._privileged_frame(fresh_reset=all_envs)))

    # ------------------------------------------------------------------ state helpers ----
    @property
    def episode_length_buf(self) -> torch.Tensor:
        """Policy steps since each world's reset (long [N])."""
        return self._episode_length

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        # written in place: rsl-rl assigns random episode lengths at the start of learn(), and the
        # captured step graphs hold this buffer's address
        self._episode_length.copy_(value)

    @property
    def base_quat(self) -> torch.Tensor:
        return self.sim.qpos[:, 3:7]

    @property
    def joint_pos(self) -> torch.Tensor:
        return self.sim.qpos[:, self._qadr]

    @property
    def joint_vel(self) -> torch.Tensor:
        return self.sim.qvel[:, self._vadr]

    @property
    def foot_force_sensors(self) -> list[str]:
        """Names of the per-foot net contact force sensors (left, right)."""
        return list(self._foot_force_s)

    @property
    def foot_vel_sensors(self) -> list[str]:
        """Names of the per-foot sole velocity sensors (left, right)."""
        return list(self._foot_vel_s)

    def _sensor_stack(self, names: list[str]) -> torch.Tensor:
        return torch.stack([self.sim.sensor(s) for s in names], dim=1)

    def leg_offset(self, height: torch.Tensor) -> torch.Tensor:
        """q_off (§III-B): IK(z_b*) in the paper's method, the default pose in the fixed-offset variants
        (§IV-B), which never evaluate the IK table."""
        if self.cfg.actions.offset == "ik":
            return self.offsets(height)
        return self._default_legs[0].expand(*height.shape, -1)

    def _reset_base_height(self, height: torch.Tensor) -> torch.Tensor:
        """Pelvis height above the soles of the reset pose ``leg_offset(height)``: z_b* for q_off(z_b*) ("ik"),
        the default pose's own height (forward kinematics of the MJCF) in the fixed variants."""
        if self.cfg.actions.offset == "ik":
            return height
        return torch.full_like(height, self.robot.default_base_height)

    @property
    def _leg_nominal(self) -> torch.Tensor:
        """This step's q_off (``leg_offset`` of the commanded height), the pose the residual actions are added to."""
        return self._q_stand

    def _proprio_now(self) -> torch.Tensor:
        return torch.cat([self.base_quat, self.sim.qvel[:, 3:6], self.joint_pos, self.joint_vel], dim=1)

    # ------------------------------------------------------------------ VecEnv API -------
    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        with torch.profiler.record_function("lalo/env.step"):  # a marked range for lalo-train profile_iterations=N
            return self._step(actions)

    def _step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        self._action_in.copy_(actions)
        with_log = (self._step_count + 1) % self.LOG_INTERVAL_STEPS == 0
        graphs = self._step_graphs()
        if graphs is None:
            self._pre_physics()
            self.sim.step()
            out = self._post_physics(with_log)
        else:  # same functions, replayed as CUDA graphs around the Warp physics graph
            graphs.pre.replay()
            self.sim.step()
            graphs.post[with_log].replay()
            out = _clone(graphs.outputs[with_log])
        return self._finish_step(*out, with_log=with_log)

    def _pre_physics(self) -> None:
        """Actions -> joint targets (§III-B) -> latency buffer -> per-substep ctrl."""
        cfg = self.cfg
        a = self._action_in.clamp(-cfg.actions.clip, cfg.actions.clip)
        self.last_last_actions.copy_(self.last_actions)
        self.last_actions.copy_(self.actions)
        self.actions.copy_(a)
        # targets: legs = offset + residual, upper body = curriculum / external targets
        self._q_stand.copy_(self.leg_offset(self.commands.command[:, 3]))  # q_off(z_b*): one evaluation per step
        q = self.q_target
        q[:, self.leg_ids] = self._leg_nominal + cfg.actions.scale * a
        q[:, self.upper_ids] = self.upper_body.step()
        self.action_delay.push(q + self.randomizer.joint_pos_offset)
        self.sim.ctrl_substeps.copy_(self.action_delay.substep_targets(self.randomizer.action_delay))

    def _post_physics(self, with_log: bool) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """Everything after physics: rewards, terminations, resets, observations. Tensors only,
        state updated in place (the CUDA-graph contract of :mod:`lalo.env.step_graph`)."""
        cfg, sim = self.cfg, self.sim
        self._episode_length += 1
        self.proprio.push(torch.cat([sim.qpos_substeps[:, :, 3:7], sim.qvel_substeps[:, :, 3:6],
                                     sim.qpos_substeps[:, :, self._qadr], sim.qvel_substeps[:, :, self._vadr]], dim=2))
        # rewards and terminations on the post-physics state
        if self.cfg.reference.enabled:
            ref = self.reference.update(self.commands.command, 1, self.commands.standing)
        else:  # no kinematic reference (§IV-B baseline): only the phase clock of the observation advances
            self.reference.advance(1)
            ref = None
        state = self._reward_state(ref, self._leg_nominal)
        reward, _ = self.rewards.compute(state)
        nonfinite = ~torch.isfinite(sim.qpos).all(1) | ~torch.isfinite(sim.qvel).all(1) | (sim.qvel.abs() > 1e3).any(1)
        nonphysical = ~nonfinite & self._nonphysical()
        bad = nonfinite | nonphysical  # garbage state: none of its values may reach an observation or a log
        overflow = (sim.overflow & FATAL_OVERFLOW) != 0  # dropped contacts/rows: counted, reset
        self.nonfinite_count += nonfinite.sum()
        self.nonphysical_count += nonphysical.sum()
        self.overflow_count += overflow.sum()
        self._failed.copy_(bad)
        self.rewards.zero_episode_sums(bad)  # their episode's sums are dropped (0 in the logged means)
        reward = torch.where(bad | overflow | ~torch.isfinite(reward), torch.zeros_like(reward), reward)
        fell = (state.base_height < cfg.terminations.min_base_height) | (state.projected_gravity[:, :2].norm(dim=1) > cfg.terminations.max_tilt)
        if self._term_contact_idx.numel():
            contacts = self._sensor_stack(self._undesired_s)[:, self._term_contact_idx, 0]
            fell |= (contacts > 0).any(1)
        terminated = fell | bad | overflow
        time_outs = self.episode_length_buf >= self.max_episode_length
        dones = terminated | time_outs
        # why each world ended this step (numerical failures take precedence over falls)
        reason = torch.where(time_outs, self.TIME_OUT, self.RUNNING)
        reason = torch.where(fell, self.FALL, reason)
        reason = torch.where(bad | overflow, self.NUMERICAL, reason)
        self.termination_reason.copy_(reason)
        successor = self._privileged_frame(state)  # before the reset: the estimator's target
        # bookkeeping before reset
        self.joint_vel_prev.copy_(self.joint_vel)
        self.root_vel_prev.copy_(sim.qvel[:, 0:3])
        if self._level_update_on:  # per-world randomization levels, before the episode sums are zeroed
            w = self.rewards.weights["lin_vel_tracking"]
            steps = self.episode_length_buf.clamp(min=1).to(torch.float32)
            tracking = self.rewards.episode_sums["lin_vel_tracking"] / (steps * w)
            self.randomizer.update_level(tracking, time_outs & ~terminated, fell & ~(bad | overflow))
        log_ = self._episode_log(dones, state, with_log)
        # reset finished worlds, advance commands / randomization
        self._reset(dones, resample=dones | self.commands.tick())  # one command draw for resets and due timers
        self.upper_body.advance_task_motions()  # task motions: the coming step's command and box load
        self.randomizer.step(self.episode_length_buf)
        privileged = self._privileged_frame(fresh_reset=dones)
        successor = torch.where(bad.unsqueeze(1), privileged, successor)  # the reset pose, not the garbage
        obs = self._observations(self.proprio.read(self.randomizer.obs_delay), privileged, successor)
        return obs, reward, dones, time_outs, log_

    def _nonphysical(self) -> torch.Tensor:
        """[N] bool: finite states no robot reaches (``terminations.max_base_speed`` / ``max_base_ang_speed`` /
        ``max_base_height``); NaN compares false, so non-finite worlds are left to the finiteness check."""
        t, qpos, qvel = self.cfg.terminations, self.sim.qpos, self.sim.qvel
        return ((qvel[:, 0:3].norm(dim=1) > t.max_base_speed) | (qvel[:, 3:6].norm(dim=1) > t.max_base_ang_speed)
                | (qpos[:, 2] > t.max_base_height))

    def _finish_step(self, obs: dict, reward: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor,
                     log_: dict, with_log: bool) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Host-side bookkeeping of a step: counters, the curriculum update, the returned TensorDict."""
        self._step_count += 1
        self._steps_since_rho += 1
        if with_log:
            if self._steps_since_rho >= self.cfg.upper_body_curriculum.update_interval_steps:
                self._steps_since_rho = 0
                if self._rho_update_on:
                    self.upper_body.update_rho(self._rho_ratio, self._rho_any)
            log_["Curriculum/rho"] = self.upper_body.rho.clone()
        self._obs = self._wrap(obs)
        self.extras = {"time_outs": time_outs, "log": log_}
        return self._obs, reward, dones, self.extras

    def _step_graphs(self) -> StepGraphs | None:
        """The captured step graphs, capturing them after ``GRAPH_WARMUP_STEPS`` eager steps
        (CUDA with ``sim.use_graph`` and ``sim.graph_step`` only); ``None`` = step eagerly."""
        if not self._graph_wanted:
            return None
        if self._graphs is not None and self._graphs_generation == self.sim.generation:
            return self._graphs
        if self._eager_steps < self.GRAPH_WARMUP_STEPS:
            self._eager_steps += 1
            return None
        try:
            graphs = StepGraphs(self._pre_physics, self._post_physics, self._generators())
            graphs.capture_pre()
            graphs.capture_post()
        except Exception as exc:  # never stop training over it: step eagerly, loudly
            log.warning("CUDA graph capture of LaloEnv.step failed (%s: %s); stepping eagerly", type(exc).__name__, exc,
                        exc_info=True)
            self._graph_wanted = False
            self._graphs = None
            torch.cuda.synchronize(self.device)
            return None
        self._graphs, self._graphs_generation = graphs, self.sim.generation
        log.info("captured CUDA graphs of LaloEnv.step (pre, post, post_log)")
        return graphs

    def _generators(self) -> list[torch.Generator]:
        gens: list[torch.Generator] = []
        for g in (self.gen, self.randomizer.gen):
            if all(g is not h for h in gens):
                gens.append(g)
        return gens

    @property
    def graphed(self) -> bool:
        """Whether steps currently replay captured CUDA graphs."""
        return self._graphs is not None and self._graph_wanted

    # ------------------------------------------------------------------ pieces -----------
    def _base_height(self, foot_pos: torch.Tensor) -> torch.Tensor:
        """h_b,rel: pelvis height above the lower (supporting) sole."""
        return self.sim.qpos[:, 2] - foot_pos[:, :, 2].min(dim=1).values

    def _reward_state(self, ref, leg_nominal: torch.Tensor) -> RewardState:
        """The reward terms' state. ``ref``: the gait reference's output, None without a reference; the stand pose
        of the stand-still row is the variant's q_off (IK(z_b*) for "ik", the default pose for "fixed")."""
        sim = self.sim
        quat = self.base_quat
        foot_pos = self._sensor_stack(self._foot_pos_s)
        base_height = self._base_height(foot_pos)
        undesired = (self._sensor_stack(self._undesired_s)[:, :, 0] > 0).sum(1).float()
        return RewardState(
            dt=self.dt, command=self.commands.command,
            base_lin_vel=quat_rotate_inverse(quat, sim.qvel[:, 0:3]), base_ang_vel=sim.qvel[:, 3:6],
            projected_gravity=projected_gravity(quat), base_height=base_height,
            root_vel_delta=sim.qvel[:, 0:3] - self.root_vel_prev,
            joint_pos=self.joint_pos, joint_vel=self.joint_vel, joint_vel_prev=self.joint_vel_prev,
            joint_torque=sim.actuator_force,
            joint_pos_limits=self._pos_limits,
            joint_vel_limits=self._vel_limits, joint_torque_limits=self._torque_limits,
            leg_ids=self.leg_ids, hip_ids=self._hip_ids,
            leg_nominal=leg_nominal, leg_stand=leg_nominal,
            leg_ref=leg_nominal if ref is None else ref.q_ref,
            stance_mask=self._no_stance if ref is None else ref.stance_mask,
            foot_force=-self._sensor_stack(self._foot_force_s), foot_vel=self._sensor_stack(self._foot_vel_s),
            foot_height=foot_pos[:, :, 2], foot_height_ref=self._no_foot_ref if ref is None else ref.foot_height_ref,
            actions=self.actions, last_actions=self.last_actions, last_last_actions=self.last_last_actions,
            undesired_contacts=undesired, stand_still=self.commands.standing,
        )

    def _policy_frame(self, proprio: torch.Tensor, noisy: bool) -> torch.Tensor:
        return torch.cat(self.frames["policy"].ordered(self._policy_fields(proprio, noisy)), dim=1)

    def _policy_fields(self, proprio: torch.Tensor, noisy: bool) -> dict[str, torch.Tensor]:
        """The policy frame's fields (``self.frames["policy"]``) by name."""
        nj, oc = self.robot.num_joints, self.cfg.observations
        quat, ang = proprio[:, 0:4], proprio[:, 4:7]
        qj, vj = proprio[:, 7:7 + nj] - self.default_pos, proprio[:, 7 + nj:7 + 2 * nj]
        grav = projected_gravity(quat)
        if noisy and oc.noise:
            u = lambda x, s: x + s * (2 * torch.rand(x.shape, device=x.device, generator=self.gen) - 1)  # noqa: E731
            grav, ang = u(grav, oc.noise_projected_gravity), u(ang, oc.noise_ang_vel)
            qj, vj = u(qj, oc.noise_joint_pos), u(vj, oc.noise_joint_vel)
        phi = 2 * torch.pi * self.reference.phase
        phase = torch.stack([torch.sin(phi), torch.cos(phi)], dim=1)
        if self.cfg.commands.step_in_place:  # the gait clock is off in the stand and squat modes: (0, 0)
            phase = phase * (~self.commands.standing).unsqueeze(1)
        return {"phase": phase, "projected_gravity": grav, "ang_vel": ang, "joint_pos": qj, "joint_vel": vj,
                "command": self.commands.command, "last_actions": self.actions}

    def _privileged_frame(self, state: RewardState | None = None, fresh_reset: torch.Tensor | None = None) -> torch.Tensor:
        """Noise-free, latency-free frame + true base velocity/height + contacts + randomization parameters.

        ``fresh_reset`` (bool [N]): worlds reset since the last physics step. Their sensor data is still
        that of the pre-reset state, so their height and contacts are those of the reset pose instead:
        soles ``RESET_CLEARANCE`` above the floor (height = pelvis z - clearance), no contact."""
        sim = self.sim
        clean = self._policy_fields(self._proprio_now(), noisy=False)
        lin_vel = quat_rotate_inverse(self.base_quat, sim.qvel[:, 0:3])
        height = self._base_height(self._sensor_stack(self._foot_pos_s)).unsqueeze(1)
        force = -self._sensor_stack(self._foot_force_s)
        if fresh_reset is not None:
            m = fresh_reset.view(-1, 1)
            height = torch.where(m, sim.qpos[:, 2:3] - self.RESET_CLEARANCE, height)
            force = torch.where(m.unsqueeze(2), torch.zeros_like(force), force)
        contact = (force[:, :, 2] > 5.0).float()
        return torch.cat(self.frames["critic"].ordered({
            **clean, "lin_vel": lin_vel, "height": height, "foot_contact": contact, "foot_force": force[:, :, 2] / 500.0,
            "randomization": self.randomizer.privileged(), "rho": self.upper_body.rho.expand(self.num_envs, 1)}), dim=1)

    def _observations(self, proprio: torch.Tensor, privileged: torch.Tensor, successor: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        frame = self._policy_frame(proprio, noisy=True)
        self.history.copy_(torch.cat([self.history[:, 1:], frame.unsqueeze(1)], dim=1))
        est_target = privileged[:, self.frames["critic"].span(self.frames["est_target"].names)]
        if successor is None:
            successor = privileged
        return {"policy": frame, "history": self.history.flatten(1).clone(), "critic": privileged,
                "est_target": est_target, "successor": successor}

    def _wrap(self, obs: dict[str, torch.Tensor]) -> TensorDict:
        return TensorDict(obs, batch_size=[self.num_envs], device=self.device)

    def _reset(self, mask: torch.Tensor, resample: torch.Tensor | None = None) -> None:
        """Reset worlds in ``mask``: new command, standing pose at the commanded height, fresh buffers.

        ``resample`` (default ``mask``) selects the worlds that draw a new command; it must include ``mask``."""
        sim, n = self.sim, self.num_envs
        self.commands.resample(mask if resample is None else resample, snap=mask)  # reset worlds start at z_b*
        self.reference.reset(mask)
        self.upper_body.reset(mask)
        self.randomizer.reset(mask)
        height = self.commands.command[:, 3]
        qpos = sim.qpos0.expand(n, -1).clone()
        joints = self.default_pos.expand(n, -1).clone()
        joints[:, self.leg_ids] = self.leg_offset(height)
        qpos[:, self._qadr] = joints
        qpos[:, 2] = self._reset_base_height(height) + self.RESET_CLEARANCE  # soles on the floor (+ clearance)
        yaw = (2 * torch.rand(n, device=self.device, generator=self.gen) - 1) * torch.pi
        qpos[:, 3] = torch.cos(yaw / 2)
        qpos[:, 4:6] = 0
        qpos[:, 6] = torch.sin(yaw / 2)
        sim.reset_worlds(mask, qpos)
        m1 = mask.unsqueeze(1)
        for buf in (self.actions, self.last_actions, self.last_last_actions):
            buf.copy_(torch.where(m1, torch.zeros_like(buf), buf))
        self.joint_vel_prev.copy_(torch.where(m1, torch.zeros_like(self.joint_vel_prev), self.joint_vel_prev))
        self.root_vel_prev.copy_(torch.where(m1, torch.zeros_like(self.root_vel_prev), self.root_vel_prev))
        self.episode_length_buf.copy_(torch.where(mask, 0, self.episode_length_buf))
        self.action_delay.fill(mask, joints + self.randomizer.joint_pos_offset)
        self.proprio.fill(mask, self._proprio_now())
        self.history.copy_(torch.where(mask.view(-1, 1, 1), torch.zeros_like(self.history), self.history))

    # ------------------------------------------------------------------ extra API --------
    def set_upper_body_targets(self, q: torch.Tensor, envs: torch.Tensor | None = None) -> None:
        """External upper-body target interface (waist + arms, 15 joints; ``upper_body_curriculum.mode=external``)."""
        if self.cfg.upper_body_curriculum.mode != "external":
            raise RuntimeError("set_upper_body_targets needs upper_body_curriculum.mode='external'")
        self.upper_body.set_targets(q, envs)

    def set_command(self, command: torch.Tensor, envs: torch.Tensor | None = None,
                    mode: str | torch.Tensor | None = None) -> None:
        """Hold a command [vx, vy, wz, z_b*] for ``envs`` (all if None) instead of sampling; ``mode`` as in
        :meth:`CommandSampler.set` (``"walk"`` with a zero command steps in place under ``commands.step_in_place``)."""
        lo, hi = self.offsets.z_min, self.offsets.z_max
        if ((command[..., 3] < lo) | (command[..., 3] > hi)).any():
            raise ValueError(f"commanded base height outside the feasible range [{lo:.3f}, {hi:.3f}] m")
        self.commands.set(command, envs, mode)

    def reset(self) -> TensorDict:
        all_envs = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._reset(all_envs)
        self._obs = self._wrap(self._observations(self._proprio_now(), self._privileged_frame(fresh_reset=all_envs)))
        return self._obs

    def curriculum_tensors(self) -> list[torch.Tensor]:
        """Training-time state that data-parallel ranks average (in place) once per iteration: the curriculum ρ.
        (The randomization levels belong to each rank's own worlds.)"""
        return [self.upper_body.rho]

    def get_state_dict(self) -> dict:
        """Training state saved with checkpoints (the curriculum's ρ, the randomization level ℓ)."""
        return {"upper_body_curriculum": self.upper_body.state_dict(), "randomization": self.randomizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        ub = state.get("upper_body_curriculum", state.get("curriculum"))  # "curriculum": checkpoints of earlier versions
        if ub is not None:
            self.upper_body.load_state_dict(ub)
        if "randomization" in state:
            self.randomizer.load_state_dict(state["randomization"])

    def metadata(self) -> dict:
        """What a deployment loop needs, for the exported policy (``policy.json``; :mod:`lalo.env.metadata`)."""
        return env_metadata(self)


def _check_variant(cfg: EnvConfig, rewards: RewardManager) -> None:
    """Without a kinematic reference (§IV-B baseline) no reward term may read it (q_ref, the stance schedule,
    the swing heights): :data:`lalo.env.rewards.REFERENCE_TERMS` must be disabled."""
    if cfg.reference.enabled:
        return
    on = [t for t in rewards.active_terms if t in REFERENCE_TERMS]
    if on:
        raise EnvConfigError(f"reference.enabled=false but reward term(s) {on} read the kinematic reference; disable "
                             f"them (reward.terms.<name>.enabled=false) or enable the reference")


def _clone(tree: Any) -> Any:
    """Copies of a graph's static outputs (the next replay overwrites them)."""
    if isinstance(tree, torch.Tensor):
        return tree.clone()
    if isinstance(tree, dict):
        return {k: _clone(v) for k, v in tree.items()}
    if isinstance(tree, tuple):
        return tuple(_clone(v) for v in tree)
    return tree


def make_env(cfg: EnvConfig | Mapping[str, Any] | None = None, **overrides: Any) -> LaloEnv:
    """Build a :class:`LaloEnv` from an :class:`EnvConfig`, a (Hydra) mapping, or keyword overrides (``sim``
    overrides are merged into the mapping's ``sim``).

    >>> env = make_env(sim={"num_worlds": 4, "device": "cpu"})
    """
    if isinstance(cfg, EnvConfig):
        return LaloEnv(cfg)
    if cfg is not None and not isinstance(cfg, dict):
        from omegaconf import OmegaConf

        cfg = OmegaConf.to_container(cfg, resolve=True)  # type: ignore[assignment]
    merged = {**(cfg or {}), **overrides}
    sims = [(cfg or {}).get("sim"), overrides.get("sim")]
    sims = [dataclasses.asdict(x) if isinstance(x, SimConfig) else dict(x or {}) for x in sims]
    if any(sims):
        merged["sim"] = {**sims[0], **sims[1]}
    return LaloEnv(env_config_from_dict(merged))
