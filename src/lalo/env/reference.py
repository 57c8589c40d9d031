"""Kinematics-based locomotion reference of §III-B (used only by the reward terms).

Per world, from the command c_t = [v_x*, v_y*, ω_z*, z_b*] and the gait phase, the reference
gives foot-end trajectories in the pelvis frame and the joint reference q_leg^ref obtained from
them by the analytic leg IK (:class:`lalo.kinematics.leg_ik.LegKinematics`). It is *not*
tracked by the controller; rewards compare against ``q_ref``, ``stance_mask`` and
``foot_height_ref``.

Phase (paper Eq. φ_t = t Δt / T_c + φ_0): φ0 ~ U[0, 1) per world, resampled on reset;
observed as (sin 2πφ, cos 2πφ).

Stance (humanoid-gym rule): left foot in stance when sin 2πφ >= 0, right when sin 2πφ < 0,
both when |sin 2πφ| < ``double_support`` (0 disables the band) or when the world stands still
(``standing`` mask, or |v_x*|, |v_y*|, |ω_z*| <= ``stand_threshold``). Equivalently, with
φ_b = asin(band) / 2π, each foot is in stance for a fraction β = 1/2 + 2φ_b of the cycle
and swings for 1 - β; the left swing window is φ ∈ [1/2 + φ_b, 1 - φ_b), the right one
φ ∈ [φ_b, 1/2 - φ_b). τ ∈ [0, 1] is the normalised swing time.

Swing height (paper Eq. z_sw^ref(τ) = a0 + a1 τ + a2 τ² + a3 τ³, zero position and velocity
at lift-off and touch-down, peak = clearance): a *single* cubic with those four boundary
conditions is identically zero, so -- the evident intent -- two cubic segments are used,
h(τ) = H·S(2τ) on [0, 1/2] and H·S(2 - 2τ) on [1/2, 1], S(x) = 3x² - 2x³ (smoothstep):
C¹, zero value and slope at τ = 0 and 1, peak H at τ = 1/2 with zero slope. Stance feet stay
on the ground (h = 0) and the pelvis is at the commanded height z_b*, so the reference sole
height in the pelvis frame is h - z_b*. H = clearance, reduced at low heights so that the
swing sole stays ``min_leg_height`` below the pelvis (the leg cannot fold further: the knee
limit gives 0.48 m).

Foot xy (pelvis frame) from (v_x*, v_y*, ω_z*): nominal r0 = (0, ±foot_y) (under the hips).
A stance foot moves relative to the pelvis at -(v + ω × r0) (ω × r evaluated at the nominal
r0, which keeps the motion linear), i.e. by D = (v + ω × r0)·β·T_c over the stance: from
r0 + D/2 at touch-down to r0 - D/2 at lift-off -- without the double-support band D/2 =
v·T_c/4, the symmetric "-v·T/4 .. +v·T/4" footstep about the hip. The swing foot goes from
r0 - D/2 back to r0 + D/2 along a cubic Hermite curve whose end velocities equal the stance
velocity, so the sole has zero world velocity at lift-off and touch-down (no slip, soft
contact). Hip yaw is 0; the feet do not rotate relative to the pelvis -- unless
``turn_with_hip_yaw`` (ours): then a stance sole keeps its heading in the world while the pelvis turns
at ω_z*, i.e. its yaw relative to the pelvis goes from +ω_z* β T_c / 2 at touch-down to -ω_z* β T_c / 2
at lift-off, and the swing brings it back along the same profile as its position (a turn in place at
0.6 rad/s: ±0.10 rad). The hip-yaw joint that gives the flat sole that heading is
ψ / (cos q_hip_roll cos q_hip_pitch) (the yaw axis lies along the thigh), which the leg IK then solves
with: first order, so the stance sole's heading rate is −ω_z* within ~8 % at the walking heights
(0.80-0.93 m) and up to ~50 % off at 0.60 m with fast walking (there the reference only guides the reward).

Everything is batched torch on the reference's device: no Python loops over worlds and no
host syncs in :meth:`GaitReference.reset`, :meth:`advance`, :meth:`compute`, :meth:`update`.
"""
from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

from lalo.kinematics.leg_ik import LegKinematics

if TYPE_CHECKING:  # pragma: no cover
    from lalo.robot import Robot

__all__ = ["GaitReference", "GaitReferenceConfig", "GaitReferenceOutput", "swing_height", "swing_xy_profile"]


@dataclasses.dataclass
class GaitReferenceConfig:
    cycle_time: float = 0.64
    """Gait cycle T_c (s)."""
    clearance: float = 0.08
    """Peak swing clearance H of the sole above the ground (m)."""
    double_support: float = 0.1
    """Both feet in stance where |sin 2πφ| < this (humanoid-gym); 0 disables the band."""
    dt: float = 0.01
    """Policy step Δt (s)."""
    randomize_phase: bool = True
    """Random φ0 ~ U[0, 1) per world on reset (False: φ0 = 0)."""
    foot_y: float | None = None
    """Nominal lateral sole position |y| (m); None: under the hip-pitch axes (0.150)."""
    min_leg_height: float | None = 0.50
    """Lower the swing peak so that z_b* - h >= this (m); None: never."""
    stand_threshold: float = 1e-3
    """A world stands still when |v_x*|, |v_y*|, |ω_z*| are all <= this (with ``stand_when_still``)."""
    stand_when_still: bool = True
    """True: a zero velocity command stands; False: only the ``standing`` mask stands (a zero walk command steps
    in place, ``commands.step_in_place``)."""
    height_range: tuple[float, float] | None = (0.55, 0.97)
    """Commanded heights are clamped to this range (that of the offset table); None: no clamp."""
    turn_with_hip_yaw: bool = False
    """Ours: the soles turn with the commanded yaw rate (hip yaw, see the module docstring); False: hip yaw 0,
    as §III-B's foot-end trajectories (position only)."""

    def __post_init__(self):
        if self.cycle_time <= 0 or self.dt <= 0:
            raise ValueError("cycle_time and dt must be > 0")
        if not 0.0 <= self.double_support < 1.0:
            raise ValueError("double_support must be in [0, 1)")
        if self.clearance < 0:
            raise ValueError("clearance must be >= 0")


class GaitReferenceOutput(NamedTuple):
    phase: Tensor  # [N] φ in [0, 1)
    phase_obs: Tensor  # [N, 2] (sin 2πφ, cos 2πφ)
    stance_mask: Tensor  # [N, 2] bool (left, right)
    swing_progress: Tensor  # [N, 2] τ in [0, 1] (0 for stance feet)
    foot_height_ref: Tensor  # [N, 2] h_ref: reference sole height above the ground (m)
    foot_pos_ref: Tensor  # [N, 2, 3] reference sole positions in the pelvis frame (m)
    q_ref: Tensor  # [N, 12] q_leg^ref (absolute; equals q_off(z*) when standing)
    reachable: Tensor  # [N, 2] bool: the IK reached the reference sole exactly
    standing: Tensor  # [N] bool


def swing_height(tau: Tensor, clearance: Tensor | float) -> Tensor:
    """Two-segment cubic swing height: H·S(2τ) on [0, ½], H·S(2 - 2τ) on [½, 1], S = 3x² - 2x³.

    h(0) = h(1) = 0, h'(0) = h'(1) = 0, h(½) = H, h'(½) = 0; τ is clamped to [0, 1]."""
    tau = tau.clamp(0.0, 1.0)
    x = 1.0 - (2.0 * tau - 1.0).abs()  # 2τ on [0, ½], 2 - 2τ on [½, 1]
    return clearance * x * x * (3.0 - 2.0 * x)


def swing_xy_profile(tau: Tensor, end_slope: float) -> Tensor:
    """Cubic Hermite s(τ): s(0) = 0, s(1) = 1, s'(0) = s'(1) = ``end_slope``."""
    t = tau.clamp(0.0, 1.0)
    t2, t3 = t * t, t * t * t
    return (3 * t2 - 2 * t3) + end_slope * (2 * t3 - 3 * t2 + t)


class GaitReference:
    """Batched gait phase, foot-end trajectories and q_ref for ``num_envs`` worlds (§III-B)."""

    def __init__(
        self,
        num_envs: int,
        cfg: GaitReferenceConfig | None = None,
        robot: Robot | None = None,
        legs: LegKinematics | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ):
        self.cfg = cfg or GaitReferenceConfig()
        self.legs = legs or LegKinematics(robot=robot)
        self.num_envs = int(num_envs)
        self.device, self.dtype = torch.device(device), dtype
        self.generator = generator
        c = self.cfg
        self.foot_y = float(self.legs.geom.foot_y if c.foot_y is None else c.foot_y)
        # the yaw pass of turn_with_hip_yaw: 4 fixed-point iterations meet the IK's float64 tolerance at |ω| <= 0.8
        # and 0.6-0.93 m (2 leave the soles within 1e-7 m but flag some unreachable; 8: the default)
        self._turn_legs = LegKinematics(self.legs.geom, yaw_iters=4) if c.turn_with_hip_yaw else None
        self.phase_band = math.asin(c.double_support) / (2 * math.pi)  # φ_b
        self.stance_fraction = 0.5 + 2 * self.phase_band  # β
        self._steps = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self._phase0 = torch.zeros(self.num_envs, dtype=dtype, device=self.device)
        self._shift = torch.tensor([0.0, 0.5], dtype=dtype, device=self.device)  # left, right
        self._side = torch.tensor([1.0, -1.0], dtype=dtype, device=self.device)
        self.reset()

    # -- phase -------------------------------------------------------------------------------
    def _mask(self, mask: Tensor | None) -> Tensor:
        if mask is None:
            return torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        mask = torch.as_tensor(mask, device=self.device)
        if mask.dtype != torch.bool:  # world indices
            mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device).index_fill_(0, mask.long(), True)
        return mask

    def reset(self, mask: Tensor | None = None) -> None:
        """Restart the phase of the worlds in ``mask`` (bool [N] or indices; None = all):
        t = 0 and a new random φ0 (drawn for all worlds and selected, so no host sync)."""
        m = self._mask(mask)
        if self.cfg.randomize_phase:
            new = torch.rand(self.num_envs, generator=self.generator, device=self.device, dtype=self.dtype)
        else:
            new = torch.zeros(self.num_envs, device=self.device, dtype=self.dtype)
        self._phase0.copy_(torch.where(m, new, self._phase0))  # in place: CUDA-graph friendly
        self._steps.masked_fill_(m, 0)

    def advance(self, steps: int | Tensor = 1) -> None:
        """t <- t + steps (policy steps; int or LongTensor [N])."""
        self._steps.add_(steps)

    @property
    def phase(self) -> Tensor:
        """φ = frac(t Δt / T_c + φ0), [N]."""
        p = self._steps.double() * (self.cfg.dt / self.cfg.cycle_time) + self._phase0.double()  # exact for long runs
        return torch.remainder(p, 1.0).to(self.dtype)

    @property
    def phase0(self) -> Tensor:
        return self._phase0

    @property
    def steps(self) -> Tensor:
        return self._steps

    # -- reference ---------------------------------------------------------------------------
    def update(
        self, command: Tensor, dt_steps: int | Tensor = 1, standing: Tensor | None = None
    ) -> GaitReferenceOutput:
        """Advance the phase by ``dt_steps`` policy steps, then :meth:`compute`."""
        self.advance(dt_steps)
        return self.compute(command, standing)

    def compute(
        self, command: Tensor, standing: Tensor | None = None, phase: Tensor | None = None
    ) -> GaitReferenceOutput:
        """Reference for ``command [N, 4]`` = [v_x*, v_y*, ω_z*, z_b*] at the current phase
        (or ``phase [N]``); ``standing [N]`` bool forces the stand-still reference."""
        c = self.cfg
        cmd = command.to(device=self.device, dtype=self.dtype)
        phi = self.phase if phase is None else phase.to(device=self.device, dtype=self.dtype)
        two_pi_phi = 2 * math.pi * phi
        phase_obs = torch.stack([torch.sin(two_pi_phi), torch.cos(two_pi_phi)], -1)

        still = (cmd[:, :3].abs() <= c.stand_threshold).all(-1)
        if not c.stand_when_still:
            still = torch.zeros_like(still)
        standing = still if standing is None else (still | standing.to(device=self.device, dtype=torch.bool))

        # per-foot cycle coordinate ψ in [0, 1): stance on [0, β), swing on [β, 1)
        beta = self.stance_fraction
        psi = torch.remainder(phi.unsqueeze(-1) - self._shift + self.phase_band, 1.0)  # [N, 2]
        stance = (psi < beta) | standing.unsqueeze(-1)
        sigma = (psi / beta).clamp(0.0, 1.0)  # stance progress
        tau = torch.where(stance, torch.zeros_like(psi), ((psi - beta) / (1.0 - beta)).clamp(0.0, 1.0))

        # heights
        z = cmd[:, 3]
        if c.height_range is not None:
            z = z.clamp(*c.height_range)
        peak = torch.full_like(z, c.clearance)
        if c.min_leg_height is not None:
            peak = torch.minimum(peak, (z - c.min_leg_height).clamp_min(0.0))
        h = torch.where(stance, torch.zeros_like(psi), swing_height(tau, peak.unsqueeze(-1)))

        # planar foot motion: D = (v + ω × r0) β T_c, zero when standing
        r0y = self.foot_y * self._side  # [2]
        vx, vy, wz = cmd[:, 0:1], cmd[:, 1:2], cmd[:, 2:3]
        moving = (~standing).to(self.dtype).unsqueeze(-1)
        span = beta * c.cycle_time
        dx = (vx - wz * r0y) * span * moving  # [N, 2]
        dy = vy * span * moving + torch.zeros_like(dx)
        slope = -(1.0 - beta) / beta  # swing end velocity = stance velocity (in τ units)
        frac = torch.where(stance, 0.5 - sigma, swing_xy_profile(tau, slope) - 0.5)  # position along D
        x = frac * dx
        y = r0y + frac * dy
        foot_pos = torch.stack([x, y, h - z.unsqueeze(-1)], -1)  # [N, 2, 3]

        q_ref, reachable = self.legs.ik(foot_pos)
        if c.turn_with_hip_yaw:
            sole_yaw = frac * (wz * span * moving)  # [N, 2]: heading of the sole relative to the pelvis
            q6 = q_ref.unflatten(-1, (2, 6))
            hip_yaw = sole_yaw / (torch.cos(q6[..., 0]) * torch.cos(q6[..., 1]))
            q_ref, reachable = self._turn_legs.ik(foot_pos, hip_yaw=hip_yaw)  # type: ignore[union-attr]
        return GaitReferenceOutput(
            phase=phi, phase_obs=phase_obs, stance_mask=stance, swing_progress=tau, foot_height_ref=h,
            foot_pos_ref=foot_pos, q_ref=q_ref, reachable=reachable, standing=standing,
        )
