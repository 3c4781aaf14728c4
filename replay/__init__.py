"""replay: ride logs — recorder, reader, replay engine, identification, tuning, reports.

The package holds the version (``__version__``, :mod:`htv_ctrl.version`) and the Python
API to a ride log's data: :func:`load` (every topic as a numpy structured array,
:class:`RideArrays`; pandas DataFrames by :meth:`RideArrays.frame`) and :class:`RideLog`
(metadata, configuration, counts, messages); docs/python-api.md describes them.  They
are imported when first asked for (PEP 562), so that importing one module of the package
(the recorder's writer process imports :mod:`replay.format`) does not import numpy."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from htv_ctrl.version import lazy_version

if TYPE_CHECKING:
    from replay.log.arrays import RideArrays, load
    from replay.log.reader import RideLog

__all__ = ["RideArrays", "RideLog", "__version__", "load"]

_MODULE_OF = {"RideArrays": "replay.log.arrays", "load": "replay.log.arrays", "RideLog": "replay.log.reader"}
_version = lazy_version(__name__)


def __getattr__(name: str):
    if name in _MODULE_OF:
        return getattr(importlib.import_module(_MODULE_OF[name]), name)
    return _version(name)
