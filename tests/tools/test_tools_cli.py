"""The command line itself: every subcommand listed, and only the chosen one loaded."""

import subprocess
import sys

from tools.cli import COMMANDS

from cli_runner import htv

_LOADED = """
import sys
from tools import cli
try:
    cli.main({argv!r})
except SystemExit:
    pass
print(sorted(m for m in sys.modules if m.startswith(("tools.", "replay.", "htv_hw.sim"))))
"""


def _modules_loaded(argv):
    proc = subprocess.run([sys.executable, "-c", _LOADED.format(argv=argv)], capture_output=True, text=True,
                          check=False, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_help_lists_every_subcommand():
    proc = htv("--help")
    assert proc.returncode == 0
    assert all(name in proc.stdout for name in COMMANDS)


def test_a_subcommand_loads_its_own_module_only():
    loaded = _modules_loaded(["inspect", "--help"])
    assert "'tools.inspect_cmd'" in loaded
    assert "tools.ride_cmd" not in loaded and "replay.vehicle.pipeline" not in loaded and "htv_hw.sim" not in loaded


def test_an_unknown_subcommand_is_one_line_with_status_2():
    proc = htv("bogus")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "invalid choice: 'bogus'" in proc.stderr
