"""The pty helpers: raw mode, and a device link that never blocks nor hangs."""

from __future__ import annotations

import os
import select
import termios
import time

import pytest

from htv_hw.hal import PwmCommand, Sample
from htv_hw.sequence import RESTART_THRESHOLD
from htv_hw.transport.framing import UPLINK, StreamDecoder, encode_arm, encode_command
from htv_hw.transport.messages import ArmRequest
from htv_hw.transport.pty import PtyDeviceLink, open_pty

QUIET_S = 0.1  # a pty delivers written bytes asynchronously: wait this long for more


def sample(n: int) -> Sample:
    return Sample(n * 5_000_000, n & 0xFFFF, n % 4096, 7, 8, -1, 0)


def drain(fd: int) -> bytes:
    """Everything readable from ``fd`` until it has been quiet for QUIET_S."""
    chunks = []
    while select.select([fd], [], [], QUIET_S)[0]:
        chunks.append(os.read(fd, 65536))
    return b"".join(chunks)


def poll_until(link: PtyDeviceLink, count: int) -> list:
    messages = []
    deadline = time.monotonic() + 2.0
    while len(messages) < count and time.monotonic() < deadline:
        messages += link.poll()
        time.sleep(0.001)
    return messages


def open_host(path: str) -> int:
    return os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)


@pytest.fixture
def pty_link():
    master_fd, slave_path = open_pty()
    link = PtyDeviceLink(master_fd)
    yield link, slave_path
    link.close()


def test_slave_is_raw_and_passes_every_byte_value_unchanged(pty_link):
    link, path = pty_link
    host = open_host(path)
    try:
        iflag, oflag, _, lflag, *_ = termios.tcgetattr(host)
        assert not lflag & (termios.ECHO | termios.ICANON | termios.ISIG | termios.IEXTEN)
        assert not iflag & (termios.ICRNL | termios.INLCR | termios.IGNCR | termios.IXON)
        assert not oflag & termios.OPOST
        every_byte = bytes(range(256)) * 4
        assert os.write(host, every_byte) == len(every_byte)
        assert drain(link.fileno()) == every_byte
        assert drain(host) == b""  # no echo back to the host
        assert os.write(link.fileno(), every_byte) == len(every_byte)
        assert drain(host) == every_byte
    finally:
        os.close(host)


def test_link_decodes_host_messages_and_sends_samples(pty_link):
    link, path = pty_link
    host = open_host(path)
    try:
        os.write(host, encode_arm(ArmRequest(0, True)) + encode_command(PwmCommand(1, 0.5, -0.5)))
        assert poll_until(link, 2) == [ArmRequest(0, True), PwmCommand(1, 0.5, -0.5)]
        assert link.host_connected
        for n in range(3):
            link.send_sample(sample(n))
        assert StreamDecoder(UPLINK).feed(drain(host)) == [sample(0), sample(1), sample(2)]
        assert link.samples_dropped == 0
    finally:
        os.close(host)


def test_no_host_drops_samples_without_blocking(pty_link):
    link, path = pty_link
    assert link.poll() == []
    for n in range(2000):  # 50 kB: more than the pty buffers
        link.send_sample(sample(n))
    assert not link.host_connected
    assert link.samples_dropped == 2000
    host = open_host(path)
    try:
        assert drain(host) == b""  # nothing stale is waiting for a new host
        link.send_sample(sample(5))
        assert link.host_connected
        assert StreamDecoder(UPLINK).feed(drain(host)) == [sample(5)]
    finally:
        os.close(host)


def test_host_not_reading_fills_the_pty_and_frames_are_dropped_whole(pty_link):
    link, path = pty_link
    host = open_host(path)
    try:
        for n in range(4000):  # 100 kB into a pty nobody reads
            link.send_sample(sample(n))
        assert link.samples_dropped > 0
        decoder = StreamDecoder(UPLINK)
        received = decoder.feed(drain(host))
        link.send_sample(sample(4000))  # sends the rest of a part-sent frame first, if any
        received += decoder.feed(drain(host))
        assert received[0] == sample(0) and received[-1] == sample(4000)
        assert decoder.stats.frames_bad == 0  # never a frame cut by another
        assert len(received) + link.samples_dropped == 4001
        # each jump between received frames is a loss the decoder counts, or, beyond what a live
        # link can lose, a restarted counter (the sequence rule); the pty may drop in several runs
        steps = [(b.seq - a.seq) % 65536 for a, b in zip(received, received[1:])]
        assert decoder.stats.frames_lost == sum(d - 1 for d in steps if d <= RESTART_THRESHOLD)
        assert decoder.stats.restarts == sum(d > RESTART_THRESHOLD for d in steps)
    finally:
        os.close(host)


def test_link_notices_the_host_going_away(pty_link):
    link, path = pty_link
    host = open_host(path)
    link.send_sample(sample(0))
    assert link.host_connected
    os.close(host)
    assert link.poll() == []
    assert not link.host_connected
    link.send_sample(sample(1))
    assert link.samples_dropped == 1
