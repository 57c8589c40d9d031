"""Passive standing check: the robot under PD at q_off(z) (§III-B) for a few seconds.

Runs in MuJoCo C (``engine="mujoco"``) or MuJoCo Warp (``engine="warp"``, any Warp device).
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import torch

from lalo.kinematics.offset import HeightOffsetTable
from lalo.robot import Robot


@dataclasses.dataclass
class StandResult:
    height_cmd: float
    height_final: float
    height_max_err: float   # max |pelvis height - z| over the last 4 s
    tilt_max_deg: float     # max base tilt over the run
    upright: bool

    @property
    def ok(self) -> bool:
        return self.upright and self.height_max_err < 0.02


def _initial_qpos(robot: Robot, model: mujoco.MjModel, table: HeightOffsetTable, z: float) -> tuple[np.ndarray, np.ndarray]:
    q = robot.default_pos.copy()
    q[robot.ids("legs")] = table(torch.tensor([z], dtype=torch.float64)).numpy()[0]
    qpos = model.qpos0.copy()
    qpos[robot.qpos_adr(model)] = q
    qpos[2] = z + 0.002
    return qpos, q


def stand(robot: Robot, heights: list[float], duration: float = 5.0, engine: str = "mujoco", device: str = "cpu") -> list[StandResult]:
    """Hold the PD targets at q_off(z) for ``duration`` seconds at each height in ``heights``."""
    table = HeightOffsetTable.for_robot(robot)
    model = robot.compile("flat")
    steps = int(round(duration / model.opt.timestep))
    settle = int(round(1.0 / model.opt.timestep))
    if engine == "mujoco":
        out = []
        for z in heights:
            data = mujoco.MjData(model)
            data.qpos[:], data.ctrl[:] = _initial_qpos(robot, model, table, z)
            mujoco.mj_forward(model, data)
            hs, tilts = [], []
            for i in range(steps):
                mujoco.mj_step(model, data)
                if i >= settle:
                    hs.append(data.qpos[2] - min(data.site(s).xpos[2] for s in robot.foot_sites))
                w = data.qpos[3:7]
                tilts.append(np.degrees(2 * np.arcsin(min(1.0, np.hypot(w[1], w[2])))))
            hs = np.asarray(hs)
            out.append(StandResult(z, float(hs[-1]), float(np.abs(hs - z).max()), float(max(tilts)), bool(max(tilts) < 20)))
        return out
    if engine == "warp":
        from lalo.sim import SimConfig, Simulator

        sim = Simulator(model, SimConfig(num_worlds=len(heights), device=device, decimation=5))
        init = [_initial_qpos(robot, model, table, z) for z in heights]
        qpos = torch.tensor(np.stack([p for p, _ in init]), dtype=torch.float32, device=sim.device)
        ctrl = torch.tensor(np.stack([c for _, c in init]), dtype=torch.float32, device=sim.device)
        sim.reset_worlds(torch.ones(len(heights), dtype=torch.bool, device=sim.device), qpos)
        sim.ctrl_substeps.copy_(ctrl.unsqueeze(0).expand_as(sim.ctrl_substeps))
        foot = [sim.sensor(f"{s}_pos") for s in ("left_foot", "right_foot")]
        errs = torch.zeros(len(heights), device=sim.device)
        tilt = torch.zeros(len(heights), device=sim.device)
        z = torch.tensor(heights, device=sim.device)
        for i in range(steps // sim.decimation):
            sim.step()
            h = sim.qpos[:, 2] - torch.minimum(sim.sensor("left_foot_pos")[:, 2], sim.sensor("right_foot_pos")[:, 2])
            if i * sim.decimation >= settle:
                errs = torch.maximum(errs, (h - z).abs())
            tilt = torch.maximum(tilt, torch.rad2deg(2 * torch.asin(sim.qpos[:, 4:6].norm(dim=1).clamp(max=1))))
        del foot
        return [StandResult(float(z[i]), float(h[i]), float(errs[i]), float(tilt[i]), bool(tilt[i] < 20)) for i in range(len(heights))]
    raise ValueError(f"engine must be 'mujoco' or 'warp', got {engine!r}")
