"""Compile the MuJoCo Warp kernels of LaloEnv for the GPU ahead of time, on a machine without one.

A fresh GPU machine spends ~2 min compiling Warp kernels before the first step. Warp's NVRTC can
build them here instead: this script steps a small CPU env (so every module the step uses is
loaded), compiles each loaded module for ``--arch`` (90 = H100/H200) as CUBIN and PTX, and packs
only the GPU artifacts into a tarball to unpack into the GPU machine's ``~/.cache/warp``:

    python experiments/build_kernel_cache.py --out .dw/wcache.tar.xz     # ~2 min on 2 CPU cores
    # on the GPU machine:  mkdir -p ~/.cache/warp && tar xJf .dw/wcache.tar.xz -C ~/.cache/warp

Modules the GPU run needs but the CPU step did not load (or whose options differ there) are still
compiled on the GPU as usual: the cache can only save time, never change results.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tarfile
import tempfile
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=".dw/wcache.tar.xz")
    p.add_argument("--arch", type=int, default=90)
    args = p.parse_args()
    cache = Path(tempfile.mkdtemp(prefix="lalo_wcache_"))
    import warp as wp

    wp.config.kernel_cache_dir = str(cache)
    import torch

    import lalo
    import warp._src.context as wpc

    for deterministic in (False, True):  # the default kernels and those of sim.deterministic (the CUDA tests use it)
        env = lalo.make_env(sim={"num_worlds": 4, "device": "cpu", "deterministic": deterministic})
        for _ in range(3):
            env.step(torch.zeros(4, env.num_actions))
    modules = [m for m in wpc.user_modules.values() if m.execs]
    t = time.time()
    for m in modules:
        for ptx in (False, True):
            wpc.compile_aot_module(m, arch=args.arch, use_ptx=ptx)
    print(f"compiled {len(modules)} modules for sm_{args.arch} in {time.time() - t:.0f} s")
    version_dir = next(cache.iterdir())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with tarfile.open(out, "w:xz") as tar:
        for d in sorted(version_dir.iterdir()):
            gpu = [f for f in d.iterdir() if f".sm{args.arch}." in f.name]
            if gpu:
                n += 1
                for f in [*gpu, *d.glob("*.meta")]:
                    tar.add(f, arcname=f"{version_dir.name}/{d.name}/{f.name}")
    shutil.rmtree(cache, ignore_errors=True)
    print(f"wrote {out} ({n} modules, {os.path.getsize(out) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
