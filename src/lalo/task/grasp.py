"""Grasp model of the paddle hands: a weld on squeeze (MuJoCo weld equalities, ``eq_active``).

The arms press both paddles ``squeeze_depth`` into the box's side faces (position targets inside the
box, so the PD pushes). :class:`WeldGrasp` closes the grasp only when the box touches **both**
paddles: it sets each weld's relative pose (``eq_data[3:10]``: the box pose in the paddle frame, as
MuJoCo defines a weld's ``relpose``) to the pose at that instant and activates the two welds
(``data.eq_active``), so nothing jumps. From then on the box is a rigid load of both paddles: its
weight and inertia reach the arms, the torso and the legs through the weld constraint forces, which
is what the locomotion policy has to absorb. ``release()`` deactivates both welds and the box is
free again (it falls if nothing supports it).
"""
from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["WeldGrasp"]


class WeldGrasp:
    """Welds between the two paddles and the boxes of a task scene (``build_task_model``'s ``grasp_*`` welds)."""

    def __init__(self, model: mujoco.MjModel, welds: dict[str, tuple[str, str]], paddle_bodies: tuple[str, str]):
        self.model = model
        self.paddle_bodies = tuple(model.body(b).id for b in paddle_bodies)
        self.paddle_geoms = tuple({g for g in range(model.ngeom) if model.geom_bodyid[g] == b}
                                  for b in self.paddle_bodies)
        self.boxes = {name: (model.body(name).id, tuple(model.equality(w).id for w in pair))
                      for name, pair in welds.items()}
        self.box_geoms = {name: {g for g in range(model.ngeom) if model.geom_bodyid[g] == bid}
                          for name, (bid, _) in self.boxes.items()}
        self.held: str | None = None

    def contact(self, data: mujoco.MjData, box: str) -> tuple[bool, bool]:
        """Whether the left / right paddle geom touches ``box`` (a contact with distance <= 0)."""
        geoms = self.box_geoms[box]
        found = [False, False]
        for c in data.contact[:data.ncon]:
            for i, pg in enumerate(self.paddle_geoms):
                if ((c.geom1 in pg and c.geom2 in geoms) or (c.geom2 in pg and c.geom1 in geoms)) and c.dist <= 0:
                    found[i] = True
        return found[0], found[1]

    def attach(self, data: mujoco.MjData, box: str) -> bool:
        """Weld ``box`` to both paddles at their current relative poses if both touch it; returns whether held."""
        if self.held is not None:
            return self.held == box
        if not all(self.contact(data, box)):
            return False
        self.weld(data, box)
        return True

    def weld(self, data: mujoco.MjData, box: str) -> None:
        """Weld ``box`` to both paddles at their current relative poses (no contact check: :meth:`attach` checks)."""
        bid, eqs = self.boxes[box]
        for eq, pb in zip(eqs, self.paddle_bodies):
            qi = np.zeros(4)
            mujoco.mju_negQuat(qi, data.xquat[pb])
            pos = np.zeros(3)
            mujoco.mju_rotVecQuat(pos, data.xpos[bid] - data.xpos[pb], qi)
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, qi, data.xquat[bid])
            self.model.eq_data[eq, 0:3] = 0.0
            self.model.eq_data[eq, 3:6] = pos
            self.model.eq_data[eq, 6:10] = quat
            data.eq_active[eq] = 1
        self.held = box

    def release(self, data: mujoco.MjData) -> None:
        if self.held is None:
            return
        for eq in self.boxes[self.held][1]:
            data.eq_active[eq] = 0
        self.held = None
