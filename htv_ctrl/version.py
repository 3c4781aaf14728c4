"""The installed htv distribution's version: the one source of every package's
``__version__``, of ``htv --version`` and of the version a ride log records.

The packages give ``__version__`` through :func:`lazy_version` (PEP 562), looked up when
first asked for: importing a package (the recorder's lean writer process imports
``htv_ctrl.errors``) does not import :mod:`importlib.metadata` for it (~30 ms)."""

from __future__ import annotations

from functools import cache
from typing import Callable

__all__ = ["lazy_version", "package_version"]


@cache
def package_version() -> str:
    """The version of the installed ``htv`` distribution (pyproject.toml's
    ``project.version``, as its metadata gives it), or ``"unknown"`` when htv is run
    from a source tree that was never installed; never fails."""
    from importlib import metadata

    try:
        return metadata.version("htv")
    except metadata.PackageNotFoundError:
        return "unknown"


def lazy_version(module: str) -> Callable[[str], str]:
    """A module-level ``__getattr__`` (PEP 562) for the package ``module``: its
    ``__version__`` is :func:`package_version`; any other unknown name raises
    AttributeError as usual."""

    def __getattr__(name: str) -> str:
        if name == "__version__":
            return package_version()
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__
