"""Command-line conventions: --version, help text in plain words, --json where a command
produces a result, quiet ends in a closed pipe, and a progress bar on a zero-width
terminal (a real pseudo-terminal)."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import shutil
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

from tools.cli import BROKEN_PIPE_STATUS, COMMANDS

from cli_runner import htv

DATA = Path(__file__).resolve().parents[1] / "data"
ROOT = Path(__file__).resolve().parents[2]
LOG = str(DATA / "fmt2-kalman-85kg.mcap")

#: every subcommand, and the actions of those that have them
SUBCOMMANDS = [(name,) for name in COMMANDS] + [("log", "recover"), ("bench", "sim"), ("bench", "loop"),
                                                ("bench", "replay")]


def test_version_prints_the_package_version():
    from importlib import metadata

    proc = htv("--version")
    assert proc.returncode == 0 and proc.stderr == ""
    assert re.fullmatch(rf"htv {re.escape(metadata.version('htv'))}( \(git [^)]+\))?\n", proc.stdout), proc.stdout


@pytest.mark.parametrize("command", SUBCOMMANDS, ids=" ".join)
def test_help_has_no_restructuredtext_markup(command):
    proc = htv(*command, "--help")
    assert proc.returncode == 0, proc.stderr
    assert "``" not in proc.stdout and not re.search(r":[a-z]+:`", proc.stdout), proc.stdout
    assert "`" not in proc.stdout, proc.stdout


@pytest.mark.parametrize("command", [("paper",), ("log", "recover"), ("bench", "sim"), ("bench", "loop"),
                                     ("bench", "replay"), ("replay",), ("identify",), ("tune",), ("inspect",),
                                     ("ride",)], ids=" ".join)
def test_every_command_with_a_result_has_json_with_help(command):
    proc = htv(*command, "--help")
    assert re.search(r"--json\s+\S", proc.stdout), proc.stdout


def test_log_recover_json_is_one_object(tmp_path):
    proc = htv("log", "recover", LOG, str(tmp_path / "fixed.mcap"), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["messages"] == sum(report["counts"].values()) > 0 and report["stopped_at"] is None


def test_bench_sim_json_is_one_object():
    proc = htv("bench", "sim", "--seconds", "0.5", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["simulated_s"] == 0.5


def test_paper_json_is_one_object(tmp_path):
    proc = htv("paper", "--out", str(tmp_path / "p"), "--duration", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["out"] == str(tmp_path / "p") and summary["claims"] and summary["figures"]
    assert json.loads((tmp_path / "p" / "summary.json").read_text())["results"] == summary["results"]


@pytest.mark.parametrize("args", [("inspect", LOG), ("inspect", LOG, "--json"), ("replay", LOG, "--check"),
                                  ("identify", str(DATA / "fmt2-excited.mcap")), ("log", "recover", LOG, "{tmp}"),
                                  ("--help",)], ids=lambda a: " ".join(a[:2]))
def test_a_closed_pipe_on_stdout_ends_quietly(tmp_path, args):
    """`htv inspect LOG | true`: the reader is gone before htv writes (as after `head`)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", "tools.cli", *(a.format(tmp=tmp_path / "f.mcap") for a in args)],
                              cwd=ROOT, stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.stderr == ""
    assert proc.returncode in (0, BROKEN_PIPE_STATUS)


def _run_on_a_terminal(columns: int, *args: str) -> tuple[int, bytes, str]:
    """``htv ARGS`` with stderr on a pseudo-terminal ``columns`` wide: (status, what
    the terminal received, stdout)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=slave, env=env)
    os.close(slave)
    seen = b""
    while True:
        ready, _, _ = select.select([master], [], [], 0.2)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # the terminal closed with the process
                break
            if not data:
                break
            seen += data
        elif proc.poll() is not None:
            break
    os.close(master)
    stdout = proc.stdout.read().decode()
    return proc.wait(timeout=60), seen, stdout


@pytest.mark.parametrize("logs", [(LOG,), (LOG, str(DATA / "fmt2-lpf-60kg.mcap"))], ids=["one", "batch"])
def test_the_progress_bar_on_a_zero_width_terminal_draws_nothing_and_the_replay_completes(logs):
    status, seen, stdout = _run_on_a_terminal(0, "replay", *logs, "--check")
    assert status == 0 and b"Traceback" not in seen
    assert stdout.count("exact") == len(logs)
    status, seen, _ = _run_on_a_terminal(80, "replay", *logs, "--check")
    assert status == 0 and b"replay" in seen  # the same replay draws a bar on an 80-column terminal


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_batch_hands_over_each_logs_result_as_it_finishes(jobs):
    """What lets `htv replay LOGS…` print a log's line as soon as that log is done."""
    from replay.offline import batch

    logs = [LOG, str(DATA / "fmt2-lpf-60kg.mcap"), str(DATA / "fmt2-faults.mcap")]
    handed: dict[int, dict] = {}
    results = batch.run_batch(batch.plan(logs, check=True), jobs, on_result=handed.__setitem__)
    assert [r["path"] for r in results] == logs
    assert [handed[i] for i in range(len(logs))] == results


def test_a_host_started_before_its_device_waits_for_the_first_sample(tmp_path):
    """`htv ride` on a serial line whose device starts a second later (a real pty, the
    device emulator serving the simulated vehicle on its master side): the first sample
    may take up to --first-sample-timeout (default 5 s), so the ride goes ahead.  It ends
    with --stop-time 0 (motors cut when the ride time is over) to be short."""
    import threading
    import time

    from htv_hw.emulator import McuEmulator
    from htv_hw.sim.vehicle import SimVehicle
    from htv_hw.transport.pty import PtyDeviceLink, open_pty

    master, path = open_pty()
    link = PtyDeviceLink(master)
    emulator = McuEmulator(SimVehicle(rate_hz=200.0, stand_until_armed=True), link, watchdog_s=0.05)
    host = subprocess.Popen([sys.executable, "-m", "tools.cli", "ride", "--backend", f"serial:{path}",
                             "--duration", "1", "--stop-time", "0", "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        time.sleep(1.0)  # the host is up and waiting; the old 0.5 s wait would have given up by now
        device = threading.Thread(target=emulator.serve, args=(12_000,), daemon=True)  # more than the ride takes
        device.start()
        out, err = host.communicate(timeout=60)
        emulator.stop()
        device.join(timeout=10)
    finally:
        link.close()
    assert host.returncode == 3, err   # the ride time is over and --stop-time 0 cuts at once (status 3)
    summary = json.loads(out)
    assert summary["stop"] == "cut" and summary["cycles"] == 200 and summary["faults"] == []
