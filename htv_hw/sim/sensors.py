"""The simulated sensors: true state → volts → ADC counts, through the device models.

Every transfer function and datasheet number comes from :mod:`htv_hw.devices` (the
adapters' :meth:`volts` and :meth:`clip_output`, the ADC's :meth:`counts`); this
module adds only what a real sensor does that an adapter does not model:

* **gyro** (ENV-05H): θ̇ + bias + white noise, through a first-order lag at the
  device's ``bandwidth_hz``.  The noise enters the lag with standard deviation
  ``noise_density · √(f_s/2)`` per sample (white over the Nyquist band), so after the
  lag its spectral density is the device's.  The bias drifts as a random walk
  (``gyro_bias_walk``).
* **tilt** (CXTA02): an accelerometer.  It reports the apparent gravity (g − a)
  along the chassis's forward axis per unit g — ``sin θ`` at rest — so it also reads
  the linear acceleration a of its mounting point, ``tilt_height`` above the axle on
  the chassis axis (:func:`indicated_sine`).  Output V0 + k·(that), with V0 and k
  from the device, then the same lag-and-noise as the gyro at the tilt's bandwidth.
* **pot**: δ − δ_ref plus wiper noise.
* **battery**: the pack voltage through the device's divider, plus noise.

Quantisation and clipping are the ADC's.  All noise comes from one numpy Generator,
drawn in blocks (:class:`~htv_hw.sim.draws.BlockDraws`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from htv_ctrl.errors import ConfigError
from htv_hw.devices import Battery, DeviceSet, Gyro, Pot, Tilt
from htv_hw.devices.battery import NOT_MEASURED_CODE
from htv_hw.sim.draws import BlockDraws


@dataclass(frozen=True, slots=True)
class SensorModel:
    """What the simulated sensors add to the device models (all assumptions).

    ``tilt_height`` the tilt sensor's height above the axle along the chassis axis [m]
    (0.10: on the controller board in the base); ``gyro_bias_walk`` the gyro bias's
    random walk [(rad/s)/√s] (0.05 (°/s)/√s: piezo gyros drift by degrees per second
    over minutes); ``gyro_initial_bias`` [rad/s]; ``pot_noise_v`` wiper noise [V rms]
    (2 mV); ``battery_noise_v`` noise at the ADC input of the battery divider [V rms]
    (2 mV); ``measures_battery`` False sends the "not measured" code −1.
    """

    tilt_height: float = 0.10
    gyro_bias_walk: float = math.radians(0.05)
    gyro_initial_bias: float = 0.0
    pot_noise_v: float = 0.002
    battery_noise_v: float = 0.002
    measures_battery: bool = True

    def __post_init__(self) -> None:
        for name in ("gyro_bias_walk", "pot_noise_v", "battery_noise_v"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"sensor model {name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def noiseless(cls, **overrides) -> "SensorModel":
        """No drift and no noise (for tests and checks); fields as ``overrides``."""
        values = dict(gyro_bias_walk=0.0, pot_noise_v=0.0, battery_noise_v=0.0)
        values.update(overrides)
        return cls(**values)


def indicated_sine(pitch: float, pitch_acc: float, accel: float, yaw_rate: float,
                   height: float, g: float) -> float:
    """What the tilt accelerometer reads, as the sine of an apparent tilt [1].

    The sensor sits ``height`` [m] above the axle on the chassis axis, pitched
    ``pitch`` θ [rad] forward; the axle accelerates at ``accel`` v̇ [m/s²] along the
    heading, the chassis at ``pitch_acc`` θ̈ [rad/s²], the heading turns at
    ``yaw_rate`` δ̇ [rad/s].  The point's acceleration along the chassis forward axis is
    v̇ cos θ + h θ̈ − h sin θ cos θ δ̇² (the θ̇² centripetal term is along the chassis
    axis, normal to the sensing axis), and gravity's is g sin θ, so the reading is
    sin θ − (v̇ cos θ + h θ̈ − h sin θ cos θ δ̇²)/g: a forward acceleration looks like a
    backward tilt."""
    s, c = math.sin(pitch), math.cos(pitch)
    return s - (accel * c + height * pitch_acc - height * s * c * yaw_rate * yaw_rate) / g


class SensorSuite:
    """The vehicle's four analog channels at ``rate_hz`` [Hz], built from ``devices``
    (the true sensors' parameters) and ``model``; noise from ``rng``."""

    __slots__ = ("devices", "model", "gyro", "tilt", "pot", "battery", "bias",
                 "_adc_counts", "_normal", "_gyro_a", "_tilt_a", "_gyro_sigma", "_tilt_sigma",
                 "_walk_sigma", "_tilt_zero", "_tilt_per_g", "_gyro_lag", "_tilt_lag")

    def __init__(self, devices: DeviceSet, model: SensorModel, rate_hz: float,
                 rng: np.random.Generator) -> None:
        self.devices = devices
        self.model = model
        adc = devices.adc
        self.gyro = Gyro(devices.gyro, adc)
        self.tilt = Tilt(devices.tilt, adc)
        self.pot = Pot(devices.pot, adc)
        self.battery = Battery(devices.battery, adc)
        self._adc_counts = adc.counts
        self._normal = BlockDraws(rng, "normal")
        period = 1.0 / rate_hz
        self._gyro_a = math.exp(-2.0 * math.pi * devices.gyro.bandwidth_hz * period)
        self._tilt_a = math.exp(-2.0 * math.pi * devices.tilt.bandwidth_hz * period)
        half_band = math.sqrt(rate_hz / 2.0)
        self._gyro_sigma = devices.gyro.noise_density_rad_s_per_rthz * half_band
        self._tilt_sigma = devices.tilt.noise_density_rad_per_rthz * half_band
        self._walk_sigma = model.gyro_bias_walk * math.sqrt(period)
        self._tilt_zero = self.tilt.volts(0.0)
        self._tilt_per_g = self.tilt.volts(0.5 * math.pi) - self._tilt_zero
        self.bias = model.gyro_initial_bias
        self._gyro_lag = 0.0
        self._tilt_lag = 0.0

    def settle(self, pitch_rate: float, sine: float) -> None:
        """Start the lags in steady state at ``pitch_rate`` [rad/s] and apparent tilt
        ``sine`` [1] (a vehicle that has been standing)."""
        self._gyro_lag = pitch_rate + self.bias
        self._tilt_lag = sine

    def tilt_code(self, angle: float) -> int:
        """The code [counts] of the tilt line for a still sensor at ``angle`` [rad]
        (no lag, no noise): what a glitch fault makes it read."""
        tilt = self.tilt
        return self._adc_counts(tilt.clip_output(tilt.volts(angle)))

    def measure(self, pitch_rate: float, sine: float, yaw_error: float, pack_voltage: float,
                gyro_offset: float = 0.0) -> tuple[int, int, int, int]:
        """One sample's codes (gyro, tilt, pot, battery) [counts] for the true chassis
        pitch rate [rad/s], the tilt's :func:`indicated_sine` [1], the yaw error
        δ − δ_ref [rad] and the pack's terminal voltage [V]; ``gyro_offset`` [rad/s] is
        an extra bias (a fault)."""
        draw = self._normal.draw
        self.bias += self._walk_sigma * draw()
        a = self._gyro_a
        gyro_lag = self._gyro_lag = a * self._gyro_lag + (1.0 - a) * (
            pitch_rate + self.bias + gyro_offset + self._gyro_sigma * draw())
        a = self._tilt_a
        tilt_lag = self._tilt_lag = a * self._tilt_lag + (1.0 - a) * (sine + self._tilt_sigma * draw())
        counts = self._adc_counts
        gyro, tilt, pot = self.gyro, self.tilt, self.pot
        model = self.model
        gyro_code = counts(gyro.clip_output(gyro.volts(gyro_lag)))
        tilt_code = counts(tilt.clip_output(self._tilt_zero + self._tilt_per_g * tilt_lag))
        pot_code = counts(pot.clip_output(pot.volts(yaw_error) + model.pot_noise_v * draw()))
        battery_noise = model.battery_noise_v * draw()
        if model.measures_battery:
            battery_code = counts(self.battery.volts(pack_voltage) + battery_noise)
        else:
            battery_code = NOT_MEASURED_CODE
        return gyro_code, tilt_code, pot_code, battery_code
