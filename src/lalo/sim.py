"""MuJoCo Warp simulation of N worlds with a graph-captured decimation loop.

One call of :meth:`Simulator.step` advances every world by ``decimation`` physics steps
(PD at 500 Hz under a 100 Hz policy with the defaults). Per physics substep ``k`` the
control comes from ``ctrl_substeps[k]`` (written by the caller in torch before the step: this
is how action latency is resolved at physics-step resolution), and ``qpos``/``qvel``/
``sensordata`` of every substep are recorded into ``*_substeps[k]`` (how observation latency
is resolved). On CUDA the whole loop is one CUDA graph; no Python runs per substep and
nothing syncs with the host. All torch tensors here are zero-copy views of Warp arrays.
"""
from __future__ import annotations

import dataclasses
import logging
from contextlib import nullcontext as _nullcontext

import mujoco
import torch
import warp as wp

wp.config.quiet = True  # before mujoco_warp initialises Warp
import mujoco_warp as mjw  # noqa: E402

from lalo.config_checks import check_positive_int  # noqa: E402

log = logging.getLogger(__name__)

def _fatal_overflow_mask() -> int:
    """Overflow bits that mean dropped contacts/constraints (physics is wrong): all but the
    solver/line-search iteration limits, which are convergence notices."""
    from mujoco_warp._src.types import OverflowType as O

    bits = int(O.ALL)
    for name in ("ITERATIONS", "LS_ITERATIONS"):
        bits &= ~int(getattr(O, name, 0))
    return bits


FATAL_OVERFLOW = _fatal_overflow_mask()

# Model fields given a per-world leading dimension so that randomization can write them.
DEFAULT_BATCHED_FIELDS = (
    "geom_friction", "geom_solref", "body_mass", "body_ipos", "body_inertia", "dof_armature",
    "dof_frictionloss", "actuator_gainprm", "actuator_biasprm",
    # derived by set_const from mass / inertia / armature: must be batched too
    "body_subtreemass", "body_invweight0", "dof_invweight0",
)


@dataclasses.dataclass
class SimConfig:
    num_worlds: int = 16
    device: str = "cpu"
    decimation: int = 5
    nconmax: int = 32       # contacts per world (pool): 8 sole spheres + undesired contacts of a fall
    njmax: int = 160        # constraint rows per world (pyramidal: 4 per contact, + limits)
    use_graph: bool = True  # CUDA graph of the decimation loop (ignored on CPU)
    graph_step: bool = True  # also capture the torch side of LaloEnv.step as CUDA graphs (needs use_graph)
    # Bitwise run-to-run reproducible GPU physics (MuJoCo Warp ``opt.deterministic``: sorted
    # contacts, canonical constraint rows, order-invariant atomics). Off by default: GPU stepping
    # then accumulates with float atomics in scheduling order, so two runs of one seed drift apart.
    deterministic: bool = False
    batched_fields: tuple[str, ...] = DEFAULT_BATCHED_FIELDS

    def validate(self) -> None:
        for name in ("num_worlds", "decimation", "nconmax", "njmax"):
            check_positive_int(getattr(self, name), f"sim.{name}")


class Simulator:
    """N MuJoCo Warp worlds of one ``mujoco.MjModel``; state exposed as torch views."""

    def __init__(self, mjm: mujoco.MjModel, cfg: SimConfig, keyframe: int | None = 0):
        cfg.validate()
        self.cfg = cfg
        self.mjm = mjm
        self.num_worlds = n = cfg.num_worlds
        self.decimation = cfg.decimation
        self.physics_dt = float(mjm.opt.timestep)
        self.dt = self.physics_dt * cfg.decimation
        self.wp_device = wp.get_device(cfg.device)
        self.device = torch.device("cuda" if self.wp_device.is_cuda else "cpu", self.wp_device.ordinal if self.wp_device.is_cuda else None)
        mjd = mujoco.MjData(mjm)
        if keyframe is not None and mjm.nkey > keyframe:
            mujoco.mj_resetDataKeyframe(mjm, mjd, keyframe)
        mujoco.mj_forward(mjm, mjd)
        self.mjd = mjd
        with wp.ScopedDevice(self.wp_device):
            self.m = mjw.put_model(mjm, batch_sizes={f: n for f in cfg.batched_fields})
            self.m.opt.warn_overflow = 0  # overflow is read from d.overflow, counted and handled
            self.m.opt.deterministic = bool(cfg.deterministic)  # True = DeterminismType.ALL
            self.d = mjw.put_data(mjm, mjd, nworld=n, nconmax=cfg.nconmax, njmax=cfg.njmax)
            k = cfg.decimation
            self._ctrl_sub = wp.zeros((k, n, mjm.nu), dtype=float)
            self._qpos_sub = wp.zeros((k, n, mjm.nq), dtype=float)
            self._qvel_sub = wp.zeros((k, n, mjm.nv), dtype=float)
            self._sens_sub = wp.zeros((k, n, max(mjm.nsensordata, 1)), dtype=float)
        t = wp.to_torch
        # state views (zero-copy)
        self.qpos, self.qvel, self.ctrl = t(self.d.qpos), t(self.d.qvel), t(self.d.ctrl)
        self.sensordata = t(self.d.sensordata)
        self.xfrc_applied = t(self.d.xfrc_applied)
        self.actuator_force = t(self.d.actuator_force)
        self.xpos, self.xquat = t(self.d.xpos), t(self.d.xquat)
        self.overflow = t(self.d.overflow)
        self.qacc_warmstart = t(self.d.qacc_warmstart)
        self.ctrl_substeps = t(self._ctrl_sub)
        self.qpos_substeps, self.qvel_substeps, self.sensordata_substeps = t(self._qpos_sub), t(self._qvel_sub), t(self._sens_sub)
        self.ctrl_substeps.copy_(self.ctrl.unsqueeze(0).expand_as(self.ctrl_substeps))
        # initial state (per-world copies) for resets
        self.qpos0 = torch.tensor(mjd.qpos, dtype=torch.float32, device=self.device)
        self._graph = None
        self.generation = 0  # bumped when model arrays may have been rebound (graphs must be re-captured)
        self._stream = _physics_stream(self.device, self.wp_device) if self.wp_device.is_cuda else None
        self._sensor_slices = {mjm.sensor(i).name: slice(int(mjm.sensor_adr[i]), int(mjm.sensor_adr[i] + mjm.sensor_dim[i])) for i in range(mjm.nsensor)}

    # -- model fields ---------------------------------------------------------------------
    def model_field(self, name: str) -> torch.Tensor:
        """Torch view of a (batched) model field, e.g. ``sim.model_field("geom_friction")``."""
        if not hasattr(self.m, name):
            raise KeyError(f"MuJoCo Warp model has no field {name!r}")
        arr = getattr(self.m, name)
        return wp.to_torch(arr)

    def set_const(self) -> None:
        """Recompute fields derived from mass, inertia, COM and armature after randomization."""
        with wp.ScopedDevice(self.wp_device):
            mjw.set_const(self.m, self.d)
        self._graph = None  # set_const may rebind arrays: re-capture to be safe
        self.generation += 1

    def sensor(self, name: str, data: torch.Tensor | None = None) -> torch.Tensor:
        """Slice of ``sensordata`` (or of a recorded copy of it) for sensor ``name``."""
        if name not in self._sensor_slices:
            raise KeyError(f"no sensor {name!r}; known: {sorted(self._sensor_slices)}")
        return (self.sensordata if data is None else data)[..., self._sensor_slices[name]]

    def sensor_names(self, prefix: str = "") -> list[str]:
        return [s for s in self._sensor_slices if s.startswith(prefix)]

    # -- stepping -------------------------------------------------------------------------
    def _substeps(self) -> None:
        for k in range(self.decimation):
            wp.copy(self.d.ctrl, self._ctrl_sub[k])
            mjw.step(self.m, self.d)
            wp.copy(self._qpos_sub[k], self.d.qpos)
            wp.copy(self._qvel_sub[k], self.d.qvel)
            wp.copy(self._sens_sub[k], self.d.sensordata)

    def step(self) -> None:
        """Advance all worlds by ``decimation`` physics steps (one policy step)."""
        if self._stream is not None:
            with wp.ScopedDevice(self.wp_device), wp.ScopedStream(self._stream):
                self._step_cuda()
        else:
            with wp.ScopedDevice(self.wp_device):
                self._substeps()

    def _step_cuda(self) -> None:
        if not self.cfg.use_graph:
            self._substeps()
            return
        if self._graph is None:
            # this call's physics runs eagerly (compiling kernels, allocating outside the capture);
            # the capture only records, so every call advances the worlds exactly once
            self._substeps()
            try:
                with wp.ScopedCapture() as cap:
                    self._substeps()
            except Exception as exc:  # a capture failure must not stop training: run eagerly, loudly
                log.warning("CUDA graph capture failed (%s: %s); stepping without a graph", type(exc).__name__, exc,
                            exc_info=True)
                self.cfg.use_graph = False
                return
            self._graph = cap.graph
            log.info("captured CUDA graph of %d physics steps", self.decimation)
            return
        wp.capture_launch(self._graph)

    def forward(self) -> None:
        """Recompute kinematics and sensors of the current state (e.g. after a reset)."""
        with wp.ScopedDevice(self.wp_device), wp.ScopedStream(self._stream) if self._stream is not None else _nullcontext():
            mjw.forward(self.m, self.d)

    def reset_worlds(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor | None = None) -> None:
        """Set ``qpos``/``qvel`` of the worlds where ``mask`` is true (no host sync)."""
        m = mask.view(-1, 1)
        self.qpos.copy_(torch.where(m, qpos, self.qpos))
        self.qvel.copy_(torch.where(m, torch.zeros_like(self.qvel) if qvel is None else qvel, self.qvel))
        self.xfrc_applied.copy_(torch.where(m.view(-1, 1, 1), torch.zeros_like(self.xfrc_applied), self.xfrc_applied))
        qacc = self.qacc_warmstart
        qacc.copy_(torch.where(m, torch.zeros_like(qacc), qacc))
        # overflow bits are sticky until mjw.reset_data: clear them for the reset worlds
        self.overflow.copy_(torch.where(mask, torch.zeros_like(self.overflow), self.overflow))


def _physics_stream(device: torch.device, wp_device) -> "wp.Stream":
    """The CUDA stream physics runs on, ordered with torch's work on the zero-copy views.

    torch's default stream is CUDA's legacy NULL stream, on which a graph cannot be captured.
    Warp's own device stream is a *blocking* stream: CUDA orders it with the legacy stream both
    ways, so torch ops before and after a physics step see its results without any sync. Where
    torch runs on a stream of its own (``torch.cuda.stream(s)``), physics shares that stream."""
    current = torch.cuda.current_stream(device)
    if current.cuda_stream == 0:
        return wp.get_stream(wp_device)
    return wp.stream_from_torch(current)
