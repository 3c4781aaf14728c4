"""The hardware abstraction layer: what the controller sees of the vehicle.

Modelled on python-can's ``BusABC`` and ArduPilot's ``AP_HAL``: one abstract base
class with a few abstract hooks, backends listed by name in one table
(:data:`BACKENDS`) and built by one factory (:func:`open_hal`), every HAL a context
manager.  Vehicle code sees only :class:`Sample` (up) and :class:`PwmCommand` (down).

Units: timestamps are integer nanoseconds of the microcontroller's clock; ADC values
are raw counts; duties are signed fractions in [-1, 1] (sign = H-bridge direction,
magnitude = PWM duty, 1.0 = 100 %).
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple

from htv_ctrl.device_status import Status  # (re-exported: the HAL's status bits)
from htv_ctrl.errors import ConfigError


#: every defined status bit (docs/protocol.md says what the host does with each); the
#: others are reserved and must be 0
STATUS_MASK = int(Status.ARMED | Status.WATCHDOG_TRIPPED | Status.ADC_OVERRUN | Status.BROWNOUT
                  | Status.BRAKE | Status.FALLBACK | Status.FALLBACK_DONE)


class Sample(NamedTuple):
    """One ADC frame from the microcontroller, exactly as received.

    ``t_ns`` microcontroller timestamp [ns]; ``seq`` frame sequence number (uint16,
    wraps); ``gyro``, ``tilt``, ``pot``, ``battery`` raw ADC counts (``battery`` is -1
    where the vehicle does not measure it); ``status`` a :class:`Status` bit set;
    ``wheel_left``, ``wheel_right`` the wheel encoders' free-running counters (uint16,
    wrap; each motor's angle relative to the chassis, latched with the ADC frame,
    :mod:`htv_hw.devices.encoder`), -1 where the vehicle has no encoders.
    """

    t_ns: int
    seq: int
    gyro: int
    tilt: int
    pot: int
    battery: int
    status: int
    wheel_left: int = -1
    wheel_right: int = -1


class PwmCommand(NamedTuple):
    """Signed duties for the left and right H-bridge, in [-1, 1].

    ``brake`` asks the bridge to short the motor (both low sides on) instead of letting
    it coast at zero duty.  ``seq`` is the host's command counter (uint16, wraps).
    """

    seq: int
    duty_left: float
    duty_right: float
    brake: bool = False


@dataclass(slots=True)
class LinkStats:
    """Counters of a transport link, all since the link was opened."""

    frames_ok: int = 0
    frames_bad: int = 0      # CRC or length failures
    frames_lost: int = 0     # sequence numbers skipped (GAP steps of htv_hw.sequence)
    duplicates: int = 0      # messages repeating the last accepted sequence number (dropped)
    late: int = 0            # messages just behind the last accepted one: reordered (dropped)
    restarts: int = 0        # the sender's counter restarted (htv_hw.sequence.RESTART_THRESHOLD)
    resyncs: int = 0         # times the decoder hunted for the sync bytes again
    bytes_discarded: int = 0


class Hal(ABC):
    """A vehicle: a stream of :class:`Sample` up, :class:`PwmCommand` down.

    Subclasses implement :meth:`_read`, :meth:`_write`, :meth:`_set_armed` and
    :meth:`_close`.  ``rate_hz`` is the declared sample rate.
    """

    rate_hz: float

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self.stats = LinkStats()
        self.armed = False
        self._closed = False
        self._last_seq = 0  # the host's command counter, continued by disarm/safe-stop

    # -- the contract -------------------------------------------------------------
    def read(self, timeout_s: float | None = None) -> Sample:
        """The next sample; raises :class:`~htv_ctrl.errors.TransportError` when none
        arrives within ``timeout_s`` (default: ten sample periods)."""
        if timeout_s is None:
            timeout_s = 10.0 / self.rate_hz
        return self._read(timeout_s)

    def write(self, cmd: PwmCommand) -> None:
        """Send duties; a disarmed HAL sends zero duty whatever ``cmd`` says."""
        if not self.armed:
            cmd = PwmCommand(cmd.seq, 0.0, 0.0, cmd.brake)
        self._last_seq = cmd.seq
        self._write(cmd)

    def clock_ns(self) -> int:
        """The host's clock for this link [ns]: when a sample arrived, when its command
        was written (the ride loop's latency and each sample's lateness against its
        device timestamp).  The monotonic wall clock; a simulation in simulated time
        answers with its own."""
        return time.perf_counter_ns()

    def arm(self) -> None:
        """Enable the H-bridges."""
        self._set_armed(True)
        self.armed = True

    def disarm(self) -> None:
        """Zero duty, then disable the H-bridges."""
        self._write(PwmCommand(self._last_seq, 0.0, 0.0, False))
        self._set_armed(False)
        self.armed = False

    def safe_stop(self) -> None:
        """Stop the motors now: zero duty with brake, then disarm.  Never raises."""
        try:
            self._write(PwmCommand(self._last_seq, 0.0, 0.0, True))
        except Exception:  # the link may be the thing that failed
            pass
        try:
            self._set_armed(False)
        except Exception:
            pass
        self.armed = False

    def close(self) -> None:
        """Safe-stop and release the transport; idempotent."""
        if self._closed:
            return
        self._closed = True
        self.safe_stop()
        self._close()

    def __enter__(self) -> "Hal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- hooks --------------------------------------------------------------------
    @abstractmethod
    def _read(self, timeout_s: float) -> Sample: ...

    @abstractmethod
    def _write(self, cmd: PwmCommand) -> None: ...

    @abstractmethod
    def _set_armed(self, armed: bool) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


#: Backend name → "module:factory".  The factory takes the rest of the spec string
#: (after ``name:``) and keyword options, and returns a :class:`Hal`.
BACKENDS: dict[str, str] = {
    "sim": "htv_hw.sim.hal:open_sim",
    "serial": "htv_hw.transport.serial_hal:open_serial",
    "can": "htv_hw.transport.can_hal:open_can",
}


def open_hal(spec: str, **options) -> Hal:
    """Open a backend from one string, like ``can.Bus(interface=...)``.

    ``"sim"`` — the in-process simulated vehicle; ``"serial:URL"`` — any pyserial URL or
    device path (``serial:/dev/ttyUSB0``, ``serial:loop://``, ``serial:/dev/pts/3``);
    ``"can:INTERFACE:CHANNEL"`` — any python-can interface (``can:slcan:/dev/pts/4``,
    ``can:socketcan:can0``, ``can:virtual:htv``); ``"can:player:FILE"`` — a recorded
    ``.blf``/``.asc``/``.log`` file played as the bus
    (:class:`~htv_hw.transport.can_hal.CanPlayerHal`).
    """
    name, _, rest = spec.partition(":")
    if name not in BACKENDS:
        raise ConfigError(f"unknown backend {spec!r}: expected one of {', '.join(BACKENDS)} "
                          "(sim, serial:URL, can:INTERFACE:CHANNEL, can:player:FILE)")
    module_name, _, factory_name = BACKENDS[name].partition(":")
    factory = getattr(importlib.import_module(module_name), factory_name)
    return factory(rest, **options)
