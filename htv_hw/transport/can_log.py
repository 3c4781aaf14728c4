"""Raw CAN frames to and from files in the CAN tools' formats, with python-can's own
readers and writers: :class:`FrameLog` (``htv ride --can-log FILE``) and
:class:`PlayerBus` (the ``can:player:FILE`` backend).

The format is chosen by the file's suffix (:data:`FORMATS`): ``.blf`` Vector binary
logging format, ``.asc`` Vector ASCII, ``.log`` candump/can-utils log
(``candump -l``; ``canplayer -I FILE`` plays it onto a real bus).  Timestamps [s since
1970, the host's wall clock] say when the host read a received frame and when it sent
one, not the interface's own receive stamp: the host's decisions depend on when it got
each sample (its lateness, :class:`replay.vehicle.ride.Lateness`), so that is the time a
replay (:class:`PlayerBus`) must reproduce.  Frames that waited in the receive queue
(at start-up, behind a stalled host) show when they were read.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from pathlib import Path

import can

from htv_ctrl.errors import ConfigError
from htv_hw.transport.can_codec import one_line

#: suffix → python-can writer class
FORMATS: dict[str, type] = {".blf": can.BLFWriter, ".asc": can.ASCWriter, ".log": can.CanutilsLogWriter}
#: frames a :class:`FrameLog` holds for its writer thread before it drops new ones
#: (~30 s of a 1 kHz ride's three frames a cycle, should the disk stall)
MAX_PENDING = 100_000


def check_can_file(path: str, flag: str) -> None:
    """Refuse (ConfigError, one line naming ``flag``) a path whose suffix is not one of
    :data:`FORMATS`."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(f"{flag} {path}: the suffix must be one of {', '.join(FORMATS)} "
                          f"(BLF, ASC, candump log), got {suffix or 'none'!r}")


class FrameLog:
    """Every frame the host receives and sends, written to ``path`` by python-can's
    writer for its suffix on a thread of its own.

    :meth:`record` only puts the frame on a queue (the control thread never waits for
    the disk; measured in docs/protocol.md, "Raw frame log"); when :data:`MAX_PENDING`
    frames are waiting, new ones are dropped and counted in :attr:`drops`.  A write
    error stops the writing: :attr:`error` says why, later frames count as drops.  The
    ride goes on either way (this log is a diagnostic, not a replay input)."""

    def __init__(self, path: str) -> None:
        check_can_file(path, "--can-log")
        self.path = path
        self.frames = 0          # frames handed to the writer (it may fail on its next flush)
        self.drops = 0           # frames not written (queue full, or after an error)
        self.error = ""
        try:
            self._writer = FORMATS[Path(path).suffix.lower()](path)
        except (OSError, ValueError) as err:
            raise ConfigError(f"--can-log {path}: cannot write it: {one_line(err)}") from None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="htv-can-log", daemon=True)
        self._thread.start()

    def record(self, frame: can.Message) -> None:
        """Queue ``frame`` for writing (never blocks).  The log owns it from now on."""
        if self._queue.qsize() >= MAX_PENDING:
            self.drops += 1
        else:
            self._queue.put(frame)

    def _drain(self) -> None:
        writer = self._writer
        while (frame := self._queue.get()) is not None:
            if self.error:
                self.drops += 1
                continue
            frame.channel = None     # every frame on the writer's one default channel
            try:
                writer.on_message_received(frame)
                self.frames += 1
            except (OSError, ValueError, can.CanError) as err:
                self.error = one_line(err)
                self.drops += 1

    def close(self) -> None:
        """Write what is queued, then close the file (BLF writes its header now);
        idempotent."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
            try:
                self._writer.stop()
            except (OSError, ValueError) as err:
                self.error = self.error or one_line(err)

    def summary(self) -> dict:
        """What the ride summary says of this log."""
        return {"path": self.path, "frames": self.frames, "drops": self.drops, "error": self.error}


class PlayerBus(can.BusABC):
    """A python-can bus that plays a recorded file (any of :data:`FORMATS`, read with
    ``can.LogReader``) as the frames a host receives; what the host sends is accepted and
    goes nowhere.

    Every frame of the file is offered in its order, whatever its recorded direction; the
    host's acceptance filters keep the sample frames, as on the live bus.  The frames
    come as fast as the host reads them; :attr:`last_timestamp` [s] is the recorded
    timestamp of the last frame handed over and :attr:`frames_played` counts them, for
    a HAL that keeps the recording's clock
    (:class:`~htv_hw.transport.can_hal.CanPlayerHal`).  At the end of the file the bus
    is quiet, like a bus whose device has stopped.  A file that is not a recording of
    its suffix's format, or holds no frame, is refused when the bus opens
    (ConfigError); one damaged further on fails the read there (``can.CanError``)."""

    def __init__(self, channel: str, can_filters=None, **kwargs) -> None:
        check_can_file(channel, "can:player:")
        try:
            self._reader = can.LogReader(channel)
            self._frames = iter(self._reader)
            self._next = next(self._frames, None)
        except Exception as err:  # python-can's readers raise what their parsers raise
            raise ConfigError(f"can:player:{channel}: cannot read it as a recording: "
                              f"{one_line(err)}") from None
        if self._next is None:
            self._reader.stop()
            raise ConfigError(f"can:player:{channel}: the recording holds no frame")
        self.channel_info = f"player {channel}"
        self.last_timestamp = math.nan
        self.frames_played = 0
        self._damage = ""               # why the file cannot be read past the last frame
        super().__init__(channel, can_filters=can_filters, **kwargs)

    def _recv_internal(self, timeout: float | None):
        if self._damage:
            raise can.CanError(f"cannot read the recording: {self._damage}")
        frame = self._next
        if frame is not None:
            try:
                self._next = next(self._frames, None)
            except Exception as err:  # as in __init__: the file is damaged after this frame
                self._next, self._damage = None, one_line(err)
        if frame is None:
            if timeout:
                time.sleep(timeout)
            return None, False
        self.last_timestamp = frame.timestamp
        self.frames_played += 1
        return frame, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Accept ``msg``; a recording has no one to send to."""

    def shutdown(self) -> None:
        super().shutdown()
        self._reader.stop()
