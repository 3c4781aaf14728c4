"""The microcontroller side of a transport, run against a simulated vehicle.

:class:`McuEmulator` is what ``htv sim-device`` runs: it plays the vehicle's
microcontroller at the far end of a real transport (a pty for serial, an emulated slcan
adapter for CAN).  Every sample period it takes the next :class:`~htv_hw.hal.Sample`
from the vehicle and sends it; it applies the host's commands, and enforces the command
watchdog: when no command or heartbeat has arrived for ``watchdog_s`` the duties are
forced to zero and :attr:`~htv_hw.hal.Status.WATCHDOG_TRIPPED` is set in the status
bits, so a dead host cannot leave the motors driven.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Protocol

from htv_hw.hal import PwmCommand, Sample, Status
from htv_hw.transport.messages import ArmRequest, Heartbeat, HostMessage


class Vehicle(Protocol):
    """What the emulator drives: the simulated vehicle with its sensors."""

    rate_hz: float

    def next_sample(self) -> Sample:
        """Advance the physics by one sample period and return the ADC frame."""

    def apply(self, cmd: PwmCommand, armed: bool) -> None:
        """Set the H-bridge duties (zero when not armed) until the next call."""


class DeviceLink(ABC):
    """The microcontroller's end of one transport."""

    @abstractmethod
    def send_sample(self, sample: Sample) -> None:
        """Encode and send one sample."""

    @abstractmethod
    def send_corrupted(self, sample: Sample) -> None:
        """Send ``sample`` damaged in transit (the simulator's frame-fault injection)."""

    @abstractmethod
    def poll(self) -> list[HostMessage]:
        """Every host message that arrived since the last call, without blocking."""

    @abstractmethod
    def close(self) -> None:
        """Release the transport."""


class McuEmulator:
    """Serve ``vehicle`` over ``link`` at the vehicle's sample rate.

    ``watchdog_s``: command watchdog time [s].  ``lockstep``: instead of pacing to the
    wall clock, send sample k+1 as soon as a command answering sample k has arrived (or
    the watchdog time has passed) — for tests that run faster than real time.
    """

    def __init__(self, vehicle: Vehicle, link: DeviceLink, watchdog_s: float = 0.05,
                 lockstep: bool = False) -> None:
        self.vehicle = vehicle
        self.link = link
        self.watchdog_s = float(watchdog_s)
        self.lockstep = lockstep
        self.armed = False
        self.watchdog_trips = 0
        self._last_cmd = PwmCommand(0, 0.0, 0.0, False)
        self._last_rx = time.monotonic()
        self._tripped = False
        self._stopping = False

    def _handle(self, msg: HostMessage, now: float) -> bool:
        """Apply one host message; True if it was a duty command."""
        self._last_rx = now
        if isinstance(msg, PwmCommand):
            self._last_cmd = msg
            self._tripped = False
            return True
        if isinstance(msg, ArmRequest):
            self.armed = msg.armed
            if not msg.armed:
                self._last_cmd = PwmCommand(msg.seq, 0.0, 0.0, False)
        elif isinstance(msg, Heartbeat):
            pass
        return False

    def _receive(self, now: float) -> bool:
        """Handle every host message waiting on the link; True if a duty command came."""
        got_cmd = False
        for msg in self.link.poll():
            got_cmd |= self._handle(msg, now)
        return got_cmd

    def _service(self) -> bool:
        """Read the link, apply commands, enforce the watchdog; True if a command came."""
        now = time.monotonic()
        got_cmd = self._receive(now)
        if now - self._last_rx > self.watchdog_s:
            if not self._tripped:
                self.watchdog_trips += 1
            self._tripped = True
        cmd = PwmCommand(self._last_cmd.seq, 0.0, 0.0, True) if self._tripped else self._last_cmd
        self.vehicle.apply(cmd, self.armed and not self._tripped)
        return got_cmd

    def _status(self) -> int:
        status = 0
        if self.armed and not self._tripped:
            status |= Status.ARMED
        if self._tripped:
            status |= Status.WATCHDOG_TRIPPED
        return status

    def step(self) -> Sample:
        """One sample period: service the link, advance the vehicle, send its sample —
        or, where the vehicle injects a frame fault (``frame_fault`` "drop" or
        "corrupt"), drop it or send it damaged."""
        self._service()
        sample = self.vehicle.next_sample()
        sample = sample._replace(status=sample.status | self._status())
        fate = getattr(self.vehicle, "frame_fault", None)
        if fate == "corrupt":
            self.link.send_corrupted(sample)
        elif fate != "drop":
            self.link.send_sample(sample)
        return sample

    def wait_until_armed(self, timeout_s: float) -> bool:
        """Service the link until the host's ARM request has arrived or ``timeout_s`` [s]
        have passed; True when armed.  Over a slow link (slcan on a pty) a request sent
        just before :meth:`serve` starts can otherwise land after the first sample."""
        deadline = time.monotonic() + timeout_s
        while not self.armed and time.monotonic() < deadline:
            self._receive(time.monotonic())
            time.sleep(0.0002)
        return self.armed

    def stop(self) -> None:
        """Make :meth:`serve` return after the sample it is serving (from another thread)."""
        self._stopping = True

    def serve(self, max_samples: int | None = None) -> None:
        """Run until ``max_samples`` samples were sent (forever when None) or :meth:`stop`."""
        period = 1.0 / self.vehicle.rate_hz
        next_t = time.monotonic()
        sent = 0
        while (max_samples is None or sent < max_samples) and not self._stopping:
            self.step()
            sent += 1
            if self.lockstep:
                deadline = time.monotonic() + self.watchdog_s
                while time.monotonic() < deadline and not self._stopping:
                    if self._service():
                        break
                    time.sleep(0.0002)
            else:
                next_t += period
                while True:
                    delay = next_t - time.monotonic()
                    if delay <= 0:
                        break
                    time.sleep(min(delay, 0.001))
                    self._service()
