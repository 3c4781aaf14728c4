"""What runs on the vehicle, every cycle, in the ride process: the pipeline (device
conversions → controller → supervisor → H-bridge shaping), the identification excitation, the
ride loop, and the recorder's producer side (the shared-memory ring the control thread writes).

Imports nothing from :mod:`replay.log` or :mod:`replay.offline` (docs/DESIGN: arrows point from
offline to the log to the vehicle part)."""

__all__: list[str] = []
