"""`htv ride --live` and `htv play --live`: a real WebSocket client on loopback reads the
live view, every message decodes against its channel's schema and equals the log's, and
nothing a client sends is accepted (the ride's log still passes --check)."""

import json
import re
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from jsonschema.validators import validator_for
from mcap.reader import make_reader

from replay import format as lf
from cli_runner import htv

pytest.importorskip("foxglove")
ws_client = pytest.importorskip("ws_client")

DATA = Path(__file__).resolve().parents[1] / "data"
_PORT = re.compile(r"live view on ws://127\.0\.0\.1:(\d+)")


def _start(*argv):
    """`htv ARGV…` in the background, and the port its live view serves (from its stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    match = _PORT.search(line)
    if match is None:
        proc.kill()
        raise AssertionError(f"no live view announced: {line!r} {proc.communicate()}")
    return proc, int(match.group(1))


def _log_messages(path):
    """{topic: [(log time, payload bytes)]} of an MCAP log, in log-time order, and
    {topic: (schema name, schema text)}."""
    out, schemas = defaultdict(list), {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out[channel.topic].append((message.log_time, message.data))
            schemas[channel.topic] = (schema.name, schema.data.decode())
    return out, schemas


def _listening_inodes() -> set[str]:
    """Socket inodes of every TCP socket listening on this machine (its network namespace)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[3] == "0A":  # TCP_LISTEN
                inodes.add(fields[9])
    return inodes


def _socket_inodes(pid: int) -> set[str]:
    """Socket inodes held by process ``pid`` and its children."""
    pids = [pid]
    children = Path(f"/proc/{pid}/task/{pid}/children")
    if children.exists():
        pids += [int(p) for p in children.read_text().split()]
    inodes = set()
    for p in pids:
        for fd in Path(f"/proc/{p}/fd").glob("*"):
            try:
                target = fd.readlink().as_posix()
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    return inodes


def _check_received(got: dict, log: dict, schemas: dict) -> None:
    """Every channel advertised with the log's schema; every received message decodes
    against it; per topic, the messages received are exactly the log's from the first one
    received on (same log times, same bytes)."""
    validators = {}
    for channel in got["channels"].values():
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        if channel["topic"] in schemas:
            assert (channel["schemaName"], channel["schema"]) == schemas[channel["topic"]]
        schema = json.loads(channel["schema"])
        validators[channel["topic"]] = validator_for(schema)(schema)  # each schema names its draft
    received = defaultdict(list)
    for topic, log_time, payload in got["messages"]:
        validators[topic].validate(json.loads(payload))
        received[topic].append((log_time, payload))
    assert set(received) <= set(log)
    for topic, messages in received.items():
        start = messages[0][0]
        expected = [m for m in log[topic] if m[0] >= start]
        assert len(messages) == len(expected), topic
        assert messages == expected, topic


def _check_refused(got: dict) -> None:
    """The client's advertise+publish, service call and parameter requests were refused."""
    texts = " | ".join(str(t.get("message")) for t in got["texts"])
    for refusal in ("does not support clientPublish", "does not support services",
                    "does not support parameters", "does not support connection graph"):
        assert refusal in texts, texts


def test_live_ride_read_by_a_client_that_tries_to_command(tmp_path):
    log_path = tmp_path / "ride.mcap"
    proc, port = _start("ride", "--duration", "3", "--stop-time", "1", "--out", str(log_path), "--live", "0",
                        "--json")
    try:
        # the port is the writer's listening socket, and it is the only one the ride holds
        time.sleep(0.3)
        held = _socket_inodes(proc.pid) & _listening_inodes()
        assert len(held) == 1
        got = ws_client.watch_sync(port, hostile=True)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode in (0, 3), err  # completed, or cut by the short --stop-time
    assert "unknown channel" not in err  # a client's refused messages stay off the rider's terminal
    summary = json.loads(out)
    assert summary["live"] == {"host": "127.0.0.1", "port": port}
    assert got["subprotocol"] == ws_client.SUBPROTOCOL
    assert got["server_info"]["capabilities"] == []
    _check_refused(got)
    log, schemas = _log_messages(log_path)
    assert schemas == {spec.topic: (spec.schema_name, spec.schema_bytes().decode()) for spec in lf.CHANNELS}
    _check_received(got, log, schemas)
    counts = defaultdict(int)
    for topic, _, _ in got["messages"]:
        counts[topic] += 1
    # the client connected in the ride's first moments: it saw nearly the whole ride
    assert counts[lf.TOPIC_COMMAND] >= 0.8 * len(log[lf.TOPIC_COMMAND]) > 0
    assert counts[lf.TOPIC_EVENTS] > 0 and counts[lf.TOPIC_SUPERVISOR] > 0
    check = htv("replay", str(log_path), "--check")
    assert check.returncode == 0, check.stdout + check.stderr


def test_no_port_without_live(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "ride", "--duration", "3", "--stop-time", "0.5",
                             "--out", str(tmp_path / "ride.mcap")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        deadline = time.monotonic() + 30
        while not children.read_text().split() and time.monotonic() < deadline:  # until the writer runs
            time.sleep(0.05)
        time.sleep(0.3)
        assert proc.poll() is None and children.read_text().split()
        assert not _socket_inodes(proc.pid) & _listening_inodes()
        proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert (tmp_path / "ride.mcap").stat().st_size > 0


@pytest.mark.parametrize("argv, message", [
    (["--live", "10.1.2.3:8765"], "needs --live-public"),
    (["--live", "127.0.0.1:70000"], "[HOST:]PORT"),
    (["--live", "0"], "--live needs --out"),
    (["--live-public"], "--live-public needs --live"),
])
def test_live_options_refused(argv, message, tmp_path):
    if "--live" in argv and argv[-1] != "0":
        argv = [*argv, "--out", str(tmp_path / "ride.mcap")]
    done = htv("ride", "--duration", "1", *argv)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "ride.mcap").exists()


def test_a_port_in_use_is_refused_before_the_ride(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        done = htv("ride", "--duration", "1", "--out", str(tmp_path / "ride.mcap"), "--live",
                   str(taken.getsockname()[1]))
    assert done.returncode == 2 and "cannot serve the live view" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "ride.mcap").exists()


@pytest.mark.parametrize("name", ["fmt2-faults.mcap", "whatif"])
def test_play_streams_a_log_read_by_a_client(name, tmp_path):
    path = DATA / "fmt2-faults.mcap"
    if name == "whatif":
        path = tmp_path / "whatif.mcap"
        made = htv("replay", str(DATA / "fmt2-faults.mcap"), "--set", "pitch.omega_n=6", "--out", str(path))
        assert path.exists(), made.stderr
    proc, port = _start("play", str(path), "--live", "0", "--speed", "20", "--json")
    try:
        got = ws_client.watch_sync(port, hostile=True)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert sorted(got["server_info"]["capabilities"]) == ["playbackControl", "time"]
    _check_refused(got)
    log, schemas = _log_messages(path)
    _check_received(got, log, schemas)
    # playing began after the client subscribed: it got every message of the log
    assert {topic: len(m) for topic, m in log.items()} == json.loads(out)["messages"]
    assert sum(len(m) for m in log.values()) == len(got["messages"])


def test_play_refuses_what_it_cannot_play(tmp_path):
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes((DATA / "fmt2-faults.mcap").read_bytes()[:100_000])
    for argv, message in [([str(truncated), "--live", "0"], "htv log recover"),
                          ([str(tmp_path / "absent.mcap"), "--live", "0"], "cannot open ride log"),
                          ([str(DATA / "fmt2-faults.mcap"), "--live", "10.0.0.1:8765"], "--live-public"),
                          ([str(DATA / "fmt2-faults.mcap"), "--live", "0", "--speed", "0"], "--speed")]:
        done = htv("play", *argv)
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
