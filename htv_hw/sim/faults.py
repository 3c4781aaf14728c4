"""Faults the simulated vehicle can suffer, and their compact string form.

A fault is a :class:`FaultSpec` (kind, target, t_start [s], t_end [s] or None =
until the end, magnitude).  String form, for the command line::

    TARGET:KIND[=MAGNITUDE]@START[-END]

    tilt:disconnect@12          the tilt line reads the low rail from 12 s on
    gyro:bias=0.05@5            gyro bias steps by +0.05 rad/s at 5 s
    motor_left:weak=0.5@10-20   left motor constant halved from 10 s to 20 s
    frames:drop=0.01@0          1 % of frames dropped from the start
    chassis:push=600@8          600 N forward on the chassis for 0.5 s from 8 s
    chassis:push=-400@8-8.3     400 N backwards from 8 s to 8.3 s
    tilt:glitch=35@8-8.2        the tilt line reads 35° from 8 s to 8.2 s
    encoder_left:disconnect@10  the left wheel encoder's counter freezes from 10 s on

Several faults join with commas.  Kinds, their targets and magnitudes:

==========  ============================  ==================================================
kind        targets                       magnitude
==========  ============================  ==================================================
disconnect  gyro, tilt, pot, battery      none (0): the line reads the low rail (code 0);
                                          1: the high rail (full scale)
            encoder_left, encoder_right   none: the counter freezes at its value (a
                                          quadrature input without its lines sees no edges)
dropout     gyro, tilt, pot, battery      probability per sample that the line reads the
                                          low rail (an intermittent contact); default 0.1
stuck       gyro, tilt, pot, battery      none: the code frozen at the fault's start;
                                          or the voltage [V] it is stuck at
spikes      gyro, tilt, pot, battery      probability per sample of a spike to a random
                                          code; default 0.01
bias        gyro                          bias step [rad/s] (required)
weak        motor_left, motor_right       motor constant factor in (0, 1] (required)
glitch      tilt                          the angle the line reads [°] (required, within
                                          ±90): the code of a still sensor tilted that
                                          far (END: a short glitch; without, it stays)
drop        frames                        probability per frame (required)
corrupt     frames                        probability per frame (required)
duplicate   frames                        none: the first frame at or after START is sent
                                          twice (the second copy right after the first)
stall       frames                        duration S [s] (required): no frames from START
                                          for S, then the held frames arrive in one burst
                                          (a stalled USB-serial adapter)
silent      host                          duration S [s] (required): from START for S the
                                          host's commands and arm requests do not reach
                                          the microcontroller (its samples still reach
                                          the host)
push        chassis                       force [N] (required; + forward) at the plant's
                                          ``push_height``, a pulse with ramps of
                                          min(0.1 s, length/3); without END it lasts
                                          :data:`PUSH_DEFAULT_S`
==========  ============================  ==================================================

``stall`` and ``silent`` take their duration as the magnitude (``host:silent=2@8``:
from 8 s to 10 s), not as an end time.  Pushes are not sensor faults: the vehicle adds
them to the scenario's push (:attr:`FaultSet.pushes`, :meth:`FaultSpec.span`).

Frame faults are for the transport: the vehicle only marks the sample it returns
(:attr:`FaultSet.frame_fault` is None, ``"drop"``, ``"corrupt"``, ``"duplicate"`` or
``"stall"``); SimHal drops it, counts it bad, returns it twice or holds it; the device
emulator does the same with its bytes.  ``host:silent`` is for the microcontroller side
(:meth:`FaultSet.host_silent`): SimHal and the emulator discard the host's messages.  Random faults draw from the
Generator given to :class:`FaultSet`, in blocks.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from htv_ctrl.errors import ConfigError
from htv_hw.devices import AdcParams
from htv_hw.sim.draws import BlockDraws

SENSORS = ("gyro", "tilt", "pot", "battery")
ENCODERS = ("encoder_left", "encoder_right")
MOTORS = ("motor_left", "motor_right")
FRAMES = "frames"
HOST = "host"
CHASSIS = "chassis"
#: how long a push without END lasts [s] (the scenario pushes' and the issue's 0.5 s shove)
PUSH_DEFAULT_S = 0.5

#: kind → (targets, default magnitude or None, magnitude required)
KINDS: dict[str, tuple[tuple[str, ...], float | None, bool]] = {
    "disconnect": (SENSORS + ENCODERS, None, False),
    "dropout": (SENSORS, 0.1, False),
    "stuck": (SENSORS, None, False),
    "spikes": (SENSORS, 0.01, False),
    "bias": (("gyro",), None, True),
    "weak": (MOTORS, None, True),
    "glitch": (("tilt",), None, True),
    "drop": ((FRAMES,), None, True),
    "corrupt": ((FRAMES,), None, True),
    "duplicate": ((FRAMES,), None, False),
    "stall": ((FRAMES,), None, True),
    "silent": ((HOST,), None, True),
    "push": ((CHASSIS,), None, True),
}
_PROBABILITY_KINDS = ("dropout", "spikes", "drop", "corrupt")
_DURATION_KINDS = ("stall", "silent")   # magnitude = duration [s]; the end follows from it

_SYNTAX = "expected TARGET:KIND[=MAGNITUDE]@START[-END], e.g. gyro:bias=0.05@5"
_PATTERN = re.compile(r"^(?P<target>[a-z_]+):(?P<kind>[a-z]+)(?:=(?P<magnitude>[^@]+))?"
                      r"@(?P<start>[0-9.eE+]+)(?:-(?P<end>[0-9.eE+]+))?$")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One fault: ``kind`` on ``target`` from ``t_start`` [s] until ``t_end`` [s] (None:
    the end of the ride), with ``magnitude`` (unit per kind, see the module table)."""

    kind: str
    target: str
    t_start: float
    t_end: float | None = None
    magnitude: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"unknown fault kind {self.kind!r}: expected one of {', '.join(KINDS)}")
        targets, default, required = KINDS[self.kind]
        if self.target not in targets:
            raise ConfigError(f"fault {self.kind} cannot target {self.target!r}: "
                              f"expected one of {', '.join(targets)}")
        if not (math.isfinite(self.t_start) and self.t_start >= 0):
            raise ConfigError(f"fault {self.target}:{self.kind} start must be >= 0 s, got {self.t_start}")
        if self.t_end is not None and not self.t_end > self.t_start:
            raise ConfigError(f"fault {self.target}:{self.kind} end {self.t_end} s must be after "
                              f"its start {self.t_start} s")
        if self.magnitude is None:
            if required:
                raise ConfigError(f"fault {self.target}:{self.kind} needs a magnitude: "
                                  f"{self.target}:{self.kind}=VALUE@START")
            object.__setattr__(self, "magnitude", default)
        m = self.magnitude
        if m is not None and not math.isfinite(m):
            raise ConfigError(f"fault {self.target}:{self.kind} magnitude must be finite, got {m}")
        if self.kind in _PROBABILITY_KINDS and not 0 < m <= 1:
            raise ConfigError(f"fault {self.target}:{self.kind} probability must be in (0, 1], got {m}")
        if self.kind == "weak" and not 0 < m <= 1:
            raise ConfigError(f"fault {self.target}:weak factor must be in (0, 1], got {m}")
        if self.kind == "glitch" and not -90.0 <= m <= 90.0:
            raise ConfigError(f"fault {self.target}:glitch angle must be within ±90°, got {m}")
        if self.kind == "disconnect" and self.target in ENCODERS and m is not None:
            raise ConfigError(f"fault {self.target}:disconnect takes no magnitude: the counter freezes")
        if self.kind == "disconnect" and m not in (None, 0.0, 1.0):
            raise ConfigError(f"fault {self.target}:disconnect rail must be 0 (low) or 1 (high), got {m}")
        if self.kind in _DURATION_KINDS:
            self._set_end_from_duration()

    def _set_end_from_duration(self) -> None:
        """``stall`` and ``silent``: the magnitude is the duration [s]; the end follows."""
        if not self.magnitude > 0:
            raise ConfigError(f"fault {self.target}:{self.kind} duration must be > 0 s, got {self.magnitude}")
        end = self.t_start + self.magnitude
        if self.t_end is not None and self.t_end != end:
            raise ConfigError(f"fault {self.target}:{self.kind} takes its duration as the magnitude "
                              f"({self.target}:{self.kind}=SECONDS@START), not an end time")
        object.__setattr__(self, "t_end", end)

    def active(self, t: float) -> bool:
        """True at time ``t`` [s] when the fault acts (start inclusive, end exclusive)."""
        return t >= self.t_start and (self.t_end is None or t < self.t_end)

    def span(self, default_s: float) -> tuple[float, float]:
        """(start, end) [s]; without an end, ``default_s`` [s] long."""
        return self.t_start, self.t_start + default_s if self.t_end is None else self.t_end

    def __str__(self) -> str:
        magnitude = "" if self.magnitude is None else f"={self.magnitude:g}"
        end = "" if self.t_end is None or self.kind in _DURATION_KINDS else f"-{self.t_end:g}"
        return f"{self.target}:{self.kind}{magnitude}@{self.t_start:g}{end}"


def parse_fault(text: str) -> FaultSpec:
    """One fault from its string form (module docstring); ConfigError on a bad one."""
    match = _PATTERN.match(text.strip())
    if match is None:
        raise ConfigError(f"bad fault {text!r}: {_SYNTAX}")
    try:
        magnitude = None if match["magnitude"] is None else float(match["magnitude"])
        start = float(match["start"])
        end = None if match["end"] is None else float(match["end"])
    except ValueError:
        raise ConfigError(f"bad fault {text!r}: a number is malformed; {_SYNTAX}") from None
    return FaultSpec(match["kind"], match["target"], start, end, magnitude)


def parse_faults(faults: str | Iterable[str | FaultSpec]) -> tuple[FaultSpec, ...]:
    """Faults from a comma-separated string, or from a sequence of strings/specs."""
    if isinstance(faults, str):
        faults = [part for part in faults.split(",") if part.strip()]
    return tuple(f if isinstance(f, FaultSpec) else parse_fault(f) for f in faults)


class FaultSet:
    """The faults of one ride, applied sample by sample (times must not decrease).

    ``adc`` is the vehicle's converter (its top code is the high rail; ``stuck`` at a
    voltage uses its volts → code); random faults draw from ``rng``; ``tilt_code`` maps
    a tilt angle [rad] to the code the tilt line reads for it (needed by ``glitch``)."""

    __slots__ = ("specs", "full_scale", "frame_fault", "pushes", "_volts_to_code", "_tilt_code", "_uniform",
                 "_stuck", "_sensor", "_encoder", "_frozen", "_motor", "_bias", "_frames", "_stalls", "_duplicates", "_silences")

    def __init__(self, specs: Iterable[FaultSpec], adc: AdcParams, rng: np.random.Generator,
                 tilt_code: Callable[[float], int] | None = None) -> None:
        self.specs = tuple(specs)
        self.full_scale = adc.full_scale
        self._volts_to_code = adc.counts
        self._tilt_code = tilt_code
        if tilt_code is None and any(s.kind == "glitch" for s in self.specs):
            raise ConfigError("a tilt glitch needs the tilt line's code of an angle (FaultSet tilt_code)")
        #: the push specs, for the vehicle (not applied here)
        self.pushes = tuple(s for s in self.specs if s.kind == "push")
        self.frame_fault: str | None = None
        self._uniform = BlockDraws(rng, "uniform")
        self._stuck: dict[int, int] = {}   # index of a stuck spec → its held code
        self._sensor = [(i, s) for i, s in enumerate(self.specs) if s.target in SENSORS]
        self._encoder = [(i, s) for i, s in enumerate(self.specs) if s.target in ENCODERS]
        self._frozen: dict[int, int] = {}   # index of an encoder disconnect → the counter it froze at
        self._motor = [s for s in self.specs if s.target in MOTORS]
        self._bias = [s for s in self.specs if s.kind == "bias"]
        self._frames = [s for s in self.specs if s.kind in ("drop", "corrupt")]
        self._stalls = [s for s in self.specs if s.kind == "stall"]
        self._duplicates = [s for s in self.specs if s.kind == "duplicate"]  # removed once sent
        self._silences = [s for s in self.specs if s.kind == "silent"]

    def motor_factors(self, t: float) -> tuple[float, float]:
        """(left, right) motor-constant factors [1] at ``t`` [s]."""
        factors = [1.0, 1.0]
        for spec in self._motor:
            if spec.active(t):
                factors[MOTORS.index(spec.target)] *= spec.magnitude
        return factors[0], factors[1]

    def gyro_bias(self, t: float) -> float:
        """The gyro bias added by faults at ``t`` [s] [rad/s]."""
        return sum(spec.magnitude for spec in self._bias if spec.active(t))

    def apply(self, t: float, codes: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        """The sensor codes (gyro, tilt, pot, battery) at ``t`` [s] with the sensor
        faults applied.  Also sets :attr:`frame_fault` for this sample."""
        self.frame_fault = self._frame_fault(t)
        if not self._sensor:
            return codes
        out = list(codes)
        for index, spec in self._sensor:
            if not spec.active(t):
                continue
            channel = SENSORS.index(spec.target)
            if out[channel] < 0:          # channel not measured: nothing to break
                continue
            kind = spec.kind
            if kind == "disconnect":
                out[channel] = self.full_scale if spec.magnitude == 1.0 else 0
            elif kind == "dropout":
                if self._uniform.draw() < spec.magnitude:
                    out[channel] = 0
            elif kind == "stuck":
                if index not in self._stuck:
                    self._stuck[index] = (out[channel] if spec.magnitude is None
                                          else self._volts_to_code(spec.magnitude))
                out[channel] = self._stuck[index]
            elif kind == "spikes":
                hit = self._uniform.draw()
                code = self._uniform.draw()
                if hit < spec.magnitude:
                    out[channel] = int(code * (self.full_scale + 1))
            elif kind == "glitch":
                out[channel] = self._tilt_code(math.radians(spec.magnitude))
        return out[0], out[1], out[2], out[3]

    def encoders(self, t: float, left: int, right: int) -> tuple[int, int]:
        """The wheel encoder counters (left, right) at ``t`` [s] with the encoder faults
        applied: a disconnected one holds the count it had at the fault's start."""
        if not self._encoder:
            return left, right
        out = [left, right]
        for index, spec in self._encoder:
            if spec.active(t):
                channel = ENCODERS.index(spec.target)
                out[channel] = self._frozen.setdefault(index, out[channel])
        return out[0], out[1]

    def host_silent(self, t: float) -> bool:
        """True at ``t`` [s] while a ``host:silent`` fault keeps the host's messages from
        the microcontroller."""
        return any(spec.active(t) for spec in self._silences)

    def _frame_fault(self, t: float) -> str | None:
        fault = None
        for spec in self._frames:
            if spec.active(t) and self._uniform.draw() < spec.magnitude:
                fault = spec.kind
                break
        if any(spec.active(t) for spec in self._stalls):
            return "stall"
        for spec in self._duplicates:
            if spec.active(t):
                self._duplicates.remove(spec)
                return "duplicate"
        return fault
