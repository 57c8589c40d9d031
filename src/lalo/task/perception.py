"""Box perception behind one interface (paper §III-E: detection + 6D pose of the target box).

Every estimator implements :class:`BoxPoseEstimator`: ``estimate(obs) -> list[BoxDetection]``,
best first. ``obs`` is a :class:`CameraObservation` (what a head camera gives at one instant);
estimators that do not need images (the ground-truth one) read ``obs.ground_truth``.
"""
from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["BoxDetection", "CameraObservation", "BoxPoseEstimator"]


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
