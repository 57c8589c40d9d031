"""The checks every typed config shares: the one did-you-mean hint and the domain checks (positive integers,
finite positive rates, ranges lo <= hi, values in an interval).

Hydra's structured configs (:mod:`lalo.learning.schemas`) already reject an unknown key or a value of the wrong
type when a config is composed; what a type cannot say (a count >= 1, a rate > 0, lo <= hi) is checked here, by
the config classes' ``validate``, with errors that name the key (``env.commands.lin_vel_x``)."""
from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Sequence
from typing import Any

__all__ = ["check_choice", "check_in", "check_number", "check_positive_int", "check_range", "did_you_mean",
           "is_number", "yaml_float_hint"]


def did_you_mean(word: str, options: Iterable[str], prefix: str = "") -> str:
    """`` (did you mean 'prefix<closest>'?)`` for the option closest to ``word``, or ``""`` when none is close."""
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1, cutoff=0.6)
    return f" (did you mean {prefix}{close[0]!r}?)" if close else ""


def is_number(value: Any) -> bool:
    """An int or a float, not a bool (YAML's true/false are not numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def yaml_float_hint(value: Any) -> str:
    """A hint for a number YAML 1.1 read as a string (``1e-5``), else ``""``."""
    return " (YAML 1.1 reads '1e-5' as a string: write 1.0e-5)" if isinstance(value, str) else ""


def check_positive_int(value: Any, key: str, error: type[Exception] = ValueError, minimum: int = 1) -> int:
    """``value`` as an integer >= ``minimum``; else ``error`` naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise error(f"{key} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_number(value: Any, key: str, error: type[Exception] = ValueError, *, positive: bool = False,
                 nonnegative: bool = False) -> float:
    """``value`` as a finite float (> 0 with ``positive``, >= 0 with ``nonnegative``); else ``error`` naming ``key``."""
    if not is_number(value) or not math.isfinite(float(value)):
        raise error(f"{key} must be a finite number, got {value!r}{yaml_float_hint(value)}")
    if positive and value <= 0:
        raise error(f"{key} must be a finite number > 0, got {value!r}")
    if nonnegative and value < 0:
        raise error(f"{key} must be >= 0, got {value!r}")
    return float(value)


def check_in(value: Any, key: str, lo: float, hi: float, error: type[Exception] = ValueError,
             open_low: bool = False) -> float:
    """``value`` as a finite float in [lo, hi] ((lo, hi] with ``open_low``); else ``error`` naming ``key``."""
    v = check_number(value, key, error)
    if not ((lo < v) if open_low else (lo <= v)) or v > hi:
        raise error(f"{key} must lie in {'(' if open_low else '['}{lo}, {hi}], got {value!r}")
    return v


def check_range(value: Any, key: str, error: type[Exception] = ValueError) -> tuple[float, float]:
    """``value`` as a finite ``(lo, hi)`` with lo <= hi; else ``error`` naming ``key``."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise error(f"{key} must be a range [lo, hi], got {value!r}")
    lo, hi = value
    if not (is_number(lo) and is_number(hi) and math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise error(f"{key} = [{lo}, {hi}] is not a range (need finite lo <= hi)")
    return float(lo), float(hi)


def check_choice(value: Any, key: str, choices: Sequence[str], error: type[Exception] = ValueError) -> str:
    """``value`` as one of ``choices``; else ``error`` naming ``key`` (with a did-you-mean hint)."""
    if value not in choices:
        raise error(f"{key} must be one of {list(choices)}, got {value!r}{did_you_mean(str(value), choices)}")
    return str(value)
