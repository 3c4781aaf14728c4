"""htv_hw: the hardware edge — the HAL (:mod:`htv_hw.hal`), device adapters
(:mod:`htv_hw.devices`), transports (:mod:`htv_hw.transport`), the simulated vehicle
(:mod:`htv_hw.sim`) and the device emulator.  Its modules are the API; the package holds
the version (``__version__``, :mod:`htv_ctrl.version`)."""

from htv_ctrl.version import lazy_version

__getattr__ = lazy_version(__name__)

__all__ = ["__version__"]
