"""What every analog sensor adapter shares: the plausibility flags, the reading, and
the counts → volts → physical pipeline with its checks.

A sensor adapter is built once from its parameters and the ADC; :meth:`AnalogSensor.read`
is then called every control cycle (up to 1 kHz), so it uses plain floats, precomputed
constants and integer flag bits.  The inverse, :meth:`AnalogSensor.volts` and
:meth:`AnalogSensor.counts`, is what the simulator uses to make sensor output, so each
transfer function is written once.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from typing import NamedTuple

from htv_ctrl.errors import DeviceFault
from htv_hw.devices.adc import AdcParams


class SensorFlag(enum.IntFlag):
    """Plausibility of one reading (bits of :attr:`Reading.flags`)."""

    DISCONNECTED = 0x01  # code at or within rail_margin_codes of 0 or full scale
    OUT_OF_RANGE = 0x02  # physical value beyond the sensor's physical range
    SATURATED = 0x04     # output voltage at the sensor's output limit
    NOT_MEASURED = 0x08  # the vehicle does not measure this channel (count −1)


_DISCONNECTED = int(SensorFlag.DISCONNECTED)
_OUT_OF_RANGE = int(SensorFlag.OUT_OF_RANGE)
_SATURATED = int(SensorFlag.SATURATED)


class Reading(NamedTuple):
    """One converted sample: ``value`` in the sensor's SI unit (rad/s, rad, V) and
    ``flags``, a :class:`SensorFlag` bit set (0: plausible).  ``value`` is NaN exactly
    when no physical value exists (tilt beyond the asin domain, channel not measured);
    a flagged finite value is what the transfer function gives and is never clamped."""

    value: float
    flags: int

    @property
    def ok(self) -> bool:
        """True when no flag is set."""
        return self.flags == 0


class AnalogSensor(ABC):
    """Counts → volts → physical, with the rail and saturation checks.

    ``name`` names the channel in fault messages; ``output_min_v``/``output_max_v`` [V]
    are the sensor's output limits: a voltage at or beyond one is SATURATED.
    Subclasses give the transfer function (:meth:`_convert`, :meth:`volts`).
    """

    __slots__ = ("name", "adc", "output_min_v", "output_max_v", "_volts_per_count",
                 "_full_scale", "_rail_low", "_rail_high")

    def __init__(self, name: str, adc: AdcParams, output_min_v: float,
                 output_max_v: float) -> None:
        self.name = name
        self.adc = adc
        self.output_min_v = output_min_v
        self.output_max_v = output_max_v
        self._volts_per_count = adc.volts_per_count
        self._full_scale = adc.full_scale
        self._rail_low = adc.rail_margin_codes
        self._rail_high = adc.full_scale - adc.rail_margin_codes

    def read(self, counts: int) -> Reading:
        """Convert one raw ADC code [counts] into a :class:`Reading`.

        A code outside 0 … full scale cannot come from the converter: it raises
        :class:`~htv_ctrl.errors.DeviceFault` (a corrupt frame or a wiring of the
        wrong channel), which stops the motors.
        """
        if counts < 0 or counts > self._full_scale:
            raise DeviceFault(f"{self.name}: ADC code {counts} outside 0..{self._full_scale}")
        volts = counts * self._volts_per_count
        flags = _DISCONNECTED if counts <= self._rail_low or counts >= self._rail_high else 0
        if volts <= self.output_min_v or volts >= self.output_max_v:
            flags |= _SATURATED
        value, range_flags = self._convert(volts)
        return Reading(value, flags | range_flags)

    def counts(self, value: float) -> int:
        """The ADC code [counts] for physical ``value``: :meth:`volts`, then the
        converter's rounding and clipping (no sensor output limit; see
        :meth:`clip_output`)."""
        return self.adc.counts(self.volts(value))

    def clip_output(self, volts: float) -> float:
        """``volts`` [V] limited to the sensor's output range — what the physical
        output stage does; for the simulator's sensor model."""
        return min(max(volts, self.output_min_v), self.output_max_v)

    @abstractmethod
    def _convert(self, volts: float) -> tuple[float, int]:
        """Physical value of output ``volts`` [V] and its OUT_OF_RANGE bit."""

    @abstractmethod
    def volts(self, value: float) -> float:
        """The sensor's output [V] for physical ``value`` (the transfer function,
        without output limits)."""


class LinearSensor(AnalogSensor):
    """A sensor with output ``V = zero_v + scale · value`` (gyro, potentiometer,
    battery divider); a value outside [``value_min``, ``value_max``] is OUT_OF_RANGE.

    ``zero_v`` [V] and ``scale`` [V per unit of value] are the calibrated numbers.
    """

    __slots__ = ("zero_v", "scale", "value_min", "value_max", "_inv_scale")

    def __init__(self, name: str, adc: AdcParams, zero_v: float, scale: float,
                 value_min: float, value_max: float, output_min_v: float,
                 output_max_v: float) -> None:
        super().__init__(name, adc, output_min_v, output_max_v)
        self.zero_v = zero_v
        self.scale = scale
        self.value_min = value_min
        self.value_max = value_max
        self._inv_scale = 1.0 / scale

    def _convert(self, volts: float) -> tuple[float, int]:
        value = (volts - self.zero_v) * self._inv_scale
        if value < self.value_min or value > self.value_max:
            return value, _OUT_OF_RANGE
        return value, 0

    def volts(self, value: float) -> float:
        """Output [V] = zero_v + scale · value."""
        return self.zero_v + self.scale * value
