"""Where lalo's data lives: ``conf/`` (Hydra configs), ``robots/`` and ``policies/`` as package data.

They are found through :mod:`importlib.resources` as ``lalo/data/<name>``: in the checkout (and an
editable install) ``src/lalo/data/{conf,robots,policies}`` are symlinks to the folders at the top of
the repository; a wheel (``pip install .``) carries copies of them (pyproject.toml ``package-data``).
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

DATA = ("conf", "robots", "policies")


def data_dir(name: str) -> Path:
    """The folder ``lalo/data/<name>`` (one of :data:`DATA`) as a real path on disk."""
    if name not in DATA:
        raise KeyError(f"unknown lalo data folder {name!r}; known: {list(DATA)}")
    root = files("lalo") / "data" / name
    if not isinstance(root, Path) or not root.is_dir():
        raise FileNotFoundError(f"lalo's package data {name!r} is not a folder at {root} (a broken install? "
                                f"reinstall lalo, or in a checkout restore the symlink src/lalo/data/{name})")
    return root.resolve()


def conf_dir() -> Path:
    """The Hydra config folder (``conf/``: config.yaml and its groups)."""
    return data_dir("conf")


def robots_dir() -> Path:
    """The robot descriptions (``robots/<name>/robot.yaml``)."""
    return data_dir("robots")


def policies_dir() -> Path:
    """The shipped policies (``policies/<name>/policy.{pt,json}``)."""
    return data_dir("policies")
