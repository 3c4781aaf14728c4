"""What a ride log is, whenever a file is written or read: the format (topics, schemas,
versions), the reader, the writer process, recovery of a damaged file, and the Python
loading API (:func:`replay.load`).

May import :mod:`replay.vehicle` (the writer decodes the recorder's records), never
:mod:`replay.offline`."""

__all__: list[str] = []
