"""A run directory's record: its config never rewritten, and "newest checkpoint" along the branch trained last.

A run directory may hold several *segments*: the first start and every resume that wrote into the same directory
(``resume=<ckpt> hydra.run.dir=<same dir>``, ``resume=auto``). Segment 0 writes ``config.yaml`` and Hydra's
``.hydra/``; segment ``k >= 1`` writes ``config.resume<k>.yaml`` and ``.hydra.resume<k>/`` beside them, so the
original config is never touched (docs/training.md, docs/reliability.md). ``launch.json``, ``summary.json`` and
``exported/`` describe the directory's current state (the latest start, the totals, the latest policy);
``chunks.jsonl`` keeps every start.

``checkpoints.jsonl`` is the directory's ledger, one JSON object a line, appended only:

* ``{"event": "start", "segment": k, "parent": <checkpoint or null>, "time": ...}`` when a segment starts,
* ``{"event": "save", "iteration": i, "path": <checkpoint>, "time": ...}`` after every checkpoint written.

Paths inside the run directory are stored relative to it (the directory can be moved). The newest checkpoint
along the branch trained last is the path of the ledger's last entry: a save, or the parent of a segment that
was stopped before its first save. A resume from an older checkpoint into the same directory therefore makes
its own checkpoints the newest, even where an abandoned branch holds higher iteration numbers.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

__all__ = ["LEDGER", "RunDirectoryError", "append_save", "append_start", "claim_segment", "newest_checkpoint",
           "process_alive", "record_name", "hydra_subdir", "remove_stale_checkpoint_temps"]

LEDGER = "checkpoints.jsonl"
_RECORD = ("config.yaml", ".hydra")  # the files of one segment's record
# A run was started in a directory once its config.yaml exists (written after every check passed): a launch that
# failed its checks leaves at most Hydra's .hydra/, and the next launch there is a new run, not a resume.
_STARTED = "config.yaml"
_claims: dict[str, int] = {}  # run dir -> segment chosen by the Hydra resolver, taken by claim_segment()


class RunDirectoryError(RuntimeError):
    """The run directory already holds a run that this launch would overwrite, or its ledger is unusable."""


def record_name(name: str, segment: int) -> str:
    """``config.yaml`` of segment 0, ``config.resume<k>.yaml`` of segment ``k`` (``.hydra`` -> ``.hydra.resume<k>``)."""
    if segment == 0:
        return name
    if name.startswith("."):
        return f"{name}.resume{segment}"
    stem, ext = os.path.splitext(name)
    return f"{stem}.resume{segment}{ext}"


def _next_segment(run_dir: str) -> int:
    d = Path(run_dir)
    if not (d / _STARTED).exists():
        return 0
    k = 1
    while any((d / record_name(n, k)).exists() for n in _RECORD):
        k += 1
    return k


def hydra_subdir(run_dir: str) -> str:
    """Hydra's ``output_subdir`` for a launch into ``run_dir`` (the ``lalo_record_subdir`` resolver of
    conf/config.yaml): ``.hydra`` for a new directory, ``.hydra.resume<k>`` where a run was started before.
    The segment is held for :func:`claim_segment`, so Hydra's files and ours carry the same number."""
    key = os.path.abspath(run_dir)
    if key not in _claims:
        _claims[key] = _next_segment(key)
    return record_name(".hydra", _claims[key])


def claim_segment(run_dir: str) -> tuple[int, bool]:
    """The segment this launch writes as, and whether Hydra already wrote its ``.hydra*`` files for it."""
    key = os.path.abspath(run_dir)
    if key in _claims:
        return _claims.pop(key), True
    return _next_segment(key), False


def _rel(run_dir: str, path: str) -> str:
    path, run_dir = os.path.abspath(path), os.path.abspath(run_dir)
    return os.path.relpath(path, run_dir) if os.path.commonpath([path, run_dir]) == run_dir else path


def _append(run_dir: str, entry: dict) -> None:
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, LEDGER), "a") as f:
        f.write(json.dumps({**entry, "time": time.time()}) + "\n")
        f.flush()
        os.fsync(f.fileno())


def append_start(run_dir: str, segment: int, parent: str | None) -> None:
    """Ledger entry: segment ``segment`` starts, resumed from ``parent`` (None: from scratch)."""
    _append(run_dir, {"event": "start", "segment": segment, "parent": None if parent is None else _rel(run_dir, parent)})


def append_save(run_dir: str, path: str, iteration: int) -> None:
    """Ledger entry: checkpoint ``path`` of iteration ``iteration`` was written (after its atomic rename)."""
    _append(run_dir, {"event": "save", "iteration": int(iteration), "path": _rel(run_dir, path)})


def newest_checkpoint(run_dir: str) -> str | None:
    """The newest checkpoint along the branch trained last (see the module docstring); ``None`` without a ledger
    or when no checkpoint was ever written or resumed from. Raises :class:`RunDirectoryError` on a ledger line that
    is not JSON, and ``FileNotFoundError`` when the checkpoint it names is gone."""
    ledger = Path(run_dir) / LEDGER
    if not ledger.is_file():
        return None
    newest, lines = None, ledger.read_text().splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines):  # a line cut by a kill: the entries before it stand
                break
            raise RunDirectoryError(f"{ledger}: line {n} is not JSON: {line[:80]!r}") from None
        if entry.get("event") == "save":
            newest = entry["path"]
        elif entry.get("event") == "start" and entry.get("parent") is not None:
            newest = entry["parent"]
    if newest is None:
        return None
    path = newest if os.path.isabs(newest) else os.path.join(run_dir, newest)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{ledger}: the newest checkpoint of the branch trained last, {path}, is missing")
    return path


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (this process counts as alive)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_checkpoint_temps(run_dir: str) -> list[str]:
    """Remove the ``.model_*.pt.tmp.<pid>`` files of saves that were killed (their process is gone); a checkpoint
    is written to such a file and renamed, so they are never a checkpoint. Returns what was removed."""
    removed = []
    for p in sorted(Path(run_dir).glob(".model_*.pt.tmp.*")) if os.path.isdir(run_dir) else []:
        pid = p.name.rsplit(".", 1)[-1]
        if p.is_file() and pid.isdigit() and not process_alive(int(pid)):
            p.unlink(missing_ok=True)
            removed.append(str(p))
    return removed
