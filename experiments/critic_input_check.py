"""How much a checkpoint's critic moves when a world leaves randomization level 0 (the 2026-12-25 collapses).

For each checkpoint: the critic columns whose running std is ~0 (< 0.02), and the change of the critic's value when
the Table III columns of a world at ``--level`` (during a push) enter through rsl-rl's normalizer, against passing
them through as ``agent.critic.raw_prescaled_fields`` does. The other inputs are synthetic (normalized N(0, 1), the
tiny-std columns 0): a relative measure, not the critic's error on real states.

    python experiments/critic_input_check.py run/model_175.pt run/model_325.pt --level 0.25
"""
from __future__ import annotations

import argparse

import torch

from lalo.frames import frame_layouts


def critic_value(sd: dict) -> callable:
    layers = sorted({int(k.split(".")[1]) for k in sd if k.startswith("mlp.") and k.endswith(".weight")})
    ws = [(sd[f"mlp.{i}.weight"], sd[f"mlp.{i}.bias"]) for i in layers]

    def value(z: torch.Tensor) -> torch.Tensor:
        h = z
        for k, (w, b) in enumerate(ws):
            h = h @ w.T + b
            if k < len(ws) - 1:
                h = torch.nn.functional.elu(h)
        return h.squeeze(-1)

    return value


def check(path: str, level: float, n: int = 4096, seed: int = 0) -> dict[str, float]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    sd = ck["critic_state_dict"]
    mean, std = sd["obs_normalizer._mean"].flatten(), sd["obs_normalizer._std"].flatten()
    critic = frame_layouts(27, 12, [f"p{i}" for i in range(52)])["critic"]
    if critic.dim != mean.numel():
        raise SystemExit(f"{path}: the critic has {mean.numel()} inputs, the critic frame {critic.dim}")
    sl, active = critic.slice("randomization"), critic.index("randomization", 51)   # push_active is the last column
    g = torch.Generator().manual_seed(seed)
    value = critic_value(sd)
    tiny = std < 0.02
    z = torch.randn(n, critic.dim, generator=g)
    z[:, tiny] = 0.0
    base = value(z)
    raw = (torch.rand(n, sl.stop - sl.start, generator=g) * 2 - 1) * level
    raw[:, active - sl.start] = 1.0
    rsl, ours = z.clone(), z.clone()
    rsl[:, sl] = (raw - mean[sl]) / (std[sl] + 1e-2)
    ours[:, sl] = raw
    out = {"tiny_std_columns": int(tiny.sum()), "value_std": float(base.std()),
           "max_input_rsl_rl": float(rsl[:, sl].abs().max()),
           "dvalue_rsl_rl": float((value(rsl) - base).abs().mean()), "dvalue_passed_through": float((value(ours) - base).abs().mean())}
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--level", type=float, default=0.25)
    a = p.parse_args(argv)
    for path in a.checkpoints:
        r = check(path, a.level)
        print(f"{path}: {r['tiny_std_columns']} critic columns with std < 0.02; a level-{a.level:g} world in a push "
              f"enters at up to {r['max_input_rsl_rl']:.0f} and moves the value by {r['dvalue_rsl_rl']:.2f} "
              f"(passed through: {r['dvalue_passed_through']:.2f}; the value's spread over states: {r['value_std']:.2f})")


if __name__ == "__main__":
    main()
