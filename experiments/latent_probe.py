"""Does the history estimator's latent carry per-sample information about the load and the world? (SwAV temperature)

Two stages, on the CPU:

1. ``collect``: a checkpoint's policy (actor + the estimator it reads) runs in the real env at the full Table III
   randomization, with the carried box and the task motions of ``recipe=omni_task`` on (the upper-body curriculum at
   the checkpoint's frozen rho), and every policy step is recorded as the estimator's training sees it
   (:meth:`lalo.learning.algorithm.LaloPPO._estimator_step`): the history ``O_t``, the labels ``[v_t, z_t]`` and the
   successor frame returned by ``env.step`` (the target encoder's input), plus the world's randomization draws in
   physical units (``Randomizer.privileged_raw``) and the box (``box_mass``, ``box_load``).
2. ``analyze``: ridge probes (train/test split by world slot, ridge lambda picked on held-out training worlds),
   R^2 per probed quantity, from (a) the checkpoint's latent z, (a') its target encoder's embedding of the
   successor, (b) the raw history (the linear upper bound), (c) a randomly initialised estimator's latent, and
   (d) fresh estimators (the project's :class:`~lalo.learning.estimator.HistoryEstimator`, its loss and optimiser
   settings, the target normaliser passing the pre-scaled fields through as the runner sets it up) trained offline
   on the same data, batches and seed, one per ``--temperatures`` value. Also: swap loss / its uniform value
   ln K / K, mean pairwise cosine of the latents, per-dimension std, participation ratio (effective dimension) of
   the latent covariance, and the test MSE of v_hat / height.

    python experiments/latent_probe.py collect .dw/g1225b/14/raw_model_500.pt --num-envs 128 --duration 15
    python experiments/latent_probe.py analyze --steps 1500 --temperatures 3.0 1.0 0.3 0.1
    python experiments/latent_probe.py analyze --temperatures --mlp-probe-steps 800   # non-linear probes

2026-12-25, 2-core CPU (one thread), .dw/g1225b/14/raw_model_500.pt (8192-world H100 run, omni_task), 128 worlds x
12 s (1200 steps at 100 Hz, collection 305 s), 96 / 32 worlds train / test (114k / 38k samples); fresh estimators
1500 Adam steps, batch 4096, seed 0 (~230 s each). Test R^2 (ridge unless marked MLP); every other world quantity
(friction, restitution, base mass, CoM x/y/z, kp/kd/torque, latencies, push) is <= 0.04 for every representation:

    representation     cos    std  PR    swap/unif   vel_mse height_mse | hand(+box) box_on_hands  v_x   v_y  height
    ckpt z (tau 3)     0.971  .028  1.1  0.947        0.051   0.0004    |  0.15       0.16         0.30  0.17  0.50
    ckpt z, MLP probe                                                   |  0.16       0.18         0.44  0.30  0.64
    ckpt target emb    0.684  .099  1.3                                 |  0.24       0.24         0.06  0.14  0.42
    raw history                                                         |  0.17       0.18         0.78  0.78  0.95
    raw history, MLP                                                    |  0.37       0.39         0.78  0.72  0.95
    random-init z      0.105  .167 16.9                                 |  0.06       0.07         0.16  0.20  0.68
    fresh tau=3.0      0.004  .176  4.0  0.93 / 0.93  0.052   0.001     |  0.02       0.02         0.15  0.21  0.65
    fresh tau=1.0      0.005  .176  6.4  0.80 / 0.82  0.051   0.001     |  0.12       0.13         0.15  0.24  0.69
    fresh tau=0.3      0.006  .176 15.6  0.42 / 0.58  0.050   0.001     |  0.11       0.12         0.54  0.54  0.67
    fresh tau=0.1      0.007  .176 21.1  0.09 / 0.55  0.052   0.001     |  0.11       0.12         0.53  0.55  0.66

(swap/unif: swap loss / ln K / K, train last 100 steps / test; PR: participation ratio of the latent covariance.)
The only world property a 6-frame history reveals is the load on the hands (MLP bound R^2 0.39); friction, masses,
CoM, gains, latencies, pushes are not recoverable even by an MLP on the history (R^2 < 0 on held-out worlds).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import torch

DATA = "/tmp/latent_probe_data.pt"


# ------------------------------------------------------------------------------------------------ collection
def collect(args: argparse.Namespace) -> None:
    import lalo
    from lalo.eval.options import EvalOptions
    from lalo.eval.sources import env_config, load_runner, resolve_source
    from lalo.learning.export import make_deployable_policy
    from lalo.learning.launch import compose_train_config
    from lalo.learning.normalization import prescaled_mask

    torch.set_num_threads(1)
    src = resolve_source(args.checkpoint)
    train_cfg = compose_train_config(args.overrides)  # the run has no config.yaml next to it: today's recipe
    if src.config is None:
        src = dataclasses.replace(src, config=train_cfg)
    ck = torch.load(src.policy_path, map_location="cpu", weights_only=False)
    rho = float((ck.get("extra_state") or {}).get("upper_body_curriculum", {}).get("rho", 1.0))
    opts = EvalOptions(num_envs=args.num_envs, duration_s=args.duration, device="cpu", upper_body="curriculum",
                       rho=rho)
    cfg = env_config(src, opts, args.seed, "cpu", upper_body="curriculum")  # full Table III, rho frozen
    # ... and the training-time box task (env_config turns both off for the evaluation protocol)
    from omegaconf import OmegaConf
    box = OmegaConf.to_container(train_cfg.randomization.carried_box, resolve=True)
    cfg["randomization"]["carried_box"] = box
    tm = OmegaConf.to_container(train_cfg.env.upper_body_curriculum.task_motion, resolve=True)
    cfg["upper_body_curriculum"]["task_motion"] = {**tm, "probability": args.task_probability}
    torch.manual_seed(args.seed)
    env = lalo.make_env(cfg)
    runner = load_runner(src, env)
    policy = make_deployable_policy(runner).eval()
    rz = env.randomizer
    obs = env.get_observations()
    widths = {g: obs[g].shape[-1] for g in obs.keys()}
    succ_mask = prescaled_mask(env.frames, ["successor"], widths)
    steps = int(round(args.duration / float(env.dt)))
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in ("history", "est_target", "successor", "priv_raw",
                                                          "box_mass", "box_load", "ep_len", "done")}
    t0 = time.time()
    with torch.inference_mode():
        for t in range(steps):
            rec["history"].append(obs["history"].clone())
            rec["est_target"].append(obs["est_target"].clone())
            rec["priv_raw"].append(rz.privileged_raw().clone())
            rec["box_mass"].append(rz.box_mass.clone() if hasattr(rz, "box_mass") else torch.zeros(env.num_envs))
            rec["box_load"].append(rz.box_load.clone() if hasattr(rz, "box_load") else torch.zeros(env.num_envs))
            rec["ep_len"].append(env.episode_length_buf.clone())
            obs, _, dones, *_ = env.step(policy(obs["history"]))
            rec["successor"].append(obs["successor"].clone())
            rec["done"].append(dones.clone().bool())
            if t % 100 == 0:
                print(f"step {t}/{steps} {time.time() - t0:.0f} s", flush=True)
    data = {k: torch.stack(v) for k, v in rec.items()}  # [T, N, ...]
    data.update(priv_names=list(rz.privileged_names), succ_mask=succ_mask, checkpoint=args.checkpoint, rho=rho,
                est_state=runner.alg.estimator.state_dict(), est_cfg=runner.alg.estimator.cfg.to_dict(),
                num_envs=args.num_envs, duration=args.duration, seed=args.seed)
    torch.save(data, args.data)
    print(f"saved {args.data}: {steps} steps x {args.num_envs} worlds in {time.time() - t0:.0f} s", flush=True)


# ------------------------------------------------------------------------------------------------ analysis
def quantities(d: dict) -> dict[str, torch.Tensor]:
    """Per-sample probe targets [T, N] in physical units."""
    raw, names = d["priv_raw"], d["priv_names"]
    col = lambda n: raw[..., names.index(n)]  # noqa: E731
    mean = lambda p: raw[..., [i for i, n in enumerate(names) if n.startswith(p)]].mean(-1)  # noqa: E731
    q = {
        "friction": col("ground_friction"), "restitution": col("restitution"),
        "base_mass": col("base_mass_offset"),
        "com_x": col("base_com_offset_x"), "com_y": col("base_com_offset_y"), "com_z": col("base_com_offset_z"),
        "hand_mass(+box)": col("hand_mass_offset_left") + col("hand_mass_offset_right"),
        "box_on_hands": d["box_mass"] * d["box_load"], "box_mass": d["box_mass"],
        "kp": mean("kp_factor"), "kd": mean("kd_factor"), "torque": mean("torque_factor"),
        "act_latency": col("action_latency"), "obs_latency": col("obs_latency"),
        "push_vx": col("push_lin_vel_x"), "push_vy": col("push_lin_vel_y"), "push_active": col("push_active"),
        "v_x": d["est_target"][..., 0], "v_y": d["est_target"][..., 1], "height": d["est_target"][..., 3],
    }
    return q


def ridge_r2(xtr, ytr, xte, yte, xval_split: float = 0.25, lams=(1e-2, 1e0, 1e2, 1e4)) -> torch.Tensor:
    """Ridge from x to every column of y (standardised features, intercept), lambda per column picked on the last
    ``xval_split`` of the training rows (whole worlds: rows are world-major); returns test R^2 per column."""
    xtr, xte, ytr, yte = xtr.double(), xte.double(), ytr.double(), yte.double()
    mu, sd = xtr.mean(0), xtr.std(0).clamp_min(1e-8)
    xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
    ym = ytr.mean(0)

    def fit(x, y, lam):
        xa = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], 1)
        a = xa.t() @ xa
        reg = torch.eye(a.shape[0], dtype=x.dtype) * lam
        reg[-1, -1] = 0
        return torch.linalg.solve(a + reg, xa.t() @ y)

    def pred(x, w):
        return torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], 1) @ w

    def r2(y, p):
        return 1 - ((y - p) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0).clamp_min(1e-12)

    n_fit = int(xtr.shape[0] * (1 - xval_split))
    best = torch.full((ytr.shape[1],), -1e9, dtype=torch.double)
    best_lam = torch.zeros(ytr.shape[1], dtype=torch.double)
    for lam in lams:
        s = r2(ytr[n_fit:], pred(xtr[n_fit:], fit(xtr[:n_fit], ytr[:n_fit], lam)))
        better = s > best
        best, best_lam = torch.where(better, s, best), torch.where(better, torch.tensor(lam, dtype=torch.double), best_lam)
    out = torch.empty(ytr.shape[1], dtype=torch.double)
    for lam in lams:
        cols = best_lam == lam
        if cols.any():
            out[cols] = r2(yte[:, cols], pred(xte, fit(xtr, ytr[:, cols] - 0, lam)))
    del ym
    return out


def mlp_r2(xtr, ytr, xte, yte, steps: int, seed: int, batch: int = 4096) -> torch.Tensor:
    """Non-linear probe: an MLP [256, 256] (ELU) regressing the standardised targets, Adam 1e-3; test R^2."""
    mu, sd = xtr.mean(0), xtr.std(0).clamp_min(1e-6)
    ym, ys = ytr.mean(0), ytr.std(0).clamp_min(1e-6)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(xtr.shape[1], 256), torch.nn.ELU(), torch.nn.Linear(256, 256),
                              torch.nn.ELU(), torch.nn.Linear(256, ytr.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed + 2)
    xn, yn = (xtr - mu) / sd, (ytr - ym) / ys
    for _ in range(steps):
        i = torch.randint(0, xn.shape[0], (batch,), generator=g)
        loss = (net(xn[i]) - yn[i]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        p = net((xte - mu) / sd) * ys + ym
    return 1 - ((yte - p) ** 2).sum(0) / ((yte - yte.mean(0)) ** 2).sum(0).clamp_min(1e-12)


def latent_stats(z: torch.Tensor, n: int = 4096) -> dict[str, float]:
    z = torch.nn.functional.normalize(z[torch.randperm(z.shape[0], generator=torch.Generator().manual_seed(0))[:n]], dim=-1)
    m = z.shape[0]
    cos = ((z @ z.t()).sum() - m).item() / (m * (m - 1))
    ev = torch.linalg.eigvalsh(torch.cov(z.t().double())).clamp_min(0)
    return {"cos": cos, "dim_std": z.std(0).mean().item(), "pr": (ev.sum() ** 2 / (ev ** 2).sum()).item()}


def build_estimator(d: dict, temperature: float | None, seed: int):
    from lalo.learning.estimator import EstimatorConfig, HistoryEstimator
    from lalo.learning.normalization import pass_prescaled_through

    cfg = dict(d["est_cfg"])
    cfg["policy_tau"] = 1.0
    if temperature is not None:
        cfg["temperature"] = float(temperature)
    torch.manual_seed(seed)
    est = HistoryEstimator(d["history"].shape[-1], d["successor"].shape[-1], EstimatorConfig.from_dict(cfg))
    if cfg.get("raw_prescaled_fields", True):
        pass_prescaled_through(est.target, "normalizer", d["succ_mask"])
    return est


@torch.no_grad()
def encode(est, h: torch.Tensor, s: torch.Tensor | None = None, bs: int = 16384):
    outs = [torch.cat(est.source(h[i:i + bs]), -1) for i in range(0, h.shape[0], bs)]
    o = torch.cat(outs)
    zt = torch.cat([est.target(s[i:i + bs]) for i in range(0, s.shape[0], bs)]) if s is not None else None
    return o[:, :4], o[:, 4:], zt


@torch.no_grad()
def swap_on(est, h, s, bs: int = 4096) -> float:
    from lalo.learning.estimator import swapped_prediction_loss
    c, vals = est.cfg, []
    p = torch.nn.functional.normalize(est.prototypes, dim=-1)
    bs = min(bs, h.shape[0])
    for i in range(0, h.shape[0] - bs + 1, bs):
        zs, zt = est.source(h[i:i + bs])[2], est.target(s[i:i + bs])
        vals.append(swapped_prediction_loss(zs @ p.t(), zt @ p.t(), c.temperature, c.sinkhorn_eps,
                                            c.sinkhorn_iters, c.swap_reduction).item())
    return sum(vals) / len(vals)


def analyze(args: argparse.Namespace) -> dict:
    torch.set_num_threads(1)
    d = torch.load(args.data, map_location="cpu", weights_only=False)
    T, N = d["history"].shape[:2]
    q = quantities(d)
    qnames = list(q)
    # samples whose history lies in one episode (>= H steps in), world-major so that a prefix is whole worlds
    H = int(d["est_cfg"]["history_length"])
    valid = d["ep_len"] >= H  # [T, N]
    n_train = int(round(N * args.train_fraction))
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(args.seed))
    tr_w, te_w = perm[:n_train].sort().values, perm[n_train:].sort().values

    def rows(w):
        idx = [(t, n) for n in w.tolist() for t in range(T) if valid[t, n]]
        t_i = torch.tensor([a for a, _ in idx]); n_i = torch.tensor([b for _, b in idx])
        return t_i, n_i

    (ttr, ntr), (tte, nte) = rows(tr_w), rows(te_w)
    get = lambda k, t_i, n_i: d[k][t_i, n_i].float()  # noqa: E731
    h_tr, h_te = get("history", ttr, ntr), get("history", tte, nte)
    s_tr, s_te = get("successor", ttr, ntr), get("successor", tte, nte)
    y_tr, y_te = get("est_target", ttr, ntr), get("est_target", tte, nte)
    Q_tr = torch.stack([q[k][ttr, ntr].float() for k in qnames], 1)
    Q_te = torch.stack([q[k][tte, nte].float() for k in qnames], 1)
    keep = Q_tr.std(0) > 1e-6  # quantities that vary in this data
    print(f"{T} steps x {N} worlds; {h_tr.shape[0]} train / {h_te.shape[0]} test samples "
          f"({len(tr_w)} / {len(te_w)} worlds); constant: {[k for k, m in zip(qnames, keep) if not m]}", flush=True)

    results: dict[str, dict] = {}

    def probe(name: str, xtr, xte, extra: dict | None = None, mlp: bool = False):
        r2 = (mlp_r2(xtr, Q_tr[:, keep], xte, Q_te[:, keep], args.mlp_probe_steps, args.seed) if mlp
              else ridge_r2(xtr, Q_tr[:, keep], xte, Q_te[:, keep]))
        results[name] = {"r2": {k: float(v) for k, v in zip([k for k, m in zip(qnames, keep) if m], r2)},
                         **(extra or {})}
        print(name, json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in results[name].items()
                                if k != "r2"}), flush=True)
        print("   " + " ".join(f"{k} {v:+.2f}" for k, v in results[name]["r2"].items()), flush=True)

    def mse(vh, y):
        e = (vh - y) ** 2
        return {"vel_mse": e[:, :3].sum(1).mean().item(), "height_mse": e[:, 3].mean().item()}

    uniform = math.log(d["est_cfg"]["num_prototypes"]) / d["est_cfg"]["num_prototypes"]
    # (a) the checkpoint's estimator
    ck = build_estimator(d, None, args.seed)
    sd = {k: v for k, v in d["est_state"].items() if not k.startswith("policy_source.")}
    ck.load_state_dict(sd)
    ck.eval()
    vh, z, zt = encode(ck, h_tr, s_tr)
    vh_te, z_te, zt_te = encode(ck, h_te, s_te)
    probe("ckpt latent z", z, z_te, {**latent_stats(z_te), **mse(vh_te, y_te),
                                     "swap/uniform": swap_on(ck, h_te, s_te) / uniform})
    probe("ckpt target emb", zt, zt_te, latent_stats(zt_te))
    if args.mlp_probe_steps:
        probe("MLP probe: ckpt latent z", z, z_te, mlp=True)
    probe("raw history", h_tr, h_te)
    if args.mlp_probe_steps:
        probe("MLP probe: raw history", h_tr, h_te, mlp=True)
    probe("raw successor", s_tr, s_te)
    rnd = build_estimator(d, None, args.seed)
    rnd.update_normalization(h_tr, s_tr)
    rnd.eval()
    _, z, _ = encode(rnd, h_tr)
    vh_te, z_te, _ = encode(rnd, h_te)
    probe("random-init z", z, z_te, latent_stats(z_te))
    # (d) fresh estimators, same init, data and batches; only the temperature differs
    for tau in args.temperatures:
        est = build_estimator(d, tau, args.seed)
        est.train()
        est.update_normalization(h_tr, s_tr)
        g = torch.Generator().manual_seed(args.seed + 1)
        t0, swaps = time.time(), []
        for step in range(args.steps):
            i = torch.randint(0, h_tr.shape[0], (args.batch_size,), generator=g)
            st = est.update(h_tr[i], y_tr[i], s_tr[i])
            swaps.append(float(st["swap"]))
            if step % 500 == 0:
                print(f"  tau {tau} step {step}: swap/uniform {swaps[-1] / uniform:.4f} vel {float(st['vel']):.4f}",
                      flush=True)
        est.eval()
        _, z, _ = encode(est, h_tr)
        vh_te, z_te, _ = encode(est, h_te)
        probe(f"trained tau={tau}", z, z_te, {**latent_stats(z_te), **mse(vh_te, y_te),
                                               "swap/uniform(train,last100)": sum(swaps[-100:]) / len(swaps[-100:]) / uniform,
                                               "swap/uniform(test)": swap_on(est, h_te, s_te) / uniform,
                                               "train_s": time.time() - t0})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return results


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("checkpoint")
    c.add_argument("--num-envs", type=int, default=128)
    c.add_argument("--duration", type=float, default=15.0, help="seconds of rollout")
    c.add_argument("--task-probability", type=float, default=0.05,
                   help="task motions per 1 s interval (training: 0.05)")
    c.add_argument("--seed", type=int, default=1)
    c.add_argument("--overrides", nargs="*", default=[], help="lalo-train overrides for the env config")
    c.add_argument("--data", default=DATA)
    a = sub.add_parser("analyze")
    a.add_argument("--data", default=DATA)
    a.add_argument("--temperatures", type=float, nargs="*", default=[3.0, 1.0, 0.3, 0.1])
    a.add_argument("--steps", type=int, default=1500)
    a.add_argument("--batch-size", type=int, default=4096)
    a.add_argument("--train-fraction", type=float, default=0.75)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--mlp-probe-steps", type=int, default=0, help="> 0: also non-linear (MLP) probes")
    a.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    collect(args) if args.cmd == "collect" else analyze(args)


if __name__ == "__main__":
    main()
