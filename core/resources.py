"""Where shipped data lives: config, robot profiles, models and sim assets are package data.

A path in a config file such as ``models/regressor.onnx`` or ``config/robots/xl430_head.toml``
names a file shipped inside the installed ``headsync`` package (its first part is the
subpackage: ``config``, ``models`` or ``sim``), so the same config works from a checkout, an
editable install and a wheel. Any other relative path is the user's own file, relative to the
config file that names it (or to the working directory on the command line).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

SHIPPED_PACKAGES = ("config", "models", "sim")


def package_dir(name: str) -> Path:
    """The folder of the subpackage ``headsync.<name>``, without importing it.

    (``headsync.sim`` picks the GL backend when imported; looking up a data file must not.)
    """
    spec = importlib.util.find_spec(f"headsync.{name}")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(f"headsync.{name} is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


def shipped_path(path: str | os.PathLike[str]) -> Path | None:
    """The shipped file a relative ``path`` like ``models/regressor.onnx`` names, or None."""
    parts = Path(path).parts
    if len(parts) < 2 or parts[0] not in SHIPPED_PACKAGES or Path(path).is_absolute():
        return None
    candidate = package_dir(parts[0]).joinpath(*parts[1:])
    return candidate if candidate.exists() else None


def resolve_path(path: str | os.PathLike[str], source: Path | None = None) -> Path:
    """Resolve a path from a config file: absolute, shipped, or relative to ``source``'s folder.

    Args:
        path: the path as written.
        source: the file that names it; None for the command line (relative to the cwd).
    """
    p = Path(path).expanduser()
    if p.is_absolute():
        return p
    shipped = shipped_path(p)
    if shipped is not None:
        return shipped
    return (source.parent / p) if source is not None else p


def default_config_path() -> Path:
    """The shipped pipeline defaults, ``config/default.toml``."""
    return package_dir("config") / "default.toml"


def user_config_dir() -> Path:
    """The per-user folder for the user's own files (``$XDG_CONFIG_HOME/headsync``)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "headsync"
