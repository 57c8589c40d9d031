"""Upper-body manipulation of a box with two paddles: grasp geometry, the pick/place waypoints and smooth
joint trajectories at the policy rate (paper §II, §III-E).

From a box pose ``T_pelvis_box`` (pelvis frame, from the perception) :class:`BoxGrasp` gives the two
paddle-face targets of the five waypoints of a pick -- **pre-grasp** (paddles open beside the box),
**grasp** (faces pressed ``squeeze_depth`` into the side faces), **lift** (grasp raised), **carry**
(box close to the chest) -- and of a place (**pre-place** above the target, **place**, **release**
(opened), **clear** (opened paddles raised)). :class:`ArmPlanner` solves them with :class:`lalo.task.ik.UpperBodyIK` and refuses the
whole plan when one waypoint is unreachable or overloads a joint (:class:`lalo.task.ik.UnreachableError`).
It tries the grasps of :meth:`ArmPlanner.grasp_candidates` flattest pitch first: centred on the side faces,
and for a box too heavy for the wrists there, slid along them toward the box's far edge (the wrist-pitch
axes nearer above the box's centre of mass: less lever for its weight; docs/task.md "Heavy boxes").
:class:`JointTrajectory` interpolates between waypoints with a minimum-jerk profile whose duration
keeps every joint below ``speed_fraction`` x its velocity limit; :meth:`JointTrajectory.sample` gives
the 15 upper-body targets (waist + arms, ``robot.ids("upper_body")``) of each 10 ms policy step, the
vector ``LaloEnv.set_upper_body_targets`` and the MuJoCo C task loop take.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from lalo.robot import Robot
from lalo.task.ik import GRAVITY, IKResult, UnreachableError, UpperBodyIK

__all__ = ["ArmPlanner", "BoxGrasp", "GraspConfig", "JointTrajectory", "PickPlan", "PlacePlan", "box_axes"]


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Geometry of a two-paddle grasp and of the pick/place waypoints (m, deg)."""

    pregrasp_open: float = 0.07       # each paddle this far outside its box face before the squeeze
    squeeze_depth: float = 0.015      # paddle targets this far inside the faces: the PD presses the box
    release_open: float = 0.07        # opening after the release
    clear_height: float = 0.10        # the open paddles' centres rise this much above the released box's top
    clear_margin: float = 0.07        # ... and at least this much (the paddle's half-width is 0.06 m)
    lift_height: float = 0.06         # the box is raised this much off its support (pelvis frame)
    # if the arms cannot raise the box straight up by lift_height (a high or heavy box: the wrists at their
    # limits), a lower lift drawn toward the torso: (up, toward the torso) m
    lift_fallback: tuple[float, float] = (0.03, 0.03)
    place_clearance: float = 0.04     # pre-place: the box this far above its final pose
    carry_position: tuple[float, float, float] = (0.42, 0.0, 0.12)  # box centre while carrying (pelvis frame)
    carry_clearance: float = 0.03
    """m: the carry pose keeps the box at least this far above the height it was picked at (pelvis frame). Carried
    at ``carry_position`` below it, a box taken from a shelf above the carry height was pressed back onto the shelf
    (the robot stands 0.44 m from it, the carry pose is 0.42 m ahead: still over the shelf) and the waist swing
    dragged it across the shelf and the next box; the friction held the torso while the legs turned the pelvis
    30-75 deg the other way (held-out rack trials, 2026-12-18: 8 of 17 failures, "place refused")."""
    swing_clearance: float = 0.01
    """m: a place plan for a waist swing (``plan_place(..., swing=True)``) adds a **transfer** waypoint, the held box
    over the target at its carry height, when that is more than this above the pre-place: the box then swings at
    the carry height and comes down only over the target (a joint-space swing straight to the lower pre-place
    would sweep it down the side of the shelf it came from)."""
    ready_position: tuple[float, float, float] = (0.30, 0.0, 0.15)  # between the open paddles while walking
    ready_open: float = 0.10
    pitches_deg: tuple[float, ...] = (0.0, 25.0, 50.0, 70.0)   # paddle pitch candidates (0 = along the box, forward)
    # heavy boxes: if no centred grasp holds, paddles slid toward the box's far edge (the wrist nearer above the
    # box's centre of mass: less lever for its weight) at these pitches, and these heights on the face (m)
    slid_pitches_deg: tuple[float, ...] = (25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 70.0, 90.0)
    slid_heights: tuple[float, ...] = (0.0, -0.03, 0.03, -0.05)
    face_margin: float = 0.005        # a slid paddle stays this far inside the edges of the box's face
    friction: float = 1.2             # paddle-box friction (the paddle geoms' mu; MuJoCo takes the larger)
    squeeze_safety: float = 1.5       # squeeze = safety * m g / (2 mu): the friction it takes to hold the box


def box_axes(T_pelvis_box: np.ndarray, box_size: np.ndarray,
             facing: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The box's grasp axes in the pelvis frame seen from a torso facing yaw ``facing`` (None: toward the box):
    ``lateral`` (the horizontal box axis closest to the torso's left, pointing left), ``forward`` (horizontal,
    away from the torso), ``up``; the half-width along ``lateral`` and the half-height along ``up``. Raises if
    the box lies on an edge (no axis near vertical)."""
    if facing is None:
        c0 = np.asarray(T_pelvis_box, dtype=np.float64)[:2, 3]
        facing = math.atan2(c0[1], c0[0]) if np.linalg.norm(c0) > 1e-6 else 0.0
    left = np.array([-math.sin(facing), math.cos(facing), 0.0])
    R = np.asarray(T_pelvis_box, dtype=np.float64)[:3, :3]
    size = np.asarray(box_size, dtype=np.float64)
    k_up = int(np.argmax(np.abs(R[2])))
    if abs(R[2, k_up]) < math.cos(math.radians(20.0)):
        raise ValueError(f"box is tilted {math.degrees(math.acos(abs(R[2, k_up]))):.0f} deg: no face is horizontal")
    up = R[:, k_up] * np.sign(R[2, k_up])
    horiz = [k for k in range(3) if k != k_up]
    k_lat = max(horiz, key=lambda k: abs(left @ R[:, k]))
    lateral = R[:, k_lat] * (1.0 if left @ R[:, k_lat] >= 0 else -1.0)
    forward = np.cross(lateral, up)
    return lateral, forward, up, 0.5 * float(size[k_lat]), 0.5 * float(size[k_up])


class BoxGrasp:
    """Paddle-face targets (4x4, pelvis frame) around a box pose, for one paddle pitch.

    Both paddle frames share the rotation ``[x, y, z] = [y × z, lateral, -d]`` with the paddle direction
    ``d = cos(pitch) forward - sin(pitch) up`` (pitch 0: the paddles point forward along the box, 90: down).
    ``offset`` (m): the face centres slid ``offset[0]`` along ``forward`` and ``offset[1]`` along ``up`` from
    the centres of the box's side faces.
    """

    def __init__(self, box_size: np.ndarray, cfg: GraspConfig, pitch_deg: float,
                 offset: tuple[float, float] = (0.0, 0.0)):
        self.size = np.asarray(box_size, dtype=np.float64)
        if self.size.shape != (3,) or not (self.size > 0).all():
            raise ValueError(f"box size must be 3 positive edge lengths, got {box_size}")
        self.cfg, self.pitch = cfg, float(pitch_deg)
        self.offset = (float(offset[0]), float(offset[1]))

    def targets(self, T_pelvis_box: np.ndarray, opening: float) -> tuple[np.ndarray, np.ndarray]:
        """Left/right paddle targets with each face ``opening`` m outside its box face (negative: inside)."""
        lateral, forward, up, half_w, _ = box_axes(T_pelvis_box, self.size)
        c = np.asarray(T_pelvis_box, dtype=np.float64)[:3, 3] + self.offset[0] * forward + self.offset[1] * up
        p = math.radians(self.pitch)
        d = math.cos(p) * forward - math.sin(p) * up
        z = -d
        y = lateral
        R = np.stack([np.cross(y, z), y, z], axis=1)
        out = []
        for sign in (1.0, -1.0):
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = c + sign * (half_w + opening) * lateral
            out.append(T)
        return out[0], out[1]


@dataclasses.dataclass
class PickPlan:
    """Upper-body joint waypoints [15] of a pick, all solved at one paddle pitch."""

    pitch_deg: float
    pregrasp: np.ndarray
    grasp: np.ndarray
    lift: np.ndarray
    carry: np.ndarray
    T_box_left: np.ndarray   # paddle frames relative to the box at the grasp (for placing it later)
    T_box_right: np.ndarray
    T_carry_box: np.ndarray  # the box pose while carrying (pelvis frame)
    results: dict[str, IKResult]
    approach: np.ndarray | None = None  # open paddles over the box before the pre-grasp, if the arms reach there
    grasp_offset: tuple[float, float] = (0.0, 0.0)  # face centres slid along / up the box faces (BoxGrasp)


@dataclasses.dataclass
class PlacePlan:
    """Upper-body joint waypoints [15] of a place; ``clear`` lifts the open paddles above the placed box so the
    way back to the ready pose cannot sweep it off."""

    preplace: np.ndarray
    place: np.ndarray
    release: np.ndarray
    clear: np.ndarray
    results: dict[str, IKResult]
    transfer: np.ndarray | None = None
    """the held box over the target at its carry height (``plan_place(..., swing=True)``, when that is more than
    ``GraspConfig.swing_clearance`` above the pre-place), else None"""

    def swing_waypoints(self) -> list[np.ndarray]:
        """The waist swing's waypoints from the carry pose: over the target at the carry height, then down to the
        pre-place (only the pre-place without a transfer)."""
        return ([] if self.transfer is None else [self.transfer]) + [self.preplace]


def _translate(T: np.ndarray, dp: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, 3] += dp
    return out


class ArmPlanner:
    """Plans picks and places of a box of known size with :class:`UpperBodyIK`; refuses what it cannot do."""

    def __init__(self, robot: Robot | None = None, box_size: tuple[float, float, float] = (0.30, 0.40, 0.30),
                 cfg: GraspConfig | None = None, ik: UpperBodyIK | None = None):
        self.ik = ik or UpperBodyIK(robot)
        self.robot = self.ik.robot
        self.cfg = cfg or GraspConfig()
        self.box_size = np.asarray(box_size, dtype=np.float64)
        self._ready: np.ndarray | None = None

    def open_above(self, T_box: np.ndarray, pitch_deg: float, opening: float, seed: np.ndarray,
                   offset: tuple[float, float] = (0.0, 0.0)) -> IKResult:
        """Open paddles over the box at ``T_box`` (a via point): their centres ``clear_height`` over its top if
        they reach, at least ``clear_margin`` (their half-width) over it; tips tilted up if that helps.
        ``ok`` False with the reason if no pitch gets them over the box."""
        cfg, ik = self.cfg, self.ik
        top = T_box[2, 3] + box_axes(T_box, self.box_size)[4]
        above = _translate(T_box, np.array([0.0, 0.0, top - T_box[2, 3] + cfg.clear_height]))
        first = None
        for pitch in (pitch_deg, -20.0, -40.0):
            r = ik.solve(*BoxGrasp(self.box_size, cfg, pitch, offset).targets(above, opening), q_seed=seed)
            first = first or r
            low = min(T[2, 3] for T in ik.fk(r.q))
            if low >= top + cfg.clear_margin and r.torque_ratio <= ik.cfg.torque_margin:
                r.ok, r.reason = True, (f"ok (via point at paddle pitch {pitch:.0f} deg, paddle centres "
                                        f"{100 * (low - top):.0f} cm over the box)")
                return r
        first.ok, first.reason = False, f"cannot lift the open paddles over the box ({first.reason})"
        return first

    def squeeze_force(self, mass_kg: float) -> float:
        """Normal force per paddle (N) that holds ``mass_kg`` by friction, with the safety factor."""
        return self.cfg.squeeze_safety * mass_kg * GRAVITY / (2.0 * self.cfg.friction)

    @property
    def ready(self) -> np.ndarray:
        """Upper-body pose while walking without a box: paddles open ``ready_open`` beside a box-sized gap at
        ``ready_position`` (above the hips, clear of racks, tables and the box tops); the default pose if that
        is unreachable."""
        if self._ready is None:
            T = np.eye(4)
            T[:3, 3] = self.cfg.ready_position
            TL, TR = BoxGrasp(self.box_size, self.cfg, 0.0).targets(T, self.cfg.ready_open)
            res = self.ik.solve(TL, TR)
            self._ready = res.q if res.ok else self.ik.q_default.copy()
        return self._ready.copy()

    def carry_box_pose(self, T_pelvis_box: np.ndarray) -> np.ndarray:
        """The box pose while carrying: at ``carry_position``, upright, its lateral axis along the pelvis y; at least
        ``carry_clearance`` above the box's pose at the pick (a box picked higher stays clear of its support)."""
        lateral, forward, up, _, _ = box_axes(T_pelvis_box, self.box_size)
        T = np.eye(4)
        T[:3, :3] = T_pelvis_box[:3, :3]
        # remove the box's yaw relative to the pelvis (turn it about "up" so "lateral" is the pelvis y)
        yaw = math.atan2(lateral[0], lateral[1])
        c, s = math.cos(yaw), math.sin(yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T[:3, :3] = Rz @ T_pelvis_box[:3, :3]
        T[:3, 3] = self.cfg.carry_position
        T[2, 3] = max(T[2, 3], float(T_pelvis_box[2, 3]) + self.cfg.carry_clearance)
        return T

    def grasp_candidates(self, T_pelvis_box: np.ndarray) -> list[tuple[float, tuple[float, float]]]:
        """(pitch, offset) of the grasps :meth:`plan_pick` tries, in order of pitch (the flattest first: it
        leaves the wrists the most range for the swing and the place), at each pitch the centred grasp of
        ``pitches_deg`` first, then the paddles slid toward the box's far edge as far as they stay on the
        face (``slid_pitches_deg`` x ``slid_heights``)."""
        cfg = self.cfg
        out = [(float(p), (0.0, 0.0)) for p in cfg.pitches_deg]
        lateral, forward, up, _, half_h = box_axes(T_pelvis_box, self.box_size)
        R = np.asarray(T_pelvis_box, dtype=np.float64)[:3, :3]
        half_f = 0.5 * float(self.box_size @ np.abs(R.T @ forward))
        hx, hz = self.ik.face_half
        for pitch in cfg.slid_pitches_deg:
            c, s = abs(math.cos(math.radians(pitch))), abs(math.sin(math.radians(pitch)))
            f = half_f - (hz * c + hx * s) - cfg.face_margin        # the paddle's extent along the box's depth
            room_h = half_h - (hz * s + hx * c) - cfg.face_margin   # ... and height
            if f <= 1e-3:
                continue
            for h in cfg.slid_heights:
                if abs(h) <= room_h:
                    out.append((float(pitch), (round(float(f), 4), float(h))))
        return sorted(out, key=lambda c: c[0])  # stable: centred before slid at one pitch

    def plan_pick(self, T_pelvis_box: np.ndarray, mass_kg: float, q_now: np.ndarray | None = None) -> PickPlan:
        """Waypoints of a pick of the box at ``T_pelvis_box``; raises :class:`UnreachableError` naming, per
        grasp tried (:meth:`grasp_candidates`), the first waypoint that failed and why.

        The first grasp whose every waypoint is reached and held within the torque limits is taken: a 5 kg
        box gets the centred grasp at pitch 0 as before; a heavier one, whose weight the wrists cannot hold
        at the centred grasp's lever, the flattest slid grasp that holds it."""
        cfg, ik = self.cfg, self.ik
        T_box = np.asarray(T_pelvis_box, dtype=np.float64)
        squeeze = self.squeeze_force(mass_kg)
        lift_box = _translate(T_box, np.array([0.0, 0.0, cfg.lift_height]))
        carry_box = self.carry_box_pose(T_box)
        seed0 = self.ready if q_now is None else np.asarray(q_now, dtype=np.float64)
        failures: list[str] = []
        best_ratio = math.inf

        def attempt(pitch: float, offset: tuple[float, float]) -> PickPlan | None:
            nonlocal best_ratio
            g = BoxGrasp(self.box_size, cfg, pitch, offset)
            stages = [("pre-grasp", g.targets(T_box, cfg.pregrasp_open), 0.0, 0.0, T_box),
                      ("grasp", g.targets(T_box, -cfg.squeeze_depth), mass_kg, squeeze, T_box),
                      ("lift", g.targets(lift_box, -cfg.squeeze_depth), mass_kg, squeeze, lift_box),
                      ("carry", g.targets(carry_box, -cfg.squeeze_depth), mass_kg, squeeze, carry_box)]
            seed = seed0
            results: dict[str, IKResult] = {}
            for name, (TL, TR), m, f, Tb in stages:
                res = ik.solve(TL, TR, q_seed=seed, payload_kg=m, squeeze_n=f, box_com=Tb[:3, 3])
                if name == "lift" and not res.ok:
                    low = _translate(T_box, cfg.lift_fallback[0] * box_axes(T_box, self.box_size)[2]
                                     - cfg.lift_fallback[1] * box_axes(T_box, self.box_size)[1])
                    alt = ik.solve(*g.targets(low, -cfg.squeeze_depth), q_seed=seed, payload_kg=m, squeeze_n=f,
                                   box_com=low[:3, 3])
                    res = alt if alt.ok else res
                results[name] = res
                if m > 0 and np.isfinite(res.torque_ratio) and res.pos_err.max() <= ik.cfg.pos_tol:
                    best_ratio = min(best_ratio, res.torque_ratio)
                if not res.ok:
                    where = f"pitch {pitch:.0f} deg" + (f", slid {100 * offset[0]:.1f}/{100 * offset[1]:+.1f} cm"
                                                        if offset != (0.0, 0.0) else "")
                    failures.append(f"{where}, {name}: {res.reason}")
                    return None
                seed = res.q
            TL, TR = g.targets(T_box, -cfg.squeeze_depth)
            inv = np.linalg.inv(T_box)
            # come down onto the box from above when the arms reach over it (the paddles then cannot sweep into it)
            over = self.open_above(T_box, pitch, cfg.pregrasp_open, seed0, offset)
            return PickPlan(pitch, results["pre-grasp"].q, results["grasp"].q, results["lift"].q,
                            results["carry"].q, inv @ TL, inv @ TR, carry_box, results,
                            approach=over.q if over.ok else None, grasp_offset=offset)

        for pitch, offset in self.grasp_candidates(T_box):
            if offset != (0.0, 0.0) and mass_kg <= 0.0:
                continue
            plan = attempt(pitch, offset)
            if plan is not None:
                return plan
        hint = (f" (least static torque reached: {best_ratio:.2f} x the effort limit, "
                f"margin {ik.cfg.torque_margin})" if math.isfinite(best_ratio) else "")
        raise UnreachableError(f"pick of the box at {np.round(T_box[:3, 3], 3).tolist()} (pelvis frame){hint}",
                               _summary(failures))

    def plan_place(self, T_pelvis_target: np.ndarray, pick: PickPlan, mass_kg: float,
                   q_now: np.ndarray | None = None, swing: bool = False) -> PlacePlan:
        """Waypoints putting the held box (paddle frames ``pick.T_box_*``) at ``T_pelvis_target``; with ``swing``
        also the **transfer** (the box over the target at its carry height, ``GraspConfig.swing_clearance``), solved
        first: a swing that cannot keep the carry height is refused like any other unreachable waypoint."""
        cfg, ik = self.cfg, self.ik
        T_t = np.asarray(T_pelvis_target, dtype=np.float64)
        # a box is symmetric under a half turn about its vertical axis: place it in the variant of the target
        # closest to how it is held (else the paddles would have to swap sides)
        # closest to how it is held once the waist faces the target
        bearing = math.atan2(T_t[1, 3], T_t[0, 3])
        c, s = math.cos(bearing), math.sin(bearing)
        held = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ pick.T_carry_box[:3, :3]
        flip = np.diag([-1.0, -1.0, 1.0, 1.0])
        T_t = min((T_t, T_t @ flip), key=lambda T: -np.trace(held.T @ T[:3, :3]))
        squeeze = self.squeeze_force(mass_kg)
        g = BoxGrasp(self.box_size, cfg, pick.pitch_deg, pick.grasp_offset)
        above = _translate(T_t, np.array([0.0, 0.0, cfg.place_clearance]))
        T_clear = _translate(T_t, np.array([0.0, 0.0, box_axes(T_t, self.box_size)[4] + cfg.clear_height]))
        stages = [("pre-place", (above @ pick.T_box_left, above @ pick.T_box_right), mass_kg, squeeze, above),
                  ("place", (T_t @ pick.T_box_left, T_t @ pick.T_box_right), mass_kg, squeeze, T_t),
                  ("release", g.targets(T_t, cfg.release_open), 0.0, 0.0, T_t),
                  ("clear", g.targets(T_clear, cfg.release_open), 0.0, 0.0, T_clear)]
        carry_z = float(pick.T_carry_box[2, 3])
        if swing and carry_z > above[2, 3] + cfg.swing_clearance:
            over = _translate(above, np.array([0.0, 0.0, carry_z - above[2, 3]]))
            stages.insert(0, ("transfer", (over @ pick.T_box_left, over @ pick.T_box_right), mass_kg, squeeze, over))
        seed = (pick.carry if q_now is None else np.asarray(q_now, dtype=np.float64)).copy()
        # start the waist facing the target (a target behind the robot is reached by turning the waist), on the
        # side the waist already is (a target right behind is at +-pi: do not swing the box all the way round)
        branch = bearing + 2.0 * math.pi * round((seed[0] - bearing) / (2.0 * math.pi))
        seed[0] = float(np.clip(branch, ik.lower[0], ik.upper[0]))
        results: dict[str, IKResult] = {}
        for name, (TL, TR), m, f, Tb in stages:
            res = ik.solve(TL, TR, q_seed=seed, payload_kg=m, squeeze_n=f, box_com=Tb[:3, 3])
            if name == "clear" and not res.ok:
                res = self.open_above(T_t, pick.pitch_deg, cfg.release_open, seed, pick.grasp_offset)
            results[name] = res
            if not res.ok:
                where = f"place at {np.round(T_t[:3, 3], 3).tolist()} (pelvis frame), {name}"
                if name == "transfer":  # say whether the pre-place alone is reachable (the transfer is solved first)
                    (TLp, TRp), mp, fp, Tp = stages[1][1:]
                    alone = ik.solve(TLp, TRp, q_seed=seed, payload_kg=mp, squeeze_n=fp, box_com=Tp[:3, 3])
                    res = dataclasses.replace(res, reason=f"{res.reason}; the pre-place alone: "
                                                          + ("reachable" if alone.ok else alone.reason))
                raise UnreachableError(where, res)
            seed = res.q
        return PlacePlan(results["pre-place"].q, results["place"].q, results["release"].q, results["clear"].q,
                         results, transfer=results["transfer"].q if "transfer" in results else None)


def _summary(failures: list[str]) -> IKResult:
    nan2 = np.full(2, np.nan)
    return IKResult(False, np.zeros(15), " | ".join(failures), nan2, nan2, nan2, np.full(15, np.nan), float("nan"), 0)


class JointTrajectory:
    """Minimum-jerk joint-space segments through waypoints, sampled at the policy rate.

    Each segment's duration is the larger of ``min_duration`` and the time that keeps every joint's peak
    speed (1.875 x the mean speed of a minimum-jerk profile) below ``speed_fraction`` x its velocity limit.
    """

    def __init__(self, q0: np.ndarray, velocity_limit: np.ndarray, speed_fraction: float = 0.25,
                 min_duration: float = 0.5):
        self.vmax = np.asarray(velocity_limit, dtype=np.float64) * speed_fraction
        self.min_duration = float(min_duration)
        self.t_end = 0.0
        self.segments: list[tuple[float, float, np.ndarray, np.ndarray]] = []  # (t0, T, q_start, q_goal)
        self.q_end = np.asarray(q0, dtype=np.float64).copy()

    @staticmethod
    def minimum_jerk(s: np.ndarray | float) -> np.ndarray | float:
        s = np.clip(s, 0.0, 1.0)
        return s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)

    def duration(self, q_from: np.ndarray, q_to: np.ndarray) -> float:
        return max(self.min_duration, float(np.max(1.875 * np.abs(q_to - q_from) / self.vmax)))

    def go_to(self, t_start: float, q_goal: np.ndarray, duration: float | None = None) -> float:
        """Append a segment from the current end pose, starting at ``t_start`` (or when the last one ends);
        returns the time it ends."""
        q_goal = np.asarray(q_goal, dtype=np.float64)
        if not np.isfinite(q_goal).all():
            raise ValueError("joint waypoint is not finite")
        t0 = max(float(t_start), self.t_end)
        T = self.duration(self.q_end, q_goal) if duration is None else max(float(duration), 1e-3)
        self.segments.append((t0, T, self.q_end.copy(), q_goal.copy()))
        self.q_end = q_goal.copy()
        self.t_end = t0 + T
        return self.t_end

    def sample(self, t: float) -> np.ndarray:
        """Joint targets at time ``t`` (the last pose after the end, the first before the start)."""
        q = None
        for t0, T, qa, qb in self.segments:
            if t < t0:
                break
            q = qa + (qb - qa) * self.minimum_jerk((t - t0) / T)
        if q is None:
            return (self.segments[0][2] if self.segments else self.q_end).copy()
        return q

    def done(self, t: float) -> bool:
        return t >= self.t_end
