"""Kinematics: MuJoCo / pinocchio / pytorch-kinematics FK on one MJCF, analytic batched leg IK
(torch), and the height-conditioned offset table q_off(z_b*) of the paper (§III-B).

The heavy back-ends (pinocchio, pytorch-kinematics) are imported lazily, so
``from lalo.kinematics import LegKinematics`` stays light.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from lalo.kinematics.leg_ik import LegGeometry, LegIKResult, LegKinematics

if TYPE_CHECKING:  # pragma: no cover
    from lalo.kinematics.models import PinModel, PkModel, load_pinocchio, load_pk, mujoco_fk
    from lalo.kinematics.offset import HeightOffsetTable

__all__ = [
    "HeightOffsetTable", "LegGeometry", "LegIKResult", "LegKinematics", "PinModel", "PkModel",
    "load_pinocchio", "load_pk", "mujoco_fk",
]

_LAZY = {
    "HeightOffsetTable": "lalo.kinematics.offset",
    "PinModel": "lalo.kinematics.models",
    "PkModel": "lalo.kinematics.models",
    "load_pinocchio": "lalo.kinematics.models",
    "load_pk": "lalo.kinematics.models",
    "mujoco_fk": "lalo.kinematics.models",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lalo.kinematics' has no attribute {name!r}")
