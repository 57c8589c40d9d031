"""Reward landscape: is the wanted gait the best-paid behaviour for every command class?

A reward table teaches what it pays for. This runs the *configured* env (the Hydra config
``lalo-train`` would use, with any overrides; randomization and observation noise off) with one
world per (command class, behaviour) pair, all in one batch, and reports each behaviour's reward
per second while it is up:

- ``stand``: zero residual actions, the legs held at q_off(z*) (§III-B): the cheapest fallback,
  and what a policy that never leaves the stand pose earns. Unassisted.
- ``follow``: the wanted gait. The legs are driven to the kinematic reference q_ref (§III-B) of
  the *commanded* velocity (the next policy step's), and a **harness** keeps the pelvis on the
  commanded path: upright, at z*, moving at the commanded velocity and yaw rate. The harness is
  the robot's ``harness`` scene: a soft weld (solref 0.02 s) from the pelvis to a mocap body that
  this tool moves along the path, solved implicitly by the simulator at every physics step. It
  stands in for the balance a trained policy supplies; its mean force and torque are reported
  (``assist_N``, ``assist_Nm``) so the help it gives is visible. Its height integrates the weld's
  vertical force (:data:`HEIGHT_GAIN`), so the legs carry the weight and pay the torque of it. For the stand and squat classes
  this is the stand reference.
- ``in_place``: a cheaper fallback: the gait of a zero walk command (stepping in place),
  harnessed in place, whatever the command.
- ``half``: a cheaper fallback: the reference at half the commanded velocity, harnessed on that
  slower path.

The recipe passes when, for every class, ``follow`` beats every fallback that moves differently
(:func:`fallbacks`) by a clear margin (``tests/eval/test_reward_landscape.py``)::

    python -m lalo.eval.reward_landscape                       # the default recipe (conf/)
    python -m lalo.eval.reward_landscape recipe=paper          # the 2026-12-14 policy's recipe
    python -m lalo.eval.reward_landscape reward.terms.lin_vel_tracking.sigma=8 --duration 3

Harnessed behaviours earn terms a free robot would also earn for the same motion (tracking,
contacts, imitation) and pay what the motion costs (torques, impacts, slip), measured by the
real simulator; they do not pay for the balance the harness gives, which is the policy's job.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

BEHAVIOURS = ("stand", "follow", "in_place", "half")
HEIGHT_GAIN = 5e-6
"""m/N per policy step: the harness height integrates the weld's vertical force (about 0.2 of the weld's
compliance per step), so that on average the weld neither holds up nor presses down the robot: it guides the
pelvis's path, yaw and tilt, and the legs carry the weight and pay its torque."""
FALLBACKS = ("stand", "in_place", "half")


@dataclasses.dataclass(frozen=True)
class CommandClass:
    """One command class of the landscape: a fixed command [vx*, vy*, wz*, z_b*] in one mode."""

    name: str
    command: tuple[float, float, float, float]
    mode: str = "walk"  # walk | stand | squat (lalo.env.commands.MODES)


COMMAND_CLASSES = (
    CommandClass("in_place", (0.0, 0.0, 0.0, 0.85)),
    CommandClass("slow_forward", (0.15, 0.0, 0.0, 0.85)),
    CommandClass("forward", (0.6, 0.0, 0.0, 0.85)),
    CommandClass("backward", (-0.4, 0.0, 0.0, 0.85)),
    CommandClass("lateral", (0.0, 0.3, 0.0, 0.85)),
    CommandClass("turn", (0.0, 0.0, 0.6, 0.85)),
    CommandClass("stand", (0.0, 0.0, 0.0, 0.891), "stand"),
    CommandClass("squat", (0.0, 0.0, 0.0, 0.70), "squat"),
)
"""The issue's classes: zero walk command, slow forward 0.15 m/s, forward, backward, pure lateral, turn in
place, stand, squat."""


@dataclasses.dataclass
class Cell:
    """What one behaviour earned under one command class."""

    command_class: str
    behaviour: str
    per_second: dict[str, float]  # weighted term, reward per second while up
    mean_alive_s: float
    assist_N: float               # mean |harness force| (0 for unassisted behaviours)
    assist_Nm: float              # mean |harness torque|

    @property
    def total(self) -> float:
        return sum(self.per_second.values())


def fallbacks(cc: CommandClass) -> tuple[str, ...]:
    """The fallbacks that move differently from ``follow`` under ``cc``: at a zero walk command ``half`` and
    ``in_place`` are ``follow`` itself; in the stand and squat modes ``follow`` stands, so stepping in place is the
    one fallback (``stand`` is the same gait without the harness)."""
    if cc.mode != "walk":
        return ("in_place",)
    if not any(cc.command[:3]):
        return ("stand",)
    return FALLBACKS


@dataclasses.dataclass
class Landscape:
    cells: list[Cell]
    duration: float
    body_weight_N: float
    command_classes: dict[str, CommandClass]

    def cell(self, command_class: str, behaviour: str) -> Cell:
        for c in self.cells:
            if c.command_class == command_class and c.behaviour == behaviour:
                return c
        raise KeyError(f"no cell ({command_class!r}, {behaviour!r})")

    def margin(self, command_class: str) -> tuple[float, str]:
        """follow's total minus the best distinct fallback's (:func:`fallbacks`), and that fallback's name."""
        follow = self.cell(command_class, "follow").total
        cc = self.command_classes[command_class]
        best = max((self.cell(command_class, b) for b in fallbacks(cc)), key=lambda c: c.total)
        return follow - best.total, best.behaviour

    def table(self) -> str:
        """Markdown: one row per class, totals per behaviour, the margin of ``follow`` over the best fallback."""
        classes = list(dict.fromkeys(c.command_class for c in self.cells))
        head = "| class | command | " + " | ".join(BEHAVIOURS) + " | follow − best fallback | assist (% weight) |"
        rows = [head, "|---|---|" + "---:|" * (len(BEHAVIOURS) + 2)]
        for k in classes:
            cmd = self.cell(k, "follow")
            m, best = self.margin(k)
            cc = self.command_classes[k]
            cmd_txt = f"{list(cc.command)} {cc.mode}"
            rows.append(f"| {k} | {cmd_txt} | " + " | ".join(f"{self.cell(k, b).total:+.2f}" for b in BEHAVIOURS)
                        + f" | **{m:+.2f}** ({best}) | {100 * cmd.assist_N / self.body_weight_N:.0f} |")
        return "\n".join(rows)

    def term_table(self, command_class: str) -> str:
        """Markdown: per-term reward/s of every behaviour for one class."""
        cells = [self.cell(command_class, b) for b in BEHAVIOURS]
        rows = [f"| term ({command_class}) | " + " | ".join(BEHAVIOURS) + " |", "|---|" + "---:|" * len(BEHAVIOURS)]
        rows += [f"| {n} | " + " | ".join(f"{c.per_second[n]:+.3f}" for c in cells) + " |" for n in cells[0].per_second]
        rows.append("| **total** | " + " | ".join(f"**{c.total:+.3f}**" for c in cells) + " |")
        return "\n".join(rows)


def compose_env_config(overrides: list[str] | None = None) -> dict:
    """The env config ``lalo-train <overrides>`` would build (reward and randomization included)."""
    from lalo.learning.launch import compose_train_config, env_config

    return env_config(compose_train_config(overrides or []))


def _quat_yaw(yaw: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], 1)


def reward_landscape(env_overrides: list[str] | None = None, classes: tuple[CommandClass, ...] = COMMAND_CLASSES,
                     duration: float = 2.0, warmup: float = 0.5, device: str = "cpu",
                     env_cfg: dict | None = None) -> Landscape:
    """Run every behaviour of :data:`BEHAVIOURS` under every class in one batched env; the first ``warmup``
    seconds (the start from the stand pose) are not counted."""
    import lalo
    from lalo.env.commands import MODES
    from lalo.eval.reward_budget import recorded_terms
    from lalo.env.randomization import NOMINAL_CONFIG_PATH, load_config

    if duration <= 0 or warmup < 0:
        raise ValueError(f"duration must be > 0 and warmup >= 0, got {duration}, {warmup}")
    cfg = dict(env_cfg) if env_cfg is not None else compose_env_config(env_overrides)
    cfg["randomization"] = load_config(NOMINAL_CONFIG_PATH)
    cfg["observations"] = {**(cfg.get("observations") or {}), "noise": False}
    cfg["upper_body_curriculum"] = {**(cfg.get("upper_body_curriculum") or {}), "mode": "default"}
    cases = [(k, b) for k in classes for b in BEHAVIOURS]
    n = len(cases)
    cfg["sim"] = {**(cfg.get("sim") or {}), "num_worlds": n, "device": device, "graph_step": False}
    cfg["scene"] = "harness"
    env = lalo.make_env(cfg)
    dev = env.device
    cmd = torch.tensor([k.command for k, _ in cases], dtype=torch.float32, device=dev)
    mode = torch.tensor([MODES.index(k.mode) for k, _ in cases], dtype=torch.long, device=dev)
    beh = [b for _, b in cases]
    is_b = {b: torch.tensor([x == b for x in beh], device=dev) for b in BEHAVIOURS}
    # the command each behaviour's legs and harness follow
    scale = torch.ones(n, 1, device=dev)
    scale[is_b["in_place"]] = 0.0
    scale[is_b["half"]] = 0.5
    own = torch.cat([cmd[:, :3] * scale, cmd[:, 3:]], 1)
    own_standing = mode != 0  # stand/squat classes stand in every behaviour but in_place
    own_standing = own_standing & ~is_b["in_place"]
    harnessed = ~is_b["stand"]

    import warp as wp

    d = env.sim.d
    mocap_pos, mocap_quat = wp.to_torch(d.mocap_pos), wp.to_torch(d.mocap_quat)
    efc_type, efc_force = wp.to_torch(d.efc.type), wp.to_torch(d.efc.force)
    eq_active = wp.to_torch(d.eq_active)
    nefc = wp.to_torch(d.nefc)
    row = torch.arange(efc_type.shape[1], device=efc_type.device)
    env.reset()
    env.set_command(cmd, mode=mode)
    steps_per_cycle = env.reference.cfg.cycle_time / env.dt
    p_ref = env.sim.qpos[:, 0:2].clone()
    yaw_ref = 2 * torch.atan2(env.sim.qpos[:, 6], env.sim.qpos[:, 3])
    z_ref = own[:, 3].clone()
    mocap_pos[:, 0, :2], mocap_pos[:, 0, 2] = p_ref, z_ref
    mocap_quat[:, 0] = _quat_yaw(yaw_ref)
    eq_active[:, 0] = harnessed.to(eq_active.dtype)
    sums: dict[str, torch.Tensor] = {}
    alive = torch.ones(n, dtype=torch.bool, device=dev)
    up = torch.zeros(n, device=dev)
    force_sum, torque_sum = torch.zeros(n, device=dev), torch.zeros(n, device=dev)
    warm_steps = int(round(warmup / env.dt))
    with recorded_terms(env) as last:
        for k in range(warm_steps + int(round(duration / env.dt))):
            # legs: the reference of each behaviour's own command at the next policy step
            ref = env.reference.compute(own, own_standing, phase=env.reference.phase + 1.0 / steps_per_cycle)
            actions = (ref.q_ref - env._leg_nominal) / env.cfg.actions.scale
            actions = torch.where(is_b["stand"].unsqueeze(1), torch.zeros_like(actions), actions)
            # harness: the mocap body on the behaviour's commanded path (the weld pulls the pelvis to it)
            c, s_ = torch.cos(yaw_ref), torch.sin(yaw_ref)
            v_ref = torch.stack([c * own[:, 0] - s_ * own[:, 1], s_ * own[:, 0] + c * own[:, 1]], 1)
            p_ref = p_ref + v_ref * env.dt  # where the pelvis should be after this step
            yaw_ref = yaw_ref + own[:, 2] * env.dt
            mocap_pos[:, 0, :2] = p_ref
            mocap_pos[:, 0, 2] = z_ref
            mocap_quat[:, 0] = _quat_yaw(yaw_ref)
            _, _, dones, _ = env.step(actions)
            env.set_command(cmd, mode=mode)
            is_eq = (efc_type == 0) & (row < nefc.unsqueeze(1))  # the weld's rows: 3 translation, then 3 rotation
            eq_row = is_eq.cumsum(1) * is_eq
            f_z = torch.where(eq_row == 3, efc_force, 0.0).sum(1)  # > 0 presses the pelvis down
            z_ref += HEIGHT_GAIN * f_z
            if k < warm_steps:
                continue
            for name, value in last.items():
                sums[name] = sums.get(name, 0.0) + value * alive
            up += alive
            force_sum += torch.where((eq_row >= 1) & (eq_row <= 3), efc_force, 0.0).norm(dim=1) * alive
            torque_sum += torch.where(eq_row >= 4, efc_force, 0.0).norm(dim=1) * alive
            alive &= ~dones
    weight = env.robot.weight(env.sim.mjm)
    cells = []
    up_s = up.clamp(min=1) * env.dt
    for i, (k, b) in enumerate(cases):
        cells.append(Cell(command_class=k.name, behaviour=b,
                          per_second={name: float(v[i]) / float(up_s[i]) for name, v in sums.items()},
                          mean_alive_s=float(up[i]) * env.dt, assist_N=float(force_sum[i] / up[i].clamp(min=1)),
                          assist_Nm=float(torque_sum[i] / up[i].clamp(min=1))))
    return Landscape(cells=cells, duration=duration, body_weight_N=weight, command_classes={c.name: c for c in classes})


def main(argv: list[str] | None = None) -> Landscape:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("overrides", nargs="*", help="Hydra overrides of the training config (recipe=..., reward.terms...)")
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--warmup", type=float, default=0.5)
    p.add_argument("--classes", nargs="+", default=None, help=f"subset of {[c.name for c in COMMAND_CLASSES]}")
    p.add_argument("--terms", nargs="*", default=None, help="also print the per-term table of these classes")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    classes = COMMAND_CLASSES
    if a.classes:
        known = {c.name: c for c in COMMAND_CLASSES}
        bad = [k for k in a.classes if k not in known]
        if bad:
            p.error(f"unknown class(es) {bad}; known: {list(known)}")
        classes = tuple(known[k] for k in a.classes)
    land = reward_landscape(a.overrides, classes, a.duration, a.warmup, a.device)
    print(f"reward landscape ({' '.join(a.overrides) or 'default recipe'}), {a.duration} s after {a.warmup} s, "
          f"randomization off; reward/s while up")
    print(land.table())
    for k in a.terms or []:
        print()
        print(land.term_table(k))
    if a.json:
        a.json.write_text(json.dumps([dataclasses.asdict(c) | {"total": c.total} for c in land.cells], indent=1))
    return land


if __name__ == "__main__":
    main()
