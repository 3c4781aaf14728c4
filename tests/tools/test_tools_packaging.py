"""The packages as a user imports them: one version everywhere, py.typed, explicit __all__."""

import fnmatch
import importlib
import pathlib
import tomllib
from importlib import metadata

import pytest

from cli_runner import htv
from htv_ctrl.version import package_version

ROOT = pathlib.Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PATTERNS = PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]
#: every package setuptools installs: the folders with an __init__.py that packages.find includes
PACKAGES = sorted(".".join(init.parent.relative_to(ROOT).parts) for init in ROOT.glob("*/**/__init__.py")
                  if any(fnmatch.fnmatch(".".join(init.parent.relative_to(ROOT).parts), p) for p in PATTERNS))
TOP = sorted({name.split(".")[0] for name in PACKAGES})


def test_the_packages_are_found():
    assert TOP == ["htv_ctrl", "htv_hw", "replay", "tools"] and "htv_hw.devices" in PACKAGES


@pytest.mark.parametrize("name", TOP)
def test_each_package_has_the_one_version(name):
    try:
        installed = metadata.version("htv")
    except metadata.PackageNotFoundError:
        installed = "unknown"
    assert importlib.import_module(name).__version__ == package_version() == installed
    assert installed in (PYPROJECT["project"]["version"], "unknown")  # pyproject.toml's, once installed


def test_htv_version_prints_it():
    proc = htv("--version")
    assert proc.returncode == 0 and proc.stdout.split()[:2] == ["htv", package_version()]


@pytest.mark.parametrize("name", TOP)
def test_each_package_is_marked_typed_and_ships_the_marker(name):
    assert (ROOT / name / "py.typed").is_file()
    assert "py.typed" in PYPROJECT["tool"]["setuptools"]["package-data"][name]


@pytest.mark.parametrize("name", PACKAGES)
def test_each_package_init_lists_its_public_names(name):
    package = importlib.import_module(name)
    assert isinstance(package.__all__, list) and package.__doc__
    assert all(hasattr(package, public) for public in package.__all__)
    namespace: dict = {}
    exec(f"from {name} import *", namespace)
    assert sorted(set(namespace) - {"__builtins__"}) == sorted(package.__all__)


def test_importing_a_package_imports_no_more_than_its_module_needs():
    # a module of a package and the packages themselves (the recorder's lean writer process
    # imports replay's): replay's load API (numpy, the reader) and the version
    # (importlib.metadata) come only when asked for
    import subprocess
    import sys

    probe = ("import sys, replay.vehicle.ring, htv_ctrl.errors; import replay, htv_ctrl, htv_hw, tools; "
             "print(sorted(m for m in ('numpy', 'replay.log.arrays', 'replay.log.reader', 'importlib.metadata') "
             "if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
