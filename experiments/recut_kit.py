"""Re-cut the wheel kit of ../shared/device/wheels.sh (.dw/c1..c4, ~60 MiB each) into folders small enough to
travel with the tracked tree under the device's 64 MiB carry limit: .dw/k1..kN of < 40 MiB, whole wheels first
(first-fit decreasing), larger ones in 38 MiB parts; install.sh goes into the last (smallest) folder.

    sed 's/warp-lang==1.19.0/warp-lang==1.20.1/' ../shared/device/wheels.sh > /tmp/wheels.sh && bash /tmp/wheels.sh .dw
    python3 experiments/recut_kit.py            # prints the folders and the calls to send them
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import zipfile

MIB = 2**20


def main(argv: list[str] | None = None) -> list[str]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kit", default=".dw", help="the folder wheels.sh wrote (c1..cN inside)")
    p.add_argument("--limit-mib", type=float, default=40.0)
    p.add_argument("--part-mib", type=float, default=38.0)
    a = p.parse_args(argv)
    limit, part = int(a.limit_mib * MIB), int(a.part_mib * MIB)
    cs = sorted((d for d in os.listdir(a.kit) if re.fullmatch(r"c\d+", d)), key=lambda d: int(d[1:]))
    if not cs:
        raise SystemExit(f"{a.kit}: no c1..cN folders; run ../shared/device/wheels.sh first")
    whole = os.path.join(a.kit, "all")
    shutil.rmtree(whole, ignore_errors=True)
    os.makedirs(whole)
    parts: dict[str, list[str]] = {}
    for c in cs:
        for f in os.listdir(os.path.join(a.kit, c)):
            src = os.path.join(a.kit, c, f)
            m = re.fullmatch(r"(.+\.whl)\.part(\d+)", f)
            if m:
                parts.setdefault(m.group(1), []).append(src)
            elif f.endswith(".whl"):
                shutil.copy(src, whole)
    for name, pieces in parts.items():  # reassemble, in part order, and check the wheel opens
        with open(os.path.join(whole, name), "wb") as out:
            for piece in sorted(pieces, key=lambda s: int(s.rsplit("part", 1)[1])):
                with open(piece, "rb") as fi:
                    shutil.copyfileobj(fi, out)
        zipfile.ZipFile(os.path.join(whole, name)).testzip()
    items = []
    for f in sorted(os.listdir(whole), key=lambda f: -os.path.getsize(os.path.join(whole, f))):
        path, size = os.path.join(whole, f), os.path.getsize(os.path.join(whole, f))
        if size <= limit:
            items.append((f, size, path, None))
        else:
            items += [(f"{f}.part{i:02d}", min(part, size - off), path, off) for i, off in enumerate(range(0, size, part))]
    bins: list[list] = []
    for it in items:
        for b in bins:
            if b[0] + it[1] <= limit:
                b[0] += it[1]
                b[1].append(it)
                break
        else:
            bins.append([it[1], [it]])
    for old in os.listdir(a.kit):
        if re.fullmatch(r"k\d+", old):
            shutil.rmtree(os.path.join(a.kit, old))
    folders = []
    for i, (_, content) in enumerate(bins, 1):
        d = os.path.join(a.kit, f"k{i}")
        os.makedirs(d)
        for name, size, path, off in content:
            with open(path, "rb") as fi, open(os.path.join(d, name), "wb") as fo:
                fi.seek(off or 0)
                fo.write(fi.read(size))
        folders.append(d)
    install = open(os.path.join(a.kit, cs[-1], "install.sh")).read()
    install = install.replace('cp -f "$K"/c*/* /root/dwk/', 'cp -f "$K"/k*/* /root/dwk/ 2>/dev/null || true')
    with open(os.path.join(folders[-1], "install.sh"), "w") as fh:
        fh.write(install)
    shutil.rmtree(whole)
    for i, d in enumerate(folders, 1):
        mib = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d)) / MIB
        last = i == len(folders)
        print(f"{d}: {mib:.1f} MiB  call {i}: " + (f"cp {d}/* /root/dwk/ && bash {d}/install.sh" if last else
                                                     ("mkdir -p /root/dwk && " if i == 1 else "") + f"cp {d}/* /root/dwk/"))
    return folders


if __name__ == "__main__":
    main()
