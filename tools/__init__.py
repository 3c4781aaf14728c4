"""tools: the ``htv`` command line (:func:`tools.cli.main`), one module per subcommand.
The package holds the version."""

from htv_ctrl import __version__

__all__ = ["__version__"]
