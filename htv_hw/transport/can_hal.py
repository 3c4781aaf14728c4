"""Both ends of the CAN link: :class:`CanHal` (the host) and :class:`CanDeviceLink`
(the microcontroller), over any python-can bus.

The host opens ``can:INTERFACE:CHANNEL`` through :func:`open_can` (named in
:data:`htv_hw.hal.BACKENDS`), e.g. ``can:socketcan:can0``, ``can:slcan:/dev/ttyACM0``,
``can:pcan:PCAN_USBBUS1`` or, in-process, ``can:virtual:htv``; ``can:player:FILE``
plays a recorded ``.blf``/``.asc``/``.log`` file as the bus (:class:`CanPlayerHal`).
The frames are those of ``htv.dbc`` (see :mod:`htv_hw.transport.can_codec`); with
``can_log`` every frame received and sent is logged (:mod:`htv_hw.transport.can_log`).
"""

from __future__ import annotations

import math
import time

import can

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.emulator import DeviceLink
from htv_hw.hal import Hal, LinkStats, PwmCommand, Sample
from htv_hw.transport.can_codec import (SAMPLE_IDS, CanFrameError, CanSampleAssembler,
                                        bus_load, decode_host_message, encode, one_line)
from htv_hw.transport.can_log import FrameLog, PlayerBus
from htv_hw.transport.messages import ArmRequest, Heartbeat, HostMessage

_SEQ_MASK = 0xFFFF

#: Kernel/driver-side acceptance filters: the host only needs the two sample frames.
_SAMPLE_FILTERS = [{"can_id": frame_id, "can_mask": 0x7FF, "extended": False}
                   for frame_id in SAMPLE_IDS]


class CanHal(Hal):
    """The vehicle over a CAN bus: assembled :class:`Sample` values up, COMMAND / ARM /
    HEARTBEAT frames down.

    ``bus`` an open python-can bus (the HAL owns it and shuts it down on close);
    ``name`` how messages name it (``"virtual:htv"``); ``rate_hz`` the declared sample
    rate [Hz]; ``bitrate`` the bus bit rate [bit/s], used for :attr:`bus_load` (the
    worst-case fraction of the bus one control cycle takes, see
    :func:`~htv_hw.transport.can_codec.bus_load`); ``send_timeout_s`` [s] how long a
    send may wait for room in the transmit queue before the bus counts as down (no
    ACK, adapter gone) and :class:`~htv_ctrl.errors.TransportError` is raised instead
    of hanging (by then the microcontroller's command watchdog has long stopped the
    motors).  Not much shorter: pyserial (under python-can's slcan) reports a write
    timeout whenever the write *took* longer than this, even if it completed, and on a
    loaded machine a thread can stall that long.  ``frame_log``: a
    :class:`~htv_hw.transport.can_log.FrameLog` given every frame received and sent
    (each stamped with the wall clock when the host read or sent it, sent ones marked
    Tx); the HAL closes it.
    """

    def __init__(self, bus: can.BusABC, name: str, rate_hz: float, bitrate: int,
                 send_timeout_s: float = 0.5, frame_log: FrameLog | None = None) -> None:
        super().__init__(rate_hz)
        self.bus = bus
        self.name = name
        self.bitrate = int(bitrate)
        self.bus_load = bus_load(self.rate_hz, self.bitrate)
        self._assembler = CanSampleAssembler(self.stats)
        self._send_timeout_s = float(send_timeout_s)
        self._arm_seq = 0
        self._heartbeat_seq = 0
        self.frame_log = frame_log

    def _read(self, timeout_s: float) -> Sample:
        deadline = time.monotonic() + timeout_s
        frames_seen = 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                frame = self.bus.recv(remaining)
            except (can.CanError, OSError) as err:
                raise TransportError(f"CAN bus {self.name}: {one_line(err)}") from None
            if frame is None:
                continue
            frames_seen += 1
            if self.frame_log is not None:    # stamped when the host got it (FrameLog)
                frame.timestamp = time.time()
                self.frame_log.record(frame)
            sample = self._assembler.feed(frame)
            if sample is not None:
                return sample
        if frames_seen == 0:
            raise TransportError(f"CAN bus {self.name} quiet for {timeout_s:.3g} s")
        raise TransportError(f"CAN bus {self.name}: no complete sample in {timeout_s:.3g} s "
                             f"({frames_seen} frames, {self.stats.frames_bad} rejected "
                             "since open)")

    def _send(self, message: HostMessage) -> None:
        log = self.frame_log
        for frame in encode(message):
            if log is not None:
                frame.timestamp, frame.is_rx = time.time(), False
            try:
                self.bus.send(frame, timeout=self._send_timeout_s)
            except (can.CanError, OSError) as err:
                raise TransportError(f"CAN bus {self.name}: cannot send: "
                                     f"{one_line(err)}") from None
            if log is not None:
                log.record(frame)

    def _write(self, cmd: PwmCommand) -> None:
        self._send(cmd)

    def _set_armed(self, armed: bool) -> None:
        self._send(ArmRequest(self._arm_seq, armed))
        self._arm_seq = (self._arm_seq + 1) & _SEQ_MASK

    def heartbeat(self) -> None:
        """Tell the microcontroller the host is alive (resets its command watchdog
        without changing the duties)."""
        self._send(Heartbeat(self._heartbeat_seq))
        self._heartbeat_seq = (self._heartbeat_seq + 1) & _SEQ_MASK

    def _close(self) -> None:
        try:
            self.bus.shutdown()
        except (can.CanError, OSError) as err:
            raise TransportError(f"CAN bus {self.name}: cannot shut down: "
                                 f"{one_line(err)}") from None
        finally:
            if self.frame_log is not None:
                self.frame_log.close()


class CanPlayerHal(CanHal):
    """The host's end of a recorded bus (``can:player:FILE``, a
    :class:`~htv_hw.transport.can_log.PlayerBus`): the frames come as fast as the host
    reads them, and :meth:`clock_ns` keeps the recording's time, so the host decides as
    it did live — each sample's lateness (:class:`replay.vehicle.ride.Lateness`) comes from the
    recorded arrival of its frames, not from how fast (or how unevenly) this machine
    plays them.

    The first reading after a frame was read is that frame's recorded timestamp; later
    readings add the host's own time since that first one, so the loop's latency (the
    write against the arrival) is this host's, measured.  The arrivals follow the
    recording; a write may read later than the next frame's recorded arrival (a host
    slower than the live one), which no one compares."""

    def __init__(self, bus: PlayerBus, *args, **kwargs) -> None:
        super().__init__(bus, *args, **kwargs)
        self._frame = 0                 # bus.frames_played at the last reading
        self._first_read_ns = 0         # perf_counter_ns() at the first reading since then

    def clock_ns(self) -> int:
        """Recorded time [ns] (class docstring); 0 before any frame was read."""
        now = time.perf_counter_ns()
        bus = self.bus
        if bus.frames_played == 0:
            return 0
        if bus.frames_played != self._frame:
            self._frame, self._first_read_ns = bus.frames_played, now
        return round(bus.last_timestamp * 1e9) + now - self._first_read_ns


def open_can(rest: str, *, rate_hz: float = 200.0, bitrate: int = 500_000,
             receive_own_messages: bool = False, send_timeout_s: float = 0.5,
             can_log: str | None = None, **bus_options) -> CanHal:
    """Open ``"INTERFACE:CHANNEL"`` (the part of ``can:INTERFACE:CHANNEL`` after
    ``can:``) as a :class:`CanHal`.

    The string is split at its first colon only, so the channel may itself contain
    colons or ``@`` (``slcan:/dev/ttyACM0@115200``).  ``rate_hz`` declared sample rate
    [Hz]; ``bitrate`` bus bit rate [bit/s] (default 500 kbit/s; use 1 Mbit/s at 1 kHz,
    see "Bus load" in docs/protocol.md); ``send_timeout_s`` see :class:`CanHal`;
    ``receive_own_messages`` as in python-can; ``can_log`` a ``.blf``/``.asc``/``.log``
    path to log every frame to (:class:`~htv_hw.transport.can_log.FrameLog`); further
    keyword options go to ``can.Bus`` unchanged
    (e.g. ``sleep_after_open=0`` for slcan adapters that do not reset on open).
    ``player:FILE`` opens a :class:`CanPlayerHal` on the recording FILE.

    Raises :class:`~htv_ctrl.errors.ConfigError` for a malformed spec, an interface
    python-can does not know, or a rate the bus cannot carry;
    :class:`~htv_ctrl.errors.TransportError` when the bus cannot be opened.
    """
    interface, _, channel = rest.partition(":")
    if not interface or not channel:
        raise ConfigError(f"CAN backend 'can:{rest}' must be can:INTERFACE:CHANNEL "
                          "(e.g. can:socketcan:can0, can:slcan:/dev/ttyACM0)")
    if interface != "player" and interface not in can.VALID_INTERFACES:
        raise ConfigError(f"unknown CAN interface {interface!r} in 'can:{rest}': "
                          f"python-can knows {', '.join(sorted(can.VALID_INTERFACES))} "
                          "(and htv plays a recording with can:player:FILE)")
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ConfigError(f"CAN rate_hz must be a finite number > 0, got {rate_hz!r}")
    if not (isinstance(bitrate, int) and bitrate > 0):
        raise ConfigError(f"CAN bitrate must be a positive integer [bit/s], "
                          f"got {bitrate!r}")
    if not (isinstance(send_timeout_s, (int, float)) and send_timeout_s > 0):
        raise ConfigError(f"CAN send_timeout_s must be > 0 [s], got {send_timeout_s!r}")
    load = bus_load(rate_hz, bitrate)
    if load >= 1.0:
        raise ConfigError(f"{rate_hz:g} Hz needs {100 * load:.0f} % of a {bitrate} bit/s "
                          "CAN bus (worst case): raise the bitrate or lower the rate")
    name = f"{interface}:{channel}"
    if interface == "player":
        if bus_options or receive_own_messages:
            raise ConfigError(f"can:{rest}: a recording takes no bus options, got "
                              f"{', '.join(sorted(bus_options)) or 'receive_own_messages'}")
        bus = PlayerBus(channel, can_filters=_SAMPLE_FILTERS)
    else:
        try:
            bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate,
                          receive_own_messages=receive_own_messages,
                          can_filters=_SAMPLE_FILTERS, **bus_options)
        except (ValueError, TypeError) as err:
            raise ConfigError(f"cannot open CAN bus {name}: {one_line(err)}") from None
        except (can.CanError, OSError, ImportError) as err:
            raise TransportError(f"cannot open CAN bus {name}: {one_line(err)}") from None
    try:
        frame_log = FrameLog(can_log) if can_log is not None else None
    except ConfigError:
        bus.shutdown()
        raise
    hal_class = CanPlayerHal if interface == "player" else CanHal
    return hal_class(bus, name, rate_hz, bitrate, send_timeout_s, frame_log)


class CanDeviceLink(DeviceLink):
    """The microcontroller's end of the CAN link, over any python-can bus (the
    in-process ``virtual`` interface, or the device side of
    :class:`~htv_hw.transport.slcan_emulator.SlcanAdapter`).

    Sends each sample as its two frames; :meth:`poll` returns the host's COMMAND,
    HEARTBEAT and ARM messages, dropping (and counting in ``stats.frames_bad``) any
    frame on a host identifier that is malformed or out of range, so the emulated
    microcontroller never acts on a bad command.  The link owns ``bus``.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.stats = LinkStats()

    def send_sample(self, sample: Sample) -> None:
        """Encode ``sample`` as SAMPLE_ADC + SAMPLE_TIME and send both."""
        for frame in encode(sample):
            self.bus.send(frame)

    def send_corrupted(self, sample: Sample) -> None:
        """Send only the first half of ``sample`` (SAMPLE_ADC): a CAN frame with a bad
        CRC never reaches the host, so the fault the host can see is an orphan half."""
        self.bus.send(encode(sample)[0])

    def poll(self) -> list[HostMessage]:
        """Every host message received since the last call, without blocking."""
        messages: list[HostMessage] = []
        while (frame := self.bus.recv(0.0)) is not None:
            try:
                message = decode_host_message(frame)
            except CanFrameError:
                self.stats.frames_bad += 1
                continue
            if message is not None:
                self.stats.frames_ok += 1
                messages.append(message)
        return messages

    def close(self) -> None:
        """Shut the bus down."""
        self.bus.shutdown()
