"""Box perception behind one interface (paper §III-E: detection + 6D pose of the target box).

Every estimator implements :class:`BoxPoseEstimator`: ``estimate(obs) -> list[BoxDetection]``,
best first. ``obs`` is a :class:`CameraObservation` (what a head camera gives at one instant);
estimators that do not need images (the ground-truth one) read ``obs.ground_truth``.

Estimators:

* :class:`lalo.task.depth_perception.DepthBoxEstimator`: the real one, geometric, from the depth image of
  the head camera (:mod:`lalo.task.camera`);
* :class:`GroundTruthBoxEstimator`: the truth with configurable noise, latency and dropouts (reference,
  training); :class:`BatchedGroundTruthBoxEstimator` does the same for many worlds at once in torch.

Target selection among identical boxes (:func:`order_by_rule`, the paper picks "the nearest box or the
leftmost/rightmost instance"): ``nearest`` (distance from the camera), ``leftmost`` / ``rightmost``
(lateral offset along the camera's x axis, i.e. as seen in the image), ``topmost`` (highest centre,
ties within 5 cm broken by distance), ``score``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Protocol, runtime_checkable

import numpy as np

from lalo.task.boxes import _CUBE_GROUP, BOX_SIZE, canonical_box_pose

__all__ = ["BoxDetection", "CameraObservation", "BoxPoseEstimator", "TARGET_RULES", "order_by_rule",
           "validate_observation", "box_pose_error", "GroundTruthEstimatorConfig", "GroundTruthBoxEstimator",
           "BatchedGroundTruthBoxEstimator"]

TARGET_RULES = ("nearest", "leftmost", "rightmost", "topmost", "score")


@dataclasses.dataclass(frozen=True)
class BoxDetection:
    """One detected box: ``T_world_box`` (4x4 SE(3), box centre, axes along its edges) and a score in [0, 1]."""

    T_world_box: np.ndarray
    score: float
    size: tuple[float, float, float] | None = None  # full edge lengths (m) when the estimator knows them


@dataclasses.dataclass
class CameraObservation:
    """A head-camera frame: images, intrinsics, the camera pose, and (for reference estimators) the truth."""

    time: float
    T_world_camera: np.ndarray                    # 4x4; camera frame: x right, y down, z forward (OpenCV)
    intrinsics: np.ndarray                        # 3x3 K
    depth: np.ndarray | None = None               # [H, W] metres along the optical axis (0 = no return)
    rgb: np.ndarray | None = None                 # [H, W, 3] uint8
    ground_truth: list[np.ndarray] | None = None  # T_world_box of every box in the scene (reference estimators only)


@runtime_checkable
class BoxPoseEstimator(Protocol):
    def estimate(self, obs: CameraObservation) -> list[BoxDetection]:
        """Detected boxes, best first (the estimator's target-selection rule decides the order)."""
        ...


def validate_observation(obs: CameraObservation, need_depth: bool = False, need_truth: bool = False) -> None:
    """Raise ``ValueError`` naming the field of ``obs`` that is missing or malformed."""
    T = np.asarray(obs.T_world_camera, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"CameraObservation.T_world_camera must be a finite 4x4, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError("CameraObservation.T_world_camera: the rotation block is not a rotation")
    K = np.asarray(obs.intrinsics, dtype=float)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"CameraObservation.intrinsics must be a 3x3 K with fx, fy > 0, got {K.tolist()}")
    if need_depth:
        if obs.depth is None:
            raise ValueError("CameraObservation.depth is None; this estimator needs a depth image")
        d = np.asarray(obs.depth)
        if d.ndim != 2 or d.size == 0:
            raise ValueError(f"CameraObservation.depth must be a non-empty [H, W] array, got shape {d.shape}")
        if not np.issubdtype(d.dtype, np.floating):
            raise ValueError(f"CameraObservation.depth must be float metres, got dtype {d.dtype}")
        if not np.isfinite(d).all() or (d < 0).any():
            raise ValueError("CameraObservation.depth has NaN/inf or negative values; mark no return with 0")
        H, W = d.shape
        if not (0 <= K[0, 2] <= W - 1 and 0 <= K[1, 2] <= H - 1):
            raise ValueError(f"CameraObservation.intrinsics: principal point ({K[0, 2]}, {K[1, 2]}) outside the "
                             f"{W}x{H} depth image (wrong K for this image?)")
        if obs.rgb is not None and np.asarray(obs.rgb).shape != (H, W, 3):
            raise ValueError(f"CameraObservation.rgb shape {np.asarray(obs.rgb).shape} != depth's {(H, W, 3)}")
    if need_truth:
        if obs.ground_truth is None:
            raise ValueError("CameraObservation.ground_truth is None; the ground-truth estimator needs the box poses")
        for i, Tb in enumerate(obs.ground_truth):
            if np.asarray(Tb).shape != (4, 4):
                raise ValueError(f"CameraObservation.ground_truth[{i}] must be a 4x4, got {np.asarray(Tb).shape}")


def order_by_rule(dets: list[BoxDetection], rule: str, T_world_camera: np.ndarray) -> list[BoxDetection]:
    """``dets`` sorted best first by the target-selection ``rule`` (see the module docstring)."""
    if rule not in TARGET_RULES:
        raise ValueError(f"unknown target rule {rule!r}; known: {TARGET_RULES}")
    if not dets:
        return []
    T = np.asarray(T_world_camera, dtype=float)
    c = np.stack([d.T_world_box[:3, 3] for d in dets])
    pc = (c - T[:3, 3]) @ T[:3, :3]  # camera frame (x right, y down, z forward)
    dist = np.linalg.norm(pc, axis=1)
    if rule == "nearest":
        key = [(x,) for x in dist]
    elif rule == "leftmost":
        key = [(x,) for x in pc[:, 0]]
    elif rule == "rightmost":
        key = [(-x,) for x in pc[:, 0]]
    elif rule == "topmost":
        top = c[:, 2].max()
        key = [(0 if z >= top - 0.05 else 1, -z if z < top - 0.05 else 0.0, r) for z, r in zip(c[:, 2], dist)]
    else:
        key = [(-d.score,) for d in dets]
    return [dets[i] for i in sorted(range(len(dets)), key=lambda i: key[i])]


def box_pose_error(T_est: np.ndarray, T_true: np.ndarray, size, size_est=None) -> tuple[float, float]:
    """(translation error m, rotation error deg) of a box pose; the rotation error is the smallest over the
    relabellings of the true box's axes that give the estimate's edge lengths ``size_est`` (default ``size``:
    the box's symmetries), so two frames of the same physical box have error 0."""
    s = np.asarray(size, dtype=float)
    se = s if size_est is None else np.asarray(size_est, dtype=float)
    Ps = _CUBE_GROUP[np.all(np.abs(np.abs(np.transpose(_CUBE_GROUP, (0, 2, 1))) @ s - se) < 1e-3, axis=1)]
    if len(Ps) == 0:
        raise ValueError(f"estimated size {tuple(se)} is no relabelling of the true size {tuple(s)}")
    dt = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    Rs = T_true[:3, :3] @ Ps                                        # [k, 3, 3] equivalent true rotations
    cos = (np.einsum("kij,ij->k", Rs, T_est[:3, :3]) - 1.0) / 2.0   # trace(Rs^T R_est)
    return dt, float(np.degrees(np.arccos(np.clip(cos.max(), -1.0, 1.0))))


@dataclasses.dataclass(frozen=True)
class GroundTruthEstimatorConfig:
    """Truth with the imperfections of a real pipeline (all seeded)."""

    translation_std: float = 0.0       # m, per axis
    rotation_std_deg: float = 0.0      # per axis of a rotation vector in the box frame
    latency: float = 0.0               # s; poses are those of `latency` seconds before obs.time
    dropout: float = 0.0               # probability a frame gives no detection at all
    target: str = "nearest"
    box_size: tuple[float, float, float] = BOX_SIZE
    canonical: bool = True             # report poses in the canonical frame (as the depth estimator does)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.translation_std < 0 or self.rotation_std_deg < 0 or self.latency < 0:
            raise ValueError("translation_std, rotation_std_deg and latency must be >= 0")
        if not 0.0 <= self.dropout <= 1.0:
            raise ValueError(f"dropout must be a probability in [0, 1], got {self.dropout}")
        if self.target not in TARGET_RULES:
            raise ValueError(f"unknown target rule {self.target!r}; known: {TARGET_RULES}")


class GroundTruthBoxEstimator:
    """``obs.ground_truth`` delayed by ``latency``, noised and dropped out (a :class:`BoxPoseEstimator`).

    Keeps the frames of the last ``latency`` seconds; until one that old exists it detects nothing
    (as a pipeline warming up). ``reset()`` clears the history (new episode)."""

    def __init__(self, cfg: GroundTruthEstimatorConfig = GroundTruthEstimatorConfig()):
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)
        self._history: list[tuple[float, list[np.ndarray]]] = []

    def reset(self) -> None:
        self._history.clear()

    def estimate(self, obs: CameraObservation) -> list[BoxDetection]:
        validate_observation(obs, need_truth=True)
        cfg = self.cfg
        if self._history and obs.time < self._history[-1][0]:
            raise ValueError(f"observation time {obs.time} is before the previous one {self._history[-1][0]}; "
                             "call reset() between episodes")
        self._history.append((float(obs.time), [np.array(T, dtype=float) for T in obs.ground_truth]))
        want = obs.time - cfg.latency + 1e-9
        old = [i for i, (t, _) in enumerate(self._history) if t <= want]
        # draw the random numbers every call so a run's noise does not depend on earlier dropouts
        drop = self._rng.random() < cfg.dropout
        if not old:
            return []
        i = old[-1]
        del self._history[:i]  # the newest frame at least `latency` old stays; newer ones wait
        poses = self._history[0][1]
        n = len(poses)
        dt = self._rng.normal(size=(n, 3)) * cfg.translation_std
        dw = self._rng.normal(size=(n, 3)) * np.radians(cfg.rotation_std_deg)
        if drop:
            return []
        dets = []
        cam = np.asarray(obs.T_world_camera)[:3, 3]
        for T, t_noise, w_noise in zip(poses, dt, dw):
            Tn = T.copy()
            Tn[:3, :3] = T[:3, :3] @ _rotvec_to_matrix(w_noise)
            Tn[:3, 3] = T[:3, 3] + t_noise
            size = tuple(cfg.box_size)
            if cfg.canonical:
                Tn, size = canonical_box_pose(Tn, cfg.box_size, view_from=cam)
            dets.append(BoxDetection(T_world_box=Tn, score=1.0, size=size))
        return order_by_rule(dets, cfg.target, obs.T_world_camera)


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


class BatchedGroundTruthBoxEstimator:
    """:class:`GroundTruthBoxEstimator` for ``num_worlds`` x ``num_boxes`` at once, in torch (MuJoCo Warp trials).

    ``update(pos, quat)`` takes the true box positions ``[B, N, 3]`` and quaternions ``[B, N, 4]`` (w, x, y, z;
    MuJoCo's order) of this control step and returns ``(pos, quat, valid)``: the poses of
    ``round(latency / dt)`` steps ago with noise, and ``valid [B, N]`` (False while a world's history is
    shorter than the latency, or the frame dropped out; a dropout takes the whole frame of a world).
    Tensor ops only: no host sync, no loop over worlds. ``reset(ids)`` restarts the history of some worlds.
    No target selection or canonical frame here (batched consumers index boxes directly)."""

    def __init__(self, num_worlds: int, num_boxes: int, dt: float,
                 cfg: GroundTruthEstimatorConfig = GroundTruthEstimatorConfig(), device="cpu"):
        import torch

        if num_worlds < 1 or num_boxes < 1:
            raise ValueError(f"need num_worlds, num_boxes >= 1, got {num_worlds}, {num_boxes}")
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.cfg = cfg
        self.delay = int(round(cfg.latency / dt))
        self.shape = (num_worlds, num_boxes)
        L = self.delay + 1
        self._pos = torch.zeros(L, num_worlds, num_boxes, 3, device=device)
        self._quat = torch.zeros(L, num_worlds, num_boxes, 4, device=device)
        self._age = torch.zeros(num_worlds, dtype=torch.long, device=device)  # frames stored since reset
        self._step = 0
        self._gen = torch.Generator(device=device)
        self._gen.manual_seed(cfg.seed)

    def reset(self, env_ids=None) -> None:
        if env_ids is None:
            self._age.zero_()
        else:
            self._age[env_ids] = 0

    def update(self, pos, quat, translation_std=None, rotation_std_deg=None):
        """``translation_std`` / ``rotation_std_deg`` ([B] tensors, optional): per-world noise instead of the
        config's (randomized trials draw the noise per trial)."""
        import torch

        B, N = self.shape
        if tuple(pos.shape) != (B, N, 3) or tuple(quat.shape) != (B, N, 4):
            raise ValueError(f"expected pos [{B}, {N}, 3] and quat [{B}, {N}, 4], got {tuple(pos.shape)}, "
                             f"{tuple(quat.shape)}")
        L = self.delay + 1
        w = self._step % L
        self._pos[w] = pos
        self._quat[w] = quat
        self._step += 1
        self._age += 1
        r = (self._step - 1 - self.delay) % L
        out_pos = self._pos[r].clone()
        out_quat = self._quat[r].clone()
        dev = pos.device
        if translation_std is not None:
            std = translation_std.to(out_pos)[:, None, None]
            out_pos += torch.randn(B, N, 3, generator=self._gen, device=dev) * std
        elif self.cfg.translation_std > 0:
            out_pos += torch.randn(B, N, 3, generator=self._gen, device=dev) * self.cfg.translation_std
        if rotation_std_deg is not None:
            std = torch.deg2rad(rotation_std_deg.to(out_quat))[:, None, None]
            rv = torch.randn(B, N, 3, generator=self._gen, device=dev) * std
            out_quat = _quat_mul(out_quat, _quat_from_rotvec(rv))
        elif self.cfg.rotation_std_deg > 0:
            rv = torch.randn(B, N, 3, generator=self._gen, device=dev) * math.radians(self.cfg.rotation_std_deg)
            out_quat = _quat_mul(out_quat, _quat_from_rotvec(rv))
        drop = torch.rand(B, generator=self._gen, device=dev) < self.cfg.dropout
        valid = ((self._age > self.delay) & ~drop)[:, None].expand(B, N)
        return out_pos, out_quat, valid


def _quat_from_rotvec(rv):
    import torch

    th = torch.linalg.norm(rv, dim=-1, keepdim=True)
    half = 0.5 * th
    k = torch.where(th > 1e-9, torch.sin(half) / th.clamp_min(1e-9), 0.5 * torch.ones_like(th))
    return torch.cat([torch.cos(half), rv * k], -1)


def _quat_mul(a, b):
    import torch

    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)
