"""Numbers in lalo-eval's outputs: JSON-safe values and the compact text of the report and its figures."""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["fmt", "fmt_agg", "sanitize"]


def sanitize(obj: Any) -> Any:
    """JSON-safe copy: NaN / inf -> None, tuples -> lists, Paths -> str."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def fmt(v: Any, std: Any = None) -> str:
    """Compact number (3 significant digits, scientific when small/large); ``mean ± std`` with ``std``."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)

    def one(x: float) -> str:
        if x == 0:
            return "0"
        if float(x).is_integer() and abs(x) < 1e6:
            return str(int(x))
        return f"{x:.3g}" if 1e-3 <= abs(x) < 1e4 else f"{x:.2e}"

    return one(v) if std is None else f"{one(v)} ± {one(std)}"


def fmt_agg(a: Mapping[str, Any] | None, runs: int) -> str:
    """An aggregate ``{"mean", "std", "n"}`` as ``mean ± std``, with ``(n=k)`` if only k of the ``runs`` had one."""
    if not a or a.get("n", 0) == 0:
        return "–"
    if a["n"] < runs:
        return f"{fmt(a['mean'])} (n={a['n']})" if a["n"] == 1 else f"{fmt(a['mean'], a['std'])} (n={a['n']})"
    return fmt(a["mean"], a["std"]) if runs > 1 else fmt(a["mean"])
