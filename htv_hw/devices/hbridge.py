"""The H-bridge PWM output: a requested signed duty → the duty the bridge is given.

Paper §5: two dual H-bridge drives fed PWM by the DSP, the PWM magnitude limited to
0 … 100 %.  Per bridge, in this order: a non-finite request (NaN, ±inf) is a fault —
both bridges get zero duty with brake, never a non-finite value; the request is
limited to ±``max_duty``; a request below ``dead_band`` in magnitude becomes 0; the
change from the previous duty is limited to ``slew_per_s · period_s`` per cycle.  A
brake request gives zero duty with brake.  After a brake or a fault the duty ramps up
again from 0.

:meth:`HBridge.step` is a pure step (previous :class:`BridgeState`, request) →
(new state, :class:`BridgeOutput`), so a replay reruns it exactly.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

from htv_ctrl import configio
from htv_ctrl.errors import ConfigError
from htv_hw.hal import PwmCommand


class DriveFlag(enum.IntFlag):
    """What shaping did to one bridge's request (bits of ``BridgeOutput.flags_*``)."""

    NON_FINITE = 0x01    # the request was NaN or ±inf: zero duty with brake
    LIMITED = 0x02       # |request| > max_duty: limited to ±max_duty
    DEAD_BAND = 0x04     # 0 < |request| < dead_band: zeroed
    SLEW_LIMITED = 0x08  # the change from the previous duty was limited


_NON_FINITE = int(DriveFlag.NON_FINITE)
_LIMITED = int(DriveFlag.LIMITED)
_DEAD_BAND = int(DriveFlag.DEAD_BAND)
_SLEW_LIMITED = int(DriveFlag.SLEW_LIMITED)


@dataclass(frozen=True, slots=True)
class HBridgeParams:
    """Output shaping numbers; duties are signed fractions, 1.0 = 100 %.

    ``dead_band`` [1] (0.02: assumption — below it the motors do not overcome
    static friction).
    ``slew_per_s`` largest change of duty per second [1/s] (20: assumption — a full
    reversal −1 → +1 in 0.1 s, against current spikes in the bridge).
    ``max_duty`` [1] (1.0: the paper's 100 % limit).
    """

    SECTION: ClassVar[str] = "devices.hbridge"

    dead_band: float = field(default=0.02, metadata=configio.bounds(0.0, 0.5, "1", "smallest duty given"))
    slew_per_s: float = field(default=20.0,
                              metadata={"gt": 0.0, "unit": "1/s", "doc": "largest change of duty per second"})
    max_duty: float = field(default=1.0, metadata=configio.bounds(0.0, 1.0, "1", "largest duty magnitude"))

    def __post_init__(self) -> None:
        configio.validate(self, f"{self.SECTION}.")

    def check(self, path: str) -> None:
        """The dead band lies below the duty limit: dead_band < max_duty."""
        configio.require_increasing(self, path, ("dead_band", "max_duty"))


class BridgeState(NamedTuple):
    """The duties [1] given to the bridges last cycle (the slew limit's memory)."""

    duty_left: float = 0.0
    duty_right: float = 0.0


class BridgeOutput(NamedTuple):
    """The duties [1] for this cycle, the brake, and a :class:`DriveFlag` bit set per
    bridge."""

    duty_left: float
    duty_right: float
    brake: bool
    flags_left: int
    flags_right: int

    def command(self, seq: int) -> PwmCommand:
        """The :class:`~htv_hw.hal.PwmCommand` carrying this output, with command
        counter ``seq``."""
        return PwmCommand(seq, self.duty_left, self.duty_right, self.brake)


_STOPPED = BridgeState()
_BRAKED = BridgeOutput(0.0, 0.0, True, 0, 0)


class HBridge:
    """The H-bridge adapter for a control cycle of ``period_s`` [s]."""

    __slots__ = ("params", "period_s", "max_step", "_dead_band", "_max_duty")

    def __init__(self, params: HBridgeParams, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigError(f"H-bridge control period must be > 0 s (got {period_s!r})")
        self.params = params
        self.period_s = period_s
        self.max_step = params.slew_per_s * period_s  # largest duty change per cycle [1]
        self._dead_band = params.dead_band
        self._max_duty = params.max_duty

    def step(self, state: BridgeState, duty_left: float, duty_right: float,
             brake: bool = False) -> tuple[BridgeState, BridgeOutput]:
        """Shape the requested duties [1] given last cycle's ``state``; returns the new
        state and this cycle's output."""
        left_finite = math.isfinite(duty_left)
        right_finite = math.isfinite(duty_right)
        if not (left_finite and right_finite):
            return _STOPPED, BridgeOutput(0.0, 0.0, True,
                                          0 if left_finite else _NON_FINITE,
                                          0 if right_finite else _NON_FINITE)
        if brake:
            return _STOPPED, _BRAKED
        left, flags_left = self._shape(state.duty_left, duty_left)
        right, flags_right = self._shape(state.duty_right, duty_right)
        return BridgeState(left, right), BridgeOutput(left, right, False, flags_left, flags_right)

    def _shape(self, previous: float, request: float) -> tuple[float, int]:
        """One bridge: limit, dead-band, slew; returns (duty, DriveFlag bits)."""
        flags = 0
        duty = request
        if duty > self._max_duty:
            duty, flags = self._max_duty, _LIMITED
        elif duty < -self._max_duty:
            duty, flags = -self._max_duty, _LIMITED
        if duty != 0.0 and -self._dead_band < duty < self._dead_band:
            duty, flags = 0.0, flags | _DEAD_BAND
        change = duty - previous
        if change > self.max_step:
            duty, flags = previous + self.max_step, flags | _SLEW_LIMITED
        elif change < -self.max_step:
            duty, flags = previous - self.max_step, flags | _SLEW_LIMITED
        return duty, flags
