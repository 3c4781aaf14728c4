"""The serial backend: a :class:`~htv_hw.hal.Hal` over any pyserial port.

The port is opened with ``serial.serial_for_url``, so one string names a physical port
or a virtual one: ``/dev/ttyUSB0``, a pty path from ``htv sim-device``, ``loop://``,
``socket://host:port``.  Frames are those of :mod:`htv_hw.transport.framing`.
"""

from __future__ import annotations

import math
import time
from collections import deque

import serial

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.hal import Hal, PwmCommand, Sample
from htv_hw.transport.framing import (FRAME_SIZE, UPLINK, MessageType, StreamDecoder,
                                      encode_arm, encode_command, encode_heartbeat)
from htv_hw.transport.messages import ArmRequest, Heartbeat

DEFAULT_RATE_HZ = 200.0
DEFAULT_BAUDRATE = 921600
_SAMPLE_FRAME_SIZE = FRAME_SIZE[MessageType.SAMPLE]
_UINT16_MASK = 0xFFFF


def _reason(err: BaseException) -> str:
    """One line saying why an OS or pyserial call failed (the OS's words if any)."""
    cause = err.__cause__ or err.__context__
    if isinstance(cause, OSError) and cause.strerror:
        return cause.strerror
    if cause is not None and len(cause.args) == 2 and isinstance(cause.args[1], str):
        return cause.args[1]  # termios.error(errno, message)
    return " ".join(str(err).split()) or type(err).__name__


class SerialHal(Hal):
    """A vehicle whose microcontroller speaks the serial framing on ``url``.

    ``rate_hz``: declared sample rate [Hz] (sets the default read timeout of ten
    periods, and the write timeout of ten periods); ``baudrate`` [bit/s] (ignored by
    virtual ports).  ``stats`` counts the frames received; ``port`` is the open pyserial
    port.  Errors of the port become :class:`~htv_ctrl.errors.TransportError`.
    """

    def __init__(self, url: str, rate_hz: float = DEFAULT_RATE_HZ,
                 baudrate: int = DEFAULT_BAUDRATE) -> None:
        if not url:
            raise ConfigError("serial backend needs a port: serial:/dev/ttyUSB0, "
                              "serial:loop:// or serial:socket://HOST:PORT")
        if (isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float))
                or not math.isfinite(rate_hz) or rate_hz <= 0):
            raise ConfigError(f"serial:{url}: rate_hz={rate_hz!r} must be a positive number [Hz]")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise ConfigError(f"serial:{url}: baudrate={baudrate!r} must be a positive integer "
                              "[bit/s]")
        super().__init__(rate_hz)
        self.url = url
        self._decoder = StreamDecoder(UPLINK)
        self.stats = self._decoder.stats
        self._samples: deque[Sample] = deque()
        self._arm_seq = 0
        self._heartbeat_seq = 0
        self._write_timeout_s = 10.0 / self.rate_hz
        try:
            self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=0.0,
                                              write_timeout=self._write_timeout_s)
        except (OSError, ValueError) as err:
            raise TransportError(f"cannot open serial port {url}: {_reason(err)}") from None

    def _lost(self, err: BaseException) -> TransportError:
        return TransportError(f"serial port {self.url} lost: {_reason(err)}")

    def _read(self, timeout_s: float) -> Sample:
        """The next sample in stream order, waiting at most ``timeout_s`` [s] for it."""
        if self._samples:
            return self._samples.popleft()
        port = self.port
        deadline = time.monotonic() + timeout_s
        wait_s = timeout_s
        while True:
            try:
                if port.timeout != wait_s:
                    port.timeout = wait_s  # reconfigures the port: only when it changes
                # Ask for at least the rest of one frame, so the read returns as soon as
                # a sample is complete and not byte by byte.
                want = max(port.in_waiting, _SAMPLE_FRAME_SIZE - self._decoder.pending_bytes, 1)
                data = port.read(want)
            except OSError as err:  # serial.SerialException is an OSError
                raise self._lost(err) from None
            if data:
                self._samples.extend(self._decoder.feed(data))
                if self._samples:
                    return self._samples.popleft()
            wait_s = deadline - time.monotonic()
            if wait_s <= 0:
                raise TransportError(f"no sample from serial:{self.url} for {timeout_s:.3g} s")

    def _send(self, frame: bytes) -> None:
        try:
            self.port.write(frame)
        except serial.SerialTimeoutException:
            raise TransportError(f"serial port {self.url}: write timed out after "
                                 f"{self._write_timeout_s:g} s (device not reading)") from None
        except OSError as err:
            raise self._lost(err) from None

    def _write(self, cmd: PwmCommand) -> None:
        """Send one COMMAND frame (seq = ``cmd.seq``)."""
        self._send(encode_command(cmd))

    def _set_armed(self, armed: bool) -> None:
        """Send one ARM frame, numbered by this HAL's own ARM counter."""
        self._send(encode_arm(ArmRequest(self._arm_seq, armed)))
        self._arm_seq = (self._arm_seq + 1) & _UINT16_MASK

    def heartbeat(self) -> None:
        """Send one HEARTBEAT frame: resets the device's command watchdog without
        changing its duties (for a host that is alive but has no new command)."""
        self._send(encode_heartbeat(Heartbeat(self._heartbeat_seq)))
        self._heartbeat_seq = (self._heartbeat_seq + 1) & _UINT16_MASK

    def _close(self) -> None:
        self.port.close()


def open_serial(rest: str, **options) -> SerialHal:
    """The ``serial:URL`` backend factory named in :data:`htv_hw.hal.BACKENDS`: ``rest``
    is the pyserial URL or device path; options ``rate_hz`` (declared sample rate [Hz],
    default 200) and ``baudrate`` ([bit/s], default 921600)."""
    unknown = sorted(set(options) - {"rate_hz", "baudrate"})
    if unknown:
        raise ConfigError(f"unknown option {', '.join(unknown)} for serial:{rest}: "
                          "expected rate_hz, baudrate")
    return SerialHal(rest, **options)
