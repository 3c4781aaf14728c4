"""No command destroys its input: an output path that is an input is refused, --force or not.

Every command that writes is pointed at its own input — by the same path, by ``./``, by a
symlink and by a hard link — and must exit 2 with one line, leaving the input's bytes as
they were.  The kept logs are copied first (they are never written).  The commands run
as subprocesses, four at a time.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from cli_runner import htv, htv_all

DATA = Path(__file__).resolve().parents[1] / "data"

#: (case id, argv with {log} {log2} {cfg} {dir} {tmp} placeholders, the input file that must stay unchanged)
CASES = [
    ("ride-out-is-its-config", ("ride", "--config", "{cfg}", "--out", "{cfg}", "--force", "--duration", "1",
                                "--fast"), "cfg"),
    ("ride-out-is-its-config-via-dot", ("ride", "--config", "{cfg}", "--out", "{dir}/./config.toml", "--force",
                                        "--duration", "1", "--fast"), "cfg"),
    ("replay-out-is-the-log", ("replay", "{log}", "--set", "pitch.omega_n=6", "--out", "{log}", "--force"), "log"),
    ("replay-out-is-the-log-via-symlink", ("replay", "{log}", "--set", "pitch.omega_n=6", "--out", "{link}",
                                           "--force"), "log"),
    ("replay-report-is-the-log", ("replay", "{log}", "--report", "{log}", "--force"), "log"),
    ("replay-batch-out-is-another-log", ("replay", "{log}", "{dir}/out/ride.whatif.mcap", "--set",
                                         "pitch.omega_n=6", "--out", "{dir}/out", "--force"), "whatif_log"),
    ("tune-out-is-the-log", ("tune", "{log}", "--out", "{log}", "--force"), "log"),
    ("tune-report-is-the-log", ("tune", "{log}", "--out", "{tmp}/t.toml", "--report", "{log}", "--force"), "log"),
    ("identify-figure-is-the-log", ("identify", "{log}", "--figure", "{log}", "--force"), "log"),
    ("recover-onto-itself", ("log", "recover", "{log}", "{log}", "--force"), "log"),
    ("recover-onto-a-hard-link", ("log", "recover", "{log}", "{hard}", "--force"), "log"),
    ("bench-replay-out-is-the-log", ("bench", "replay", "--log", "{log}", "--out", "{log}"), "log"),
    ("ride-can-log-is-its-recording", ("ride", "--backend", "can:player:{canrec}", "--can-log", "{canrec}",
                                       "--force", "--duration", "1"), "canrec"),
    ("ride-can-log-is-its-recording-via-symlink", ("ride", "--backend", "can:player:{canrec}", "--can-log",
                                                   "{canlink}", "--force", "--duration", "1"), "canrec"),
]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("outputs")
    shutil.copy(DATA / "fmt2-excited.mcap", tmp / "ride.mcap")
    (tmp / "out").mkdir()
    shutil.copy(DATA / "fmt2-kalman-85kg.mcap", tmp / "out" / "ride.whatif.mcap")
    (tmp / "config.toml").write_text("[pitch]\nomega_n = 6.0\n")
    os.symlink(tmp / "ride.mcap", tmp / "link.mcap")
    os.link(tmp / "ride.mcap", tmp / "hard.mcap")
    (tmp / "bus.log").write_text("(1.000000) vcan0 020#0000000000000000 R\n")   # a candump recording
    os.symlink(tmp / "bus.log", tmp / "buslink.log")
    places = {"log": str(tmp / "ride.mcap"), "cfg": str(tmp / "config.toml"), "dir": str(tmp), "tmp": str(tmp),
              "link": str(tmp / "link.mcap"), "hard": str(tmp / "hard.mcap"), "canrec": str(tmp / "bus.log"),
              "canlink": str(tmp / "buslink.log")}
    files = {"log": tmp / "ride.mcap", "cfg": tmp / "config.toml", "whatif_log": tmp / "out" / "ride.whatif.mcap",
             "canrec": tmp / "bus.log"}
    before = {name: path.read_bytes() for name, path in files.items()}

    runs = htv_all([[a.format(**places) for a in args] for _, args, _ in CASES])
    done = {name: proc for (name, _, _), proc in zip(CASES, runs)}
    return done, before, {name: path.read_bytes() for name, path in files.items()}, tmp


@pytest.mark.parametrize("name, args, kept", CASES, ids=[c[0] for c in CASES])
def test_an_output_onto_an_input_is_refused_and_the_input_kept(runs, name, args, kept):
    done, before, after, _ = runs
    proc = done[name]
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "never overwrites its input" in lines[0] or "not both" in lines[0], lines[0]
    assert after[kept] == before[kept]


def test_tune_with_an_unwritable_report_writes_no_out_file(tmp_path):
    shutil.copy(DATA / "fmt2-excited.mcap", tmp_path / "ride.mcap")
    proc = htv("tune", str(tmp_path / "ride.mcap"), "--out", str(tmp_path / "t.toml"), "--report", "/proc/r")
    assert proc.returncode == 2 and "/proc/r" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert not (tmp_path / "t.toml").exists()


@pytest.mark.parametrize("command", [("paper",), ("bench", "loop", "--cycles", "10")])
def test_an_existing_out_needs_force(tmp_path, command):
    target = tmp_path / ("paper-out" if command[0] == "paper" else "loop.mcap")
    if command[0] == "paper":
        target.mkdir()
        (target / "summary.json").write_text("{}")
    else:
        target.write_bytes(b"mine")
    proc = htv(*command, "--out", str(target))
    assert proc.returncode == 2 and "use --force" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert (target / "summary.json").read_text() == "{}" if command[0] == "paper" else target.read_bytes() == b"mine"
