"""The trained policies that ship with lalo (``policies/<name>/``: ``policy.pt``, ``policy.json``, README).

``default_policy()`` is the folder of the embedded default policy, which ``lalo-showcase``,
``lalo-play default`` and :func:`lalo.load_exported_policy` use::

    import lalo
    policy = lalo.load_exported_policy(lalo.default_policy())
"""
from __future__ import annotations

from pathlib import Path

from lalo.paths import policies_dir

DEFAULT_POLICY = "lalo-2026-12-25-h200-omni_task-iter1796"
"""Name of the default policy's folder under ``policies/`` (its README has its evaluation)."""


def available_policies() -> list[str]:
    """Names of the shipped policies (folders with a ``policy.json``)."""
    return sorted(p.name for p in policies_dir().iterdir() if (p / "policy.json").is_file())


def resolve_policy_arg(path: str | Path) -> Path:
    """A command-line policy argument: ``default`` (unless a file of that name exists) is the shipped policy."""
    if str(path) == "default" and not Path(path).exists():
        return default_policy()
    return Path(path)


def default_policy(name: str | None = None) -> Path:
    """Folder of the shipped policy ``name`` (None: the default); raises naming the known ones."""
    name = DEFAULT_POLICY if name is None else name
    path = policies_dir() / name
    if not (path / "policy.json").is_file() or not (path / "policy.pt").is_file():
        raise FileNotFoundError(f"no shipped policy {name!r} in {policies_dir()}; known: {available_policies()}")
    return path
