"""FrameLog (the writer thread behind --can-log) and PlayerBus (can:player:FILE) on their
own: a disk that stalls costs frames, not the control thread's time; a disk that fails
is reported; a recording plays back frame for frame and then goes quiet."""

import os
import threading

import can
import pytest

from htv_ctrl.errors import ConfigError
from htv_hw.transport import can_log
from htv_hw.transport.can_log import FrameLog, PlayerBus


def frame(k: int, is_rx: bool = True) -> can.Message:
    return can.Message(timestamp=1000.0 + k / 1000, arbitration_id=0x20 + k % 2, is_extended_id=False,
                       data=k.to_bytes(8, "little"), is_rx=is_rx)


def test_a_stalled_writer_drops_new_frames_and_never_blocks(tmp_path, monkeypatch):
    monkeypatch.setattr(can_log, "MAX_PENDING", 5)
    log = FrameLog(str(tmp_path / "r.log"))
    writing, release = threading.Event(), threading.Event()
    write = log._writer.on_message_received

    def stalled(msg):
        writing.set()
        release.wait(10)
        write(msg)

    monkeypatch.setattr(log._writer, "on_message_received", stalled)
    log.record(frame(0))
    assert writing.wait(10)            # the writer thread is stuck on frame 0
    for k in range(1, 11):
        log.record(frame(k))           # 5 wait in the queue, 5 are dropped
    release.set()
    log.close()
    assert (log.frames, log.drops, log.error) == (6, 5, "")
    assert [bytes(f.data) for f in can.LogReader(str(tmp_path / "r.log"))] == \
        [k.to_bytes(8, "little") for k in range(6)]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_failing_disk_is_reported_not_raised(tmp_path):
    path = tmp_path / "full.log"
    path.symlink_to("/dev/full")
    log = FrameLog(str(path))
    for k in range(5000):              # more than a write buffer
        log.record(frame(k))
    log.close()
    assert "No space left on device" in log.error
    assert log.frames + log.drops == 5000 and log.drops > 0


def test_a_recording_plays_every_frame_in_order_then_is_quiet(tmp_path):
    path = str(tmp_path / "bus.asc")
    with can.ASCWriter(path) as writer:
        for k in range(6):
            writer.on_message_received(frame(k, is_rx=k != 3))
    bus = PlayerBus(path)
    played = [bus.recv(0.0) for _ in range(6)]
    assert [bytes(f.data) for f in played] == [k.to_bytes(8, "little") for k in range(6)]
    assert bus.frames_played == 6 and bus.last_timestamp == pytest.approx(played[-1].timestamp)
    assert bus.recv(0.01) is None      # the end of the file: a quiet bus
    bus.send(frame(9))                 # sending goes nowhere, without error
    bus.shutdown()


def test_a_player_file_must_have_a_known_suffix():
    with pytest.raises(ConfigError, match=r"\.blf, \.asc, \.log"):
        PlayerBus("ride.trc")


def test_a_recording_damaged_midway_plays_up_to_the_damage_then_fails(tmp_path):
    path = tmp_path / "bus.log"
    path.write_text("(1.000000) vcan0 020#0102030405060708 R\n(1.000100) vcan0 021#0102 R\nnot a frame\n")
    bus = PlayerBus(str(path))
    assert [f.arbitration_id for f in (bus.recv(0.0), bus.recv(0.0))] == [0x20, 0x21]
    with pytest.raises(can.CanError, match="cannot read the recording"):
        bus.recv(0.0)
    bus.shutdown()
