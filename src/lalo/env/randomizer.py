"""The generic sampler and writer of the randomization rows: :class:`Randomizer`.

The rows it runs are declarations (:mod:`lalo.env.randomization_table`, :class:`TableRow`).

=================  ==========================================================================
``startup()``      draws the ``sampled: startup`` rows, rebuilds every model target from the nominal
                   model (``sim.mjm``, never the randomized fields: repeating it does not compound)
                   and writes the rows into it, then ``sim.set_const()`` and ``reset()`` of all worlds.
``reset(mask)``    draws the ``sampled: reset`` rows for the masked worlds, rewrites their targets,
                   restarts the push timers.
``step(t)``        once per policy step: the interval (push) rows, for the worlds whose timer fired.
``privileged()``   the rows' critic columns, normalized; ``factors()``, ``log_stats()``.
=================  ==========================================================================

Everything in ``reset``/``step``/``privileged``/``factors``/``log_stats`` runs on the device without reading
values back to the host (CUDA-graph safe: fixed tensor addresses, updates in place, masks via ``where``).
"""
from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import mujoco
import numpy as np
import torch
from torch import Tensor

from lalo.env.randomization_rows import TARGETS, Columns, Draw, TableRow, Target, suggest
from lalo.env.randomization_table import LEGS, PUSH_ACTIVE, CarriedBoxRow

log = logging.getLogger("lalo.env.randomization")

__all__ = ["Randomizer"]


class Randomizer:
    """Applies a :class:`~lalo.env.randomization.RandomizationConfig` (its rows: ``type(cfg).TABLE``) to ``sim``.

    Args:
        cfg: the config (or a dict, passed to ``RandomizationConfig.from_dict``).
        sim: the :class:`lalo.sim.Simulator`; needs the written fields batched (its defaults).
        robot: the :class:`lalo.robot.Robot` (joint order, base/hand bodies, kp/kd).
        generator: torch.Generator for every sample (one on ``sim.device`` is used as is;
            otherwise a device generator is seeded from it once).
        ground_geoms: names of the geoms that make the ground.

    Per-world state (tensors on ``sim.device``, updated in place, safe to keep references to): the ``state``
    of every row as an attribute (joint order = robot's), e.g. ``ground_friction [N]``, ``restitution [N]``
    (effective e), ``contact_damping_ratio [N]``, ``base_mass_offset [N]`` kg, ``hand_mass_offset [N, 2]`` kg,
    ``base_com_offset [N, 3]`` m, ``link_mass_scale [N, L]``, ``joint_friction / joint_armature [N, 27]``,
    ``kp_factor / kd_factor / torque_factor [N, 27]``, ``joint_pos_offset [N, 27]`` rad (the env adds it to the
    PD target), ``action_delay / obs_delay [N]`` long (physics steps), ``box_mass [N]`` kg and ``box_load [N]`` (its
    share on the hands now: :meth:`write_box_load`), ``push_lin_vel
    [N, 2]``, ``push_ang_vel [N, 3]`` (last push); and the push timer's ``push_active [N]`` bool,
    ``time_since_push [N]`` s (since the last push or the episode start), ``level [N]`` (curriculum ℓ).
    """

    def __init__(self, cfg: Any, sim: Any, robot: Any, generator: torch.Generator,
                 ground_geoms: Sequence[str] = ("floor",)) -> None:
        from lalo.env.randomization import RandomizationConfig

        if not isinstance(cfg, RandomizationConfig):
            cfg = RandomizationConfig.from_dict(cfg)
        cfg.validate()
        self.cfg, self.sim, self.robot = cfg, sim, robot
        self.rows: tuple[TableRow, ...] = type(cfg).TABLE
        """The row declarations, in drawing order (Table III's, then the extra rows)."""
        self.num_worlds = n = sim.num_worlds
        self.device = dev = sim.device
        self.physics_dt = float(sim.physics_dt)
        self.policy_dt = float(sim.dt)
        gen_dev = torch.device(generator.device)
        if gen_dev.type == dev.type and (dev.type == "cpu" or gen_dev.index == dev.index):
            self.gen = generator
        else:
            seed = int(torch.randint(0, 2**62, (1,), generator=generator))
            self.gen = torch.Generator(device=dev).manual_seed(seed)
        self.num_joints = robot.num_joints
        self.targets: dict[str, Target] = {**TARGETS, **{k: t for r in self.rows for k, t in r.targets.items()}}
        """The model targets rows write: :data:`TARGETS` and those a row declares itself."""
        self._index_model(sim.mjm, robot, ground_geoms)
        for row in self.rows:
            if cfg.is_on(row.name):
                row.check_model(self, getattr(cfg, row.name))
        self._bind_targets()
        self._active = {r.name: cfg.is_on(r.name) for r in self.rows}  # rows written to the model (+ set_param)
        self._reset_rows = tuple(r for r in self.rows if self._active[r.name] and r.sampled(self._row(r)) == "reset")
        self._reset_targets = tuple(t for t in self.targets if any(t in r.writes for r in self._reset_rows))
        self._interval_rows = tuple(r for r in self.rows if r.sampled(self._row(r)) == "interval")

        self.max_delay_steps = int(math.floor(cfg.max_latency_ms * 1e-3 / self.physics_dt + 1e-6))
        """Longest delay (physics steps) any latency can take: size of the env's delay buffers."""
        self.level = torch.full((n,), float(cfg.curriculum.level_init) if cfg.curriculum.enabled else 1.0, device=dev)
        """ℓ_i [N] of :class:`LevelCurriculum` (1 = the full Table III; always 1 when the curriculum is off)."""
        self._make_state()
        # the push timer (pushes.interval_s, pushes.active_s)
        z = lambda *s: torch.zeros(s, device=dev)  # noqa: E731
        self.push_active = torch.zeros(n, dtype=torch.bool, device=dev)
        self.time_since_push = z(n)
        self.next_push_step = torch.zeros(n, dtype=torch.long, device=dev)
        self._last_push_step = torch.zeros(n, dtype=torch.long, device=dev)
        self._active_steps = round(cfg.pushes.active_s / self.policy_dt)
        self.num_pushes = torch.zeros((), device=dev)
        self._pushed = torch.zeros(n, dtype=torch.bool, device=dev)
        self._all = torch.ones(n, dtype=torch.bool, device=dev)
        lo, hi = cfg.pushes.interval_s
        self._push_steps = (max(1, round(lo / self.policy_dt)), max(1, round(hi / self.policy_dt)))
        self._reset_pushes(self._all)
        self._build_privileged_meta()

    # -- setup ----------------------------------------------------------------------------------------
    def _row(self, row: TableRow) -> Any:
        return getattr(self.cfg, row.name)

    def _index_model(self, mjm: mujoco.MjModel, robot: Any, ground_geoms: Sequence[str]) -> None:
        """Body, geom, dof and actuator indices and the nominal model (from the host MjModel, never from the
        randomized fields)."""
        dev = self.device

        def body_id(name: str) -> int:
            i = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, name)
            if i < 0:
                raise ValueError(f"randomization: body {name!r} not in the model")
            return i

        self._base = body_id(robot.base_body)
        self._hands = [body_id(b) for b in robot.hand_bodies]
        robot_bodies = [i for i in range(1, mjm.nbody) if mjm.body_rootid[i] == self._base]
        self._links = [i for i in robot_bodies if i != self._base and i not in self._hands]
        ground = []
        for g in ground_geoms:
            i = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, g)
            if i < 0:
                raise ValueError(f"randomization.ground_friction: ground geom {g!r} not in the model")
            ground.append(i)
        rb = set(robot_bodies)
        touching = [
            i for i in range(mjm.ngeom) if mjm.geom_bodyid[i] in rb and any(
                (mjm.geom_contype[i] & mjm.geom_conaffinity[g]) or (mjm.geom_contype[g] & mjm.geom_conaffinity[i])
                for g in ground)
        ]
        self._contact_geoms_np = np.array(ground + touching, dtype=np.int64)
        self._dofs_np = robot.dof_adr(mjm).astype(np.int64)
        try:
            self._acts_np = np.array([mjm.actuator(name).id for name in robot.joint_names], dtype=np.int64)
        except KeyError as e:
            raise ValueError(f"randomization.pd_factors: no actuator named after joint ({e})") from None
        jnt = mjm.body_jntadr[self._base]
        if jnt < 0 or mjm.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"randomization.push_lin_vel_xy: base body {robot.base_body!r} has no free joint")
        self._vadr = int(mjm.jnt_dofadr[jnt])
        lt = lambda a: torch.as_tensor(np.asarray(a, dtype=np.int64), device=dev)  # noqa: E731
        self._cg, self._dofs, self._acts = lt(self._contact_geoms_np), lt(self._dofs_np), lt(self._acts_np)
        self._links_t, self._hands_t = lt(self._links), lt(self._hands)
        chains = [_chain(mjm.body_parentid, h) for h in self._hands]  # each hand and the bodies above it
        self._hand_subtrees = torch.tensor([[float(b in c) for b in range(mjm.nbody)] for c in chains], device=dev)
        """[2, nbody]: 1 where a body's subtree holds the hand (``body_subtreemass``; ``CarriedBoxRow.hold``)."""
        self._leg_ids = lt(np.arange(LEGS))
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=dev)  # noqa: E731
        self._nom = {f: f32(getattr(mjm, f)) for t in self.targets.values() for f in t.fields}
        self._kp, self._kd = f32(robot.kp), f32(robot.kd)
        self._m_base = float(mjm.body_mass[self._base])
        self._m_hand = np.asarray(mjm.body_mass[self._hands], dtype=np.float64)
        self._mu_nom = float(mjm.geom_friction[self._contact_geoms_np, 0].max())
        self._zeta_nom = float(np.mean(mjm.geom_solref[self._contact_geoms_np, 1]))
        if self._m_base <= 0 or (self._m_hand <= 0).any():
            raise ValueError("randomization.base_mass_offset: base/hand bodies need a positive nominal mass")

    def _bind_targets(self) -> None:
        """The batched model fields of every target; a target no active row writes may be unbatched (skipped)."""
        n, c, sim = self.num_worlds, self.cfg, self.sim
        self._fields: dict[str, Tensor | None] = {}
        self._targets_on: dict[str, bool] = {}
        const = False
        for r in self.rows:
            unknown = [t for t in r.writes if t not in self.targets]
            if unknown:
                raise ValueError(f"randomization.{r.name}: writes unknown model target(s) {unknown}; "
                                 f"known: {list(self.targets)}")
        for name, target in self.targets.items():
            on = [r.name for r in self.rows if name in r.writes and c.is_on(r.name)]
            const |= bool(on) and target.set_const
            ok = True
            for f in target.fields:
                t = sim.model_field(f)
                if t.shape[0] != n or t.dim() != self._nom[f].dim() + 1:
                    if on:
                        raise ValueError(f"randomization.{on[0]}: model field {f!r} is not batched per world; "
                                         f"add it to SimConfig.batched_fields")
                    ok = False
            self._targets_on[name] = ok
            for f in target.fields:
                self._fields[f] = sim.model_field(f) if ok else None
        for f in ("body_subtreemass", "body_invweight0", "dof_invweight0"):
            if const and sim.model_field(f).shape[0] != n:
                raise ValueError(f"randomization: set_const output {f!r} must be batched (SimConfig.batched_fields)")
        sub = sim.model_field("body_subtreemass")
        self._subtreemass = sub if sub.dim() == 2 and sub.shape[0] == n else None

    def _make_state(self) -> None:
        n, dims = self.num_worlds, {"joints": self.num_joints, "links": len(self._links)}
        self._settable: dict[str, TableRow] = {}
        for row in self.rows:
            for name, st in row.state.items():
                if name in self.__dict__:
                    raise ValueError(f"randomization.{row.name}: state {name!r} is already taken")
                shape = (n, *(dims[s] if isinstance(s, str) else s for s in st.shape))
                if callable(st.init):
                    t = st.init(self).to(device=self.device, dtype=st.dtype).expand(shape).clone()
                else:
                    t = torch.full(shape, st.init, dtype=st.dtype, device=self.device)
                setattr(self, name, t)
                if st.settable:
                    self._settable[name] = row

    def nominal(self, field: str) -> Tensor:
        """A fresh [N, ...] copy of the nominal model field ``field`` (what every write starts from)."""
        t = self._nom[field]
        return t.expand(self.num_worlds, *t.shape).clone()

    def delay_steps(self, row: Any) -> tuple[int, int]:
        """A latency row's range (ms) as whole physics steps ceil(lo / dt) .. floor(hi / dt)."""
        lo = math.ceil(row.lo * 1e-3 / self.physics_dt - 1e-6)
        hi = math.floor(row.hi * 1e-3 / self.physics_dt + 1e-6)
        if lo > hi:  # range narrower than one physics step
            lo = hi = round(0.5 * (row.lo + row.hi) * 1e-3 / self.physics_dt)
        return lo, hi

    # -- the generic sampler and writer ---------------------------------------------------------------
    def _draw(self, row: TableRow) -> dict[str, Tensor]:
        return row.draw(Draw(self, self._row(row)))

    def _assign(self, values: Mapping[str, Tensor], mask: Tensor | None = None) -> None:
        for attr, v in values.items():
            cur = getattr(self, attr)
            v = v.to(cur.dtype)
            if mask is not None:
                v = torch.where(mask.view(-1, *([1] * (cur.dim() - 1))), v, cur)
            cur.copy_(v)

    def _write(self, target: str) -> None:
        """Rebuild ``target`` from the nominal model, apply the rows that write it (in order), store it."""
        if not self._targets_on[target]:
            return
        t = self.targets[target]
        w = t.start(self)
        for row in self.rows:
            if target in row.writes and (row.write_when_off or self._active[row.name]):
                row.write(w, self)
        for f, v in t.finish(self, w).items():
            self._fields[f].copy_(v)

    # -- public API -----------------------------------------------------------------------------------
    def startup(self) -> None:
        """Sample the ``sampled: startup`` rows for all worlds (Table III), write the model fields from the
        nominal model, run ``sim.set_const()``, then :meth:`reset` all worlds (the ``sampled: reset`` rows).
        Repeatable: nothing compounds."""
        for row in self.rows:
            if self.cfg.is_on(row.name) and row.sampled(self._row(row)) == "startup":
                self._assign(self._draw(row))
        for target in self.targets:
            self._write(target)
        self.sim.set_const()
        self.reset(self._all)

    def reset(self, mask: Tensor | None = None) -> None:
        """Resample the per-episode rows (``sampled: reset``) and push timers of the worlds in
        ``mask`` (bool [N]; None = all). No host sync: samples all worlds, keeps via where."""
        mask = self._all if mask is None else mask.to(device=self.device, dtype=torch.bool)
        for row in self._reset_rows:
            self._assign(self._draw(row), mask)
        for target in self._reset_targets:
            self._write(target)
        self._reset_pushes(mask)

    def _reset_pushes(self, mask: Tensor) -> None:
        a, b = self._push_steps
        nxt = torch.randint(a, b + 1, (self.num_worlds,), generator=self.gen, device=self.device)
        self.next_push_step.copy_(torch.where(mask, nxt, self.next_push_step))
        for row in self._interval_rows:
            self._assign({k: torch.zeros_like(getattr(self, k)) for k in row.state}, mask)
        self._last_push_step.copy_(torch.where(mask, torch.zeros_like(self._last_push_step), self._last_push_step))
        self.time_since_push.copy_(torch.where(mask, torch.zeros_like(self.time_since_push), self.time_since_push))
        self._pushed.copy_(self._pushed & ~mask)
        self.push_active.copy_(self.push_active & ~mask)

    def pushed_within(self, seconds: float) -> Tensor:
        """[N] bool: world was pushed in this episode, at most ``seconds`` ago (eval's fall causes)."""
        return self._pushed & (self.time_since_push <= seconds)

    @property
    def push_on(self) -> Tensor:
        """[N] float32: 1 while ``push_active`` (the critic sees the last push's velocities then)."""
        return self.push_active.to(torch.float32)

    def step(self, episode_step: Tensor) -> None:
        """Once per policy step: push the worlds whose timer fired (``episode_step >= next_push_step``; the next
        one U[interval_s] later) with the interval rows (Table III push rows). ``episode_step``: long [N]."""
        n, dev = self.num_worlds, self.device
        ep = episode_step.to(device=dev, dtype=torch.long)
        if self.cfg.is_on("pushes"):
            fire = ep >= self.next_push_step
            pushes = [(row, self._draw(row) if self.cfg.is_on(row.name)
                       else {k: torch.zeros_like(getattr(self, k)) for k in row.state}) for row in self._interval_rows]
            for row, values in pushes:
                row.kick(self, values, fire)
            for _, values in pushes:
                self._assign(values, fire)
            self._last_push_step.copy_(torch.where(fire, ep, self._last_push_step))
            self._pushed.copy_(self._pushed | fire)
            lo, hi = self._push_steps
            nxt = ep + torch.randint(lo, hi + 1, (n,), generator=self.gen, device=dev)
            self.next_push_step.copy_(torch.where(fire, nxt, self.next_push_step))
            self.num_pushes.copy_(fire.sum())
        since = ep - self._last_push_step
        self.time_since_push.copy_(since.to(torch.float32) * self.policy_dt)
        self.push_active.copy_(self._pushed & (since < self._active_steps))

    def update_level(self, tracking: Tensor, timed_out: Tensor, fell: Tensor) -> None:
        """Per-world ℓ_i update at episode ends (:class:`LevelCurriculum`), before the reset draws the next
        episode: ``tracking`` [N] mean lin-vel tracking kernel of the ending episode, ``timed_out`` [N] it
        lasted the full episode, ``fell`` [N] it ended in a fall. In place, no host sync. Off: no-op."""
        cur = self.cfg.curriculum
        if not cur.enabled:
            return
        up = timed_out & (tracking >= cur.success_ratio)
        step = torch.where(up, cur.level_step, torch.where(fell, -cur.level_step, 0.0))
        self.level.copy_((self.level + step).clamp(0.0, 1.0))

    def set_levels(self, levels: Tensor | float) -> None:
        """Hold world i at level ``levels[i]`` (or all at one level) from the next reset draw on. Refused while a
        live curriculum would move them (``curriculum.enabled`` with ``level_step > 0``)."""
        cur = self.cfg.curriculum
        if cur.enabled and cur.level_step > 0:
            raise ValueError("set_levels: the randomization curriculum is live (level_step > 0) and would move the "
                             "levels; build the env with randomization.at_level(cfg, L) or curriculum.enabled=false")
        lv = torch.as_tensor(levels, dtype=self.level.dtype, device=self.device).expand(self.num_worlds)
        if not bool(((lv >= 0) & (lv <= 1)).all()):  # setup-time check
            raise ValueError("randomization levels must lie in [0, 1]")
        self.level.copy_(lv)

    def state_dict(self) -> dict:
        return {"level": float(self.level.mean()), "levels": self.level.detach().cpu().clone()}

    def load_state_dict(self, state: dict) -> None:
        """Per-world levels when the world count matches, else every world at the saved mean (also for
        checkpoints from before the per-world levels, which hold one ``level``)."""
        if not (self.cfg.curriculum.enabled and "level" in state):
            return
        levels = state.get("levels")
        if torch.is_tensor(levels) and levels.shape == self.level.shape:
            self.level.copy_(levels.to(self.level))
        else:
            why = (f"it holds {levels.shape[0]} worlds' levels, this env has {self.num_worlds}"
                   if torch.is_tensor(levels) else "it holds one global level")
            log.warning("randomization curriculum: %s, so every world starts at the saved mean level %.3f",
                        why, float(state["level"]))
            self.level.fill_(float(state["level"]))

    def write_box_load(self, load: Tensor) -> None:
        """Put the share ``load`` [N] (0..1) of each world's carried box on its hands now (``box_load``; in place,
        per policy step, no host sync): :meth:`CarriedBoxRow.hold <lalo.env.randomization_table.CarriedBoxRow.hold>`,
        called by :mod:`lalo.env.task_motions`; docs/task.md."""
        CarriedBoxRow.hold(self, load)

    def set_param(self, name: str, value: Tensor | float | Sequence[float]) -> None:
        """Override per-world values (effective units, broadcast to the attribute's shape) and
        write them to the model, e.g. ``set_param("ground_friction", [0.1, 3.0, ...])`` for an
        evaluation sweep; the row is written from then on even if disabled. ``restitution``
        takes e (mapped and clamped). Host-side (may sync): not for the step loop."""
        row = self._settable.get(name)
        if row is None:
            known = list(self._settable)
            raise KeyError(f"unknown randomization parameter {name!r}{suggest(name, known)}; known: {known}")
        cur = getattr(self, name)
        v = torch.as_tensor(value, device=self.device, dtype=cur.dtype)
        if v.dim() == 1 and cur.dim() > 1 and v.shape[0] == self.num_worlds:
            v = v[:, None]
        row.set_value(self, name, v.expand_as(cur))
        off = [f for t in row.writes if not self._targets_on[t] for f in self.targets[t].fields]
        if off:
            raise ValueError(f"randomization.{row.name}: model fields {tuple(off)} are not batched per world")
        self._active[row.name] = True
        for target in row.writes:
            self._write(target)
        if any(self.targets[t].set_const for t in row.writes):
            self.sim.set_const()

    # -- critic / logging -----------------------------------------------------------------------------
    def _build_privileged_meta(self) -> None:
        """The critic columns of all rows (and the push timer's), placed at their declared ``at``."""
        cols = [(c, row) for row in self.rows for c in row.privileged] + [(PUSH_ACTIVE, None)]
        placed = sorted((p for p in cols if p[0].at is not None), key=lambda p: p[0].at)
        ordered = placed + [p for p in cols if p[0].at is None]
        names: list[str] = []
        center: list[float] = []
        scale: list[float] = []
        for c, row in ordered:
            if c.at is not None and c.at != len(names):
                raise ValueError(f"randomization.{row.name if row else 'pushes'}: privileged columns declared at "
                                 f"{c.at}, but the columns before them end at {len(names)} (gap or overlap)")
            cn = tuple(c.names(self.robot) if callable(c.names) else c.names)
            ch = _norm(c, row)
            names += cn
            center += [ch[0]] * len(cn)
            scale += [ch[1]] * len(cn)
        if len(set(names)) != len(names):
            raise ValueError(f"randomization: privileged column names repeat: {names}")
        self._columns = tuple(c for c, _ in ordered)
        self.privileged_names: tuple[str, ...] = tuple(names)
        """Names of the :meth:`privileged` columns."""
        self._p_center = torch.tensor(center, device=self.device)
        self._p_scale = torch.tensor(scale, device=self.device)
        factors = [f for row in self.rows for f in row.factors]
        index = [(f, self._factor_cols(f)) for f in factors]
        self._factors = tuple(sorted(index, key=lambda p: p[1][0]))  # in column order
        self._factor_index = [(torch.tensor(cols, device=self.device), f.how) for f, cols in self._factors]

    def _factor_cols(self, f: Any) -> list[int]:
        cols = [i for i, n in enumerate(self.privileged_names)
                if any(n == k or (k.endswith("_") and n.startswith(k)) for k in f.columns)]
        if not cols:
            raise ValueError(f"randomization: factor {f.name!r} names no privileged column ({f.columns})")
        return cols

    @property
    def privileged_dim(self) -> int:
        """Width of :meth:`privileged` (52 for Table III; independent of the config)."""
        return len(self.privileged_names)

    def privileged_raw(self) -> Tensor:
        """[N, P] privileged parameters in physical units (latencies in seconds)."""
        return torch.cat([c.value(self) for c in self._columns], dim=1)

    def privileged(self) -> Tensor:
        """[N, privileged_dim] normalized randomization parameters for the critic:
        (v - c) / h with c, h the centre and half-width of the Table III range (fixed, not the
        configured range); push velocities are those of the last push while ``push_active``."""
        return (self.privileged_raw() - self._p_center) / self._p_scale

    def factor_spec(self) -> list[tuple[str, str, float, float]]:
        """``(name, unit, lo, hi)`` of each :meth:`factors` column; [lo, hi] is Table III's range (leg
        means of the per-joint PD/torque factors; both hands' mass offsets summed)."""
        out = []
        for f, cols in self._factors:
            c, h = float(self._p_center[cols[0]]), float(self._p_scale[cols[0]])
            k = len(cols) if f.how == "sum" else 1
            out.append((f.name, f.unit, k * (c - h), k * (c + h)))
        return out

    def factors(self) -> Tensor:
        """[N, F] each world's current randomization draws condensed to :meth:`factor_spec`'s columns
        (physical units), for attributing falls to table rows. No host sync."""
        raw = self.privileged_raw()
        return torch.stack([raw.index_select(1, i).sum(1) if how == "sum" else raw.index_select(1, i).mean(1)
                            for i, how in self._factor_index], dim=1)

    def log_stats(self) -> dict[str, Tensor]:
        """Scalar tensors for ``extras["log"]`` (no host sync): the rows' ``log`` keys, pushes, curriculum."""
        out = {f"randomization/{k}": fn(self) for row in self.rows for k, fn in row.log.items()}
        out.update({
            "randomization/pushes": self.num_pushes.clone(),
            "randomization/push_active": self.push_on.mean(),
            "Curriculum/randomization_level": self.level.mean(),
            "Curriculum/randomization_full_fraction": (self.level >= 1.0).to(torch.float32).mean(),
        })
        return out


def _chain(parent: np.ndarray, body: int) -> set[int]:
    """``body`` and the bodies above it in the kinematic tree, up to the world body 0."""
    out = {body}
    while body != 0:
        body = int(parent[body])
        out.add(body)
    return out


def _norm(c: Columns, row: TableRow | None) -> tuple[float, float]:
    """(centre, half-width) of columns ``c``, from the row's Table III (default) range."""
    if isinstance(c.norm, tuple):
        return c.norm
    lo, hi = row.config.range
    if c.norm == "magnitude":
        return 0.0, hi
    if c.norm != "range":
        raise ValueError(f"randomization.{row.name}: unknown column norm {c.norm!r}")
    return (lo + hi) / 2 * c.unit_scale, (hi - lo) / 2 * c.unit_scale
