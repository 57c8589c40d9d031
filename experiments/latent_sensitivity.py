"""How much a shift of the estimator's latent moves a trained policy (the 2026-12-25 collapses; docs/training.md).

Loads a checkpoint's policy (actor + the estimator it reads) and measures, on the CPU:

* offline, on rollout histories: how alike the latents of different samples are (mean pairwise cosine), the std
  the actor's input normaliser keeps for the latent columns, and how far the mean action moves (in units of the
  policy's action std) when the latent is rotated coherently by ``1 - cos`` = each ``--rotations`` value;
* closed loop (``--closed-loop``): lalo-eval's rollout (full randomization) of the policy as it is and with each
  rotation, same env seed: survival and the direction ratios.

    python experiments/latent_sensitivity.py runs/x/model_500.pt --num-envs 64 --duration 8 --closed-loop

2026-12-25 (checkpoint 500 of the `raw` H100 run, 2-core CPU): pairwise cosine 0.996-1.000, latent std in the
actor's normaliser ~0.066; a rotation of 1 - cos = 0.05 moved the actions 0.75-0.89 std and dropped survival from
0.70 to 0.17 (64 worlds x 8 s); 0.2: survival 0.
"""
from __future__ import annotations

import argparse
import json
import math

import torch


def rotation(dim: int, one_minus_cos: float, seed: int = 0) -> torch.Tensor:
    """An orthogonal matrix that turns *every* vector by the same angle (``dim``/2 plane rotations by θ in a
    random basis), so ``z · (R z) = cos θ`` for every unit ``z``."""
    if dim % 2:
        raise ValueError(f"rotation needs an even dimension, got {dim}")
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(dim, dim, generator=g))
    th = math.acos(1.0 - one_minus_cos)
    b = torch.zeros(dim, dim)
    for i in range(0, dim, 2):
        b[i, i] = b[i + 1, i + 1] = math.cos(th)
        b[i, i + 1], b[i + 1, i] = -math.sin(th), math.sin(th)
    return q @ b @ q.t()


class RotatedLatent(torch.nn.Module):
    """A :class:`lalo.learning.export.DeployablePolicy` whose estimator latent is rotated by ``R`` before the actor."""

    def __init__(self, policy, R: torch.Tensor | None):
        super().__init__()
        self.p, self.R = policy, R

    def estimate(self, history: torch.Tensor) -> torch.Tensor:
        v, h, z = self.p.source(history)
        return torch.cat([v, h, z if self.R is None else z @ self.R.t()], -1)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        p = self.p
        obs, est = history[:, p.input_dim - p.frame_dim:], self.estimate(history)
        x = torch.cat([est, obs], -1) if p.estimate_first else torch.cat([obs, est], -1)
        return p.deterministic_output(p.actor_mlp(p.actor_normalizer(x)))


def main(argv: list[str] | None = None) -> dict:
    from lalo.eval.metrics import metric_config_for_env, rollout
    from lalo.eval.options import EvalOptions
    from lalo.eval.sources import build_env, load_policy, resolve_source

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--duration", type=float, default=8.0, help="closed-loop seconds")
    ap.add_argument("--rotations", type=float, nargs="+", default=[0.01, 0.05, 0.2])
    ap.add_argument("--closed-loop", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    opts = EvalOptions(num_envs=args.num_envs, duration_s=args.duration, device="cpu")
    src = resolve_source(args.checkpoint)
    torch.manual_seed(args.seed)
    env = build_env(src, opts, args.seed, "cpu")
    policy = load_policy(src, env)
    dim = policy.source.latent_dim
    # offline: histories of a short rollout of the policy itself
    hist, obs = [], env.get_observations()
    with torch.inference_mode():
        for _ in range(50):
            obs, *_ = env.step(policy(obs["history"]))
            hist.append(obs["history"].clone())
        h = torch.cat(hist[10:])
        h = h[torch.randperm(h.shape[0], generator=torch.Generator().manual_seed(0))[:4096]]
        zn = torch.nn.functional.normalize(policy.source(h)[2], dim=-1)
        n = zn.shape[0]
        cos = ((zn @ zn.t()).sum() - n).item() / max(1, n * (n - 1))  # mean over distinct pairs
        norm = policy.actor_normalizer
        cols = slice(3 + 1, 4 + dim) if policy.estimate_first else slice(policy.frame_dim + 4, policy.frame_dim + 4 + dim)
        std = float(norm._std.squeeze(0)[cols].mean()) if hasattr(norm, "_std") else float("nan")
        raw = bool(norm._raw.squeeze(0)[cols].all()) if hasattr(norm, "_raw") else False
        ck = torch.load(src.policy_path, map_location="cpu", weights_only=False)
        if "actor_state_dict" not in ck:
            raise SystemExit(f"{args.checkpoint}: needs a training checkpoint (model_<N>.pt or its run directory)")
        a_std = ck["actor_state_dict"]["distribution.std_param"].abs().mean().item()
        a0 = policy(h)
        shifts = {str(r): ((RotatedLatent(policy, rotation(dim, r))(h) - a0).square().mean().sqrt() / a_std).item()
                  for r in args.rotations}
    out = {"checkpoint": args.checkpoint, "latent_mean_pairwise_cosine": cos, "latent_normaliser_std": std,
           "latent_passed_through": raw, "action_std": a_std, "action_shift_per_std": shifts, "closed_loop": {}}
    print(json.dumps({k: v for k, v in out.items() if k != "closed_loop"}, indent=1), flush=True)
    if args.closed_loop:
        for r in [None, *args.rotations]:
            torch.manual_seed(args.seed)
            env = build_env(src, opts, args.seed, "cpu")
            pol = RotatedLatent(policy, None if r is None else rotation(dim, r))
            m = rollout(env, pol, args.duration, cfg=metric_config_for_env(env, trace_steps=0, trace_env=None))
            m = m["groups"][0]["metrics"]
            keep = ("survival_rate", "falls", "speed_ratio_forward", "speed_ratio_backward", "speed_ratio_sideways",
                    "yaw_ratio_turn", "lin_vel_error")
            out["closed_loop"]["none" if r is None else str(r)] = {k: m[k] for k in keep}
            print(f"1 - cos = {r}: " + ", ".join(f"{k} {m[k]:.3g}" if m[k] is not None else f"{k} n/a"
                                                 for k in keep), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
