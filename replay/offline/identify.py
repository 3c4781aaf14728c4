"""Plant identification from ride data (the excitation that makes it possible is
:mod:`replay.vehicle.excitation`; the closed-loop what-if on the identified plant is
:mod:`replay.offline.simulated`).

What is estimated (docs/identification.md derives every step and gives the measured
accuracy):

* pitch, eq (5) with the wheel base free to roll: θ̈P = A43·θP + B4·Cθ + d_θ(t);
* yaw, eq (4): δ̈ = A66·δ̇ + B6·Cδ + d_δ(t).

d(t) is a smooth unknown disturbance — the rider's lean, the handlebar's intent, rolling
and Coulomb friction, the slow errors of the speed estimate — written as a cubic B-spline
with knots every ``disturbance_knot_s``: the physical coefficients come from the content
faster than that, and the spline's mean is the channel's constant (Coulomb/bias) term.

The torque is the one the motors *deliver*, not the one the controller commanded: the
applied duty d, the measured battery voltage V_b and the DC motor equation give per
wheel C = (C_stall/V_nom)·d·V_b − (C_stall/ω_nl)·ω_rel (htv_hw/sim/drive.py below its
current limit), ω_rel = v/R ± (D/2R)·δ̇ − θ̇ the wheel's speed relative to the chassis.
The log has no wheel encoder: θ̇ is the gyro, v is integrated from the tilt
accelerometer and the gyro (the accelerometer reads sin θ − (v̇ + h·θ̈)/g), and the
handlebar's part of the yaw rate is in d_δ.

No measured signal is differentiated.  Each channel's equation is multiplied by the
triangular kernel φ(s) = H − |s| over ±H around every sample and integrated: by parts,
∫φ ẍ ds = x(t + H) − 2x(t) + x(t − H), so the model holds between samples of the angle —
the integrated gyro for pitch, the handlebar pot for yaw — and the input, held over each
sample period, is integrated exactly.  The gyro's first-order lag is applied to the other
regressors, so both sides see it.  Least squares after partialling out the spline
(Frisch–Waugh–Lovell); 95 % intervals from a Newey–West (Bartlett) covariance, because
the overlapping windows and the sensors' lags correlate the residuals; each coefficient
reports the effective sample size its interval corresponds to.

In closed loop the rider's lean — the excitation of an ordinary ride — is not measured
and enters exactly like the plant's own terms.  :class:`~replay.vehicle.excitation.Excitation` adds a small
known band-limited torque to the commands (:class:`~replay.vehicle.excitation.ExcitedPipeline`) while the rider holds
still; that makes A43, B4 and B6 identifiable.  A66 is not: the motors' back-EMF damps
yaw a hundred times more than the friction A66 stands for.

From a ride log (``htv ride --excite``, ``htv identify``): :func:`identify_log`, its
arrays :meth:`RideArrays.from_log`, the excitation from the log's ``htv.excitation`` record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.signal
import scipy.stats
from scipy.interpolate import BSpline

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError, HtvError
from htv_ctrl.model import G, Chassis, PlantChannel
from htv_hw.devices import DeviceSet
from htv_hw.sim.sensors import SensorModel
from replay.vehicle.pipeline import Pipeline, PipelineOutput

#: a coefficient counts as identified when the half-width of its 95 % interval is below
#: this fraction of |estimate| (:attr:`ChannelFit.identified`)
IDENTIFIED_PRECISION = 0.25
#: sample intervals further than this fraction from 1/rate are gaps (lost frames)
_GAP_TOLERANCE = 0.01


class IdentificationError(HtvError):
    """The ride's data cannot give an identification (too few usable samples, channels
    of different lengths, a plant no simulated rider can represent)."""


# -- the ride's data ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RideArrays:
    """One value per control cycle, SI units (float64 arrays of equal length).

    ``t`` [s] since the first cycle; the controller's estimates ``theta`` θ̂P [rad],
    ``omega`` ω̂P [rad/s], ``delta`` δ [rad] (the handlebar pot), ``delta_dot`` δ̇ [rad/s];
    the torques it commanded ``c_theta`` Cθ, ``c_delta`` Cδ [N·m] (eqs (6), (17)); the
    sensors as converted, ``omega_gyro`` the gyro's pitch rate [rad/s] and
    ``theta_tilt`` the tilt sensor's angle [rad]; the duties the H-bridges were given,
    ``duty_left``, ``duty_right`` [1]; ``battery_v`` the measured pack voltage [V] (NaN
    when not measured); the wheel speed commands of (34)/(35) ``omega_left``,
    ``omega_right`` [rad/s]; ``rate_hz`` the control rate [Hz]."""

    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    delta: np.ndarray
    delta_dot: np.ndarray
    c_theta: np.ndarray
    c_delta: np.ndarray
    omega_gyro: np.ndarray
    theta_tilt: np.ndarray
    duty_left: np.ndarray
    duty_right: np.ndarray
    battery_v: np.ndarray
    omega_left: np.ndarray
    omega_right: np.ndarray
    rate_hz: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise IdentificationError(f"ride rate must be > 0 Hz, got {self.rate_hz}")
        channels = [f for f in self.__dataclass_fields__ if f != "rate_hz"]
        for name in channels:
            values = np.asarray(getattr(self, name), dtype=float)
            if values.ndim != 1:
                raise IdentificationError(f"ride channel {name} must be one-dimensional, got shape {values.shape}")
            object.__setattr__(self, name, values)
        if len({getattr(self, name).size for name in channels}) != 1:
            lengths = ", ".join(f"{name} {getattr(self, name).size}" for name in channels)
            raise IdentificationError(f"ride channels differ in length: {lengths}")
        if not np.all(np.isfinite(self.t)) or np.any(np.diff(self.t) <= 0):
            raise IdentificationError("ride times must be finite and strictly increasing")

    def __len__(self) -> int:
        return self.t.size

    @classmethod
    def from_outputs(cls, times_ns: Sequence[int], outputs: Sequence[PipelineOutput], rate_hz: float) -> "RideArrays":
        """From what the ride loop's ``on_cycle(t_ns, out)`` sees, cycle by cycle: the
        sample times [ns] and each cycle's :class:`~replay.vehicle.pipeline.PipelineOutput`."""
        if len(times_ns) != len(outputs):
            raise IdentificationError(f"{len(times_ns)} sample times for {len(outputs)} pipeline outputs")
        if not outputs:
            raise IdentificationError("the ride has no cycles")
        t0 = int(times_ns[0])
        rows = [((int(t) - t0) * 1e-9, o.cycle.theta, o.cycle.omega, o.cycle.delta, o.cycle.delta_dot,
                 o.cycle.c_theta, o.cycle.c_delta, o.measurements.omega_gyro, o.measurements.theta_tilt,
                 o.command.duty_left, o.command.duty_right, o.measurements.battery_v,
                 o.cycle.omega_left, o.cycle.omega_right) for t, o in zip(times_ns, outputs)]
        return cls(*np.array(rows, dtype=float).T, rate_hz=float(rate_hz))

    @classmethod
    def from_log(cls, ride) -> "RideArrays":
        """From a loaded ride log (:class:`replay.offline.engine.LoggedRide`), exactly what
        :meth:`from_outputs` would have had during the ride: the logged estimates and
        commands (``/htv/estimate``, ``/htv/command`` — the duties handed to the HAL, an
        excitation included), and the measurements converted from the logged raw samples
        by the logged devices' adapters (:meth:`replay.vehicle.pipeline.Pipeline.measurements`);
        ``t`` in ride time since cycle 0 (:attr:`~replay.offline.engine.LoggedRide.origin_ns`:
        the first cycle's time, or a recovered ride's from a later checkpoint placed at its
        cycle) [s]."""
        if not ride.samples:
            raise IdentificationError(f"ride log {ride.path} has no cycles")
        pipeline = Pipeline(ride.config, ride.devices)
        measurements = [pipeline.measurements(pipeline.readings(s)) for s in ride.samples]
        gyro, tilt, battery = np.array([(m.omega_gyro, m.theta_tilt, m.battery_v) for m in measurements],
                                       dtype=float).T
        v = ride.values
        t_ns = np.array([s.t_ns for s in ride.samples], dtype=np.int64)
        return cls((t_ns - ride.origin_ns) * 1e-9, v["estimate.theta"], v["estimate.omega"], v["estimate.delta"],
                   v["estimate.delta_dot"], v["c_theta"], v["c_delta"], gyro, tilt,
                   v["duty_left"], v["duty_right"], battery, v["omega_left"], v["omega_right"],
                   rate_hz=float(ride.config.rate_hz))


@dataclass(frozen=True, slots=True)
class KnownParameters:
    """What identification takes as known rather than estimates.

    The drive (:class:`~htv_ctrl.config.DriveConfig`: the motor its duty law inverts):
    ``stall_torque`` C_stall [N·m] at ``nominal_voltage`` V_nom [V], ``no_load_speed``
    ω_nl [rad/s], ``wheel_radius`` R [m]; the ``track`` D [m] (the yaw back-EMF);
    the gyro's first-order ``gyro_bandwidth_hz`` [Hz]; the tilt sensor's ``tilt_height``
    above the axle [m] (the speed from the accelerometer); gravity ``g`` [m/s²]."""

    stall_torque: float
    nominal_voltage: float
    no_load_speed: float
    wheel_radius: float
    track: float
    gyro_bandwidth_hz: float
    tilt_height: float
    g: float = G

    def __post_init__(self) -> None:
        for name in ("stall_torque", "nominal_voltage", "no_load_speed", "wheel_radius", "track",
                     "gyro_bandwidth_hz", "g"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"identification: {name} must be > 0, got {getattr(self, name)}")
        if not (math.isfinite(self.tilt_height) and self.tilt_height >= 0):
            raise ConfigError(f"identification: tilt_height must be >= 0, got {self.tilt_height}")

    @classmethod
    def from_config(cls, config: ControllerConfig, devices: DeviceSet = DeviceSet(),
                    track: float = Chassis().track,
                    tilt_height: float = SensorModel().tilt_height) -> "KnownParameters":
        """From the ride's controller configuration and devices; ``track`` [m] defaults to
        the nominal chassis', ``tilt_height`` [m] to the simulator's sensor mounting
        (0.10 m, an assumption) — measure both on a real vehicle."""
        d = config.drive
        if d.stall_torque == 0:
            raise ConfigError("identification needs the motor's stall torque, but drive.stall_torque is 0 "
                              "(speed PWM only): give KnownParameters the motor's value")
        return cls(d.stall_torque, d.nominal_voltage, d.no_load_speed, d.wheel_radius, track,
                   devices.gyro.bandwidth_hz, tilt_height)

    @property
    def volt_torque(self) -> float:
        """C_stall/V_nom [N·m/V]: wheel torque per volt across a stalled motor."""
        return self.stall_torque / self.nominal_voltage

    @property
    def emf_torque(self) -> float:
        """C_stall/ω_nl [N·m·s/rad]: the back-EMF's torque per rad/s of relative wheel speed."""
        return self.stall_torque / self.no_load_speed


# -- the results ----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ChannelFit:
    """One channel's least-squares fit.

    ``names`` of the coefficients; ``estimate``, ``std_error`` and the 95 % interval
    ``ci_low`` … ``ci_high`` (Newey–West, t quantile at the effective sample size);
    ``n_eff`` per coefficient, the number of independent samples its interval
    corresponds to; ``n_windows`` regression rows used; ``hac_lags`` the Bartlett
    bandwidth [samples]; ``r2`` of the whole fit, ``r2_physical`` of the physical terms
    on what the disturbance spline leaves; ``residual_rms`` [rad/s²]; ``bias`` the mean of
    the disturbance d(t) over the windows [rad/s²] — for yaw the channel's constant
    (Coulomb, asymmetry) term; for pitch not a physical constant: it also carries A43 ×
    the integrated gyro's unknown offset, and the lean's and the rolling resistance's
    constant torques are inseparable from it; per window, for the figure: centre ``t``
    [s], ``measured`` and ``predicted`` acceleration [rad/s²] (kernel-weighted means)."""

    names: tuple[str, ...]
    estimate: np.ndarray
    std_error: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    n_eff: np.ndarray
    n_windows: int
    hac_lags: int
    r2: float
    r2_physical: float
    residual_rms: float
    bias: float
    t: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray

    def __getitem__(self, name: str) -> float:
        return float(self.estimate[self.names.index(name)])

    def interval(self, name: str) -> tuple[float, float]:
        """The 95 % interval of coefficient ``name``."""
        i = self.names.index(name)
        return float(self.ci_low[i]), float(self.ci_high[i])

    @property
    def identified(self) -> tuple[bool, ...]:
        """Per coefficient: its 95 % half-width is below :data:`IDENTIFIED_PRECISION` × |estimate|."""
        half = 0.5 * (self.ci_high - self.ci_low)
        return tuple(bool(h < IDENTIFIED_PRECISION * abs(e)) for h, e in zip(half, self.estimate))


@dataclass(frozen=True, eq=False)
class Identification:
    """Both channels' fits, the known parameters and the settings that produced them:
    ``window`` [s of ride time], ``window_samples``, ``disturbance_knot_s`` [s],
    ``min_wheel_speed`` [m/s] (see :func:`identify`)."""

    pitch: ChannelFit
    yaw: ChannelFit
    known: KnownParameters
    window: tuple[float, float]
    window_samples: int
    disturbance_knot_s: float
    min_wheel_speed: float

    @property
    def a43(self) -> float:
        """Â43 [1/s²]."""
        return self.pitch["A43"]

    @property
    def b4(self) -> float:
        """B̂4 [rad/(s²·N·m)]."""
        return self.pitch["B4"]

    @property
    def a66(self) -> float:
        """Â66 [1/s]: not identifiable in practice (see its interval and the docs)."""
        return self.yaw["A66"]

    @property
    def b6(self) -> float:
        """B̂6 [rad/(s²·N·m)]."""
        return self.yaw["B6"]

    def to_plants(self, prior: tuple[PlantChannel, PlantChannel] | None = None) -> tuple[PlantChannel, PlantChannel]:
        """(pitch, yaw) as :class:`~htv_ctrl.model.PlantChannel`: pitch a_pos = A43,
        b = B4; yaw a_vel = A66, b = B6.  With ``prior`` (e.g. the configuration's nominal
        channels) a coefficient that is not :attr:`~ChannelFit.identified` — in
        practice A66 — takes the prior's value instead of its estimate."""
        values = {}
        for channel, fit, attributes in ((0, self.pitch, ("a_pos", "b")), (1, self.yaw, ("a_vel", "b"))):
            for name, attribute, ok in zip(fit.names, attributes, fit.identified):
                keep = ok or prior is None
                values[channel, attribute] = fit[name] if keep else getattr(prior[channel], attribute)
        return (PlantChannel(a_pos=values[0, "a_pos"], a_vel=0.0, b=values[0, "b"]),
                PlantChannel(a_pos=0.0, a_vel=values[1, "a_vel"], b=values[1, "b"]))

    def summary(self) -> dict:
        """Plain dict (JSON ready): per coefficient its estimate, 95 % interval, n_eff and
        whether it is identified; per channel bias, R², residual, windows; the settings."""
        out: dict = {"window_s": list(self.window), "window_samples": self.window_samples,
                     "disturbance_knot_s": self.disturbance_knot_s, "min_wheel_speed": self.min_wheel_speed}
        for label, fit in (("pitch", self.pitch), ("yaw", self.yaw)):
            out[label] = {
                "coefficients": {name: {"estimate": float(e), "ci95": [float(lo), float(hi)], "n_eff": float(ne),
                                        "identified": ok}
                                 for name, e, lo, hi, ne, ok in zip(fit.names, fit.estimate, fit.ci_low,
                                                                    fit.ci_high, fit.n_eff, fit.identified)},
                "bias": fit.bias, "r2": fit.r2, "r2_physical": fit.r2_physical,
                "residual_rms": fit.residual_rms, "n_windows": fit.n_windows}
        return out


# -- the regression -------------------------------------------------------------------------
def _finite(x: np.ndarray) -> np.ndarray:
    """``x`` with non-finite values as 0 (no window that holds them is used)."""
    return np.where(np.isfinite(x), x, 0.0)


def _lag(x: np.ndarray, pole: float) -> np.ndarray:
    """The discrete first-order lag y(k) = pole·y(k−1) + (1 − pole)·x(k), from rest at x(0)."""
    return scipy.signal.lfilter([1.0 - pole], [1.0, -pole], x, zi=[pole * x[0]])[0]


def _cumulative(x: np.ndarray, period: float) -> np.ndarray:
    """∫x dt from the first sample, trapezoidal, one value per sample."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (x[1:] + x[:-1])) * period])


def _period_voltage(battery_v: np.ndarray) -> np.ndarray:
    """The battery voltage [V] over each sample period: the next sample's reading, taken
    under the load of this period's duty (the last period keeps its own)."""
    volts = _finite(battery_v)
    return np.append(volts[1:], volts[-1])


def _spline_basis(t: np.ndarray, start: float, end: float, knot_s: float) -> np.ndarray:
    """Cubic B-splines on [start, end] with knots every ≈ ``knot_s`` [s], at times ``t``."""
    pieces = max(int(math.ceil((end - start) / knot_s)), 1)
    knots = np.concatenate([[start] * 3, np.linspace(start, end, pieces + 1), [end] * 3])
    return BSpline.design_matrix(np.clip(t, start, end), knots, 3).toarray()


class _Triangle:
    """The kernel φ(s) = H − |s| over ±``half`` samples (H = half·T) around each centre
    sample c: ∫φ ẍ ds = x(c + half) − 2x(c) + x(c − half), so a second-order model
    multiplied by φ and integrated holds between samples of x."""

    def __init__(self, n: int, half: int, period: float) -> None:
        self.half, self.period = half, period
        self.centre = np.arange(half, n - half)
        self.extent = half * period
        offsets = np.arange(-half, half + 1) * period
        self._state = (self.extent - np.abs(offsets)) * period           # φ at the samples × T
        start = np.arange(-half, half) * period
        primitive = lambda s: self.extent * s - np.sign(s) * s * s / 2.0
        self._input = (primitive(start + period) - primitive(start))[::-1]  # ∫φ over each hold period

    def second_difference(self, x: np.ndarray) -> np.ndarray:
        """x(c + half) − 2x(c) + x(c − half) = ∫φ ẍ ds."""
        c, h = self.centre, self.half
        return x[c + h] - 2.0 * x[c] + x[c - h]

    def of_rate(self, x: np.ndarray) -> np.ndarray:
        """∫φ ẋ ds = ∫₀ᴴ x ds − ∫₋ᴴ⁰ x ds (by parts), from the samples of x."""
        c, h = self.centre, self.half
        total = _cumulative(x, self.period)
        return (total[c + h] - total[c]) - (total[c] - total[c - h])

    def of_state(self, x: np.ndarray) -> np.ndarray:
        """∫φ x ds for a sampled state x (trapezoidal)."""
        return np.convolve(x, self._state, mode="valid")

    def of_input(self, u: np.ndarray) -> np.ndarray:
        """∫φ u ds for an input u held over each sample period (exact)."""
        return np.convolve(u, self._input, mode="valid")[:self.centre.size]


def _newey_west(x: np.ndarray, e: np.ndarray, lags: int) -> np.ndarray:
    """(XᵀX)⁻¹ S (XᵀX)⁻¹, S the Bartlett-weighted sum over lags of Σₜ xₜeₜ eₜ₋ₗxₜ₋ₗᵀ."""
    g = x * e[:, None]
    s = g.T @ g
    for lag in range(1, min(lags, e.size - 1) + 1):
        c = g[lag:].T @ g[:-lag]
        s += (1.0 - lag / (lags + 1.0)) * (c + c.T)
    inverse = np.linalg.inv(x.T @ x)
    return inverse @ s @ inverse


def _fit(channel: str, names: tuple[str, ...], y: np.ndarray, physical: np.ndarray, nuisance: np.ndarray,
         lags: int, t: np.ndarray, scale: float) -> ChannelFit:
    """Least squares of ``y`` on the ``physical`` columns and the ``nuisance`` spline,
    the spline partialled out first; ``scale`` turns y into acceleration [rad/s²]."""
    u, sv, _ = np.linalg.svd(nuisance, full_matrices=False)
    q = u[:, sv > 1e-10 * sv[0]]                          # orthonormal basis of the spline's span
    y_res = y - q @ (q.T @ y)
    x_res = physical - q @ (q.T @ physical)
    n, p = x_res.shape
    dof = n - p - q.shape[1]
    if dof < 10:
        raise IdentificationError(f"{channel}: {n} usable windows are too few for {p + q.shape[1]} coefficients")
    if np.linalg.matrix_rank(x_res) < p:
        raise IdentificationError(f"{channel}: the ride does not excite the channel (its regressors are "
                                  "collinear once the slow disturbance is removed)")
    beta, *_ = np.linalg.lstsq(x_res, y_res, rcond=None)
    e = y_res - x_res @ beta
    naive = (e @ e / dof) * np.linalg.inv(x_res.T @ x_res)
    cov = _newey_west(x_res, e, lags) * n / dof
    std = np.sqrt(np.diag(cov))
    n_eff = n * np.diag(naive) / np.diag(cov)
    quantile = scipy.stats.t.ppf(0.975, max(float(np.min(n_eff)) - p, 1.0))
    disturbance = (y - y_res) - (physical - x_res) @ beta  # the spline's part of the fitted values
    total = y - y.mean()
    return ChannelFit(
        names=names, estimate=beta, std_error=std, ci_low=beta - quantile * std, ci_high=beta + quantile * std,
        n_eff=n_eff, n_windows=n, hac_lags=lags, r2=float(1.0 - e @ e / (total @ total)),
        r2_physical=float(1.0 - e @ e / (y_res @ y_res)), residual_rms=float(np.sqrt(e @ e / n) * scale),
        bias=float(np.mean(disturbance) * scale), t=t, measured=y * scale,
        predicted=(physical @ beta + disturbance) * scale)


def _usable(ride: RideArrays, window: tuple[float, float], min_wheel_speed: float, known: KnownParameters,
            signals: tuple[np.ndarray, ...]) -> np.ndarray:
    """Per sample: inside ``window``, both wheel speed commands at least
    ``min_wheel_speed`` [m/s], and not within the gyro lag's settling time after a gap or
    a non-finite value of ``signals``."""
    n = len(ride)
    period = 1.0 / ride.rate_hz
    bad = ~np.all(np.isfinite(np.vstack(signals)), axis=0)
    bad[1:] |= np.abs(np.diff(ride.t) - period) > _GAP_TOLERANCE * period
    settle = int(math.ceil(5.0 / (2.0 * math.pi * known.gyro_bandwidth_hz) * ride.rate_hz))
    spoiled = np.convolve(bad.astype(float), np.ones(settle + 1))[:n] > 0
    rolling = np.minimum(np.abs(ride.omega_left), np.abs(ride.omega_right)) * known.wheel_radius >= min_wheel_speed
    inside = (ride.t >= window[0]) & (ride.t <= window[1])
    return inside & rolling & ~spoiled


def _channel_fit(channel: str, names: tuple[str, ...], ride: RideArrays, usable: np.ndarray, win: _Triangle,
                 knot_s: float, window: tuple[float, float], y: np.ndarray, physical: np.ndarray,
                 pole: float) -> ChannelFit:
    """Keep the windows whose samples are all usable, add the disturbance spline (seen
    through the lag ``pole``) and fit."""
    c, h = win.centre, win.half
    bad_before = np.concatenate([[0], np.cumsum(~usable)])
    rows = bad_before[c + h + 1] - bad_before[c - h] == 0
    if rows.sum() < 20:
        raise IdentificationError(f"{channel}: only {int(rows.sum())} usable windows in {seconds_span(*window)} "
                                  "of ride time (the vehicle must roll at the minimum wheel speed)")
    used = c[rows]
    basis = _spline_basis(ride.t, ride.t[used[0] - h], ride.t[used[-1] + h], knot_s)
    nuisance = np.column_stack([_lag(win.of_state(basis[:, j]), pole) for j in range(basis.shape[1])])
    return _fit(channel, names, y[rows], physical[rows], nuisance[rows], 8 * h, ride.t[used], 1.0 / win.extent ** 2)


def _pitch_fit(ride: RideArrays, known: KnownParameters, usable: np.ndarray, half: int, knot_s: float,
               window: tuple[float, float]) -> ChannelFit:
    """∫φ θ̈ = A43·∫φ θ + B4·∫φ C_del + ∫φ d, θ the integrated gyro; every regressor
    through the gyro's lag."""
    period = 1.0 / ride.rate_hz
    pole = math.exp(-2.0 * math.pi * known.gyro_bandwidth_hz * period)
    rate = _finite(ride.omega_gyro)
    theta = _cumulative(rate, period)                     # the gyro's pitch, up to a slow drift
    sine = _lag(_finite(np.sin(ride.theta_tilt)), pole)
    # v̇ = g·(θ − z) − h·θ̈ from the accelerometer's reading z, integrated (h·θ̈ to h·θ̇)
    speed = _cumulative(known.g * (theta - sine), period) - known.tilt_height * (rate - rate[0])
    volts = known.volt_torque * (_finite(ride.duty_left) + _finite(ride.duty_right)) * _period_voltage(ride.battery_v)
    win = _Triangle(len(ride), half, period)
    emf = known.emf_torque
    torque = (_lag(win.of_input(volts), pole) + 2.0 * emf * win.of_rate(theta)
              - 2.0 * emf / known.wheel_radius * win.of_state(speed))
    physical = np.column_stack([win.of_state(theta), torque])
    return _channel_fit("pitch", ("A43", "B4"), ride, usable, win, knot_s, window, win.second_difference(theta),
                        physical, pole)


def _yaw_fit(ride: RideArrays, known: KnownParameters, usable: np.ndarray, half: int, knot_s: float,
             window: tuple[float, float]) -> ChannelFit:
    """∫φ δ̈ = A66·∫φ δ̇ + B6·∫φ C_del + ∫φ d, δ the handlebar pot."""
    period = 1.0 / ride.rate_hz
    delta = _finite(ride.delta)
    volts = known.volt_torque * (_finite(ride.duty_left) - _finite(ride.duty_right)) * _period_voltage(ride.battery_v)
    win = _Triangle(len(ride), half, period)
    rate = win.of_rate(delta)
    torque = win.of_input(volts) - known.emf_torque * known.track / known.wheel_radius * rate
    physical = np.column_stack([rate, torque])
    return _channel_fit("yaw", ("A66", "B6"), ride, usable, win, knot_s, window, win.second_difference(delta),
                        physical, 0.0)


def seconds_span(start: float, stop: float) -> str:
    """``start`` to ``stop`` [s] as a person reads it: "−5 to 3 s" (a true minus sign)."""
    return f"{start:g} to {stop:g} s".replace("-", "\u2212")


def identify(ride: RideArrays, known: KnownParameters | None = None, window: tuple[float, float] | None = None,
             window_samples: int = 20, disturbance_knot_s: float = 2.0,
             min_wheel_speed: float = 0.3) -> Identification:
    """Least-squares estimates of A43, B4 (pitch) and A66, B6 (yaw) from ``ride``.

    ``known`` the drive and sensor constants (default: the default configuration's);
    ``window`` (start, end) [s of ride time] to use (default: the whole ride) — the time
    the excitation ran while the rider held still, :attr:`~replay.vehicle.excitation.Excitation.window`;
    ``window_samples`` the kernel's full width 2·half [samples, even]; ``disturbance_knot_s``
    the spline's knot spacing [s]; ``min_wheel_speed`` [m/s]: only cycles where both
    wheel speed commands exceed it are used — at rest the Coulomb friction holds the
    wheel base and the plant is the fixed-axle one.  See the module docstring."""
    known = KnownParameters.from_config(ControllerConfig()) if known is None else known
    period = float(ride.t[1] - ride.t[0]) if len(ride) > 1 else 0.0
    span = (float(ride.t[0]), float(ride.t[-1]) + period)  # the last cycle's period included
    window = (float(ride.t[0]), float(ride.t[-1])) if window is None else (float(window[0]), float(window[1]))
    if not window[0] < window[1]:
        raise ConfigError(f"identification window must have start < end (T0 < T1), got {seconds_span(*window)}")
    if not (span[0] <= window[0] and window[1] <= span[1]):
        raise ConfigError(f"identification window {seconds_span(*window)} is not within the ride's data, "
                          f"{seconds_span(*span)}")
    if not (isinstance(window_samples, int) and window_samples >= 4 and window_samples % 2 == 0):
        raise ConfigError(f"identification window_samples must be an even integer >= 4, got {window_samples!r}")
    if not disturbance_knot_s > 0:
        raise ConfigError(f"identification disturbance_knot_s must be > 0, got {disturbance_knot_s}")
    if not min_wheel_speed >= 0:
        raise ConfigError(f"identification min_wheel_speed must be >= 0, got {min_wheel_speed}")
    if len(ride) < 4 * window_samples:
        raise IdentificationError(f"the ride has {len(ride)} cycles: identification needs at least "
                                  f"{4 * window_samples}")
    half = window_samples // 2
    pitch_ok = _usable(ride, window, min_wheel_speed, known,
                       (ride.omega_gyro, ride.theta_tilt, ride.duty_left, ride.duty_right, ride.battery_v))
    yaw_ok = _usable(ride, window, min_wheel_speed, known,
                     (ride.delta, ride.duty_left, ride.duty_right, ride.battery_v))
    return Identification(_pitch_fit(ride, known, pitch_ok, half, disturbance_knot_s, window),
                          _yaw_fit(ride, known, yaw_ok, half, disturbance_knot_s, window),
                          known, window, window_samples, disturbance_knot_s, min_wheel_speed)


def identify_log(ride, known: KnownParameters | None = None, window: tuple[float, float] | None = None,
                 **settings) -> Identification:
    """:func:`identify` on a loaded ride log (:class:`replay.offline.engine.LoggedRide`,
    :meth:`RideArrays.from_log`) of an identification ride: one recorded with an
    :class:`~replay.vehicle.excitation.Excitation` (``htv ride --excite``, the log's ``htv.excitation`` record).

    ``known`` defaults to the logged configuration's drive and the logged devices' gyro
    (:meth:`KnownParameters.from_config`); ``window`` [s of ride time] to the
    excitation's; ``settings`` are :func:`identify`'s.  IdentificationError (one line,
    naming the log) for a log without an excitation — an ordinary ride does not identify
    the plant (docs/identification.md §4) — and for one too short or without usable
    samples."""
    excitation = ride.excitation
    if excitation is None:
        raise IdentificationError(f"ride log {ride.path} has no excitation: an ordinary ride does not identify the "
                                  "plant (the rider's lean is not measured); record one with htv ride --excite")
    known = KnownParameters.from_config(ride.config, ride.devices) if known is None else known
    arrays = RideArrays.from_log(ride)
    if window is None:  # the excitation's window, as far as the log has data (a log may stop early)
        last = float(arrays.t[-1]) + 1.0 / ride.config.rate_hz
        window = (max(excitation.window[0], float(arrays.t[0])), min(excitation.window[1], last))
        if not window[0] < window[1]:
            raise IdentificationError(f"ride log {ride.path}: its data ({seconds_span(arrays.t[0], last)}) "
                                      f"misses the excitation's window {seconds_span(*excitation.window)}")
    try:
        return identify(arrays, known, window, **settings)
    except IdentificationError as err:
        raise IdentificationError(f"ride log {ride.path}: {err}") from None


# -- the figure -----------------------------------------------------------------------------
def fit_figure(identification: Identification, ride: RideArrays, path) -> None:
    """Write a PNG to ``path``: the ride's gyro rate and handlebar angle with the window
    used; per channel the measured versus predicted acceleration, and the residual."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 12.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(5, 1, sharex=True)
    top = axes[0]
    top.plot(ride.t, np.degrees(ride.omega_gyro), lw=0.6, label="gyro pitch rate [°/s]")
    top.plot(ride.t, np.degrees(ride.delta), lw=0.6, label="handlebar δ [°]")
    top.axvspan(*identification.window, color="0.9", zorder=0, label="identification window")
    top.set_title("ride")
    top.legend(loc="upper right", fontsize=8)
    for row, (label, fit) in enumerate((("pitch θ̈", identification.pitch), ("yaw δ̈", identification.yaw))):
        ax, res = axes[1 + 2 * row], axes[2 + 2 * row]
        ax.plot(fit.t, fit.measured, ".", ms=1.0, color="0.4", label="measured (window mean)")
        ax.plot(fit.t, fit.predicted, ".", ms=1.0, color="C3", label="predicted")
        terms = ", ".join(f"{n} = {e:.4g} [{lo:.4g}, {hi:.4g}]"
                          for n, e, lo, hi in zip(fit.names, fit.estimate, fit.ci_low, fit.ci_high))
        ax.set_title(f"{label}: {terms} (95 %), R² {fit.r2:.3f}")
        ax.set_ylabel("rad/s²")
        ax.legend(loc="upper right", fontsize=8, markerscale=8)
        res.plot(fit.t, fit.measured - fit.predicted, ".", ms=1.0, color="C0")
        res.set_title(f"{label} residual, rms {fit.residual_rms:.3g} rad/s²")
        res.set_ylabel("rad/s²")
    axes[-1].set_xlabel("ride time [s]")
    fig.savefig(path, format="png", dpi=90)
