"""``SimHal``: the simulated vehicle in process, behind the :class:`~htv_hw.hal.Hal` contract.

``open_hal("sim")`` / ``open_hal("sim:lean-and-turn", rider="60", seed=3)`` build one
through :func:`open_sim`.  :meth:`SimHal.read` advances the simulation by one sample
period and returns the sample; a frame the vehicle marks ``"drop"`` is skipped (the next
sample arrives with a sequence gap, counted in ``stats.frames_lost``), one marked
``"corrupt"`` is skipped and counted in ``stats.frames_bad``, one marked ``"duplicate"``
is returned twice, and while ``"stall"`` marks them the samples are held, then returned
one after another without the simulation advancing (the burst).  The microcontroller's
rules — arming, the command watchdog (``watchdog_s`` of simulated time), the fallback for
a silent host, the status bits — are :class:`~htv_hw.mcu.Microcontroller`'s, the same as
``htv sim-device``'s; a ``host:silent`` fault keeps the host's messages from it.
``fallback=False`` leaves the fallback out (a watchdog trip then cuts the motors).
``paced=False`` runs
simulated time as fast as the host asks; ``paced=True`` waits so that sample k is
returned no earlier than k·T after the first read, by the wall clock.  ``wait`` says how:
``"sleep"`` (the default) gives the core away until then; ``"spin"`` busy-waits, as a
control loop on a core of its own does.  Spinning keeps the core awake and its caches
warm: on this machine's virtual CPUs a sleep of most of a 1 ms period costs the next
cycle about 50 µs of wake-up and cold caches (README, benchmarks), which is half the
1 kHz deadline.
"""

from __future__ import annotations

import time

from collections import deque

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.hal import Hal, PwmCommand, Sample, Status
from htv_hw.mcu import Microcontroller
from htv_hw.sim.vehicle import SimVehicle
from htv_hw.transport.messages import ArmRequest, HostMessage

#: the options :func:`open_sim` accepts, passed on to :class:`SimVehicle` unless noted
OPTIONS = ("rider", "scenario", "seed", "faults", "rate_hz", "plant_rate_hz", "paced", "wait",
           "watchdog_s", "fallback")

#: the microcontroller's command watchdog [s], as ``htv sim-device``'s default
WATCHDOG_S = 0.05

#: how a paced HAL waits for the wall clock
WAITS = ("sleep", "spin")


class SimHal(Hal):
    """The HAL of ``vehicle`` (a :class:`SimVehicle`); ``paced`` keeps to the wall clock,
    waiting by ``wait`` (one of :data:`WAITS`); the microcontroller's watchdog
    ``watchdog_s`` [s] and its ``fallback`` (on by default)."""

    def __init__(self, vehicle: SimVehicle, paced: bool = False, wait: str = "sleep",
                 watchdog_s: float = WATCHDOG_S, fallback: bool = True) -> None:
        if wait not in WAITS:
            raise ConfigError(f"unknown sim wait {wait!r}: expected one of {', '.join(WAITS)}")
        if not 0.0 < watchdog_s <= 10.0:
            raise ConfigError(f"sim watchdog_s must be in (0, 10] s, got {watchdog_s}")
        super().__init__(vehicle.rate_hz)
        self.vehicle = vehicle
        self.paced = bool(paced)
        self.spin = wait == "spin"
        self.mcu = Microcontroller(watchdog_s, vehicle.fallback_params() if fallback else None, vehicle.t)
        self._held: deque[Sample] = deque()   # frames made but not yet delivered (a stall, a duplicate)
        self._stalling = False
        self._last_sample_seq: int | None = None
        self._arm_seq = 0
        self._wall_start: float | None = None
        self._period_s = vehicle.period_ns * 1e-9

    def _read(self, timeout_s: float) -> Sample:
        """The next good sample; TransportError when frame faults swallow (or a stall
        holds) every sample for ``timeout_s`` of simulated time."""
        deadline = self.vehicle.t + timeout_s
        while not self._held or self._stalling:
            sample = self._next_sample()
            fault = self.vehicle.frame_fault
            self._stalling = fault == "stall"
            if fault == "corrupt":
                self.stats.frames_bad += 1
            elif fault != "drop":
                self._held.extend((sample, sample) if fault == "duplicate" else (sample,))
            if (not self._held or self._stalling) and self.vehicle.t >= deadline:
                raise TransportError(f"sim: no valid frame for {timeout_s:g} s of simulated time "
                                     "(frame faults dropped, corrupted or held every one)")
        sample = self._held.popleft()
        if self._last_sample_seq is not None:
            gap = (sample.seq - self._last_sample_seq - 1) & 0xFFFF
            self.stats.frames_lost += gap if gap < 0x8000 else 0  # a repeat is no loss
        self._last_sample_seq = sample.seq
        self.stats.frames_ok += 1
        if self.paced:
            self._pace()
        return sample

    def _next_sample(self) -> Sample:
        """One sample period of the microcontroller: the vehicle's sample, observed by the
        fallback, the watchdog checked, the bridges set, the status bits stamped."""
        vehicle, mcu = self.vehicle, self.mcu
        sample = vehicle.next_sample()
        mcu.observe(sample, vehicle.bridge_sense())
        mcu.tick(vehicle.t)
        vehicle.apply(*mcu.drive())
        status = sample.status | mcu.status()
        if vehicle.braking:
            status |= Status.BRAKE
        return sample._replace(status=int(status))

    def _pace(self) -> None:
        """Wait (sleep or spin) until the wall clock has caught up with the simulated time."""
        now = time.monotonic()
        if self._wall_start is None:
            self._wall_start = now - self.vehicle.t
        due = self._wall_start + self.vehicle.t
        if self.spin:
            while time.monotonic() < due:
                pass
        elif due > now:
            time.sleep(due - now)

    def _send(self, msg: HostMessage) -> None:
        """Deliver a host message to the microcontroller (unless ``host:silent`` keeps
        it away) and set the bridges as it decides."""
        vehicle = self.vehicle
        if vehicle.host_silent:
            return
        self.mcu.receive(msg, vehicle.t)
        vehicle.apply(*self.mcu.drive())

    def _write(self, cmd: PwmCommand) -> None:
        self._send(cmd)

    def _set_armed(self, armed: bool) -> None:
        self._send(ArmRequest(self._arm_seq, armed))
        self._arm_seq = (self._arm_seq + 1) & 0xFFFF

    def _close(self) -> None:
        """Nothing to release: the simulation lives in this process."""


def open_sim(rest: str = "", **options) -> SimHal:
    """The ``"sim"`` backend of :data:`htv_hw.hal.BACKENDS`.

    ``rest`` is "" or a scenario name (``"sim:lean-and-turn"``).  Options: ``rider``
    ("60", "85", "87"), ``scenario`` (name; conflicts with a different ``rest``),
    ``seed`` (int), ``faults`` (string form or a sequence), ``rate_hz`` [Hz] (200),
    ``plant_rate_hz`` [Hz], ``paced`` (False), ``wait`` ("sleep" or "spin"), ``watchdog_s``
    [s] (0.05), ``fallback`` (True).  Unknown options raise ConfigError."""
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown sim option {unknown[0]!r}: expected one of {', '.join(OPTIONS)}")
    scenario = options.pop("scenario", None)
    if rest and scenario is not None and scenario != rest:
        raise ConfigError(f"sim scenario given twice: {rest!r} in the spec and {scenario!r} as an option")
    scenario = rest or scenario or "stand"
    hal_options = {name: options.pop(name) for name in ("paced", "wait", "watchdog_s", "fallback")
                   if name in options}
    return SimHal(SimVehicle(scenario=scenario, **options), **hal_options)
