"""Signal filters of the control cycle: first-order low-pass, derivative, tilt/gyro Kalman.

Each filter is an immutable description built once from its parameters (a frozen
dataclass whose ``__post_init__`` precomputes the coefficients); its state is a separate
small frozen value passed in and returned by the pure method ``step(state, ...)``, which
returns ``(new_state, output)``.  No I/O, no clock, no randomness: the same inputs give
bit-identical outputs.  The steps use plain ``+ - * /`` only, so every state field (and
input) may also be a numpy array holding one value per candidate parameter set.

Units: signals in SI (rad, rad/s); frequencies in Hz; ``rate_hz`` is the sampling rate
1/T of the loop.  Equations and recommended values: ``docs/filters.md``.

Numeric fields carry ``metadata`` with ``min`` (or ``gt``, exclusive), ``max``, ``unit``
and ``doc`` for the configuration loader (:mod:`htv_ctrl.configio`); ``__post_init__``
enforces what the mathematics needs and raises :class:`~htv_ctrl.errors.ConfigError`
naming the parameter otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from htv_ctrl.configio import bounds as _meta
from htv_ctrl.configio import is_finite_number as _finite
from htv_ctrl.errors import ConfigError, DeviceFault

DEFAULT_RATE_HZ = 200.0
"""Recommended control-loop rate [Hz] (the paper leaves T open; see paper-notes.md)."""

DEFAULT_THETA_CUTOFF_HZ = 20.0
"""Recommended low-pass cut-off on the tilt-sensor pitch angle θP [Hz] (docs/filters.md)."""

DEFAULT_OMEGA_CUTOFF_HZ = 20.0
"""Recommended low-pass cut-off on the gyro pitch rate ωP [Hz] (docs/filters.md)."""

DEFAULT_DELTA_DOT_CUTOFF_HZ = 10.0
"""Recommended low-pass cut-off after the backward difference of the handle-bar angle δ [Hz]."""

_NAN = float("nan")




def _require(ok: bool, owner: str, name: str, value: object, why: str) -> None:
    """Raise a one-line :class:`ConfigError` naming ``owner.name`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{owner}.{name} = {value!r}: {why}")


def _check_rate(owner: str, rate_hz: float) -> None:
    """Validate a sampling rate [Hz]: finite and > 0."""
    _require(_finite(rate_hz) and rate_hz > 0.0, owner, "rate_hz", rate_hz,
             "the sampling rate must be a finite number > 0 Hz")


# --------------------------------------------------------------------------------------
# First-order low-pass
# --------------------------------------------------------------------------------------


class LowPassState(NamedTuple):
    """State of :class:`FirstOrderLowPass`: previous input ``x_prev`` and output ``y_prev``
    (units of the filtered signal)."""

    x_prev: float
    y_prev: float


@dataclass(frozen=True, slots=True)
class FirstOrderLowPass:
    """First-order low-pass H(s) = ωc/(s + ωc), the paper's filters on θP and ωP (§4.1.2).

    Discretised by the bilinear (Tustin) transform pre-warped at the cut-off, so the
    −3 dB point of the discrete filter is exactly ``cutoff_hz``::

        K  = tan(π·fc/fs)
        y(k) = b0·(x(k) + x(k−1)) − a1·y(k−1),   b0 = K/(1 + K),  a1 = (K − 1)/(K + 1)

    DC gain is exactly 1.  For fc > fs/4 the pole −a1 is negative and the step response
    alternates; keep fc ≤ fs/4 for a monotone response.
    """

    cutoff_hz: float = field(metadata=_meta(
        0.0, 1e4, "Hz", "cut-off (−3 dB) frequency; must be below rate_hz/2", exclusive=True))
    rate_hz: float = field(default=DEFAULT_RATE_HZ, metadata=_meta(
        1.0, 1e5, "Hz", "sampling rate 1/T of the loop"))
    b0: float = field(init=False, repr=False)
    a1: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_rate(owner, self.rate_hz)
        nyquist = 0.5 * self.rate_hz
        _require(_finite(self.cutoff_hz) and 0.0 < self.cutoff_hz < nyquist, owner,
                 "cutoff_hz", self.cutoff_hz,
                 f"the cut-off must be > 0 and below the Nyquist frequency {nyquist:g} Hz")
        k = math.tan(math.pi * self.cutoff_hz / self.rate_hz)
        object.__setattr__(self, "b0", k / (1.0 + k))
        object.__setattr__(self, "a1", (k - 1.0) / (k + 1.0))

    def initial_state(self, x0: float = 0.0) -> LowPassState:
        """The filter at rest at ``x0``: input and output both ``x0`` for all past time."""
        return LowPassState(x0, x0)

    def step(self, state: LowPassState, x: float) -> tuple[LowPassState, float]:
        """One sample: returns ``(new_state, y(k))`` for input ``x(k)`` (same units)."""
        y = self.b0 * (x + state.x_prev) - self.a1 * state.y_prev
        return LowPassState(x, y), y


# --------------------------------------------------------------------------------------
# Derivative (backward difference, optionally low-passed)
# --------------------------------------------------------------------------------------


class DerivativeState(NamedTuple):
    """State of :class:`DerivativeFilter`: the previous sample ``x_prev`` and the
    low-pass state ``lowpass`` (``None`` when the derivative is unfiltered)."""

    x_prev: float
    lowpass: LowPassState | None


@dataclass(frozen=True, slots=True)
class DerivativeFilter:
    """Rate estimate from a sampled angle, e.g. δ̇ from the handle-bar potentiometer δ.

    Backward difference as in the paper's digital laws (30)/(32), optionally followed by
    :class:`FirstOrderLowPass`::

        d(k) = (x(k) − x(k−1))/T,      ẋ̂(k) = LPF(d)(k)   (or d(k) when unfiltered)

    ``cutoff_hz`` ``None`` or 0 means unfiltered.  Output units: input units per second.
    """

    cutoff_hz: float | None = field(default=DEFAULT_DELTA_DOT_CUTOFF_HZ, metadata=_meta(
        0.0, 1e4, "Hz", "low-pass cut-off after the difference; 0 or None = unfiltered"))
    rate_hz: float = field(default=DEFAULT_RATE_HZ, metadata=_meta(
        1.0, 1e5, "Hz", "sampling rate 1/T of the loop"))
    lowpass: FirstOrderLowPass | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_rate(owner, self.rate_hz)
        if self.cutoff_hz is None or self.cutoff_hz == 0.0:
            object.__setattr__(self, "lowpass", None)
            return
        try:
            lowpass = FirstOrderLowPass(self.cutoff_hz, self.rate_hz)
        except ConfigError as err:
            raise ConfigError(f"{owner}.cutoff_hz: {err}") from None
        object.__setattr__(self, "lowpass", lowpass)

    def initial_state(self, x0: float = 0.0, rate0: float = 0.0) -> DerivativeState:
        """Start with previous sample ``x0`` and the low-pass at rest at ``rate0`` [units/s]."""
        lp = None if self.lowpass is None else self.lowpass.initial_state(rate0)
        return DerivativeState(x0, lp)

    def step(self, state: DerivativeState, x: float) -> tuple[DerivativeState, float]:
        """One sample: returns ``(new_state, ẋ̂(k))`` for the sample ``x(k)``."""
        difference = (x - state.x_prev) * self.rate_hz
        if self.lowpass is None:
            return DerivativeState(x, None), difference
        lp, rate = self.lowpass.step(state.lowpass, difference)  # type: ignore[arg-type]  # set with lowpass
        return DerivativeState(x, lp), rate


# --------------------------------------------------------------------------------------
# Kalman tilt/gyro fusion
# --------------------------------------------------------------------------------------


class TiltGyroState(NamedTuple):
    """State of :class:`TiltGyroKalman`.

    ``theta`` pitch estimate θ̂ [rad]; ``bias`` gyro-bias estimate b̂ [rad/s]; ``p_tt``,
    ``p_tb``, ``p_bb`` the covariance entries P = [[p_tt, p_tb], [p_tb, p_bb]]
    [rad², rad²/s, rad²/s²] (stored once: symmetric by construction); ``tilt_rate`` the
    state of the background derivative of θ_tilt used in the tilt-only mode; ``gated`` the
    consecutive tilt samples the innovation gate has refused.
    """

    theta: float
    bias: float
    p_tt: float
    p_tb: float
    p_bb: float
    tilt_rate: DerivativeState
    gated: int = 0


class TiltGyroEstimate(NamedTuple):
    """Output of one :meth:`TiltGyroKalman.step`.

    ``theta`` θ̂ [rad]; ``omega`` ω̂ [rad/s] (ω_g − b̂, or the tilt derivative in tilt-only
    mode); ``bias`` b̂ [rad/s]; ``innovation`` ν = z − θ̂⁻ [rad]; ``innovation_var`` its
    variance S [rad²]; ``nis`` ν²/S, χ² with 1 degree of freedom when the filter is
    consistent.  The last three are NaN on a step without a tilt update.
    """

    theta: float
    omega: float
    bias: float
    innovation: float
    innovation_var: float
    nis: float


@dataclass(frozen=True, slots=True)
class TiltGyroKalman:
    """Two-state Kalman filter fusing the gyro rate (input) and the tilt sensor (measurement).

    Model, x = [θ, b] (pitch [rad], gyro bias [rad/s]), input u = ω_g [rad/s]::

        θ(k) = θ(k−1) + T·(ω_g(k) − b(k−1)) + w_θ,    b(k) = b(k−1) + w_b
        z(k) = θ_tilt(k) = θ(k) + v,                   v ~ N(0, r_tilt)

    i.e. F = [[1, −T], [0, 1]], B = [T, 0]ᵀ, H = [1, 0]; the gyro sample of the current
    cycle drives the prediction.  Q is the exact discretisation of white noise with
    spectral densities ``q_theta`` on θ̇ and ``q_bias`` on ḃ (C. F. Van Loan, "Computing
    integrals involving the matrix exponential", IEEE Trans. Automatic Control 23(3),
    1978, pp. 395–404; derivation in docs/filters.md)::

        Q = [[q_θ·T + q_b·T³/3, −q_b·T²/2], [−q_b·T²/2, q_b·T]]

    Each step predicts, then (tilt valid) updates in Joseph form on the three stored
    entries of P, so P stays symmetric and positive semi-definite.  Plain scalar
    arithmetic; equal to ``filterpy.kalman.KalmanFilter`` with the same F, B, H, Q, R, P0.

    Tilt-only mode (gyro flagged bad): the model has no input, so the filter does not
    run; θ̂ = θ_tilt, ω̂ = the filtered backward difference of θ_tilt (``tilt_rate``, a
    :class:`DerivativeFilter` that runs on every step so it has no start-up transient),
    b̂ is held, and P is reset to what the tilt sample alone says,
    [[r_tilt, 0], [0, p_bb + q_b·T]], from which the filter resumes when the gyro returns.
    """

    rate_hz: float = field(default=DEFAULT_RATE_HZ, metadata=_meta(
        1.0, 1e5, "Hz", "sampling rate 1/T of the loop"))
    q_theta: float = field(default=1e-6, metadata=_meta(
        0.0, 1.0, "rad^2/s", "spectral density of the gyro-rate white noise driving theta"
        " (assumption: ENV-05H noise not found in a datasheet, docs/filters.md)"))
    q_bias: float = field(default=1e-7, metadata=_meta(
        0.0, 1.0, "rad^2/s^3", "spectral density of the gyro-bias random walk (assumption)"))
    r_tilt: float = field(default=1e-4, metadata=_meta(
        0.0, 1.0, "rad^2", "variance of the tilt measurement, including the"
        " accelerometer's response to linear acceleration (assumption)", exclusive=True))
    p0_theta: float = field(default=1e-2, metadata=_meta(
        0.0, 10.0, "rad^2", "initial variance of the pitch estimate"))
    p0_bias: float = field(default=1e-3, metadata=_meta(
        0.0, 10.0, "rad^2/s^2", "initial variance of the gyro-bias estimate"))
    tilt_rate_cutoff_hz: float | None = field(default=5.0, metadata=_meta(
        0.0, 1e4, "Hz", "low-pass cut-off of the tilt derivative used in tilt-only mode;"
        " 0 or None = unfiltered"))
    gate: float = field(default=0.0, metadata=_meta(
        0.0, math.inf, "", "innovation gate: a tilt sample with NIS above this does not update the"
        " estimate (an outlier); 0 = every sample updates"))
    gate_max_periods: int = field(default=100, metadata=_meta(
        0, 10**9, "periods", "consecutive samples the gate may refuse: a disagreement that lasts longer"
        " is no outlier, and the tilt updates again (the supervisor's NIS test judges it)"))
    period_s: float = field(init=False, repr=False)
    q_tt: float = field(init=False, repr=False)
    q_tb: float = field(init=False, repr=False)
    q_bb: float = field(init=False, repr=False)
    tilt_rate: DerivativeFilter = field(init=False, repr=False)

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_rate(owner, self.rate_hz)
        for name in ("q_theta", "q_bias", "p0_theta", "p0_bias"):
            value = getattr(self, name)
            _require(_finite(value) and value >= 0.0, owner, name, value,
                     "a variance or spectral density must be finite and >= 0")
        _require(_finite(self.r_tilt) and self.r_tilt > 0.0, owner, "r_tilt",
                 self.r_tilt, "the tilt measurement variance must be finite and > 0")
        t = 1.0 / self.rate_hz
        object.__setattr__(self, "period_s", t)
        object.__setattr__(self, "q_tt", self.q_theta * t + self.q_bias * t ** 3 / 3.0)
        object.__setattr__(self, "q_tb", -self.q_bias * t ** 2 / 2.0)
        object.__setattr__(self, "q_bb", self.q_bias * t)
        try:
            tilt_rate = DerivativeFilter(self.tilt_rate_cutoff_hz, self.rate_hz)
        except ConfigError as err:
            raise ConfigError(f"{owner}.tilt_rate_cutoff_hz: {err}") from None
        object.__setattr__(self, "tilt_rate", tilt_rate)

    def initial_state(self, theta0: float = 0.0, bias0: float = 0.0) -> TiltGyroState:
        """Start at θ̂ = ``theta0`` [rad], b̂ = ``bias0`` [rad/s], P = diag(p0_theta, p0_bias);
        the tilt derivative starts at rest at ``theta0``."""
        return TiltGyroState(theta0, bias0, self.p0_theta, 0.0, self.p0_bias,
                             self.tilt_rate.initial_state(theta0))

    def step(self, state: TiltGyroState, omega_gyro: float, theta_tilt: float,
             gyro_valid: bool = True, tilt_valid: bool = True
             ) -> tuple[TiltGyroState, TiltGyroEstimate]:
        """One cycle: returns ``(new_state, estimate)``.

        ``omega_gyro`` ω_g [rad/s] and ``theta_tilt`` z [rad] are this cycle's samples;
        the flags say whether each is valid (an invalid value is not read).  Both valid:
        predict, then update.  Tilt invalid: predict only.  Gyro invalid: tilt-only mode
        (class docstring).  Both invalid: raises :class:`~htv_ctrl.errors.DeviceFault`.
        A tilt sample whose NIS ν²/S exceeds ``gate`` is not used in the update (innovation
        gating: an outlier), its ν, S and NIS still reported — for at most
        ``gate_max_periods`` samples in a row.
        """
        if not gyro_valid:
            if not tilt_valid:
                raise DeviceFault("pitch estimate lost: both gyro and tilt sensor are invalid")
            return self._tilt_only(state, theta_tilt)
        t = self.period_s
        # predict: x⁻ = F x + B u,  P⁻ = F P Fᵀ + Q
        theta = state.theta + t * (omega_gyro - state.bias)
        bias = state.bias
        p_tb_t = state.p_tb - t * state.p_bb
        p_tt = state.p_tt - t * state.p_tb - t * p_tb_t + self.q_tt
        p_tb = p_tb_t + self.q_tb
        p_bb = state.p_bb + self.q_bb
        if not tilt_valid:
            tilt_rate, _ = self.tilt_rate.step(state.tilt_rate, theta)
            new = TiltGyroState(theta, bias, p_tt, p_tb, p_bb, tilt_rate)
            return new, TiltGyroEstimate(theta, omega_gyro - bias, bias, _NAN, _NAN, _NAN)
        # update: K = P⁻Hᵀ/S,  P = (I − KH) P⁻ (I − KH)ᵀ + K R Kᵀ  (Joseph form)
        r = self.r_tilt
        nu = theta_tilt - theta
        s = p_tt + r
        if self.gate and nu * nu > self.gate * s and state.gated < self.gate_max_periods:
            # an outlier by its innovation: predict only, but report the NIS (cross-check)
            tilt_rate, _ = self.tilt_rate.step(state.tilt_rate, theta)
            new = TiltGyroState(theta, bias, p_tt, p_tb, p_bb, tilt_rate, state.gated + 1)
            return new, TiltGyroEstimate(theta, omega_gyro - bias, bias, nu, s, nu * nu / s)
        k_t = p_tt / s
        k_b = p_tb / s
        one_k = 1.0 - k_t
        new_p_tt = one_k * one_k * p_tt + k_t * k_t * r
        new_p_tb = one_k * (p_tb - k_b * p_tt) + k_t * k_b * r
        new_p_bb = k_b * k_b * p_tt - 2.0 * k_b * p_tb + p_bb + k_b * k_b * r
        theta = theta + k_t * nu
        bias = bias + k_b * nu
        tilt_rate, _ = self.tilt_rate.step(state.tilt_rate, theta_tilt)
        # an outlier let through because the gate ran out keeps it open until one passes by itself
        gated = state.gated if self.gate and nu * nu > self.gate * s else 0
        new = TiltGyroState(theta, bias, new_p_tt, new_p_tb, new_p_bb, tilt_rate, gated)
        return new, TiltGyroEstimate(theta, omega_gyro - bias, bias, nu, s, nu * nu / s)

    def _tilt_only(self, state: TiltGyroState, theta_tilt: float
                   ) -> tuple[TiltGyroState, TiltGyroEstimate]:
        """Gyro flagged bad: θ̂ = θ_tilt, ω̂ = filtered tilt derivative, b̂ held."""
        tilt_rate, omega = self.tilt_rate.step(state.tilt_rate, theta_tilt)
        new = TiltGyroState(theta_tilt, state.bias, self.r_tilt, 0.0,
                            state.p_bb + self.q_bb, tilt_rate)
        return new, TiltGyroEstimate(theta_tilt, omega, state.bias, _NAN, _NAN, _NAN)
