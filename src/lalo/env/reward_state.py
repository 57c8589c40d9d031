"""The per-step state every reward term reads.

The env fills one :class:`RewardState` per policy step (after the decimation loop, before
terminated worlds are reset) and hands it to :class:`lalo.env.rewards.RewardManager`.
Every tensor is batched over the N worlds (except the per-robot constants: limits and index
maps) and lives on one device. Terms only read the state; they never write into it.

Frames: "base" = the pelvis (root) body frame; "world" = the simulator's inertial frame
(z up, gravity along -z). Units: SI (m, s, rad, N, N·m).

Joint order is the contract's 27-joint actuator order (docs/dev/contracts.md): the 12 leg
joints are indices 0..11, so ``leg_ids`` is ``arange(12)`` for Tiangong 2.0 Pro; it is kept
explicit so that no term hard-codes the layout.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

NUM_JOINTS = 27
NUM_LEG_JOINTS = 12
NUM_FEET = 2


@dataclass
class RewardState:
    """Batched quantities for the reward terms of Table II (N worlds, 27 joints, 2 feet).

    Feet are ordered (left, right) everywhere.
    """

    # --- time -----------------------------------------------------------------------------
    dt: float
    """Policy step [s] (0.01 = 5 physics steps of 0.002 s). Used by ``joint_acc``."""

    # --- command and base -----------------------------------------------------------------
    command: Tensor
    """[N, 4] ``[vx*, vy*, wz*, z_b*]``: commanded planar velocity (base/heading frame, m/s),
    yaw rate (rad/s), and base height relative to the supporting feet (m, compared with
    ``base_height``)."""
    base_lin_vel: Tensor
    """[N, 3] true base linear velocity, base frame (m/s)."""
    base_ang_vel: Tensor
    """[N, 3] true base angular velocity, base frame (rad/s)."""
    projected_gravity: Tensor
    """[N, 3] unit gravity vector expressed in the base frame ((0, 0, -1) when upright)."""
    base_height: Tensor
    """[N] pelvis height relative to the supporting feet, h_b,rel (m)."""
    root_vel_delta: Tensor
    """[N, 3] world root linear velocity now minus at the previous policy step (m/s; not
    divided by dt). Zero on the first step after a reset."""

    # --- joints (27, actuator order) -------------------------------------------------------
    joint_pos: Tensor
    """[N, 27] joint positions (rad)."""
    joint_vel: Tensor
    """[N, 27] joint velocities (rad/s)."""
    joint_vel_prev: Tensor
    """[N, 27] joint velocities at the previous policy step (rad/s); equal to ``joint_vel``
    on the first step after a reset."""
    joint_torque: Tensor
    """[N, 27] applied joint torques (N·m), as actuated at the last physics step."""
    joint_pos_limits: Tensor
    """[27, 2] hard position limits ``[min, max]`` (rad)."""
    joint_vel_limits: Tensor
    """[27] velocity limits (rad/s, > 0)."""
    joint_torque_limits: Tensor
    """[27] torque limits (N·m, > 0)."""
    leg_ids: Tensor
    """LongTensor[12] indices of the 12 leg joints in the 27 (the action order)."""
    hip_ids: Tensor
    """LongTensor[4] indices of the hip roll and hip yaw joints of both legs *within the
    12-leg vector* (positions in ``leg_ids``; equal to their 27-indices since legs are
    0..11): (0, 2, 6, 8) for Tiangong 2.0 Pro."""

    # --- leg poses (12, action order) ------------------------------------------------------
    leg_nominal: Tensor
    """[N, 12] q^0: the offset the residual actions are added to (rad): q_off(z_b*) = IK(z_b*)
    with ``actions.offset=ik``, the default pose with ``fixed`` (§IV-B)."""
    leg_stand: Tensor
    """[N, 12] stand pose of the stand-still row (rad). The env passes ``leg_nominal`` (so a
    fixed-offset variant never sees IK(z_b*)); kept separate so the row can use another pose."""
    leg_ref: Tensor
    """[N, 12] kinematic reference q_ref (absolute joint positions, offset included) (rad)."""

    # --- feet (left, right) ---------------------------------------------------------------
    stance_mask: Tensor
    """[N, 2] bool reference stance s_f (True = the reference foot is on the ground)."""
    foot_force: Tensor
    """[N, 2, 3] net contact force on each foot, world frame (N); z > 0 pushes up."""
    foot_vel: Tensor
    """[N, 2, 3] linear velocity of each foot (sole), world frame (m/s)."""
    foot_height: Tensor
    """[N, 2] sole height above the ground under it (m)."""
    foot_height_ref: Tensor
    """[N, 2] reference sole height from the swing trajectory (m)."""

    # --- actions (12, normalised policy outputs) ------------------------------------------
    actions: Tensor
    """[N, 12] actions a_t (as output by the policy, before scaling/clipping to targets)."""
    last_actions: Tensor
    """[N, 12] a_{t-1}; zero after a reset."""
    last_last_actions: Tensor
    """[N, 12] a_{t-2}; zero after a reset."""

    # --- misc -----------------------------------------------------------------------------
    undesired_contacts: Tensor
    """[N] number of bodies other than the feet touching anything (float or int)."""
    stand_still: Tensor
    """[N] bool: the command asks for zero planar velocity and yaw rate (stand-still mode;
    also squat mode, whose velocity is zero); gates the ``stand_still`` row."""

    # ---------------------------------------------------------------------------------------
    @property
    def num_envs(self) -> int:
        return self.base_lin_vel.shape[0]

    @property
    def device(self) -> torch.device:
        return self.base_lin_vel.device

    def check(self) -> None:
        """Check shapes, dtypes and devices (no value is read, so no host sync).

        Raises ``ValueError`` naming the first bad field. Meant for env tests and debugging,
        not for every step.
        """
        n = self.num_envs
        expected: dict[str, tuple[int, ...]] = {
            "command": (n, 4),
            "base_lin_vel": (n, 3),
            "base_ang_vel": (n, 3),
            "projected_gravity": (n, 3),
            "base_height": (n,),
            "root_vel_delta": (n, 3),
            "joint_pos": (n, NUM_JOINTS),
            "joint_vel": (n, NUM_JOINTS),
            "joint_vel_prev": (n, NUM_JOINTS),
            "joint_torque": (n, NUM_JOINTS),
            "joint_pos_limits": (NUM_JOINTS, 2),
            "joint_vel_limits": (NUM_JOINTS,),
            "joint_torque_limits": (NUM_JOINTS,),
            "leg_ids": (NUM_LEG_JOINTS,),
            "hip_ids": (4,),
            "leg_nominal": (n, NUM_LEG_JOINTS),
            "leg_stand": (n, NUM_LEG_JOINTS),
            "leg_ref": (n, NUM_LEG_JOINTS),
            "stance_mask": (n, NUM_FEET),
            "foot_force": (n, NUM_FEET, 3),
            "foot_vel": (n, NUM_FEET, 3),
            "foot_height": (n, NUM_FEET),
            "foot_height_ref": (n, NUM_FEET),
            "actions": (n, NUM_LEG_JOINTS),
            "last_actions": (n, NUM_LEG_JOINTS),
            "last_last_actions": (n, NUM_LEG_JOINTS),
            "undesired_contacts": (n,),
            "stand_still": (n,),
        }
        if not isinstance(self.dt, (int, float)) or isinstance(self.dt, bool) or self.dt <= 0:
            raise ValueError(f"RewardState.dt must be a positive float, got {self.dt!r}")
        for f in fields(self):
            if f.name == "dt":
                continue
            t = getattr(self, f.name)
            if not isinstance(t, Tensor):
                raise ValueError(f"RewardState.{f.name} must be a torch.Tensor, got {type(t)}")
            if tuple(t.shape) != expected[f.name]:
                raise ValueError(
                    f"RewardState.{f.name} has shape {tuple(t.shape)}, expected {expected[f.name]}"
                )
            if t.device != self.device:
                raise ValueError(f"RewardState.{f.name} is on {t.device}, expected {self.device}")
        for name in ("leg_ids", "hip_ids"):
            if getattr(self, name).dtype != torch.long:
                raise ValueError(f"RewardState.{name} must be a LongTensor")
        for name in ("stance_mask", "stand_still"):
            if getattr(self, name).dtype != torch.bool:
                raise ValueError(f"RewardState.{name} must be a bool tensor")

    # ---------------------------------------------------------------------------------------
    @classmethod
    def random(
        cls,
        num_envs: int,
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> RewardState:
        """A plausible random state (walking Tiangong-like robot), for tests and benchmarks.

        Values are drawn on the generator's device (CPU when ``generator`` is None) and then
        moved to ``device``, so a CPU generator gives the same state on every device.
        """
        g = generator
        gdev = g.device if g is not None else torch.device("cpu")
        n = num_envs

        def u(*shape: int, lo: float = -1.0, hi: float = 1.0) -> Tensor:
            return torch.rand(*shape, generator=g, device=gdev, dtype=dtype) * (hi - lo) + lo

        def nrm(*shape: int, std: float = 1.0) -> Tensor:
            return torch.randn(*shape, generator=g, device=gdev, dtype=dtype) * std

        leg_stand_one = torch.tensor(
            [0.0, -0.5, 0.0, 1.0, -0.5, 0.0] * 2, dtype=dtype, device=gdev
        )
        leg_nominal = leg_stand_one.expand(n, -1).clone()
        joint_pos = torch.zeros(n, NUM_JOINTS, dtype=dtype, device=gdev)
        joint_pos[:, :NUM_LEG_JOINTS] = leg_nominal + nrm(n, NUM_LEG_JOINTS, std=0.1)
        joint_pos[:, NUM_LEG_JOINTS:] = nrm(n, NUM_JOINTS - NUM_LEG_JOINTS, std=0.3)
        joint_vel = nrm(n, NUM_JOINTS, std=2.0)
        lims = torch.tensor([[-0.785, 0.785], [-2.793, 2.094], [-1.047, 1.047],
                             [0.0, 2.391], [-1.222, 0.524], [-0.436, 0.436]] * 2
                            + [[-2.967, 2.967]] * (NUM_JOINTS - NUM_LEG_JOINTS),
                            dtype=dtype, device=gdev)
        gravity = torch.stack([nrm(n, std=0.05), nrm(n, std=0.05), -torch.ones(n, dtype=dtype,
                                                                                 device=gdev)], -1)
        gravity = gravity / gravity.norm(dim=-1, keepdim=True)
        stance = torch.rand(n, NUM_FEET, generator=g, device=gdev) < 0.6
        fz = torch.where(stance, u(n, NUM_FEET, lo=100.0, hi=700.0), u(n, NUM_FEET, lo=0.0, hi=3.0))
        foot_force = torch.stack([nrm(n, NUM_FEET, std=30.0), nrm(n, NUM_FEET, std=30.0), fz], -1)
        actions = nrm(n, NUM_LEG_JOINTS, std=0.3)
        stand_still = torch.rand(n, generator=g, device=gdev) < 0.1
        command = torch.stack([u(n, lo=-0.8, hi=1.2), u(n, lo=-0.4, hi=0.4),
                               u(n, lo=-0.8, hi=0.8), u(n, lo=0.6, hi=0.9)], -1)
        command[:, :3] *= (~stand_still).unsqueeze(-1).to(dtype)
        state = cls(
            dt=0.01,
            command=command,
            base_lin_vel=nrm(n, 3, std=0.5),
            base_ang_vel=nrm(n, 3, std=0.5),
            projected_gravity=gravity,
            base_height=u(n, lo=0.6, hi=0.9),
            root_vel_delta=nrm(n, 3, std=0.1),
            joint_pos=joint_pos,
            joint_vel=joint_vel,
            joint_vel_prev=joint_vel + nrm(n, NUM_JOINTS, std=0.2),
            joint_torque=nrm(n, NUM_JOINTS, std=40.0),
            joint_pos_limits=lims,
            joint_vel_limits=torch.full((NUM_JOINTS,), 12.0, dtype=dtype, device=gdev),
            joint_torque_limits=torch.full((NUM_JOINTS,), 150.0, dtype=dtype, device=gdev),
            leg_ids=torch.arange(NUM_LEG_JOINTS, device=gdev),
            hip_ids=torch.tensor([0, 2, 6, 8], device=gdev),
            leg_nominal=leg_nominal,
            leg_stand=leg_nominal.clone(),
            leg_ref=leg_nominal + nrm(n, NUM_LEG_JOINTS, std=0.1),
            stance_mask=stance,
            foot_force=foot_force,
            foot_vel=nrm(n, NUM_FEET, 3, std=0.3),
            foot_height=u(n, NUM_FEET, lo=0.0, hi=0.1),
            foot_height_ref=u(n, NUM_FEET, lo=0.0, hi=0.1),
            actions=actions,
            last_actions=actions + nrm(n, NUM_LEG_JOINTS, std=0.05),
            last_last_actions=actions + nrm(n, NUM_LEG_JOINTS, std=0.1),
            undesired_contacts=(torch.rand(n, generator=g, device=gdev) < 0.05).to(dtype),
            stand_still=stand_still,
        )
        return state.to(device)

    def to(self, device: torch.device | str) -> RewardState:
        """A new state with every tensor on ``device`` (tensors already there are shared)."""
        device = torch.device(device)
        kwargs = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kwargs[f.name] = v.to(device) if isinstance(v, Tensor) else v
        return type(self)(**kwargs)
