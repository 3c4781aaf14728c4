"""``SimHal``: the simulated vehicle in process, behind the :class:`~htv_hw.hal.Hal` contract.

``open_hal("sim")`` / ``open_hal("sim:lean-and-turn", rider="60", seed=3)`` build one
through :func:`open_sim`.  :meth:`SimHal.read` advances the simulation by one sample
period and returns the sample; a frame the vehicle marks ``"drop"`` is skipped (the next
sample arrives with a sequence gap, counted in ``stats.frames_lost``), one marked
``"corrupt"`` is skipped and counted in ``stats.frames_bad``.  ``paced=False`` runs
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

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.hal import Hal, PwmCommand, Sample, Status
from htv_hw.sim.vehicle import SimVehicle

#: the options :func:`open_sim` accepts, passed on to :class:`SimVehicle` unless noted
OPTIONS = ("rider", "scenario", "seed", "faults", "rate_hz", "plant_rate_hz", "paced", "wait")

#: how a paced HAL waits for the wall clock
WAITS = ("sleep", "spin")


class SimHal(Hal):
    """The HAL of ``vehicle`` (a :class:`SimVehicle`); ``paced`` keeps to the wall clock,
    waiting by ``wait`` (one of :data:`WAITS`)."""

    def __init__(self, vehicle: SimVehicle, paced: bool = False, wait: str = "sleep") -> None:
        if wait not in WAITS:
            raise ConfigError(f"unknown sim wait {wait!r}: expected one of {', '.join(WAITS)}")
        super().__init__(vehicle.rate_hz)
        self.vehicle = vehicle
        self.paced = bool(paced)
        self.spin = wait == "spin"
        self._last_cmd = PwmCommand(0, 0.0, 0.0, False)
        self._last_seq: int | None = None
        self._wall_start: float | None = None
        self._period_s = vehicle.period_ns * 1e-9

    def _read(self, timeout_s: float) -> Sample:
        """The next good sample; TransportError when frame faults swallow every sample
        for ``timeout_s`` of simulated time."""
        deadline = self.vehicle.t + timeout_s
        while True:
            sample = self.vehicle.next_sample()
            fault = self.vehicle.frame_fault
            if fault == "corrupt":
                self.stats.frames_bad += 1
            if fault is None:
                break
            if self.vehicle.t >= deadline:
                raise TransportError(f"sim: no valid frame for {timeout_s:g} s of simulated time "
                                     "(frame faults dropped or corrupted every one)")
        if self._last_seq is not None:
            self.stats.frames_lost += (sample.seq - self._last_seq - 1) & 0xFFFF
        self._last_seq = sample.seq
        self.stats.frames_ok += 1
        if self.paced:
            self._pace()
        status = sample.status
        if self.armed:
            status |= Status.ARMED
        if self.vehicle.braking:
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

    def _write(self, cmd: PwmCommand) -> None:
        self._last_cmd = cmd
        self.vehicle.apply(cmd, self.armed)

    def _set_armed(self, armed: bool) -> None:
        cmd = self._last_cmd if armed else PwmCommand(self._last_cmd.seq, 0.0, 0.0, self._last_cmd.brake)
        self._last_cmd = cmd
        self.vehicle.apply(cmd, armed)

    def _close(self) -> None:
        """Nothing to release: the simulation lives in this process."""


def open_sim(rest: str = "", **options) -> SimHal:
    """The ``"sim"`` backend of :data:`htv_hw.hal.BACKENDS`.

    ``rest`` is "" or a scenario name (``"sim:lean-and-turn"``).  Options: ``rider``
    ("60", "85", "87"), ``scenario`` (name; conflicts with a different ``rest``),
    ``seed`` (int), ``faults`` (string form or a sequence), ``rate_hz`` [Hz] (200),
    ``plant_rate_hz`` [Hz], ``paced`` (False), ``wait`` ("sleep" or "spin").  Unknown options
    raise ConfigError."""
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown sim option {unknown[0]!r}: expected one of {', '.join(OPTIONS)}")
    scenario = options.pop("scenario", None)
    if rest and scenario is not None and scenario != rest:
        raise ConfigError(f"sim scenario given twice: {rest!r} in the spec and {scenario!r} as an option")
    scenario = rest or scenario or "stand"
    paced = options.pop("paced", False)
    wait = options.pop("wait", "sleep")
    return SimHal(SimVehicle(scenario=scenario, **options), paced=paced, wait=wait)
