"""The controller side of the sim-to-sim gate: everything a deployer builds from ``policy.json``.

:class:`DeploymentSpec` reads and checks the metadata of an export directory (through
:func:`lalo.policy_json.check_policy_json`) and derives the joint targets, the gait phase and the policy frame
from it; :class:`ObservationBuilder` keeps the frame history the exported policy reads. Nothing here imports
lalo's environment code, so a gap in the metadata shows up as an error or a mismatch, not as a silently shared
default (:mod:`lalo.eval.sim2sim` runs it against the MuJoCo C plant).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from lalo.frames import POLICY_LAYOUT, policy_layout
from lalo.policy_json import DEPLOYMENT_KEYS, MetadataError, check_policy_json

__all__ = ["DeploymentSpec", "KNOWN_BLOCKS", "MetadataError", "ObservationBuilder", "REQUIRED_KEYS",
           "quat_rotate_inverse"]

# Entries of the policy frame the controller knows how to fill (names of metadata["observation_layout"]).
KNOWN_BLOCKS = POLICY_LAYOUT.names
REQUIRED_KEYS = DEPLOYMENT_KEYS  # every key of policy.json (lalo.policy_json): none missing, none unknown


# ---------------------------------------------------------------------------------------------------
# small math helpers (numpy, batched)
# ---------------------------------------------------------------------------------------------------
def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate world vectors ``v`` [..., 3] into the frame of unit quaternions ``q`` [..., 4] (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(xyz, v)
    return v - w * t + np.cross(xyz, t)


def _not_a_knot_second_derivatives(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Second derivatives M [n, ...] of the not-a-knot cubic spline through (x, y [n, ...])."""
    n = len(x)
    h = np.diff(x)
    a = np.zeros((n, n))
    r = np.zeros((n,) + y.shape[1:])
    if n < 4:  # too few nodes for not-a-knot: natural spline
        a[0, 0] = a[-1, -1] = 1.0
    else:
        # third derivative continuous across x[1] and x[n-2]
        a[0, :3] = [h[1], -(h[0] + h[1]), h[0]]
        a[-1, -3:] = [h[-1], -(h[-2] + h[-1]), h[-2]]
    for i in range(1, n - 1):
        a[i, i - 1: i + 2] = [h[i - 1], 2.0 * (h[i - 1] + h[i]), h[i]]
        r[i] = 6.0 * ((y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1])
    return np.linalg.solve(a, r.reshape(n, -1)).reshape(r.shape)


# ---------------------------------------------------------------------------------------------------
# controller side: everything from policy.json
# ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DeploymentSpec:
    """The deployment contract of an exported policy, parsed and checked from ``policy.json`` alone.

    Arrays are in the metadata's joint order (``joint_names``). ``derived`` records, per item, how it
    was obtained where the metadata does not state it explicitly (the "metadata gaps").
    """

    robot: str
    joint_names: tuple[str, ...]
    leg_ids: np.ndarray
    other_ids: np.ndarray
    default_pos: np.ndarray
    kp: np.ndarray | None
    kd: np.ndarray | None
    policy_dt: float
    physics_dt: float
    decimation: int
    action_scale: float
    action_clip: float
    offset_mode: str
    offset_z: np.ndarray
    offset_q: np.ndarray
    layout: tuple[tuple[str, int], ...]
    frame_dim: int
    history_length: int
    num_actions: int
    cycle_time: float
    height_range: tuple[float, float]
    derived: dict[str, str]
    height_rate: float | None = None  # z_b* slews to a new commanded height at this rate (m/s); None = steps
    stand_phase: str = "clock"  # phase features while standing: "clock" runs on, "zero" = (0, 0) (policy.json phase.in_stand_modes)
    armature: np.ndarray | None = None  # joint armature (kg m^2) the policy was trained with (policy.json "armature")
    _offset_m: np.ndarray = dataclasses.field(repr=False, default=None)  # spline second derivatives

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def input_dim(self) -> int:
        return self.frame_dim * self.history_length

    def slices(self) -> dict[str, slice]:
        """Frame layout by name: ``{"phase": slice(0, 2), ...}``."""
        out, start = {}, 0
        for name, dim in self.layout:
            out[name] = slice(start, start + dim)
            start += dim
        return out

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def from_metadata(cls, meta: Mapping[str, Any]) -> "DeploymentSpec":
        check_policy_json(meta)  # no key missing (no silent default), none unknown (no renamed key ignored)
        model = meta["model"]
        derived: dict[str, str] = {}
        names = tuple(str(n) for n in meta["joint_names"])
        nj = len(names)
        if len(set(names)) != nj:
            raise MetadataError("joint_names lists a joint twice")
        default = np.asarray(meta["default_joint_pos"], dtype=np.float64)
        if default.shape != (nj,):
            raise MetadataError(f"default_joint_pos has {default.shape} entries, expected ({nj},) = len(joint_names)")
        leg_ids = np.asarray(meta["leg_joint_ids"], dtype=np.int64)
        num_actions = int(model["num_actions"])
        if (leg_ids.shape != (num_actions,) or leg_ids.min() < 0 or leg_ids.max() >= nj
                or len(set(leg_ids.tolist())) != len(leg_ids)):
            raise MetadataError(f"leg_joint_ids {leg_ids.tolist()} must be {num_actions} distinct indices "
                                "into joint_names")
        other = np.array([i for i in range(nj) if i not in set(leg_ids.tolist())], dtype=np.int64)
        derived["non_leg_targets"] = ("joints not in leg_joint_ids are held at default_joint_pos "
                                      "(metadata gives no upper-body target rule)")
        kp = np.asarray(meta["kp"], dtype=np.float64)
        kd = np.asarray(meta["kd"], dtype=np.float64)
        armature = np.asarray(meta["armature"], dtype=np.float64) if "armature" in meta else None
        if armature is None:
            derived["armature"] = "no armature in the metadata (exports before 2026-12-18): the plant model's is used"
        elif armature.shape != (nj,):
            raise MetadataError(f"armature has {armature.shape} entries, expected ({nj},) = len(joint_names)")
        policy_dt, physics_dt = float(meta["policy_dt"]), float(meta["physics_dt"])
        dec = int(round(policy_dt / physics_dt))
        if dec < 1 or abs(dec * physics_dt - policy_dt) > 1e-9:
            raise MetadataError(f"policy_dt {policy_dt} is not a whole multiple of physics_dt {physics_dt}")
        offset_mode = str(meta["offset"])
        if offset_mode not in ("ik", "fixed"):
            raise MetadataError(f"offset must be 'ik' or 'fixed', got {offset_mode!r}")
        table = meta["offset_table"]
        if not isinstance(table, Mapping) or "z" not in table or "q_leg" not in table:
            raise MetadataError("offset_table must be {'z': [M], 'q_leg': [M, n_legs]}")
        oz = np.asarray(table["z"], dtype=np.float64)
        oq = np.asarray(table["q_leg"], dtype=np.float64)
        if oz.ndim != 1 or len(oz) < 2 or not np.all(np.diff(oz) > 0):
            raise MetadataError("offset_table.z must be strictly increasing with >= 2 nodes")
        if oq.shape != (len(oz), num_actions):
            raise MetadataError(f"offset_table.q_leg has shape {oq.shape}, expected ({len(oz)}, {num_actions})")
        derived["offset_interpolation"] = (
            "metadata gives nodes only (no method, no slopes): not-a-knot cubic spline through the nodes, "
            "heights clamped to the table range")
        layout = tuple((str(n), int(d)) for n, d in meta["observation_layout"])
        expect = {f.name: f.size for f in policy_layout(nj, num_actions).fields}
        for name, dim in layout:
            if name not in expect:
                raise MetadataError(f"observation_layout entry {name!r} is unknown to this loop; known: {KNOWN_BLOCKS}")
            if dim != expect[name]:
                raise MetadataError(f"observation_layout: {name!r} has {dim} entries, expected {expect[name]}")
        if len({n for n, _ in layout}) != len(layout):
            raise MetadataError("observation_layout lists an entry twice")
        named = [(str(f["name"]), int(f["size"])) for f in meta["frame_layouts"]["policy"]]
        if named != list(layout):
            raise MetadataError(f"frame_layouts.policy {named} disagrees with observation_layout {list(layout)}")
        frame_dim = sum(d for _, d in layout)
        if frame_dim != int(model["frame_dim"]):
            raise MetadataError(f"observation_layout sums to {frame_dim}, model.frame_dim is {model['frame_dim']}")
        history = int(meta["history_length"])
        if history != int(model["history_length"]):
            raise MetadataError(f"history_length {history} != model.history_length {model['history_length']}")
        if str(model["frame_order"]) != "oldest_to_newest":
            raise MetadataError(f"model.frame_order {model['frame_order']!r} not supported (need 'oldest_to_newest')")
        scales = meta["observation_scales"]
        if not (isinstance(scales, str) and scales.strip().lower().startswith("none")):
            raise MetadataError(f"observation_scales {scales!r}: only unscaled observations are supported")
        if str(meta["joint_pos_obs"]).replace(" ", "") != "q-default_joint_pos":
            raise MetadataError(f"joint_pos_obs {meta['joint_pos_obs']!r}: expected 'q - default_joint_pos'")
        derived["phase"] = ("phase = (sin 2*pi*phi, cos 2*pi*phi), phi = frac(phi0 + k * policy_dt / gait_cycle_time), "
                            "k = policy steps since start, advanced every step (also when standing); phi0 is free")
        derived["history_init"] = "frames before the first tick are zeros (metadata states only the frame order)"
        derived["last_actions"] = ("the clipped raw policy output of the previous tick (before action_scale); "
                                   "zeros at start")
        derived["command"] = ("[v_x*, v_y*, w_z*, z_b*] in m/s, m/s, rad/s (base frame) and m (pelvis above the "
                              "soles); order and units are not in the metadata")
        derived["imu_frame"] = ("projected gravity and angular velocity in the pelvis (IMU) frame; the metadata does "
                                "not name the frame or the sensors")
        hr = tuple(float(v) for v in meta["height_range"])
        if len(hr) != 2 or not hr[0] < hr[1]:
            raise MetadataError(f"height_range {meta['height_range']} is not a range")
        cycle = float(meta["gait_cycle_time"])
        if cycle <= 0:
            raise MetadataError(f"gait_cycle_time must be > 0, got {cycle}")
        if not isinstance(meta["command"], Mapping) or "height_rate" not in meta["command"]:
            raise MetadataError("policy.json: command must state height_rate (m/s, or null for height steps)")
        rate = meta["command"]["height_rate"]
        if rate is not None and not float(rate) > 0:
            raise MetadataError(f"command.height_rate must be > 0 m/s or null, got {rate!r}")
        if rate is None:
            derived["height_rate"] = "command.height_rate is null: z_b* steps as commanded"
        phase_meta = meta["phase"] if isinstance(meta["phase"], Mapping) else {}
        stand_phase = phase_meta.get("in_stand_modes")
        if stand_phase is None:
            stand_phase = "clock"
            derived["stand_phase"] = "no phase.in_stand_modes in the metadata: the phase runs while standing (clock)"
        if stand_phase not in ("clock", "zero"):
            raise MetadataError(f"phase.in_stand_modes must be 'clock' or 'zero', got {stand_phase!r}")
        return cls(
            robot=str(meta["robot"]), joint_names=names, leg_ids=leg_ids, other_ids=other, default_pos=default,
            kp=kp, kd=kd, armature=armature, policy_dt=policy_dt, physics_dt=physics_dt, decimation=dec,
            action_scale=float(meta["action_scale"]), action_clip=float(meta["action_clip"]), offset_mode=offset_mode,
            offset_z=oz, offset_q=oq, layout=layout, frame_dim=frame_dim, history_length=history,
            num_actions=num_actions, cycle_time=cycle, height_range=(hr[0], hr[1]), derived=derived,
            _offset_m=_not_a_knot_second_derivatives(oz, oq),
            height_rate=None if rate is None else float(rate), stand_phase=str(stand_phase),
        )

    # -- actions ---------------------------------------------------------------------------------
    def table_offset(self, z: float | np.ndarray) -> np.ndarray:
        """Interpolated ``offset_table`` at heights ``z`` [...] (clamped to the table) -> [..., n_legs]."""
        x, y, m = self.offset_z, self.offset_q, self._offset_m
        z = np.clip(np.asarray(z, dtype=np.float64), x[0], x[-1])
        i = np.clip(np.searchsorted(x, z, side="right") - 1, 0, len(x) - 2)
        h = (x[i + 1] - x[i])[..., None]
        a = ((x[i + 1] - z) / (x[i + 1] - x[i]))[..., None]
        b = 1.0 - a
        return a * y[i] + b * y[i + 1] + ((a ** 3 - a) * m[i] + (b ** 3 - b) * m[i + 1]) * h * h / 6.0

    def leg_nominal(self, z: float | np.ndarray) -> np.ndarray:
        """q_off: the table at z* for ``offset == "ik"``, the default leg pose for ``"fixed"``."""
        if self.offset_mode == "ik":
            return self.table_offset(z)
        z = np.asarray(z, dtype=np.float64)
        return np.broadcast_to(self.default_pos[self.leg_ids], z.shape + (len(self.leg_ids),)).copy()

    def clip_actions(self, actions: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(actions, dtype=np.float64), -self.action_clip, self.action_clip)

    def joint_targets(self, actions: np.ndarray, height: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
        """PD targets [B, nj]: legs ``q_off(z*) + scale * clip(a)``, other joints ``other`` (default pose)."""
        a = self.clip_actions(actions)
        q = np.broadcast_to(self.default_pos, a.shape[:-1] + (self.num_joints,)).copy()
        q[..., self.leg_ids] = self.leg_nominal(height) + self.action_scale * a
        if other is not None:
            q[..., self.other_ids] = other
        return q

    # -- observations ----------------------------------------------------------------------------
    def phase(self, step: int | np.ndarray, phase0: float | np.ndarray) -> np.ndarray:
        """(sin 2πφ, cos 2πφ) [..., 2] for policy step ``step`` since the start."""
        phi = np.remainder(np.asarray(step, dtype=np.float64) * (self.policy_dt / self.cycle_time)
                           + np.asarray(phase0, dtype=np.float64), 1.0)
        return np.stack([np.sin(2 * np.pi * phi), np.cos(2 * np.pi * phi)], axis=-1)

    def frame(self, *, phase: np.ndarray, imu_quat: np.ndarray, imu_gyro: np.ndarray, joint_pos: np.ndarray,
              joint_vel: np.ndarray, command: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        """One policy frame [B, F] (float32) in the metadata's layout, from robot-side readings.

        ``imu_quat`` [B, 4] (w, x, y, z, IMU frame -> world), ``imu_gyro`` [B, 3] (rad/s, IMU frame),
        ``joint_pos``/``joint_vel`` [B, nj] (rad, rad/s, metadata joint order), ``command`` [B, 4],
        ``last_actions`` [B, n_act] (clipped raw actions of the previous tick).
        """
        quat = np.asarray(imu_quat, dtype=np.float64)
        quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
        grav = quat_rotate_inverse(quat, np.broadcast_to([0.0, 0.0, -1.0], quat.shape[:-1] + (3,)))
        blocks = {
            "phase": phase, "projected_gravity": grav, "ang_vel": imu_gyro,
            "joint_pos": np.asarray(joint_pos, dtype=np.float64) - self.default_pos, "joint_vel": joint_vel,
            "command": command, "last_actions": last_actions,
        }
        parts = []
        for name, dim in self.layout:
            x = np.asarray(blocks[name], dtype=np.float64)
            if x.shape[-1] != dim:
                raise ValueError(f"frame entry {name!r}: got {x.shape[-1]} values, layout says {dim}")
            parts.append(x)
        return np.concatenate(parts, axis=-1).astype(np.float32)


class ObservationBuilder:
    """Controller-side observation state of B robots: phase counter and the H-frame history."""

    def __init__(self, spec: DeploymentSpec, batch: int, phase0: np.ndarray | float = 0.0):
        self.spec = spec
        self.batch = batch
        self.phase0 = np.broadcast_to(np.asarray(phase0, dtype=np.float64), (batch,)).copy()
        self.step = 0
        self.history = np.zeros((batch, spec.history_length, spec.frame_dim), dtype=np.float32)
        self.last_actions = np.zeros((batch, spec.num_actions), dtype=np.float64)

    def observe(self, imu_quat: np.ndarray, imu_gyro: np.ndarray, joint_pos: np.ndarray, joint_vel: np.ndarray,
                command: np.ndarray, standing: np.ndarray | None = None) -> np.ndarray:
        """Build this tick's frame, append it to the history and return the flat history [B, H·F].

        ``standing`` (bool [B]): robots in the stand or squat mode; with ``stand_phase == "zero"`` their phase
        features are (0, 0). None: a zero velocity command stands."""
        phase = self.spec.phase(self.step, self.phase0)
        if self.spec.stand_phase == "zero":
            if standing is None:
                standing = np.abs(np.asarray(command, dtype=np.float64)[..., :3]).sum(-1) == 0
            phase = phase * ~np.asarray(standing, dtype=bool)[..., None]
        frame = self.spec.frame(phase=phase, imu_quat=imu_quat, imu_gyro=imu_gyro,
                                joint_pos=joint_pos, joint_vel=joint_vel, command=command,
                                last_actions=self.last_actions)
        self.history = np.concatenate([self.history[:, 1:], frame[:, None]], axis=1)
        return self.history.reshape(self.batch, -1)

    def act(self, actions: np.ndarray) -> np.ndarray:
        """Record this tick's (clipped) actions as next tick's last actions; advance the phase."""
        self.last_actions = self.spec.clip_actions(actions)
        self.step += 1
        return self.last_actions

    @property
    def frame(self) -> np.ndarray:
        """The newest frame [B, F]."""
        return self.history[:, -1]
