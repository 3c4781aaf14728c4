"""htv_ctrl: the mathematics of the vehicle — model, regulators, filters, baseline, controller cycle.

Its modules are the API (:mod:`htv_ctrl.config`, :mod:`htv_ctrl.controller`, …); the
package itself holds the version (``__version__``, :mod:`htv_ctrl.version`) and the one
exception family every htv package raises (:mod:`htv_ctrl.errors`)."""

from htv_ctrl.errors import ConfigError, DeviceFault, HtvError, LogFormatError, TransportError
from htv_ctrl.version import lazy_version

__getattr__ = lazy_version(__name__)

__all__ = ["ConfigError", "DeviceFault", "HtvError", "LogFormatError", "TransportError", "__version__"]
