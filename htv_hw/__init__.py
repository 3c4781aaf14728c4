"""htv_hw: the hardware edge — the HAL (:mod:`htv_hw.hal`), device adapters
(:mod:`htv_hw.devices`), transports (:mod:`htv_hw.transport`), the simulated vehicle
(:mod:`htv_hw.sim`) and the device emulator.  Its modules are the API; the package holds
the version."""

from htv_ctrl import __version__

__all__ = ["__version__"]
