"""The files a command writes, checked before it does any work: no output is an input.

Every command that writes calls :func:`check_outputs` with its outputs (files and
directories, each with the flag that named it) and its inputs before it starts.  An
output that resolves (``os.path.realpath``: ``./x`` and symlinks count, and hard links
by inode) to one of the inputs is refused whatever ``--force`` says; two outputs that
are the same path are refused; an existing output is refused unless ``force``; an
output file is probed (created and removed, or opened for writing without truncation)
and an output directory is created, so an unwritable place (``/proc/x``, a missing
directory) fails here and not after minutes of work.  Every refusal is one
:class:`~htv_ctrl.errors.ConfigError` line naming the flag and the path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from htv_ctrl.errors import ConfigError


@dataclass(frozen=True)
class Output:
    """One path a command writes: ``flag`` names it in messages (``--out``), ``path`` is
    as given, ``directory`` tells a directory from a file."""

    flag: str
    path: str | None
    directory: bool = False


def _identities(path: str) -> set:
    """What makes two paths the same file: the resolved path and, for an existing file,
    its (device, inode) — so a hard link counts too."""
    ids: set = {os.path.realpath(path)}
    try:
        st = os.stat(path)
        ids.add((st.st_dev, st.st_ino))
    except OSError:
        pass
    return ids


def _reason(err: OSError) -> str:
    return err.strerror or str(err)


def _probe_file(out: Output) -> None:
    """Fail now if ``out.path`` cannot be written (touching nothing that exists)."""
    path = out.path
    parent = os.path.dirname(path) or "."
    if not os.path.isdir(parent):
        raise ConfigError(f"{out.flag} {path}: no directory {parent}")
    try:
        if os.path.exists(path):
            os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))  # a FIFO must not block here
        else:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
            os.unlink(path)
    except OSError as err:
        raise ConfigError(f"{out.flag} {path}: cannot write it: {_reason(err)}") from None


def make_directory(out: Output) -> None:
    """Create the output directory ``out`` (and its parents) now, or ConfigError."""
    try:
        Path(out.path).mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{out.flag} {out.path}: cannot create the directory: {_reason(err)}") from None


def check_outputs(outputs: list[Output], inputs: list[tuple[str, str]], force: bool) -> None:
    """Refuse (ConfigError) any of ``outputs`` that is one of ``inputs`` ((what, path)
    pairs, e.g. ("the ride log", "ride.mcap")) or another output, or that exists without
    ``force``, or cannot be written; create the output directories.  An output or input
    whose path is None (a flag not given) is left out.  See the module docstring."""
    outputs = [out for out in outputs if out.path is not None]
    inputs = [(what, path) for what, path in inputs if path is not None]
    taken: dict = {}  # identity -> what holds it
    for what, path in inputs:
        for identity in _identities(path):
            taken[identity] = f"is {what} ({path}): a command never overwrites its input, --force or not"
    for out in outputs:
        if out.path == "":
            raise ConfigError(f"{out.flag} needs a path, got ''")
        identities = _identities(out.path)
        for identity in identities:
            if identity in taken:
                raise ConfigError(f"{out.flag} {out.path} {taken[identity]}")
        for identity in identities:
            taken[identity] = f"is also the path of {out.flag}"
    for out in outputs:
        exists = os.path.lexists(out.path)
        if out.directory:
            if exists and not os.path.isdir(out.path):
                raise ConfigError(f"{out.flag} {out.path} is a file, not a directory")
        elif os.path.isdir(out.path):
            raise ConfigError(f"{out.flag} {out.path} is a directory, not a file")
        if exists and not force:
            raise ConfigError(f"{out.flag} {out.path} already exists (use --force to overwrite it)")
    for out in outputs:
        (make_directory if out.directory else _probe_file)(out)
