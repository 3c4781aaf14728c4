"""The microcontroller side of a transport, run against a simulated vehicle.

:class:`McuEmulator` is what ``htv sim-device`` runs: it plays the vehicle's
microcontroller at the far end of a real transport (a pty for serial, an emulated slcan
adapter for CAN).  Every sample period it takes the next :class:`~htv_hw.hal.Sample`
from the vehicle and sends it; it applies the host's commands, and enforces the command
watchdog: when no command or heartbeat has arrived for ``watchdog_s``
:attr:`~htv_hw.hal.Status.WATCHDOG_TRIPPED` is set in the status bits and, with a
fallback law, the microcontroller keeps an armed vehicle upright on its own, brings it to
rest and only then cuts the motors (:mod:`htv_hw.mcu`); without one the duties are
forced to zero with brake, so a dead host cannot leave the motors driven.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Protocol

from htv_hw.fallback import FallbackParams
from htv_hw.hal import PwmCommand, Sample
from htv_hw.mcu import Microcontroller
from htv_hw.transport.messages import HostMessage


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

    ``watchdog_s``: command watchdog time [s] (on the wall clock).  ``lockstep``: instead
    of pacing to the wall clock, send sample k+1 as soon as a command answering sample k
    has arrived (or the watchdog time has passed) — for tests that run faster than real
    time.  ``fallback``: the microcontroller's balance law for a silent host (None: a
    watchdog trip cuts the motors); it needs a vehicle with ``bridge_sense()``.  The
    rules are :class:`~htv_hw.mcu.Microcontroller`'s.  A vehicle may also mark frames
    ``"duplicate"`` (sent twice) or ``"stall"`` (held, then sent in a burst after the
    first frame that is not), and say ``host_silent`` (the host's messages are dropped).
    """

    def __init__(self, vehicle: Vehicle, link: DeviceLink, watchdog_s: float = 0.05,
                 lockstep: bool = False, fallback: FallbackParams | None = None) -> None:
        self.vehicle = vehicle
        self.link = link
        self.watchdog_s = float(watchdog_s)
        self.lockstep = lockstep
        self.mcu = Microcontroller(self.watchdog_s, fallback, time.monotonic())
        self._held: list[Sample] = []   # frames of a stall, sent in a burst when it ends
        self._stopping = False

    @property
    def armed(self) -> bool:
        """True while the host has the motors."""
        return self.mcu.armed

    @property
    def watchdog_trips(self) -> int:
        """How often the command watchdog has tripped."""
        return self.mcu.watchdog_trips

    def _receive(self, now: float) -> bool:
        """Handle every host message waiting on the link (dropped while the vehicle says
        ``host_silent``); True if a duty command came."""
        got_cmd = False
        silent = getattr(self.vehicle, "host_silent", False)
        for msg in self.link.poll():
            if silent:
                continue
            self.mcu.receive(msg, now)
            got_cmd |= isinstance(msg, PwmCommand)
        return got_cmd

    def _service(self) -> bool:
        """Read the link, apply commands, enforce the watchdog; True if a command came."""
        now = time.monotonic()
        got_cmd = self._receive(now)
        self.mcu.tick(now)
        self.vehicle.apply(*self.mcu.drive())
        return got_cmd

    def step(self) -> Sample:
        """One sample period: service the link, advance the vehicle, send its sample —
        or, where the vehicle injects a frame fault (``frame_fault`` "drop", "corrupt",
        "duplicate" or "stall"), drop it, send it damaged, twice, or hold it."""
        self._service()
        vehicle = self.vehicle
        sample = vehicle.next_sample()
        if self.mcu.fallback is not None:
            self.mcu.observe(sample, vehicle.bridge_sense())
        sample = sample._replace(status=sample.status | self.mcu.status())
        fate = getattr(vehicle, "frame_fault", None)
        if fate == "stall":
            self._held.append(sample)
            return sample
        for held in self._held:
            self.link.send_sample(held)
        self._held.clear()
        if fate == "corrupt":
            self.link.send_corrupted(sample)
        elif fate != "drop":
            self.link.send_sample(sample)
            if fate == "duplicate":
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
