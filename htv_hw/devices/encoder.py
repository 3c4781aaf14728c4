"""The wheel encoders: each motor's free-running counter → its spin relative to the chassis.

Not in the paper (its vehicle measures no wheel speed).  Assumed here: a 256-line
quadrature encoder on each motor shaft (1024 counts per motor turn, all four edges
counted) ahead of a 16:1 gear, so :data:`COUNTS_PER_REV` = 16384 counts per wheel turn
(2608 counts/rad, a count every 0.38 mrad).  The microcontroller latches both 16-bit counters with each ADC
frame (:attr:`~htv_hw.hal.Sample.wheel_left`, ``wheel_right``; −1: no encoders); the
counter counts up as the wheel turns forward relative to the chassis and wraps at
65536.  A disconnected quadrature input sees no edges: the counter freezes (the
supervisor's ENCODER test catches that, :mod:`htv_ctrl.supervisor`).

The conversion needs the previous sample's counts, so it is a pure step over an
:class:`EncoderState` the pipeline carries: the wrap-aware count difference over the
sample periods since the previous sample (``1 + samples_missed``).  No value on the
first sample, on −1 (NOT_MEASURED), or after a gap so long that the difference could
have wrapped (OUT_OF_RANGE, like a rate beyond ``max_rate``: an implausible jump).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

from htv_ctrl import configio
from htv_hw.devices.sensor import Reading, SensorFlag

#: counts per wheel revolution: 256 lines × 4 quadrature edges × 16:1 gear
COUNTS_PER_REV = 16384
#: the counter's modulus (uint16)
COUNTER_MODULUS = 65536
#: the code a Sample carries for a vehicle without encoders
NOT_MEASURED_CODE = -1

_HALF = COUNTER_MODULUS // 2
_NOT_MEASURED = Reading(math.nan, int(SensorFlag.NOT_MEASURED))
_OUT_OF_RANGE = int(SensorFlag.OUT_OF_RANGE)


@dataclass(frozen=True, slots=True)
class EncoderParams:
    """Wheel encoder numbers (assumptions, module docstring).

    ``counts_per_rev`` counts per wheel revolution [1]; ``max_rate`` the largest
    plausible relative wheel spin [rad/s] (60 rad/s: 12 m/s on the 0.2 m wheel, four
    times the no-load speed); a faster reading is an implausible jump (OUT_OF_RANGE).
    """

    SECTION: ClassVar[str] = "devices.encoder"

    counts_per_rev: int = field(default=COUNTS_PER_REV, metadata=configio.bounds(
        4, 1 << 24, "1", "encoder counts per wheel revolution"))
    max_rate: float = field(default=60.0, metadata=configio.bounds(
        0.0, 1000.0, "rad/s", "largest plausible wheel spin relative to the chassis", exclusive=True))

    def __post_init__(self) -> None:
        configio.validate(self, f"{self.SECTION}.")

    @property
    def counts_per_rad(self) -> float:
        """Counts per radian of wheel rotation [1/rad]."""
        return self.counts_per_rev / (2.0 * math.pi)

    def counts(self, angle: float) -> int:
        """The counter for a wheel angle [rad] relative to the chassis since power-up
        (the simulator's side): floor(angle·counts/rad) mod 65536."""
        return math.floor(angle * self.counts_per_rad) % COUNTER_MODULUS


class EncoderState(NamedTuple):
    """The previous sample's counters (−1: none yet or not measured)."""

    left: int = NOT_MEASURED_CODE
    right: int = NOT_MEASURED_CODE


class Encoders:
    """Both wheel encoders at sample period ``period_s`` [s]: counts → relative wheel
    spin [rad/s] (+ forward)."""

    __slots__ = ("params", "_rad_per_count", "_rate_per_count", "_max_counts")

    def __init__(self, params: EncoderParams, period_s: float) -> None:
        self.params = params
        self._rad_per_count = 1.0 / params.counts_per_rad
        self._rate_per_count = self._rad_per_count / period_s      # [rad/s per count per period]
        self._max_counts = params.max_rate * params.counts_per_rad * period_s   # per period

    def _rate(self, previous: int, counts: int, periods: int) -> Reading:
        if counts == NOT_MEASURED_CODE:
            return _NOT_MEASURED
        if previous == NOT_MEASURED_CODE:
            return Reading(math.nan, _OUT_OF_RANGE)
        step = (counts - previous) % COUNTER_MODULUS
        if step >= _HALF:
            step -= COUNTER_MODULUS
        if abs(step) > self._max_counts * periods or self._max_counts * periods >= _HALF:
            return Reading(math.nan, _OUT_OF_RANGE)
        return Reading(step * self._rate_per_count / periods, 0)

    def step(self, state: EncoderState, left: int, right: int,
             samples_missed: int = 0) -> tuple[EncoderState, Reading, Reading]:
        """(the next state, the left reading, the right reading) for this sample's
        counters, ``samples_missed`` periods after the previous sample's."""
        periods = 1 + samples_missed
        return (EncoderState(left, right), self._rate(state.left, left, periods),
                self._rate(state.right, right, periods))
