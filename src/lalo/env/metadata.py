"""The deployment contract of a LaloEnv: the ``metadata`` an exported policy carries in ``policy.json``
(:mod:`lalo.policy_json` checks it; the MuJoCo C loop and outside deployers read it)."""
from __future__ import annotations

import dataclasses
import json
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lalo.env.config import MODES

if TYPE_CHECKING:
    from lalo.env.env import LaloEnv


def env_metadata(env: LaloEnv) -> dict[str, Any]:
    """What a deployment loop needs to run a policy trained on ``env``: robot tables, PD convention, the q_off
    table, frame layouts, phase and command conventions, the trained latency range."""
    rob = env.robot
    z = np.linspace(env.offsets.z_min, env.offsets.z_max, 64)
    return {
        "robot": rob.name, "joint_names": list(rob.joint_names), "leg_joint_ids": rob.ids("legs").tolist(),
        "default_joint_pos": rob.default_pos.tolist(), "kp": rob.kp.tolist(), "kd": rob.kd.tolist(),
        "effort_limit": rob.effort_limit.tolist(), "policy_dt": env.dt, "physics_dt": env.sim.physics_dt,
        **rob.actuation_metadata(),  # the PD convention and the armature (robot.xml carries both)
        "action_scale": env.cfg.actions.scale, "action_clip": env.cfg.actions.clip, "offset": env.cfg.actions.offset,
        # the q_off the policy was trained with: IK(z) for "ik", the default leg pose at every z for "fixed"
        "offset_table": {"z": z.tolist(), "q_leg": env.leg_offset(torch.tensor(z, dtype=torch.float32, device=env.device)).expand(len(z), -1).cpu().tolist()},
        "observation_layout": [[f.name, f.size] for f in env.frames["policy"].fields],
        "frame_layouts": {k: v.to_json() for k, v in env.frames.items()},  # every group's columns by name
        "observation_scales": "none (raw SI units)",
        "joint_pos_obs": "q - default_joint_pos", "history_length": env.cfg.observations.history_length,
        "gait_cycle_time": env.cfg.reference.cycle_time, "height_range": [env.offsets.z_min, env.offsets.z_max],
        # the exact q_off(z) nodes ("ik" only): cubic Hermite between nodes with the given slopes dq/dz (float64)
        "offset_nodes": ({"z": env.offsets.z_nodes.tolist(), "q_leg": env.offsets.q_nodes.tolist(),
                          "dq_dz": env.offsets.dq_nodes.tolist(), "interpolation": "cubic_hermite"}
                         if env.cfg.actions.offset == "ik" else None),
        "phase": {"formula": "phi = frac(k * policy_dt / gait_cycle_time + phi0), k = policy ticks since reset",
                  "features": ["sin(2 pi phi)", "cos(2 pi phi)"], "advances_while_standing": True,
                  # "zero": the features are (0, 0) in the stand and squat modes; a zero walk command steps in place
                  "in_stand_modes": "zero" if env.cfg.commands.step_in_place else "clock",
                  "phi0": "uniform [0, 1) per episode in training; any value at deployment"},
        "command": {"order": ["vx", "vy", "wz", "z_b"], "units": ["m/s", "m/s", "rad/s", "m"],
                    "modes": (list(MODES) if env.cfg.commands.step_in_place
                              else "a zero velocity command stands"),
                    "frame": "base (pelvis) frame; z_b = pelvis height above the lower sole",
                    # trained with z_b slewing to new heights at this rate (m/s); null = steps
                    "height_rate": env.cfg.commands.height_rate,
                    # the command distribution it was trained on (lalo-eval of an export samples from it)
                    "training_distribution": json.loads(json.dumps(dataclasses.asdict(env.cfg.commands)))},
        "imu": {"frame": "pelvis", "orientation_sensor": "imu_quat", "gyro_sensor": "imu_gyro",
                "projected_gravity": "R_pelvis^T (0, 0, -1)"},
        "last_actions": "the previous policy outputs after clipping to +-action_clip (not scaled)",
        "history_init": "frames before the first tick are zeros",
        "upper_body": "waist and arm targets come from the manipulation controller; default pose when idle",
        "trained_latency_ms": {"action": list(env.randomizer.cfg.action_latency.range),
                               "observation": list(env.randomizer.cfg.obs_latency.range)},
    }
