"""tools: the ``htv`` command line (:func:`tools.cli.main`), one module per subcommand.
The package holds the version (``__version__``, :mod:`htv_ctrl.version`)."""

from htv_ctrl.version import lazy_version

__getattr__ = lazy_version(__name__)

__all__ = ["__version__"]
