"""Pitch state estimation for the controller cycle: (θP, ωP) from tilt sensor and gyro.

Two estimators with one interface — ``initial_state(theta0)`` and
``step(state, theta_tilt, omega_gyro, tilt_ok, gyro_ok) -> (state, estimate)``, the
estimate having :class:`PitchEstimate`'s fields ``theta``, ``omega``, ``bias``, ``nis``:

* :class:`FirstOrderEstimator` — the paper's two first-order filters (§4.1.2), one on
  the tilt sensor's θP and one on the gyro's ωP.  With one sensor flagged bad it
  degrades to the other: tilt bad → θ̂ integrates the filtered gyro rate; gyro bad →
  ω̂ is the filtered backward difference of the tilt angle.
* :class:`KalmanEstimator` — :class:`~htv_ctrl.filters.TiltGyroKalman`, which fuses
  both, estimates the gyro bias and reports the normalised innovation squared (NIS)
  with which a supervisor detects a gyro and a tilt sensor that disagree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from htv_ctrl.errors import DeviceFault
from htv_ctrl.filters import (
    DerivativeFilter,
    DerivativeState,
    FirstOrderLowPass,
    LowPassState,
    TiltGyroEstimate,
    TiltGyroKalman,
    TiltGyroState,
)

_NAN = float("nan")


class PitchEstimate(NamedTuple):
    """θ̂ [rad], ω̂ [rad/s], the gyro-bias estimate [rad/s] (0 for the first-order
    filters) and the NIS of the tilt update (NaN where there is none)."""

    theta: float
    omega: float
    bias: float
    nis: float


class FirstOrderState(NamedTuple):
    """The two low-pass states and the tilt-derivative state of the degraded mode."""

    theta: LowPassState
    omega: LowPassState
    tilt_rate: DerivativeState


@dataclass(frozen=True)
class FirstOrderEstimator:
    """First-order filters on θP (``theta_cutoff_hz``) and ωP (``omega_cutoff_hz``)."""

    theta_cutoff_hz: float
    omega_cutoff_hz: float
    rate_hz: float
    theta_lpf: FirstOrderLowPass = field(init=False, repr=False)
    omega_lpf: FirstOrderLowPass = field(init=False, repr=False)
    tilt_rate: DerivativeFilter = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta_lpf", FirstOrderLowPass(self.theta_cutoff_hz, self.rate_hz))
        object.__setattr__(self, "omega_lpf", FirstOrderLowPass(self.omega_cutoff_hz, self.rate_hz))
        object.__setattr__(self, "tilt_rate", DerivativeFilter(self.omega_cutoff_hz, self.rate_hz))

    def initial_state(self, theta0: float = 0.0) -> FirstOrderState:
        """At rest at θP = ``theta0``."""
        return FirstOrderState(self.theta_lpf.initial_state(theta0), self.omega_lpf.initial_state(0.0),
                               self.tilt_rate.initial_state(theta0))

    def step(self, state: FirstOrderState, theta_tilt: float, omega_gyro: float, tilt_ok: bool = True,
             gyro_ok: bool = True) -> tuple[FirstOrderState, PitchEstimate]:
        """One cycle (the samples of a sensor flagged bad are not read)."""
        if gyro_ok:
            omega_s, omega = self.omega_lpf.step(state.omega, omega_gyro)
        if tilt_ok:
            theta_s, theta = self.theta_lpf.step(state.theta, theta_tilt)
            rate_s, tilt_rate = self.tilt_rate.step(state.tilt_rate, theta_tilt)
        elif gyro_ok:
            theta = state.theta.y_prev + omega / self.rate_hz
            theta_s = LowPassState(theta, theta)
            rate_s = DerivativeState(theta, state.tilt_rate.lowpass)
        else:
            raise DeviceFault("pitch estimate lost: both gyro and tilt sensor are invalid")
        if not gyro_ok:
            omega = tilt_rate
            omega_s = LowPassState(omega, omega)
        return FirstOrderState(theta_s, omega_s, rate_s), PitchEstimate(theta, omega, 0.0, _NAN)


@dataclass(frozen=True)
class KalmanEstimator:
    """The Kalman tilt/gyro fusion as a pitch estimator."""

    kalman: TiltGyroKalman

    def initial_state(self, theta0: float = 0.0) -> TiltGyroState:
        """θ̂ = ``theta0``, zero bias, the filter's initial covariance."""
        return self.kalman.initial_state(theta0)

    def step(self, state: TiltGyroState, theta_tilt: float, omega_gyro: float, tilt_ok: bool = True,
             gyro_ok: bool = True) -> tuple[TiltGyroState, TiltGyroEstimate]:
        """One predict/update cycle.  The filter's own estimate is the pitch estimate: it
        has PitchEstimate's fields (θ̂, ω̂, b̂, NIS) and the innovation besides."""
        return self.kalman.step(state, omega_gyro, theta_tilt, gyro_ok, tilt_ok)
