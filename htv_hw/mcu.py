"""The microcontroller's rules: arming, the command watchdog, the fallback, the status bits.

One implementation for both microcontroller sides: :class:`~htv_hw.emulator.McuEmulator`
(``htv sim-device``, at the far end of a real transport) and
:class:`~htv_hw.sim.hal.SimHal` (in process).  Each tells a :class:`Microcontroller`
what arrived from the host (:meth:`~Microcontroller.receive`), what its clock says
(:meth:`~Microcontroller.tick`) and every sample it converts
(:meth:`~Microcontroller.observe`), and applies to the H-bridges what
:meth:`~Microcontroller.drive` returns.  docs/protocol.md ("Command watchdog and
fallback") specifies the rules; in short:

* the host arms (ARM 1) and drives (COMMAND); every host message restarts the watchdog;
* no host message for ``watchdog_s`` while armed: the microcontroller balances on its
  own law (:mod:`htv_hw.fallback`) — FALLBACK — brings the vehicle to rest, stands it
  for ``stand_s``, then cuts the motors (zero duty, brake) — FALLBACK_DONE; |θ̂| beyond
  the fall bound cuts at once;
* during FALLBACK host commands are not applied; an ARM 1 followed by a COMMAND hands
  the motors back to the host; an ARM 0 ends the standing time (the motors are cut as
  soon as the vehicle is at rest);
* without a fallback law (``fallback=None``) a trip forces zero duty with brake until
  the next COMMAND (the rule before the fallback existed).

The clock of the watchdog is the caller's (wall time in the emulator, simulated time in
SimHal); the fallback's own times run on the samples' timestamps, so they are
deterministic.
"""

from __future__ import annotations

import enum

from htv_hw.fallback import (BridgeSense, FallbackEstimate, FallbackParams, at_rest, duties, estimate,
                             fallen, first_estimate, speed_reference, torque)
from htv_hw.hal import PwmCommand, Sample, Status
from htv_hw.transport.messages import ArmRequest, HostMessage

_NS = 1e-9


class Phase(enum.IntEnum):
    """Who drives the bridges."""

    DISARMED = 0   # nobody: bridges off (a brake request still brakes)
    ARMED = 1      # the host's commands
    STOPPING = 2   # fallback: the microcontroller's law brings the vehicle to rest
    STANDING = 3   # fallback: at rest, balanced for stand_s
    DONE = 4       # fallback over: zero duty, brake, bridges off until the host re-arms


_FALLBACK = (Phase.STOPPING, Phase.STANDING)


class Microcontroller:
    """The microcontroller's state, from ``now`` [s] on the caller's clock.

    ``watchdog_s`` the command watchdog time [s]; ``fallback`` the numbers of the
    balance law (None: no fallback, a trip cuts the motors)."""

    def __init__(self, watchdog_s: float, fallback: FallbackParams | None = None, now: float = 0.0) -> None:
        self.watchdog_s = float(watchdog_s)
        self.fallback = fallback
        self.phase = Phase.DISARMED
        self.tripped = False
        self.watchdog_trips = 0
        self.last_cmd = PwmCommand(0, 0.0, 0.0, False)
        self.estimate: FallbackEstimate | None = None
        self._last_rx = now
        self._applied = (0.0, 0.0)      # duties on the bridges over the current period [1]
        self._handover = False          # an ARM 1 arrived during the fallback
        self._stop_requested = False    # an ARM 0 arrived during the fallback
        self._duty = 0.0                # the fallback law's duty for the current period [1]
        self._t_ns = 0                  # timestamp of the last sample [ns]
        self._bus_voltage = 0.0         # the driver's bus voltage at the last sample [V]
        self._start_ns = 0              # fallback start
        self._start_speed = 0.0         # v̂ at the fallback start [m/s]
        self._integral = 0.0            # ξ of (F5): ∫ v̂ dt since v_ref reached 0 [m]
        self._rest_since_ns: int | None = None
        self._standing_since_ns = 0

    # -- the host -----------------------------------------------------------------------
    def receive(self, msg: HostMessage, now: float) -> None:
        """Apply one host message that arrived at ``now`` [s]."""
        self._last_rx = now
        phase = self.phase
        if isinstance(msg, PwmCommand):
            self.last_cmd = msg
            self.tripped = False
            if self._handover and phase in _FALLBACK:
                self.phase = Phase.ARMED
                self._handover = False
        elif isinstance(msg, ArmRequest):
            if msg.armed:
                if phase in _FALLBACK:
                    self._handover = True
                else:
                    self.phase = Phase.ARMED
            else:
                self._handover = False
                if phase in _FALLBACK:
                    self._stop_requested = True
                else:
                    self.phase = Phase.DISARMED
                    self.last_cmd = PwmCommand(msg.seq, 0.0, 0.0, self.last_cmd.brake)

    def tick(self, now: float) -> None:
        """The watchdog at ``now`` [s]: trip after ``watchdog_s`` without a host message;
        an armed vehicle the host was driving (its last command without brake) goes to
        its fallback."""
        if now - self._last_rx <= self.watchdog_s:
            return
        if not self.tripped:
            self.watchdog_trips += 1
            self.tripped = True
        self._handover = False   # an ARM 1 followed by silence hands nothing over
        # only a vehicle the host was driving falls back: one it held at zero with brake (not
        # engaged, or fallen) stays braked, as the host asked
        driving = not self.last_cmd.brake
        if self.phase == Phase.ARMED and driving and self.fallback is not None and self.estimate is not None:
            self._start_fallback()

    # -- the samples ----------------------------------------------------------------------
    def observe(self, sample: Sample, sense: BridgeSense) -> None:
        """Run the fallback estimator on the ``sample`` just converted and the driver's
        ``sense`` readings, and step the fallback's phases (no-op without a law)."""
        p = self.fallback
        if p is None:
            return
        self._t_ns = sample.t_ns
        self._bus_voltage = sense.bus_voltage
        if self.estimate is None:
            self.estimate = first_estimate(p, sample.gyro, sample.tilt)
            return
        est = self.estimate = estimate(p, self.estimate, sample.gyro, sample.tilt, sense, *self._applied)
        if self.phase not in _FALLBACK:
            return
        if fallen(p, est):
            self.phase = Phase.DONE
            return
        t = sample.t_ns
        if self.phase == Phase.STOPPING:
            self._rest_since_ns = (self._rest_since_ns if self._rest_since_ns is not None else t) \
                if at_rest(p, est) else None
            settled = self._rest_since_ns is not None and (t - self._rest_since_ns) * _NS >= p.rest_s
            if settled or (t - self._start_ns) * _NS >= p.stop_max_s:
                self.phase = Phase.STANDING
                self._standing_since_ns = t
        if self.phase == Phase.STANDING and (self._stop_requested or
                                             (t - self._standing_since_ns) * _NS >= p.stand_s):
            self.phase = Phase.DONE
            return
        self._duty = self._law_duty()

    def _start_fallback(self) -> None:
        self.phase = Phase.STOPPING
        self._start_ns = self._t_ns
        self._start_speed = self.estimate.speed
        self._rest_since_ns = None
        self._stop_requested = False
        self._integral = 0.0
        self._duty = self._law_duty()

    def _law_duty(self) -> float:
        """(F5)–(F6) on the last estimate: v_ref ramps down while stopping, 0 standing."""
        p, est = self.fallback, self.estimate
        ref = 0.0 if self.phase == Phase.STANDING else \
            speed_reference(p, self._start_speed, (self._t_ns - self._start_ns) * _NS)
        if ref == 0.0:
            self._integral += est.speed * p.period_s
        return duties(p, est, torque(p, est, ref, self._integral), self._bus_voltage)

    # -- the bridges ------------------------------------------------------------------------
    def drive(self) -> tuple[PwmCommand, bool]:
        """The bridge command for now and whether the bridges are enabled; the caller
        applies it, and its duties count as applied (the estimator's back-EMF input)."""
        phase, cmd = self.phase, self.last_cmd
        if phase in _FALLBACK:
            out, enabled = PwmCommand(cmd.seq, self._duty, self._duty, False), True
        elif phase == Phase.DONE or self.tripped:
            out, enabled = PwmCommand(cmd.seq, 0.0, 0.0, True), False
        else:
            out, enabled = cmd, phase == Phase.ARMED
        self._applied = (out.duty_left, out.duty_right) if enabled else (0.0, 0.0)
        return out, enabled

    def status(self) -> int:
        """The status bits the microcontroller reports now (htv_hw.hal.Status)."""
        phase = self.phase
        status = 0
        if phase in _FALLBACK or (phase == Phase.ARMED and not self.tripped):
            status |= Status.ARMED
        if self.tripped:
            status |= Status.WATCHDOG_TRIPPED
        if phase in _FALLBACK:
            status |= Status.FALLBACK
        elif phase == Phase.DONE:
            status |= Status.FALLBACK_DONE
        return int(status)

    @property
    def armed(self) -> bool:
        """True while the host has the motors (armed, not in a fallback)."""
        return self.phase == Phase.ARMED
