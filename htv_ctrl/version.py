"""The installed htv distribution's version: the one source of every package's
``__version__``, of ``htv --version`` and of the version a ride log records."""

from __future__ import annotations

from importlib import metadata

__all__ = ["package_version"]


def package_version() -> str:
    """The version of the installed ``htv`` distribution (pyproject.toml's
    ``project.version``, as its metadata gives it), or ``"unknown"`` when htv is run
    from a source tree that was never installed; never fails."""
    try:
        return metadata.version("htv")
    except metadata.PackageNotFoundError:
        return "unknown"
