"""The controller's whole configuration: one validated object, TOML ⇄ dataclass ⇄ dict.

Sections are named for the user, and every key is addressable from the command line
as ``--set SECTION.KEY=VALUE`` (see :mod:`htv_ctrl.configio`):

* ``rate_hz`` — control loop rate (50–1000 Hz; the paper leaves T open, 200 Hz default);
* ``regulator`` — "adaptive" (§3) or "state_feedback" (the baseline of Figs 9–10);
* ``pitch``, ``yaw`` — the adaptive robust regulators (6) and (17);
* ``filter`` — first-order filters ("lpf", §4.1.2) or the Kalman filter ("kalman");
* ``drive`` — torque → wheel speed (34)/(35) → duty;
* ``limits`` — duty and wheel-speed limits;
* ``baseline`` — the state-feedback design for each channel;
* ``tilt_observer`` — pitch from the tilt sensor and the torque when the gyro is lost;
* ``supervisor`` — arming, fall and fault responses, speed limits (:mod:`htv_ctrl.supervisor`).

The defaults are for the vehicle of :mod:`htv_ctrl.model` with its nominal (85 kg)
rider, using the exact linearisation; the paper's experimental tuning otherwise
(ωn1 = 5, ωn2 = 10 rad/s, ξ = 0.707, γ1 = −4.3, γ3 = 2.34, §4.4).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from htv_ctrl import configio
from htv_ctrl.adaptive import ROBUST_MODES, AdaptiveRegulator, check_signs
from htv_ctrl.baseline import StateFeedbackDesign
from htv_ctrl.errors import ConfigError
from htv_ctrl.filters import (DEFAULT_DELTA_DOT_CUTOFF_HZ, DEFAULT_OMEGA_CUTOFF_HZ, DEFAULT_THETA_CUTOFF_HZ,
                              TiltGyroKalman)
from htv_ctrl.model import NOMINAL_RIDER_KG, RIDERS, linearise, vehicle_params, wheel_drive_inertia

_REGULATOR = {f.name: f.default for f in dataclasses.fields(AdaptiveRegulator)}  # the law's own defaults
_KALMAN = TiltGyroKalman()  # its defaults are the recommended ones (docs/filters.md)
_NOMINAL = linearise(vehicle_params(RIDERS[NOMINAL_RIDER_KG]))
_NOMINAL_R = vehicle_params(RIDERS[NOMINAL_RIDER_KG]).R
_NOMINAL_DRIVE_INERTIA = wheel_drive_inertia(_NOMINAL, _NOMINAL_R)


def _f(default, doc: str, unit: str = "", legacy=dataclasses.MISSING, **bounds):
    """A config field: ``default``, its ``doc`` and ``unit``, bounds (configio), and the
    ``legacy`` value a configuration logged before the field existed gets."""
    meta = {"doc": doc, "unit": unit, **bounds}
    if legacy is not dataclasses.MISSING:
        meta["legacy"] = legacy
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RegulatorConfig:
    """One adaptive robust regulator (pitch: (6), (13), (16), (28); yaw: (17), (23), (26), (29)).

    The nominal plant ẍ = a_pos·x + a_vel·ẋ + b·u gives the model-matching gains (8):
    pitch a_pos = A43, a_vel = 0, b = B4; yaw a_pos = 0, a_vel = A66, b = B6."""

    omega_n: float = _f(5.0, "reference-model natural frequency ωn", "rad/s", gt=0.0, max=200.0)
    xi: float = _f(0.707, "reference-model damping ratio ξ", "", gt=0.0, max=10.0)
    gamma: float = _f(-4.3, "adaptation rate γ1 (pitch, < 0) or γ3 (yaw, > 0) of (13)/(23)", "")
    gamma_robust: float = _f(-20.0, "robust-gain rate γ2 (pitch, < 0) or γ4 (yaw, > 0) of (16)/(26)", "")
    a_pos: float = _f(_NOMINAL.pitch.a_pos, "nominal plant: coefficient of x (A43 for pitch)", "1/s²")
    a_vel: float = _f(_NOMINAL.pitch.a_vel, "nominal plant: coefficient of ẋ (A66 for yaw)", "1/s")
    b: float = _f(_NOMINAL.pitch.b, "nominal plant input gain (B4 < 0 pitch, B6 > 0 yaw)", "rad/(s²·N·m)")
    kp_init: float | str = _f("matched", "initial K̂P, or \"matched\" for the model-matching gain (8)", "N·m/rad")
    kd_init: float | str = _f("matched", "initial K̂D, or \"matched\" for the model-matching gain (8)", "N·m·s/rad")
    k_robust_init: float = _f(_REGULATOR["k_robust_init"], "initial robust gain K (Kθ or Kδ)", "N·m")
    robust: str = _f(_REGULATOR["robust"], "robust term: tanh (28)/(29), sign (14)/(24) or off", "", choices=ROBUST_MODES)
    tanh_a: float = _f(_REGULATOR["tanh_a"], "a of tanh((a + b·t)·s)", "1/[s]", min=0.0)
    tanh_b: float = _f(_REGULATOR["tanh_b"], "b of tanh((a + b·t)·s)", "1/([s]·s)", min=0.0)
    tanh_cap: float = _f(_REGULATOR["tanh_cap"], "upper limit of a + b·t", "1/[s]", gt=0.0)
    derivative: str = _f("filtered", "ẋ from the filter (gyro for pitch) or the backward difference of (30)/(32)",
                         "", choices=("filtered", "difference"))
    projection_ratio: float = _f(_REGULATOR["projection_ratio"], "keep K̂P, K̂D within a factor of their matched values (0 = off, else > 1)", "",
                                 min=0.0)
    k_robust_max: float = _f(1.0, "bound on |K| (0 = off): (16)/(26) integrate |s|, which noise keeps above zero, "
                                   "so without a bound K grows for as long as the vehicle rides (a 30-minute ride: "
                                   "Kθ −0.57 to −7.9 N·m, the chattering 8×); 1 N·m for pitch, 0.1 N·m for yaw — about "
                                   "what K reaches in the first minute of riding, so short rides are the paper's law "
                                   "(docs/adaptation.md)", "N·m", min=0.0)
    leakage: float = _f(_REGULATOR["leakage"], "σ-modification rate towards the initial gains (0 = off)", "1/s", min=0.0)
    dead_zone: float = _f(_REGULATOR["dead_zone"], "no adaptation while |s| is below this (0 = off)", "[s]", min=0.0)

    def check(self, path: str) -> None:
        for key in ("kp_init", "kd_init"):
            value = getattr(self, key)
            if isinstance(value, str) and value != "matched":
                raise ConfigError(f"{path}.{key} must be a number or \"matched\", got {value!r}")
        if 0.0 < self.projection_ratio <= 1.0:
            raise ConfigError(f"{path}.projection_ratio must be 0 (off) or > 1, got {self.projection_ratio}")
        check_signs(path, self.b, self.gamma, self.gamma_robust)


def _yaw_defaults() -> RegulatorConfig:
    return RegulatorConfig(omega_n=10.0, xi=0.707, gamma=2.34, gamma_robust=2.0, a_pos=_NOMINAL.yaw.a_pos,
                           a_vel=_NOMINAL.yaw.a_vel, b=_NOMINAL.yaw.b, k_robust_max=0.1)


@dataclass(frozen=True)
class FilterConfig:
    """State estimation: the Kalman tilt/gyro fusion or the paper's first-order filters.

    The default is the Kalman filter with r_tilt = 1e-2 rad² and acceleration
    compensation: the CXTA02 is an accelerometer and reads the axle acceleration the
    controller commands as tilt (0.1 g ≈ 5.7°), so a tilt reading trusted at high
    frequency closes a positive loop through the motors.  On the simulated vehicle the
    paper's first-order filters (``kind = "lpf"``) fall within seconds without the
    compensation and ride 45–130 kg riders only with it bounded near 1 m/s², never
    completing a controlled stop (docs/filters.md §6); the Kalman filter with r_tilt
    1e-2 … 3e-2 rides the 60, 85 and 87 kg riders through the lean-and-turn scenario
    (1e-4 and 1e-1 fall)."""

    kind: str = _f("kalman", "kalman (tilt + gyro, gyro bias) or lpf (the paper's first-order filters on θP, ωP)",
                   "",
                   choices=("lpf", "kalman"))
    theta_cutoff_hz: float = _f(DEFAULT_THETA_CUTOFF_HZ, "cut-off of the first-order filter on θP", "Hz", gt=0.0)
    omega_cutoff_hz: float = _f(DEFAULT_OMEGA_CUTOFF_HZ, "cut-off of the first-order filter on ωP", "Hz", gt=0.0)
    delta_dot_cutoff_hz: float = _f(DEFAULT_DELTA_DOT_CUTOFF_HZ, "cut-off of the low-pass after the δ̇ difference (0 = none)", "Hz",
                                    min=0.0)
    q_theta: float = _f(_KALMAN.q_theta, "Kalman process noise density on θ", "rad²/s", min=0.0)
    q_bias: float = _f(_KALMAN.q_bias, "Kalman process noise density on the gyro bias", "rad²/s³", min=0.0)
    r_tilt: float = _f(1e-2, "Kalman tilt measurement variance (noise + acceleration)", "rad²", gt=0.0)
    accel_compensation: bool = _f(True, "add the axle acceleration of (34)/(35), R·Cθ/(2J)/g, to the tilt "
                                        "sensor's sine (an accelerometer reads acceleration as tilt)", "")
    accel_compensation_max: float = _f(2.0, "largest |axle acceleration| the compensation adds (0 = unbounded): "
                                            "(34)/(35) assume the nominal rider's inertia, so for a heavy rider "
                                            "they command accelerations the vehicle never reaches, and compensating "
                                            "those closes a positive loop through the tilt reading (130 kg: θ̂ 28° "
                                            "off in 2 s); 2 m/s² ≈ g·tan 12° is more than an upright vehicle "
                                            "sustains", "m/s²", min=0.0, legacy=0.0)
    gyro_accel_max: float = _f(20.0, "a gyro sample that differs from the last one used by more than this "
                                     "times the period is an outlier (a spike): the last one is used instead, "
                                     "for at most bridge_max_periods, unless two in a row agree (0 = off); healthy rides of 45-130 kg riders "
                                     "change the rate by at most 2.4 rad/s² between samples", "rad/s²",
                               min=0.0, legacy=0.0)
    tilt_gate: float = _f(9.0, "Kalman: a tilt sample whose NIS (ν²/S) is above this is an outlier and does "
                                "not update the estimate (3σ; in a violent push the accelerometer reads the push "
                                "and would drag the estimate 5° behind; 0 = off); the NIS is still reported for the "
                                "supervisor's cross-check", "", min=0.0, legacy=0.0)
    tilt_gate_max_s: float = _f(0.5, "longest run of tilt samples the gate refuses: a disagreement that lasts "
                                      "longer is no outlier, and the tilt updates again (a 35° glitch of 0.2 s is "
                                      "refused whole)", "s", min=0.0, max=10.0)
    bridge_max_periods: int = _f(10, "periods bridged on the estimator's prediction (the last gyro rate, no "
                                     "tilt update): a sample gap, both pitch sensors flagged at once, or a held "
                                     "gyro outlier; longer, and the estimate is lost (0 = no bridging)", "periods",
                                 min=0, max=1000, legacy=0)


@dataclass(frozen=True)
class DriveConfig:
    """Torque → wheel speed (34)/(35) → duty.

    The duty inverts the DC motor's steady-state equation V = k_e·N·ω + R_a·τ/(N·k_t):
    duty = ω/no_load_speed + C_wheel/stall_torque, both at ``nominal_voltage`` — the
    paper's "speed PWM" is the first term; the second (beyond the paper; 0 switches it
    off) makes the motor deliver the torque C of (6)/(17) at once instead of through the
    slow speed error of a voltage-driven motor.  Defaults: the nominal vehicle's drive
    (24 V, 16:1 gear, k = 0.06 V·s/rad, R_a = 0.3 Ω, η = 0.85 — assumptions, the same as
    the simulator's motor; docs/simulator.md).

    ``inertia_left``/``inertia_right`` are J_L, J_R of (34)/(35): the paper's motor
    inertias, left open there.  The default makes (34)'s commanded wheel acceleration
    C_L/J_L the one the torque C_L gives the wheel of the nominal vehicle at upright
    (:func:`htv_ctrl.model.wheel_drive_inertia`).  A rider heavier than that (a larger drive
    inertia) makes the speed PWM command more wheel speed than the torque gives, and the
    back-EMF term then adds a torque that grows with the integral of Cθ: most falls of the
    heaviest riders come from it; J set for the heaviest rider drops light riders after small
    pushes instead (docs/adaptation.md) — J has to follow the rider."""

    inertia_left: float = _f(_NOMINAL_DRIVE_INERTIA, "J_L of (34)", "kg·m²", gt=0.0)
    inertia_right: float = _f(_NOMINAL_DRIVE_INERTIA, "J_R of (35) (a motor inertia, not Table 1's J_R)",
                              "kg·m²", gt=0.0)
    no_load_speed: float = _f(25.0, "wheel speed at 100 % duty and nominal voltage", "rad/s", gt=0.0)
    stall_torque: float = _f(65.28, "wheel torque at 100 % duty, standstill, nominal voltage (0 = speed PWM only, "
                                    "as the paper)", "N·m", min=0.0)
    wheel_radius: float = _f(_NOMINAL_R, "wheel radius R, for the axle acceleration", "m", gt=0.0)
    nominal_voltage: float = _f(24.0, "battery voltage at which no_load_speed holds", "V", gt=0.0)
    battery_compensation: bool = _f(True, "scale duty by nominal/measured battery voltage", "")


@dataclass(frozen=True)
class LimitsConfig:
    """Output limits (Step 4: PWM limited to ±100 %)."""

    duty_max: float = _f(1.0, "largest |duty| sent to an H-bridge", "", gt=0.0, max=1.0)
    wheel_speed_max: float = _f(25.0, "clamp of the speed commands of (34)/(35) (anti-windup)", "rad/s", gt=0.0)


@dataclass(frozen=True)
class BaselineConfig:
    """The state-feedback controller of Figs 9–10, one design per channel."""

    pitch: StateFeedbackDesign = field(default_factory=lambda: StateFeedbackDesign(method="poles", omega_n=5.0))
    yaw: StateFeedbackDesign = field(default_factory=lambda: StateFeedbackDesign(method="poles", omega_n=10.0))


@dataclass(frozen=True)
class TiltObserverConfig:
    """The gyro-lost fallback (beyond the paper): θP and ωP from the tilt sensor and the
    commanded torque through the nominal pitch model, with the rider's lean as an unknown
    constant disturbance (:class:`htv_ctrl.controller.TiltObserver`, docs/supervisor.md).

    ``axle_a_pos``/``axle_b`` are A23 and B2 of the linearised model (1) (the axle's
    acceleration per rad of pitch and per N·m of Cθ); with ``pitch.a_pos``, ``pitch.b``
    and ``tilt_height`` they say what the tilt accelerometer reads.  The noise settings
    are tuned on the simulated vehicle: after a gyro disconnect q_rate 0.01–1 with
    r_tilt 1e-4–1e-2 all hold the 60 and 85 kg riders; r_tilt = 1e-3, q_rate = 0.1 also
    recover from the pitch error a gyro bias leaves by the time it is found (docs/
    supervisor.md)."""

    tilt_height: float = _f(0.10, "height of the tilt sensor above the axle along the chassis axis (assumption: "
                                  "on the controller board in the base, as the simulator's)", "m", min=0.0, max=2.0)
    axle_a_pos: float = _f(float(_NOMINAL.A[1, 2]), "A23 of (1): axle acceleration per rad of pitch", "m/(s²·rad)")
    axle_b: float = _f(float(_NOMINAL.B[1, 0]), "B2 of (1): axle acceleration per N·m of Cθ", "m/(s²·N·m)")
    q_rate: float = _f(0.1, "process noise density on θ̈", "rad²/s³", gt=0.0)
    q_disturbance: float = _f(1.0, "process noise density on the lean disturbance's rate", "rad²/s⁵", gt=0.0)
    r_tilt: float = _f(1e-3, "tilt measurement variance", "rad²", gt=0.0)
    torque_max: float = _f(49.0, "largest |Cθ| the drive delivers, the model's input bound (both drivers at their "
                                 "30 A limit, 2 × 24.5 N·m: the nominal drive, an assumption as the simulator's)",
                           "N·m", gt=0.0)


@dataclass(frozen=True)
class SupervisorConfig:
    """The safety supervisor's thresholds (:mod:`htv_ctrl.supervisor`; docs/supervisor.md
    gives each default's reason).  Angles in rad, speeds in m/s, times in s."""

    arm_pitch: float = _f(math.radians(3.0), "|θ̂| below which the vehicle counts as upright for arming (3°)", "rad",
                          gt=0.0, max=0.5)
    arm_rate: float = _f(math.radians(5.0), "|ω̂| below which it counts as still (5°/s)", "rad/s", gt=0.0)
    arm_s: float = _f(0.5, "upright and still this long before the motors engage", "s", min=0.0, max=10.0)
    fall_pitch: float = _f(math.radians(15.0), "|θ̂| beyond which the vehicle is falling: motors off unless the "
                                               "pitch rate heads back upright (15°: inside the simulated footplate's "
                                               "ground contact at 20°, beyond any ridden pitch)", "rad",
                           gt=0.0, max=1.5)
    fall_pitch_certain: float = _f(math.radians(18.0), "|θ̂| beyond which the vehicle has fallen whatever its pitch "
                                                       "rate (0 = fall_pitch alone decides, as before)", "rad",
                                   min=0.0, max=1.5, legacy=0.0)
    fall_rate: float = _f(math.radians(70.0), "a gyro rate this high (or over its range) heading away from "
                                              "upright, with |θ̂| beyond fall_rate_pitch, is a fall: a pitch rate "
                                              "no rider makes, seen before the estimate, which lags a violent "
                                              "fall (0 = off)", "rad/s", min=0.0, legacy=0.0)
    fall_rate_pitch: float = _f(math.radians(8.0), "|θ̂| beyond which fall_rate counts", "rad", min=0.0, max=1.5)
    fall_cycles: int = _f(2, "cycles in a row beyond the fall rule before the motors go off (one outlier "
                             "sample is no fall; 2 = off in the second cycle)", "cycles", min=1, max=10, legacy=1)
    stream_lost_periods: int = _f(10, "sample periods without a sample (or this late) that count as a lost "
                                      "stream; shorter gaps are bridged on the estimator's prediction "
                                      "(filter.bridge_max_periods); 10 = the device's 50 ms command watchdog",
                                  "periods", min=1, max=1000)
    sensor_fault_s: float = _f(0.05, "a sensor flagged implausible this long without a break has failed", "s",
                               min=0.0, max=5.0)
    gyro_stuck_s: float = _f(0.3, "gyro reading exactly unchanged this long while riding: frozen, failed (0 = off)",
                             "s", min=0.0, max=10.0)
    nis_threshold: float = _f(1.0, "Kalman NIS (averaged over nis_filter_s) above which gyro and tilt sensor "
                                   "disagree", "", gt=0.0)
    nis_rate_max: float = _f(math.radians(20.0), "the NIS test counts only while |ω̂| is below this (20°/s): in fast "
                                                 "pitch motion the tilt accelerometer reads the motion", "rad/s", gt=0.0)
    nis_s: float = _f(0.15, "NIS above the threshold this long without a break: the gyro is distrusted", "s",
                      min=0.0, max=10.0)
    nis_filter_s: float = _f(0.25, "time constant of the NIS average the test compares (0 = each sample's NIS, "
                                  "as before): a rider's pitch swings give single high samples, a gyro bias a "
                                  "lasting rise", "s", min=0.0, max=10.0, legacy=0.0)
    tilt_stuck_s: float = _f(0.3, "tilt reading exactly unchanged this long while the estimate shows "
                                  "tilt_stuck_motion of pitch motion: frozen, failed (0 = off)", "s", min=0.0,
                             max=10.0, legacy=0.0)
    tilt_stuck_motion: float = _f(math.radians(0.5), "pitch motion (∫|ω̂| dt) while the tilt reading does not "
                                                     "change, for a frozen tilt sensor (0.5°: the tilt ADC resolves "
                                                     "0.14° and healthy rides repeat a reading for at most 70 ms "
                                                     "and 0.17° of motion)", "rad", gt=0.0)
    disagreement_masks_gyro: bool = _f(False, "on a gyro/tilt disagreement balance on the tilt sensor alone (True, "
                                              "as before: stops a biased gyro in 4-6 s for 60-85 kg riders, but the "
                                              "tilt-only observer's nominal model drops a 130 kg rider) or stop on "
                                              "both (False: no fall; a 0.1 rad/s gyro bias then stops in 11-12 s)",
                                       "", legacy=True)
    gyro_outliers_per_s: float = _f(5.0, "gyro spikes held by the estimator (filter.gyro_accel_max) at this rate, "
                                         "averaged over 1 s, are a fault: logged, speed limited, riding on (0 = off)",
                                    "1/s", min=0.0, legacy=0.0)
    steer_error_max: float = _f(math.radians(2.0), "a yaw error |δ| held beyond this while steering means the "
                                                   "drive does not follow (a weak motor, a slipping wheel): a "
                                                   "fault logged, riding on — a speed limit or a stop drops a "
                                                   "rider on a weak motor (healthy 45-130 kg rides stay "
                                                   "within 0.4°; a left motor at 30 % passes 3° within 1.3 s; "
                                                   "0 = off)", "rad", min=0.0, max=1.0, legacy=0.0)
    steer_error_s: float = _f(0.25, "how long the yaw error must stay beyond steer_error_max", "s", gt=0.0,
                              max=10.0)
    battery_sensor_check: bool = _f(True, "a battery reading that was valid and is lost for sensor_fault_s raises "
                                          "a fault: low battery can no longer be seen, so the speed is limited",
                                    "", legacy=False)
    device_status_check: bool = _f(True, "answer the microcontroller's status bits (watchdog, brownout, ADC "
                                         "overrun, arming, its own fallback) and log each change as an event",
                                   "", legacy=False)
    speed_max: float = _f(3.0, "speed limit in normal riding", "m/s", gt=0.0)
    limited_speed_max: float = _f(1.0, "speed limit on low battery or without steering", "m/s", gt=0.0)
    degraded_speed_max: float = _f(1.0, "speed limit on one pitch sensor, before the shutdown", "m/s", gt=0.0)
    warning_s: float = _f(1.0, "time in DEGRADED (warning given, speed limited) before the safety shutdown", "s",
                          min=0.0)
    shutdown_decel: float = _f(0.5, "rate at which the shutdown ramps the speed limit to zero", "m/s²", gt=0.0)
    shutdown_s: float = _f(10.0, "from the fault to standstill: longer raises an error event", "s", gt=0.0)
    stop_speed: float = _f(0.1, "|speed| below which the vehicle counts as stopped", "m/s", gt=0.0)
    speed_source: str = _f("encoders", "the speed estimate v̂ of pushback and the stop test: \"encoders\" (the wheel "
                                       "encoders' spin over ground, R·((ω_rel,L + ω_rel,R)/2 + ω̂P), where valid; the "
                                       "commands otherwise) or \"commands\" (R·(ω_L + ω_R)/2 of (34)/(35) always, as "
                                       "before: it reads ~1 m/s high while the drive holds torque on a slope)", "",
                           legacy="commands", choices=("encoders", "commands"))
    encoder_frozen_speed: float = _f(0.5, "|v̂| from the commands above which an encoder counter that does not "
                                          "change for encoder_frozen_s is frozen (a disconnected input): ENCODER "
                                          "fault, back to the command estimate, riding on", "m/s", gt=0.0)
    encoder_frozen_s: float = _f(0.5, "how long an encoder counter must stay unchanged while the commands say the "
                                      "wheels move", "s", gt=0.0, max=10.0)
    stop_pitch: float = _f(math.radians(10.0), "|θ̂| below which a stopped vehicle counts as upright (10°)", "rad",
                           gt=0.0, max=0.5)
    stop_hold_s: float = _f(0.5, "stopped and upright this long before the shutdown disarms", "s", min=0.0)
    pushback_gain: float = _f(0.05, "pitch setpoint per m/s of speed above the limit", "rad·s/m", min=0.0)
    pushback_integral_gain: float = _f(0.04, "pitch setpoint per m of integrated speed excess", "rad/m", min=0.0)
    pushback_leak_s: float = _f(1.0, "time constant at which the integral decays within the limit", "s", gt=0.0)
    pushback_max: float = _f(math.radians(10.0), "largest |pitch setpoint| (10°)", "rad", min=0.0, max=0.35)
    pushback_rate: float = _f(math.radians(10.0), "largest rate of change of the pitch setpoint (10°/s)", "rad/s",
                              gt=0.0)
    battery_low_v: float = _f(23.8, "filtered battery voltage below which the speed is limited", "V", min=0.0)
    battery_shutdown_v: float = _f(23.4, "filtered battery voltage below which the vehicle shuts down", "V", min=0.0)
    battery_filter_s: float = _f(2.0, "time constant of the battery voltage's low-pass (rides out load sag)", "s",
                                 gt=0.0)

    def check(self, path: str) -> None:
        if not self.battery_shutdown_v < self.battery_low_v:
            raise ConfigError(f"{path}.battery_shutdown_v must be below {path}.battery_low_v, got "
                              f"{self.battery_shutdown_v} and {self.battery_low_v}")
        if not self.arm_pitch < self.fall_pitch:
            raise ConfigError(f"{path}.arm_pitch must be below {path}.fall_pitch, got {self.arm_pitch} and "
                              f"{self.fall_pitch}")
        slowest = self.warning_s + self.speed_max / self.shutdown_decel + self.stop_hold_s
        if slowest > self.shutdown_s:
            raise ConfigError(f"{path}.shutdown_s {self.shutdown_s} s is shorter than warning_s + speed_max/"
                              f"shutdown_decel + stop_hold_s = {slowest:g} s")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller cycle needs, and nothing it could read elsewhere."""

    rate_hz: float = _f(200.0, "control loop rate", "Hz", min=50.0, max=1000.0)
    regulator: str = _f("adaptive", "adaptive (§3) or state_feedback (baseline)", "",
                        choices=("adaptive", "state_feedback"))
    pitch: RegulatorConfig = field(default_factory=RegulatorConfig)
    yaw: RegulatorConfig = field(default_factory=_yaw_defaults)
    filter: FilterConfig = field(default_factory=FilterConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    tilt_observer: TiltObserverConfig = field(default_factory=TiltObserverConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    def __post_init__(self) -> None:
        configio.validate(self)

    def check(self, path: str) -> None:
        nyquist = self.rate_hz / 2.0
        for key in ("theta_cutoff_hz", "omega_cutoff_hz", "delta_dot_cutoff_hz"):
            if getattr(self.filter, key) >= nyquist:
                raise ConfigError(f"filter.{key} must be below the Nyquist frequency {nyquist:g} Hz "
                                  f"(rate_hz/2), got {getattr(self.filter, key)}")

    @property
    def period_s(self) -> float:
        """Sample period T [s]."""
        return 1.0 / self.rate_hz

    def with_settings(self, assignments: list[str]) -> "ControllerConfig":
        """A copy with ``--set KEY=VALUE`` assignments applied, each validated (a key
        given twice is an error)."""
        return configio.set_all(self, assignments)

    def to_toml(self) -> str:
        """The TOML text of this configuration."""
        return configio.dumps_toml(self)

    @classmethod
    def from_toml(cls, text: str, source: str = "config") -> "ControllerConfig":
        """Parse TOML text (unknown keys and bad values are errors naming the key)."""
        return configio.loads_toml(cls, text, source)

    @classmethod
    def load(cls, path) -> "ControllerConfig":
        """Read a TOML file."""
        return configio.load_toml(cls, path)

    @classmethod
    def from_dict(cls, data: dict, legacy: bool = False) -> "ControllerConfig":
        """From the plain-dict form (as written into ride logs; ``legacy=True`` for one
        read back from a log: keys added since take their legacy values, see
        :mod:`htv_ctrl.configio`)."""
        return configio.from_dict(cls, data, legacy=legacy)

    def to_dict(self) -> dict:
        """The plain-dict form."""
        return configio.to_dict(self)
