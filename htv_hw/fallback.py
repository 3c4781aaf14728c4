"""The microcontroller's own balance law: what keeps the rider up when the host goes silent.

Written as the firmware would run it, once per sample period T, on numbers handed to it
once (:class:`FallbackParams`: the calibration's zero and scale of the gyro and the tilt
sensor, the motor and wheel constants) and on what the microcontroller measures itself:
the raw gyro and tilt ADC counts and its H-bridge driver's current-sense and bus-voltage
readings (:class:`BridgeSense`; the same shunts the driver's cycle-by-cycle current limit
uses).  Plain floats, no numpy, no allocation beyond a NamedTuple per step.

**Estimator** (:func:`estimate`, every sample, also while the host drives, so it has
converged when it is needed):

* rate     ω = (n_gyro − n_gyro0)·s_gyro                                       (F1)
* speed    v̂ = R·(ω̄_rel + ω),  ω_rel,k = (d_k·V_bus − i_k·R_a)/k_e               (F2)
  — each wheel's speed relative to the chassis from its back-EMF, the duty d_k the
  microcontroller applied, the measured armature current i_k and bus voltage; ω̄_rel
  the mean of the two wheels;
* tilt     sin θ_a = (n_tilt − n_tilt0)·s_tilt + (v̂_k − v̂_k−1)/(g·T) + h·(ω_k − ω_k−1)/(g·T)  (F3)
  — the accelerometer reads the axle's acceleration v̇ and the sensor's h·θ̈ as tilt
  (htv_hw.sim.sensors.indicated_sine); both are put back from the estimator's own
  differences, whose sum over any window is exactly the change of v̂ and ω, so the
  compensation cannot drift;
* pitch    θ̂_k = a·(θ̂_k−1 + ω·T) + (1 − a)·asin(sin θ_a),  a = τ/(τ + T)          (F4)
  — a complementary filter: the gyro above 1/(2πτ), the tilt sensor below.

**Law** (:func:`torque`, :func:`duties`):

* total wheel torque  Cθ = kθ·θ̂ + kω·ω + kv·(v̂ − v_ref) + ki·ξ                   (F5)
  — a PD balance law with a slow speed-to-zero term; v_ref ramps from the speed at the
  start of the fallback to 0 at ``decel`` [m/s²], so the stop is gentle and the speed
  term starts from zero instead of a torque step.  ξ = ∫ v̂ dt from the end of the
  ramp (v_ref = 0) on: the integral takes out the speed a rider's steady lean would
  otherwise leave and holds the vehicle where it stopped, without the roll back that
  integrating the ramp's tracking lag would ask for;
* per wheel  i* = clip(Cθ/(2·k_t), ±I_max),  d = clip((k_e·ω̄_rel + R_a·i*)/V_bus, ±1)   (F6)
  — the DC motor equation inverted: the back-EMF term keeps the duty with the wheel's
  speed, the resistive term sets the torque.  Both wheels get the same duty; the
  difference of their back-EMFs then brakes any yaw rate left from a turn.

Why back-EMF for the speed: the paper's vehicle has no wheel encoder, the simulator's
samples carry none, and the microcontroller already has what (F2) needs — it sets the
duty, its driver measures the armature current for the current limit, and the bus
voltage for the duty's scale.  The error of (F2) is R_a's drift with temperature times
the current (≈ 0.1 m/s at 10 A for a 30 % change of R_a), small at the low currents of a
vehicle coming to rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from htv_ctrl.errors import ConfigError
from htv_hw.devices import DeviceSet, Gyro, Tilt

#: standard gravity [m/s²]
G = 9.80665


class BridgeSense(NamedTuple):
    """What the H-bridge driver measures at a sample: armature currents of the left and
    right motor [A] (+ = driving forward) and the bus (battery) voltage [V]."""

    current_left: float
    current_right: float
    bus_voltage: float


@dataclass(frozen=True, slots=True)
class FallbackParams:
    """The numbers the firmware is given once.

    Sensors (from the device calibration): ``gyro_zero`` [counts] and ``gyro_scale``
    [rad/s per count]; ``tilt_zero`` [counts] and ``tilt_scale`` [sin θ per count];
    ``tilt_height`` h of the tilt sensor above the axle [m]; ``period_s`` T [s].
    Drive: ``back_emf`` k_e at the wheel [V·s/rad]; ``torque_constant`` k_t at the
    wheel, gear losses in [N·m/A]; ``resistance`` R_a [Ω]; ``current_limit`` I_max [A];
    ``wheel_radius`` R [m].
    Law: ``tau_s`` τ of (F4) [s]; ``k_theta`` [N·m/rad], ``k_omega`` [N·m·s/rad],
    ``k_speed`` [N·s], ``k_integral`` [N] of (F5) (placed on eq (3) linearised for the
    85 kg, 1.75 m rider at closed-loop poles −0.4, −1, −4, −5 rad/s; every rider of
    45–130 kg keeps all four poles in the left half-plane, see
    tests/htv_hw/test_hw_fallback.py);
    ``decel`` the ramp of v_ref [m/s²].
    Ending: ``fall_pitch`` |θ̂| beyond which the vehicle has fallen and the motors are
    cut at once [rad] (17°: beyond what the 30 A drive can recover, inside the
    footplate's ground contact at 20°); ``rest_speed`` [m/s], ``rest_rate`` [rad/s] and
    ``rest_s`` [s]: at rest when |v̂| and |ω| stay below them for that long;
    ``stand_s`` how long it then stands balanced before the motors are cut [s] (the
    rider's time to step off, or the host's to come back and re-arm);
    ``stop_max_s`` the longest stop [s]: after it the standing time starts even if the
    speed has not settled.
    """

    gyro_zero: float
    gyro_scale: float
    tilt_zero: float
    tilt_scale: float
    tilt_height: float
    period_s: float
    back_emf: float
    torque_constant: float
    resistance: float
    current_limit: float
    wheel_radius: float
    tau_s: float = 1.0
    k_theta: float = 750.3
    k_omega: float = 255.5
    k_speed: float = 72.76
    k_integral: float = 18.42
    decel: float = 0.5
    fall_pitch: float = 0.30
    rest_speed: float = 0.05
    rest_rate: float = 0.05
    rest_s: float = 0.5
    stand_s: float = 30.0
    stop_max_s: float = 15.0

    def __post_init__(self) -> None:
        for name in ("gyro_scale", "tilt_scale", "period_s", "back_emf", "torque_constant", "resistance",
                     "current_limit", "wheel_radius", "tau_s", "decel", "fall_pitch", "rest_speed",
                     "rest_rate", "stand_s", "stop_max_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"fallback {name} must be > 0, got {getattr(self, name)}")
        if not self.fall_pitch < 0.5 * math.pi:
            raise ConfigError(f"fallback fall_pitch must be below 90°, got {self.fall_pitch} rad")

    @property
    def filter_weight(self) -> float:
        """a = τ/(τ + T) of (F4) [1]."""
        return self.tau_s / (self.tau_s + self.period_s)


class FallbackEstimate(NamedTuple):
    """The estimator's state after a sample: pitch θ̂ [rad], rate ω [rad/s], speed v̂
    [m/s] and the mean wheel speed relative to the chassis ω̄_rel [rad/s]."""

    theta: float
    omega: float
    speed: float
    wheel_rate: float


def _tilt_angle(sine: float) -> float:
    return math.asin(-1.0 if sine < -1.0 else 1.0 if sine > 1.0 else sine)


def first_estimate(p: FallbackParams, gyro: int, tilt: int) -> FallbackEstimate:
    """The estimator started from one sample of a vehicle at rest: θ̂ the tilt's angle."""
    return FallbackEstimate(_tilt_angle((tilt - p.tilt_zero) * p.tilt_scale), (gyro - p.gyro_zero) * p.gyro_scale,
                            0.0, 0.0)


def estimate(p: FallbackParams, prev: FallbackEstimate, gyro: int, tilt: int, sense: BridgeSense,
             duty_left: float, duty_right: float) -> FallbackEstimate:
    """(F1)–(F4) for one sample: raw ``gyro`` and ``tilt`` [counts], the driver's
    ``sense`` and the duties [1] applied over the period that ended at this sample."""
    omega = (gyro - p.gyro_zero) * p.gyro_scale
    v_bus = sense.bus_voltage
    r_a = p.resistance
    wheel_rate = 0.5 * ((duty_left * v_bus - sense.current_left * r_a)
                        + (duty_right * v_bus - sense.current_right * r_a)) / p.back_emf
    speed = p.wheel_radius * (wheel_rate + omega)
    g_t = G * p.period_s
    sine = ((tilt - p.tilt_zero) * p.tilt_scale + (speed - prev.speed) / g_t
            + p.tilt_height * (omega - prev.omega) / g_t)
    a = p.filter_weight
    theta = a * (prev.theta + omega * p.period_s) + (1.0 - a) * _tilt_angle(sine)
    return FallbackEstimate(theta, omega, speed, wheel_rate)


def torque(p: FallbackParams, est: FallbackEstimate, speed_ref: float, integral: float) -> float:
    """(F5): the total wheel torque Cθ [N·m] for speed reference ``speed_ref`` [m/s] and
    the integral ξ [m] of the speed since the ramp ended."""
    return (p.k_theta * est.theta + p.k_omega * est.omega + p.k_speed * (est.speed - speed_ref)
            + p.k_integral * integral)


def duties(p: FallbackParams, est: FallbackEstimate, c_theta: float, bus_voltage: float) -> float:
    """(F6): the duty [1] of each wheel that gives the torque ``c_theta`` [N·m] (total)."""
    i_max = p.current_limit
    current = 0.5 * c_theta / p.torque_constant
    current = -i_max if current < -i_max else i_max if current > i_max else current
    duty = (p.back_emf * est.wheel_rate + p.resistance * current) / bus_voltage
    return -1.0 if duty < -1.0 else 1.0 if duty > 1.0 else duty


def speed_reference(p: FallbackParams, start_speed: float, elapsed_s: float) -> float:
    """v_ref [m/s] ``elapsed_s`` [s] into the stop begun at ``start_speed`` [m/s]:
    toward 0 at ``decel``, then 0."""
    left = abs(start_speed) - p.decel * elapsed_s
    return math.copysign(left, start_speed) if left > 0.0 else 0.0


def fallen(p: FallbackParams, est: FallbackEstimate) -> bool:
    """True when |θ̂| is beyond ``fall_pitch``: cut the motors at once."""
    return abs(est.theta) > p.fall_pitch


def at_rest(p: FallbackParams, est: FallbackEstimate) -> bool:
    """True for this sample when |v̂| < ``rest_speed`` and |ω| < ``rest_rate``."""
    return abs(est.speed) < p.rest_speed and abs(est.omega) < p.rest_rate


def params_for(devices: DeviceSet, period_s: float, tilt_height: float, back_emf: float, torque_constant: float,
               resistance: float, current_limit: float, wheel_radius: float, **law) -> FallbackParams:
    """The firmware's numbers for a vehicle with ``devices`` (a
    :class:`~htv_hw.devices.DeviceSet`: the calibrated zero and scale of gyro and tilt
    in counts) and the given drive constants; ``law`` overrides the law's defaults."""
    volts_per_count = devices.adc.volts_per_count
    gyro, tilt = Gyro(devices.gyro, devices.adc), Tilt(devices.tilt, devices.adc)
    return FallbackParams(gyro_zero=gyro.zero_v / volts_per_count, gyro_scale=volts_per_count / gyro.scale,
                          tilt_zero=tilt.zero_v / volts_per_count, tilt_scale=volts_per_count / tilt.scale,
                          tilt_height=tilt_height, period_s=period_s, back_emf=back_emf,
                          torque_constant=torque_constant, resistance=resistance,
                          current_limit=current_limit, wheel_radius=wheel_radius, **law)
