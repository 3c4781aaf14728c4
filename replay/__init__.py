"""replay: ride logs — recorder, reader, replay engine, identification, tuning, reports.

The package holds the version and the Python API to a ride log's data:
:func:`load` (every topic as a numpy structured array, :class:`RideArrays`; pandas
DataFrames by :meth:`RideArrays.frame`) and :class:`RideLog` (metadata, configuration,
counts, messages).  docs/python-api.md describes them."""

from htv_ctrl import __version__
from replay.arrays import RideArrays, load
from replay.logreader import RideLog

__all__ = ["RideArrays", "RideLog", "__version__", "load"]
