"""The policies ``lalo-eval`` evaluates: an exported policy, a checkpoint or a run directory resolved to a
:class:`Source` (validated before any simulation), its env config, the env and the loaded policy."""
from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
from pathlib import Path
from typing import Any

from lalo.eval.options import EvalOptions
from lalo.policy_json import MetadataError, check_policy_json

__all__ = ["Source", "build_env", "env_config", "load_policy", "load_runner", "resolve_source", "set_upper_body"]

log = logging.getLogger("lalo.eval")


@dataclasses.dataclass
class Source:
    """One policy to evaluate, resolved from a path."""

    path: str                       # as given
    kind: str                       # "exported" | "checkpoint"
    policy_path: str                # exported dir or checkpoint file
    run_dir: str | None             # the run directory (config.yaml, TensorBoard events) if known
    config: Any = None              # the run's config.yaml (OmegaConf) or None
    metadata: dict | None = None    # policy.json of an exported policy
    label: str = ""
    group: str = "policy"


# ---------------------------------------------------------------------------------------------- sources
def _is_exported_dir(p: Path) -> bool:
    return (p / "policy.pt").exists() or (p / "policy.json").exists()


def _run_config(run_dir: Path) -> Any:
    from omegaconf import OmegaConf

    path = run_dir / "config.yaml"
    try:
        cfg = OmegaConf.load(path)
    except Exception as exc:
        raise ValueError(f"cannot read the run config {str(path)!r}: {exc}") from exc
    if not hasattr(cfg, "keys") or "env" not in cfg:
        raise ValueError(f"{str(path)!r} is not a lalo-train run config (no 'env' section)")
    return cfg


def resolve_source(path: str | Path, group_by: str = "variant") -> Source:
    """Resolve an exported policy dir, a checkpoint file or a run dir; validate it before any simulation.

    Raises:
        FileNotFoundError: the path, or the checkpoint / policy files it should contain, do not exist.
        CheckpointError: the checkpoint is corrupt or not a LaloRunner checkpoint.
        ValueError: an exported policy or a run config that cannot be read.
    """
    from lalo.learning.launch import resolve_checkpoint
    from lalo.learning.export import load_exported_policy
    from lalo.learning.runner import load_checkpoint

    from lalo.policies import resolve_policy_arg

    p = resolve_policy_arg(path)
    if not p.exists():
        raise FileNotFoundError(f"{str(path)!r}: no such exported policy, checkpoint or run directory")
    kind: str
    run_dir: Path | None = None
    metadata = None
    if p.is_file():
        if p.name in ("policy.pt", "policy.json", "policy.onnx"):
            p = p.parent
        else:
            kind, policy = "checkpoint", p
            load_checkpoint(p, map_location="cpu")
            run_dir = p.parent if (p.parent / "config.yaml").is_file() else None
    if p.is_dir():
        if _is_exported_dir(p):
            kind, policy = "exported", p
        elif (p / "config.yaml").is_file() or list(p.glob("model_*.pt")):
            run_dir = p
            try:
                kind, policy = "checkpoint", Path(resolve_checkpoint(str(p)))
            except FileNotFoundError as exc:
                if _is_exported_dir(p / "exported"):
                    kind, policy = "exported", p / "exported"
                elif list(p.glob("model_*.pt")):  # e.g. the ledger's newest checkpoint was moved away
                    raise FileNotFoundError(f"{str(path)!r}: {exc}; pass a checkpoint file (model_<N>.pt) to "
                                            "evaluate another of the run's checkpoints") from None
                else:
                    raise FileNotFoundError(f"{str(path)!r}: run directory without a checkpoint (model_*.pt) "
                                            "or an exported policy (exported/policy.pt)") from None
            if kind == "checkpoint":
                load_checkpoint(policy, map_location="cpu")
        else:
            raise FileNotFoundError(f"{str(path)!r} is neither an exported policy directory (policy.pt + policy.json),"
                                    " a run directory (config.yaml, model_*.pt) nor a checkpoint file")
        if kind == "exported":
            metadata = load_exported_policy(policy).metadata  # FileNotFoundError / ValueError name the file
            check_policy_json(metadata, str(policy / "policy.json"))  # no missing key runs with a default
            if run_dir is None and (policy.parent / "config.yaml").is_file():
                run_dir = policy.parent
    cfg = _run_config(run_dir) if run_dir is not None else None
    if metadata is not None and cfg is not None:  # the run's config builds the env: it must be the export's
        pairs = (("offset", cfg.env.actions.offset), ("action_scale", cfg.env.actions.scale),
                 ("action_clip", cfg.env.actions.clip), ("history_length", cfg.env.observations.history_length))
        for key, want in pairs:
            if metadata[key] != want:
                raise MetadataError(f"{str(policy)!r}: exported with {key} {metadata[key]!r} but "
                                    f"{str(run_dir / 'config.yaml')!r} says {want!r}")
    label = f"{policy.parent.name}/{policy.stem if kind == 'checkpoint' else policy.name}"
    if group_by == "variant":
        group = str(cfg.variant.name) if cfg is not None and "variant" in cfg and "name" in cfg.variant else "policy"
    elif group_by == "source":
        group = label
    else:
        group = "all"
    return Source(path=str(path), kind=kind, policy_path=str(policy), run_dir=str(run_dir) if run_dir else None,
                  config=cfg, metadata=metadata, label=label, group=group)


# ---------------------------------------------------------------------------------------------- env, policy
def _curriculum_mode(upper_body: str) -> str:
    return "curriculum" if upper_body == "curriculum" else "external"  # default and carry: external targets


def env_config(source: Source, opts: EvalOptions, seed: int, device: str, upper_body: str | None = None) -> dict:
    """The env config of ``source`` (its run config, else the defaults + the exported metadata) for evaluation."""
    from omegaconf import OmegaConf

    from lalo.env.config import upgrade_renamed_keys
    from lalo.env.randomization import NOMINAL_CONFIG_PATH, at_level, load_config

    if source.config is not None:
        cfg = source.config
        env_cfg = upgrade_renamed_keys(OmegaConf.to_container(cfg.env, resolve=True))  # runs of earlier key names
        for key in ("reward", "randomization"):
            if key in cfg and cfg[key] is not None:
                env_cfg[key] = OmegaConf.to_container(cfg[key], resolve=True)
        commands = env_cfg.setdefault("commands", {})
        if "height_rate" not in commands:  # runs from before commands.height_rate were trained with height steps
            commands["height_rate"] = None
    else:
        meta = source.metadata  # checked by resolve_source (lalo.policy_json): every key below is present
        if not meta:  # a checkpoint file without its run's config.yaml
            log.warning("%s: no run config.yaml and no policy.json; the env uses the default config", source.path)
            env_cfg = {}
        else:
            env_cfg = _env_config_of_export(meta, source.policy_path)
    if not opts.randomization:
        env_cfg["randomization"] = load_config(NOMINAL_CONFIG_PATH)
    # evaluation meets the full Table III (a training-time curriculum's level < 1 is off), or a fixed level
    env_cfg["randomization"] = at_level(env_cfg.get("randomization") or None, opts.randomization_level)
    env_cfg["sim"] = {**(env_cfg.get("sim") or {}), "num_worlds": int(opts.num_envs), "device": device}
    env_cfg["seed"] = int(seed)
    ub = upper_body or opts.upper_body
    cur = dict(env_cfg.get("upper_body_curriculum") or {})
    cur["mode"] = _curriculum_mode(ub)
    if ub == "curriculum":
        cur.update(rho_init=float(opts.rho), rho_step=0.0)  # frozen intensity
    # the box task's motions are training-time, like the carried box (at_full_table): the protocol's random targets
    cur["task_motion"] = {**(cur.get("task_motion") or {}), "probability": 0.0}
    env_cfg["upper_body_curriculum"] = cur
    return env_cfg


def _env_config_of_export(meta: dict, policy_path: str) -> dict:
    """The env settings an exported policy was trained with, from its (checked) policy.json."""
    command, phase = meta["command"], meta["phase"]
    if not isinstance(command, dict) or "height_rate" not in command:
        raise MetadataError(f"{policy_path}/policy.json: command must state height_rate (m/s, or null for steps)")
    if "training_distribution" in command:  # the commands as trained (exports since 2026-12-18)
        commands = dict(command["training_distribution"])
    else:  # older exports: the height commands as trained, slewing at command.height_rate or steps (null)
        commands = {"height_rate": command["height_rate"]}
    # stepping in place at a zero walk command, or standing there (exports before phase.in_stand_modes: standing)
    commands["step_in_place"] = (phase.get("in_stand_modes", "clock") if isinstance(phase, dict) else "clock") == "zero"
    return {"robot": meta["robot"],
            "actions": {"offset": meta["offset"], "scale": meta["action_scale"], "clip": meta["action_clip"]},
            "observations": {"history_length": int(meta["history_length"])},
            "reference": {"cycle_time": float(meta["gait_cycle_time"])},
            "commands": commands}


def set_upper_body(env: Any, upper_body: str) -> None:
    """Hold the default or the carry pose (env in ``external`` mode); ``curriculum`` needs nothing."""
    import torch

    if upper_body == "curriculum":
        return
    pose = env.robot.pose("carry") if upper_body == "carry" else env.robot.default_pos
    env.set_upper_body_targets(torch.as_tensor(pose, dtype=torch.float32, device=env.device)[env.upper_ids])


def build_env(source: Source, opts: EvalOptions, seed: int, device: str, upper_body: str | None = None) -> Any:
    import lalo

    env = lalo.make_env(env_config(source, opts, seed, device, upper_body))
    set_upper_body(env, upper_body or opts.upper_body)
    return env


def load_runner(source: Source, env: Any) -> Any:
    """A :class:`~lalo.learning.runner.LaloRunner` on ``env`` (the run's agent config, else the defaults) with the
    actor, estimator and iteration of the checkpoint ``source`` loaded (no critic, optimisers or env state)."""
    from lalo.learning.launch import build_train_cfg
    from lalo.learning.runner import LaloRunner, default_train_cfg

    has_agent = source.config is not None and "agent" in source.config
    train_cfg = build_train_cfg(source.config) if has_agent else default_train_cfg()
    train_cfg["num_steps_per_env"] = 1  # no rollout storage needed
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model structure
        runner = LaloRunner(env, train_cfg, log_dir=None, device=str(env.device))
    runner.load(source.policy_path, load_cfg={"actor": True, "estimator": True, "critic": False, "optimizer": False,
                                              "iteration": True, "extra_state": False}, map_location=str(env.device))
    return runner


def load_policy(source: Source, env: Any) -> Any:
    """A callable ``history -> actions`` with ``.estimate(history)``, on the env's device.

    Exported: the TorchScript policy. Checkpoint: a :class:`~lalo.learning.runner.LaloRunner` is built on
    ``env`` (with the run's agent config), the actor and estimator are loaded, and the deployable module
    (the same network the export writes) is returned.
    """
    import torch

    device = str(env.device)
    hist_dim = int(env.get_observations()["history"].shape[-1])
    if source.kind == "exported":
        from lalo.learning.export import load_exported_policy

        policy = load_exported_policy(source.policy_path, device=device)
        if policy.input_dim != hist_dim:
            raise ValueError(f"{source.policy_path!r}: the policy takes a history of {policy.input_dim} values, "
                             f"the env gives {hist_dim}")
        return policy
    from lalo.learning.export import make_deployable_policy

    runner = load_runner(source, env)
    policy = make_deployable_policy(runner).to(device).eval()
    del runner
    for p in policy.parameters():
        p.requires_grad_(False)
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return policy
