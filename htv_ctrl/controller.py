"""The controller cycle: the paper's Steps 1–6 as one pure, deterministic function.

:class:`Controller` is built once from a :class:`~htv_ctrl.config.ControllerConfig` and
never changes; everything that changes lives in a :class:`ControllerState` value that
each step takes and returns.  No I/O, no clock, no randomness: the same measurements
from the same state give bit-identical outputs, which is what makes replay exact.

One cycle (§4.3):

1. measurements (converted by the device adapters) → filter → θ̂P, ω̂P; δ, δ̇;
2. Cθ (6)/(30) and Cδ (17)/(32);
3. decoupling (2) → C_L, C_R → wheel speed commands (34)/(35);
4. a signed duty per H-bridge, limited to ±duty_max          — :meth:`Controller.output`
5. gain adaptation (31)/(33), after the output is written    — :meth:`Controller.advance`
6. wait for the next sample (the caller's loop).

Beyond the paper, for the safety supervisor (:mod:`htv_ctrl.supervisor`): a pitch
setpoint ``theta_ref`` (the pitch regulator (6)/(30) acts on θ − θ_ref — "pushback"),
a ``steer`` switch (False: Cδ = 0), :class:`TiltObserver` (θP, ωP from the tilt sensor
and the torque when the gyro is lost), and ``advance(engaged=False)`` for cycles whose
output did not reach the motors.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from htv_ctrl.adaptive import AdaptiveRegulator, RegulatorState, model_matching_gains
from htv_ctrl.baseline import StateFeedback
from htv_ctrl.config import ControllerConfig, RegulatorConfig, TiltObserverConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.estimator import FirstOrderEstimator, KalmanEstimator
from htv_ctrl.filters import DerivativeFilter, DerivativeState, TiltGyroKalman
from htv_ctrl.model import G as GRAVITY
from htv_ctrl.model import PlantChannel

_NAN = math.nan


class Measurements(NamedTuple):
    """One cycle's converted sensor values (from the device adapters).

    ``theta_tilt`` tilt sensor pitch [rad] (+ forward); ``omega_gyro`` gyro pitch rate
    [rad/s]; ``delta`` handlebar yaw error [rad] (actual minus intended heading, the δ
    that (17) drives to zero); ``battery_v`` [V] (NaN when not measured); the ``*_ok``
    flags are False when the adapter flagged the value implausible; ``gyro_overrange``
    True when the gyro reads beyond its rated range or at its output limit (flagged,
    but not a disconnect: the true rate is at least the reading — a fall cue);
    ``wheel_left``, ``wheel_right`` each wheel's spin relative to the chassis from its
    encoder [rad/s] (+ forward; NaN when there is no valid reading: no encoders, the
    first sample, a flagged one) and ``wheel_ok`` False when an encoder reading was
    flagged implausible (a jump; the supervisor's ENCODER test)."""

    theta_tilt: float
    omega_gyro: float
    delta: float
    battery_v: float = math.nan
    tilt_ok: bool = True
    gyro_ok: bool = True
    pot_ok: bool = True
    gyro_overrange: bool = False
    wheel_left: float = math.nan
    wheel_right: float = math.nan
    wheel_ok: bool = True


class TiltObserverState(NamedTuple):
    """:class:`TiltObserver`'s estimate after a sample: pitch ``theta`` [rad], pitch rate
    ``omega`` [rad/s], the lean disturbance ``disturbance`` [rad/s²], and the torque
    Cθ [N·m] applied until the next sample (the prediction's input)."""

    theta: float
    omega: float
    disturbance: float
    torque: float


class TiltObserver:
    """θP and ωP from the tilt sensor and the commanded torque alone: the fallback for a
    lost gyro (beyond the paper).

    Without the gyro the Kalman filter's tilt-only mode takes the tilt reading as θ̂, and
    the reading holds the axle's acceleration: compensated with the commanded one it
    closes an algebraic loop of gain ≈ 8 (the estimate runs away in three cycles, the
    vehicle falls), uncompensated it cuts the pitch loop's gain below what balances.
    This observer instead models what the accelerometer reads.  The pitch channel (5)
    with the rider's lean λ as an unknown, slowly varying disturbance d = A43·λ::

        θ̈ = A43·θ + B4·Cθ + d,      ḋ = w_d

    The sensor at height h on the chassis axis reads sin θ − (v̇ + h·θ̈)/g (docs/
    simulator.md), with the axle row of (1), v̇ = A23·(θ + λ) + B2·Cθ, so linearised::

        z = (1 − (A23 + h·A43)/g)·θ − (A23/A43 + h)/g·d − (B2 + h·B4)/g·Cθ

    F, G are the exact zero-order-hold discretisation (scipy), Q = diag(0, q_rate·T,
    q_disturbance·T), and the gain is the steady-state Kalman gain of the discrete
    Riccati equation, computed once: a cycle is a dozen multiplications.  It runs every
    cycle beside the main filter, so it has converged when the gyro is lost."""

    __slots__ = ("f", "g", "h_theta", "h_dist", "h_torque", "gain", "a_pos", "torque_max")

    def __init__(self, cfg: TiltObserverConfig, a_pos: float, b: float, rate_hz: float) -> None:
        period = 1.0 / rate_hz
        a = np.array([[0.0, 1.0, 0.0], [a_pos, 0.0, 1.0], [0.0, 0.0, 0.0]])
        augmented = np.zeros((4, 4))
        augmented[:3, :3] = a * period
        augmented[1, 3] = b * period
        zoh = scipy.linalg.expm(augmented)
        f, g = zoh[:3, :3], zoh[:3, 3]
        h = np.array([1.0 - (cfg.axle_a_pos + cfg.tilt_height * a_pos) / GRAVITY, 0.0,
                      -(cfg.axle_a_pos / a_pos + cfg.tilt_height) / GRAVITY])
        q = np.diag([0.0, cfg.q_rate * period, cfg.q_disturbance * period])
        try:
            p = scipy.linalg.solve_discrete_are(f.T, h[:, None], q, np.array([[cfg.r_tilt]]))
        except (np.linalg.LinAlgError, ValueError) as err:
            raise ConfigError(f"tilt_observer: no steady-state gain for this pitch model: {err}") from None
        gain = p @ h / (h @ p @ h + cfg.r_tilt)
        if not np.all(np.isfinite(gain)):
            raise ConfigError("tilt_observer: no steady-state gain for this pitch model")
        self.f = tuple(float(v) for v in f.ravel())
        self.g = tuple(float(v) for v in g)
        self.h_theta, self.h_dist = float(h[0]), float(h[2])
        self.h_torque = -(cfg.axle_b + cfg.tilt_height * b) / GRAVITY
        self.gain = tuple(float(v) for v in gain)
        self.a_pos = a_pos
        self.torque_max = cfg.torque_max

    def initial_state(self, theta0: float = 0.0) -> TiltObserverState:
        """At rest at pitch ``theta0`` [rad] (so d = −A43·θ0), no torque."""
        return TiltObserverState(theta0, 0.0, -self.a_pos * theta0, 0.0)

    def estimate(self, state: TiltObserverState, theta_tilt: float, tilt_ok: bool) -> tuple[float, float, float]:
        """(θ [rad], ω [rad/s], d [rad/s²]) after this cycle's tilt reading [rad]
        (prediction only when the tilt is flagged); the caller adds this cycle's torque
        to make the next :class:`TiltObserverState`.  The torque input is bounded by
        ``torque_max``: beyond it the drive does not deliver what was asked."""
        f, g = self.f, self.g
        u = max(-self.torque_max, min(self.torque_max, state.torque))
        th, om, d = state.theta, state.omega, state.disturbance
        th, om, d = (f[0] * th + f[1] * om + f[2] * d + g[0] * u,
                     f[3] * th + f[4] * om + f[5] * d + g[1] * u,
                     f[6] * th + f[7] * om + f[8] * d + g[2] * u)
        if tilt_ok:
            nu = theta_tilt - (self.h_theta * th + self.h_dist * d + self.h_torque * u)
            k = self.gain
            th, om, d = th + k[0] * nu, om + k[1] * nu, d + k[2] * nu
        return th, om, d


class ControllerState(NamedTuple):
    """Everything the cycle carries forward: filter states, both regulators' gains and
    previous samples, the wheel speed commands of (34)/(35) [rad/s], the axle
    acceleration they command [m/s²] (for the tilt sensor's compensation), the
    gyro-lost observer's state, the last gyro rate the estimator used [rad/s] (NaN:
    none), the consecutive periods bridged on it (``bridged``) and the last gyro
    reading as read [rad/s] (``gyro_raw``: two outliers in a row that agree are a real
    change, two that do not are spikes)."""

    estimator: Any   # FirstOrderState or TiltGyroState, by the filter kind
    delta_rate: DerivativeState
    pitch: RegulatorState
    yaw: RegulatorState
    omega_left: float
    omega_right: float
    accel: float
    cycle: int
    observer: TiltObserverState
    gyro_used: float = math.nan
    bridged: int = 0
    gyro_raw: float = math.nan


class CycleOutput(NamedTuple):
    """What Steps 1–4 computed: estimates, switching functions, torques [N·m], wheel
    speed commands [rad/s] and duties in [−1, 1]; plus the filter states to carry on.
    ``theta`` and ``omega`` are the main filter's, or the tilt observer's when the gyro
    is flagged; ``theta_ref`` [rad] the pitch setpoint regulated to; ``steering`` False
    when Cδ was held at 0.  A cycle without any valid pitch sensor has NaN estimates,
    zero duties and ``finite`` False.  ``gyro_used`` [rad/s] and ``bridged`` go on to
    :class:`ControllerState`."""

    theta: float
    omega: float
    gyro_bias: float
    nis: float
    delta: float
    delta_dot: float
    s_pitch: float
    s_yaw: float
    c_theta: float
    c_delta: float
    c_left: float
    c_right: float
    omega_left: float
    omega_right: float
    duty_left: float
    duty_right: float
    accel: float
    finite: bool
    estimator: Any   # FirstOrderState or TiltGyroState, by the filter kind
    delta_rate: DerivativeState
    theta_ref: float
    steering: bool
    observer: TiltObserverState
    gyro_used: float = math.nan
    bridged: int = 0
    gyro_raw: float = math.nan


def build_regulator(channel: str, cfg: RegulatorConfig, config: ControllerConfig) -> AdaptiveRegulator:
    """The regulator of one channel: adaptive (§3), or the state-feedback baseline as
    the same law with fixed gains (no adaptation, no robust term)."""
    plant = PlantChannel(cfg.a_pos, cfg.a_vel, cfg.b)
    kp0, kd0 = model_matching_gains(plant, cfg.omega_n, cfg.xi)
    if config.regulator == "state_feedback":
        design = getattr(config.baseline, channel)
        fb = StateFeedback.design(design, cfg.a_pos, cfg.a_vel, cfg.b)
        return AdaptiveRegulator(channel, plant, cfg.omega_n, cfg.xi, 0.0, 0.0, fb.k_pos, fb.k_vel,
                                 robust="off")
    return AdaptiveRegulator(
        channel, plant, cfg.omega_n, cfg.xi, cfg.gamma, cfg.gamma_robust,
        kp0 if cfg.kp_init == "matched" else float(cfg.kp_init),
        kd0 if cfg.kd_init == "matched" else float(cfg.kd_init),
        k_robust_init=cfg.k_robust_init, robust=cfg.robust, tanh_a=cfg.tanh_a, tanh_b=cfg.tanh_b,
        tanh_cap=cfg.tanh_cap, projection_ratio=cfg.projection_ratio, k_robust_max=cfg.k_robust_max,
        leakage=cfg.leakage, dead_zone=cfg.dead_zone)


class Controller:
    """The controller of one vehicle, built once from its configuration."""

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        self.period_s = config.period_s
        f = config.filter
        self.estimator: FirstOrderEstimator | KalmanEstimator
        if f.kind == "kalman":
            self.estimator = KalmanEstimator(TiltGyroKalman(config.rate_hz, f.q_theta, f.q_bias, f.r_tilt,
                                                            gate=f.tilt_gate,
                                                            gate_max_periods=math.ceil(f.tilt_gate_max_s * config.rate_hz)))
        else:
            self.estimator = FirstOrderEstimator(f.theta_cutoff_hz, f.omega_cutoff_hz, config.rate_hz)
        self.delta_rate = DerivativeFilter(f.delta_dot_cutoff_hz or None, config.rate_hz)
        self.observer = TiltObserver(config.tilt_observer, config.pitch.a_pos, config.pitch.b, config.rate_hz)
        self.pitch = build_regulator("pitch", config.pitch, config)
        self.yaw = build_regulator("yaw", config.yaw, config)
        self._pitch_difference = config.pitch.derivative == "difference"
        self._yaw_difference = config.yaw.derivative == "difference"
        d = config.drive
        self._no_load_speed = d.no_load_speed
        self._stall_torque = d.stall_torque
        self._battery_nominal_v = d.nominal_voltage if d.battery_compensation else 0.0
        self._dt_over_2jl = self.period_s / (2.0 * d.inertia_left)
        self._dt_over_2jr = self.period_s / (2.0 * d.inertia_right)
        self._omega_max = config.limits.wheel_speed_max
        self._accel_compensation = f.accel_compensation
        self._accel_max = f.accel_compensation_max or math.inf
        self._gyro_step_max = f.gyro_accel_max * self.period_s or math.inf
        self._bridge_max = f.bridge_max_periods
        self._wheel_radius = d.wheel_radius
        self._duty_max = config.limits.duty_max

    def initial_state(self, meas: Measurements | None = None) -> ControllerState:
        """State before the first cycle: filters at rest at the first measurement."""
        theta0 = meas.theta_tilt if meas is not None and meas.tilt_ok else 0.0
        delta0 = meas.delta if meas is not None and meas.pot_ok else 0.0
        return ControllerState(self.estimator.initial_state(theta0), self.delta_rate.initial_state(delta0),
                               self.pitch.initial_state(theta0), self.yaw.initial_state(delta0), 0.0, 0.0, 0.0, 0,
                               self.observer.initial_state(theta0))

    def _duty(self, omega_cmd: float, torque: float, battery_v: float) -> float:
        """Wheel speed command [rad/s] and wheel torque [N·m] → signed duty: ω/ω_nl +
        C/C_stall (the DC motor equation, see DriveConfig), scaled by V_nom/V_batt when
        battery compensation is on and the battery is measured, limited to ±duty_max."""
        stall = self._stall_torque
        duty = omega_cmd / self._no_load_speed + (torque / stall if stall else 0.0)
        if self._battery_nominal_v and battery_v > 0.0:
            duty *= self._battery_nominal_v / battery_v
        return max(-self._duty_max, min(self._duty_max, duty))

    def output(self, state: ControllerState, meas: Measurements, theta_ref: float = 0.0,
               steer: bool = True, periods_missed: int = 0) -> CycleOutput:
        """Steps 1–4: from this cycle's measurements to the duties (pure).  The pitch
        regulator acts on θ − ``theta_ref`` [rad]; Cδ is 0 unless ``steer`` and the pot
        is valid.  With the gyro flagged, θ and ω come from :class:`TiltObserver`.

        Bridging (beyond the paper; ``filter.bridge_max_periods``): a gyro sample more
        than ``gyro_accel_max``·T from the last one used is a spike and the last rate is used
        instead — unless it agrees with the outlier before it (two in a row that agree are a
        real change: a push or a fall must not lag); a cycle with both pitch sensors
        flagged predicts on the last rate; and
        ``periods_missed`` sample periods without a sample before this one are predicted
        through on it, one estimator step each with no tilt update — each for at most
        ``bridge_max_periods`` in a row, after which a lost estimate is lost."""
        T = self.period_s
        tilt_ok, gyro_ok = meas.tilt_ok, meas.gyro_ok
        omega_gyro, held, bridged = meas.omega_gyro, state.gyro_used, 0
        can_bridge = held == held and state.bridged < self._bridge_max
        if (gyro_ok and can_bridge and abs(omega_gyro - held) > self._gyro_step_max
                and not (state.bridged and abs(omega_gyro - state.gyro_raw) <= self._gyro_step_max)):
            omega_gyro, bridged = held, state.bridged + 1   # a spike: hold the last rate
        elif not (tilt_ok or gyro_ok):
            if not can_bridge:
                return self._estimate_lost(state, theta_ref)
            omega_gyro, gyro_ok, bridged = held, True, state.bridged + 1   # predict on the last rate
        estimator_state = state.estimator
        if 0 < periods_missed <= self._bridge_max and held == held:
            for _ in range(periods_missed):                        # a short gap: predict through it
                estimator_state, _ = self.estimator.step(estimator_state, _NAN, held, False, True)
        theta_tilt = meas.theta_tilt
        if self._accel_compensation and tilt_ok and math.isfinite(theta_tilt):
            # the accelerometer reads sin θ − v̇/g: add back the commanded v̇, bounded by
            # what the vehicle can do (a non-finite reading goes on to make the cycle non-finite)
            compensated = max(-self._accel_max, min(self._accel_max, state.accel))
            theta_tilt = math.asin(max(-1.0, min(1.0, math.sin(theta_tilt) + compensated / GRAVITY)))
        est_state, est = self.estimator.step(estimator_state, theta_tilt, omega_gyro, tilt_ok, gyro_ok)
        obs_theta, obs_omega, obs_dist = self.observer.estimate(state.observer, meas.theta_tilt, tilt_ok)
        theta, omega = (est.theta, est.omega) if gyro_ok else (obs_theta, obs_omega)
        x = theta - theta_ref
        omega = (x - state.pitch.x_prev) / T if self._pitch_difference and state.cycle else omega
        delta = meas.delta if meas.pot_ok else 0.0
        rate_state, delta_dot = self.delta_rate.step(state.delta_rate, delta)
        if self._yaw_difference:
            delta_dot = (delta - state.yaw.x_prev) / T if state.cycle else 0.0
        steering = steer and meas.pot_ok
        s_pitch = self.pitch.switching(x, omega)
        s_yaw = self.yaw.switching(delta, delta_dot)
        c_theta = self.pitch.control(state.pitch, x, omega, s_pitch)                      # (6), digitally (30)
        c_delta = self.yaw.control(state.yaw, delta, delta_dot, s_yaw) if steering else 0.0   # (17), (32)
        c_left = 0.5 * c_theta + 0.5 * c_delta                    # decoupling (2)
        c_right = 0.5 * c_theta - 0.5 * c_delta
        finite = math.isfinite(c_left) and math.isfinite(c_right)
        if finite:
            wl = state.omega_left + self._dt_over_2jl * (c_theta + c_delta)   # (34)
            wr = state.omega_right + self._dt_over_2jr * (c_theta - c_delta)  # (35)
            wl = max(-self._omega_max, min(self._omega_max, wl))
            wr = max(-self._omega_max, min(self._omega_max, wr))
            duty_l, duty_r = self._duty(wl, c_left, meas.battery_v), self._duty(wr, c_right, meas.battery_v)
            accel = self._wheel_radius * 0.5 * (wl - state.omega_left + wr - state.omega_right) / T
            observer = TiltObserverState(obs_theta, obs_omega, obs_dist, c_theta)
        else:
            wl, wr, duty_l, duty_r, accel = state.omega_left, state.omega_right, 0.0, 0.0, 0.0
            observer = TiltObserverState(obs_theta, obs_omega, obs_dist, 0.0)
        return CycleOutput(theta, omega, est.bias, est.nis, delta, delta_dot,
                           s_pitch, s_yaw,
                           c_theta, c_delta, c_left, c_right, wl, wr, duty_l, duty_r, accel, finite,
                           est_state, rate_state, theta_ref, steering, observer,
                           omega_gyro if gyro_ok else _NAN, bridged, meas.omega_gyro)

    def _estimate_lost(self, state: ControllerState, theta_ref: float) -> CycleOutput:
        """A cycle with neither pitch sensor valid: no estimate (NaN), zero duties,
        ``finite`` False; the filters' states are carried unchanged."""
        return CycleOutput(_NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN,
                           state.omega_left, state.omega_right, 0.0, 0.0, 0.0, False,
                           state.estimator, state.delta_rate, theta_ref, False,
                           TiltObserverState(state.observer.theta, state.observer.omega,
                                             state.observer.disturbance, 0.0))

    def advance(self, state: ControllerState, out: CycleOutput, engaged: bool = True) -> ControllerState:
        """Step 5: adapt both regulators (33) from this cycle's X(k) and carry the filter
        states and speed commands on (pure).  A non-finite cycle adapts nothing; the yaw
        regulator adapts only while it steered.  ``engaged`` False (the output did not
        reach the motors: disarmed, braked) adapts nothing either, records X(k), and puts
        the wheel speed commands and the observer's torque at rest."""
        T = self.period_s
        x = out.theta - out.theta_ref
        if not out.finite:
            pitch, yaw = state.pitch, state.yaw
        elif engaged:
            pitch = self.pitch.adapt(state.pitch, x, out.omega, T)
            yaw = self.yaw.adapt(state.yaw, out.delta, out.delta_dot, T) if out.steering else state.yaw
        else:
            p, y = state.pitch, state.yaw
            pitch = RegulatorState(p.kp_hat, p.kd_hat, p.k_robust, x, out.omega, p.t)
            yaw = RegulatorState(y.kp_hat, y.kd_hat, y.k_robust, out.delta, out.delta_dot, y.t)
        if engaged:
            return ControllerState(out.estimator, out.delta_rate, pitch, yaw, out.omega_left, out.omega_right,
                                   out.accel, state.cycle + 1, out.observer, out.gyro_used, out.bridged,
                                   out.gyro_raw)
        o = out.observer
        return ControllerState(out.estimator, out.delta_rate, pitch, yaw, 0.0, 0.0, 0.0, state.cycle + 1,
                               TiltObserverState(o.theta, o.omega, o.disturbance, 0.0), out.gyro_used, out.bridged,
                               out.gyro_raw)

    def step(self, state: ControllerState, meas: Measurements, theta_ref: float = 0.0,
             steer: bool = True) -> tuple[ControllerState, CycleOutput]:
        """Steps 1–5 of one cycle."""
        out = self.output(state, meas, theta_ref, steer)
        return self.advance(state, out), out
