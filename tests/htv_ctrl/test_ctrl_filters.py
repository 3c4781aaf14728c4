"""Tests of htv_ctrl.filters: first-order low-pass, derivative filter, tilt/gyro Kalman."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
import scipy.stats
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from htv_ctrl.errors import ConfigError, DeviceFault
from htv_ctrl.filters import (
    DEFAULT_DELTA_DOT_CUTOFF_HZ,
    DEFAULT_OMEGA_CUTOFF_HZ,
    DEFAULT_RATE_HZ,
    DEFAULT_THETA_CUTOFF_HZ,
    DerivativeFilter,
    FirstOrderLowPass,
    LowPassState,
    TiltGyroKalman,
)


def run_lowpass(lpf: FirstOrderLowPass, xs, x0=0.0):
    state = lpf.initial_state(x0)
    ys = []
    for x in xs:
        state, y = lpf.step(state, x)
        ys.append(y)
    return np.array(ys)


# -- first-order low-pass -------------------------------------------------------------


@pytest.mark.parametrize("cutoff_hz, rate_hz", [(20.0, 200.0), (5.0, 1000.0), (2.0, 50.0),
                                                (80.0, 200.0)])
def test_lowpass_coefficients_equal_scipy_prewarped_bilinear(cutoff_hz, rate_hz):
    lpf = FirstOrderLowPass(cutoff_hz, rate_hz)
    ours_b, ours_a = np.array([lpf.b0, lpf.b0]), np.array([1.0, lpf.a1])
    # analog prototype with the cut-off pre-warped so that Tustin maps it back onto fc
    wa = 2.0 * rate_hz * math.tan(math.pi * cutoff_hz / rate_hz)
    b, a = scipy.signal.bilinear([wa], [1.0, wa], fs=rate_hz)
    np.testing.assert_allclose(ours_b, b, rtol=0, atol=1e-14)
    np.testing.assert_allclose(ours_a, a, rtol=0, atol=1e-14)
    num, den, _ = scipy.signal.cont2discrete(([wa], [1.0, wa]), 1.0 / rate_hz, method="bilinear")
    np.testing.assert_allclose(ours_b, np.ravel(num), rtol=0, atol=1e-14)
    np.testing.assert_allclose(ours_a, den, rtol=0, atol=1e-14)
    b, a = scipy.signal.butter(1, cutoff_hz, fs=rate_hz)  # first-order Butterworth: same filter
    np.testing.assert_allclose(ours_b, b, rtol=0, atol=1e-14)
    np.testing.assert_allclose(ours_a, a, rtol=0, atol=1e-14)


@settings(max_examples=200, deadline=None)
@given(rate_hz=st.floats(50.0, 1000.0), fraction=st.floats(1e-4, 0.499))
def test_lowpass_gain_is_one_at_dc_and_minus_3db_at_the_cutoff(rate_hz, fraction):
    lpf = FirstOrderLowPass(fraction * rate_hz, rate_hz)
    _, h = scipy.signal.freqz([lpf.b0, lpf.b0], [1.0, lpf.a1],
                              worN=[0.0, lpf.cutoff_hz], fs=rate_hz)
    assert abs(abs(h[0]) - 1.0) < 1e-12
    assert abs(abs(h[1]) - 1.0 / math.sqrt(2.0)) < 1e-9


def test_lowpass_step_response_is_monotone_and_matches_the_analytic_response():
    lpf = FirstOrderLowPass(DEFAULT_THETA_CUTOFF_HZ, DEFAULT_RATE_HZ)
    y = run_lowpass(lpf, np.ones(400), x0=0.0)
    k = math.tan(math.pi * lpf.cutoff_hz / lpf.rate_hz)
    n = np.arange(400)
    analytic = 1.0 - (1.0 / (1.0 + k)) * ((1.0 - k) / (1.0 + k)) ** n
    np.testing.assert_allclose(y, analytic, rtol=0, atol=1e-13)
    assert np.all(np.diff(y[:40]) > 0.0)            # strictly rising while resolvable
    assert np.all(np.diff(y) >= 0.0) and np.all(y <= 1.0)  # never overshoots
    assert abs(y[-1] - 1.0) < 1e-12


def test_lowpass_initial_state_is_at_rest():
    lpf = FirstOrderLowPass(10.0, 200.0)
    y = run_lowpass(lpf, np.full(50, 0.3), x0=0.3)
    np.testing.assert_allclose(y, 0.3, rtol=0, atol=1e-15)


@pytest.mark.parametrize("kwargs, name", [
    ({"cutoff_hz": 100.0, "rate_hz": 200.0}, "cutoff_hz"),
    ({"cutoff_hz": 150.0, "rate_hz": 200.0}, "cutoff_hz"),
    ({"cutoff_hz": 0.0, "rate_hz": 200.0}, "cutoff_hz"),
    ({"cutoff_hz": -1.0, "rate_hz": 200.0}, "cutoff_hz"),
    ({"cutoff_hz": float("nan"), "rate_hz": 200.0}, "cutoff_hz"),
    ({"cutoff_hz": "20", "rate_hz": 200.0}, "cutoff_hz"),
    ({"cutoff_hz": 10.0, "rate_hz": 0.0}, "rate_hz"),
    ({"cutoff_hz": 10.0, "rate_hz": float("inf")}, "rate_hz"),
])
def test_lowpass_rejects_bad_parameters_naming_them(kwargs, name):
    with pytest.raises(ConfigError, match=rf"FirstOrderLowPass\.{name}") as err:
        FirstOrderLowPass(**kwargs)
    assert "\n" not in str(err.value)


def test_lowpass_works_on_candidate_arrays_bit_identically():
    lpf = FirstOrderLowPass(15.0, 200.0)
    rng = np.random.default_rng(3)
    xs = rng.normal(size=(300, 3))
    x0 = np.array([0.0, 0.5, -1.0])
    state = LowPassState(x0.copy(), x0.copy())
    ys = []
    for x in xs:
        state, y = lpf.step(state, x)
        ys.append(y)
    for j in range(3):
        scalar = run_lowpass(lpf, [float(v) for v in xs[:, j]], x0=float(x0[j]))
        assert np.array_equal(np.array(ys)[:, j], scalar)


# -- derivative filter ----------------------------------------------------------------


def run_derivative(df: DerivativeFilter, xs):
    state = df.initial_state(xs[0])
    out = []
    for x in xs[1:]:
        state, rate = df.step(state, x)
        out.append(rate)
    return np.array(out)


@pytest.mark.parametrize("cutoff_hz", [None, 0.0])
def test_unfiltered_derivative_of_a_ramp_is_the_slope_from_the_first_sample(cutoff_hz):
    df = DerivativeFilter(cutoff_hz, 200.0)
    assert df.lowpass is None
    slope = 0.37
    xs = 0.1 + slope * np.arange(100) / 200.0
    np.testing.assert_allclose(run_derivative(df, xs), slope, rtol=0, atol=1e-12)


def test_filtered_derivative_of_a_ramp_settles_on_the_slope():
    df = DerivativeFilter(DEFAULT_DELTA_DOT_CUTOFF_HZ, 200.0)
    slope = -0.8
    xs = slope * np.arange(401) / 200.0
    rates = run_derivative(df, xs)
    assert abs(rates[0] - slope) > 0.1            # the low-pass starts at rest at 0
    np.testing.assert_allclose(rates[200:], slope, rtol=0, atol=1e-12)  # after 1 s
    assert np.all(np.diff(rates[:40]) < 0.0)      # monotone approach, no overshoot
    assert np.all(rates >= slope - 1e-12)


@pytest.mark.parametrize("cutoff_hz, freq_hz", [(10.0, 1.0), (10.0, 10.0), (None, 3.0),
                                                (25.0, 40.0)])
def test_derivative_of_a_sine_has_the_expected_gain_and_phase(cutoff_hz, freq_hz):
    rate_hz = 200.0
    df = DerivativeFilter(cutoff_hz, rate_hz)
    t = np.arange(4001) / rate_hz
    rates = run_derivative(df, np.sin(2 * np.pi * freq_hz * t))
    tk = t[1:]
    keep = tk > 5.0  # steady state
    design = np.column_stack([np.sin(2 * np.pi * freq_hz * tk[keep]),
                              np.cos(2 * np.pi * freq_hz * tk[keep])])
    (c_sin, c_cos), *_ = np.linalg.lstsq(design, rates[keep], rcond=None)
    gain, phase = math.hypot(c_sin, c_cos), math.atan2(c_cos, c_sin)
    # discrete frequency response of (1 − z⁻¹)/T · H_lpf(z)
    z = np.exp(1j * 2 * np.pi * freq_hz / rate_hz)
    expected = (1 - 1 / z) * rate_hz
    if cutoff_hz is not None:
        lpf = FirstOrderLowPass(cutoff_hz, rate_hz)
        expected *= lpf.b0 * (1 + 1 / z) / (1 + lpf.a1 / z)
    assert abs(gain - abs(expected)) < 1e-9 * abs(expected)
    assert abs(phase - np.angle(expected)) < 1e-9
    # and close to the continuous ideal ω/(1 + jω/ωc) at low frequency
    w = 2 * np.pi * freq_hz
    ideal = 1j * w if cutoff_hz is None else 1j * w / (1 + 1j * freq_hz / cutoff_hz)
    if freq_hz <= 3.0:
        assert abs(gain - abs(ideal)) < 0.02 * abs(ideal)
        assert abs(phase - np.angle(ideal)) < 0.1


def test_derivative_rejects_a_bad_cutoff_naming_it():
    with pytest.raises(ConfigError, match=r"DerivativeFilter\.cutoff_hz"):
        DerivativeFilter(120.0, 200.0)
    with pytest.raises(ConfigError, match=r"DerivativeFilter\.rate_hz"):
        DerivativeFilter(10.0, -5.0)


# -- Kalman tilt/gyro fusion -----------------------------------------------------------


def test_kalman_q_is_the_van_loan_discretisation():
    kf = TiltGyroKalman(rate_hz=50.0, q_theta=3e-4, q_bias=2e-3)
    t = 1.0 / 50.0
    a = np.array([[0.0, -1.0], [0.0, 0.0]])
    qc = np.diag([3e-4, 2e-3])
    m = scipy.linalg.expm(np.block([[-a, qc], [np.zeros((2, 2)), a.T]]) * t)
    phi = m[2:, 2:].T
    qd = phi @ m[:2, 2:]
    np.testing.assert_allclose(phi, [[1.0, -t], [0.0, 1.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose([[kf.q_tt, kf.q_tb], [kf.q_tb, kf.q_bb]], qd, rtol=1e-12, atol=0)


def filterpy_twin(kf: TiltGyroKalman, theta0: float, bias0: float) -> KalmanFilter:
    t = kf.period_s
    ref = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    ref.x = np.array([[theta0], [bias0]])
    ref.F = np.array([[1.0, -t], [0.0, 1.0]])
    ref.B = np.array([[t], [0.0]])
    ref.H = np.array([[1.0, 0.0]])
    ref.Q = np.array([[kf.q_theta * t + kf.q_bias * t ** 3 / 3, -kf.q_bias * t ** 2 / 2],
                      [-kf.q_bias * t ** 2 / 2, kf.q_bias * t]])
    ref.R = np.array([[kf.r_tilt]])
    ref.P = np.diag([kf.p0_theta, kf.p0_bias])
    return ref


def test_kalman_equals_filterpy_over_2000_random_steps_with_skipped_updates():
    kf = TiltGyroKalman(rate_hz=200.0, q_theta=2e-5, q_bias=1e-6, r_tilt=3e-4,
                        p0_theta=0.05, p0_bias=0.01)
    ref = filterpy_twin(kf, 0.02, -0.01)
    state = kf.initial_state(0.02, -0.01)
    rng = np.random.default_rng(20240601)
    skipped = 0
    for _ in range(2000):
        omega, z = float(rng.normal(0, 0.5)), float(rng.normal(0, 0.1))
        tilt_valid = bool(rng.random() > 0.2)
        skipped += not tilt_valid
        state, est = kf.step(state, omega, z, tilt_valid=tilt_valid)
        ref.predict(u=np.array([[omega]]))
        if tilt_valid:
            ref.update(np.array([[z]]))
            assert abs(est.innovation - ref.y[0, 0]) < 1e-12
            assert abs(est.innovation_var - ref.S[0, 0]) < 1e-12
            assert abs(est.nis - ref.y[0, 0] ** 2 / ref.S[0, 0]) < 1e-9 * max(1.0, est.nis)
        else:
            assert math.isnan(est.innovation) and math.isnan(est.nis)
        assert abs(est.theta - ref.x[0, 0]) < 1e-12
        assert abs(est.bias - ref.x[1, 0]) < 1e-12
        assert est.omega == omega - est.bias
        assert (state.theta, state.bias) == (est.theta, est.bias)
        p = np.array([[state.p_tt, state.p_tb], [state.p_tb, state.p_bb]])
        np.testing.assert_allclose(p, ref.P, rtol=0, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(p) >= 0.0)
    assert 300 < skipped < 500


def simulate_consistent(kf: TiltGyroKalman, n: int, rng: np.random.Generator):
    """Truth drawn from the filter's own model: gyro input, process noise ~ N(0, Q)."""
    t = kf.period_s
    q = np.array([[kf.q_tt, kf.q_tb], [kf.q_tb, kf.q_bb]])
    x = rng.multivariate_normal([0.0, 0.01], np.diag([kf.p0_theta, kf.p0_bias]))
    w = rng.multivariate_normal([0.0, 0.0], q, size=n)
    omega = 0.3 * np.sin(2 * np.pi * 0.7 * np.arange(n) * t)
    zs = []
    for k in range(n):
        x = np.array([x[0] + t * (omega[k] - x[1]), x[1]]) + w[k]
        zs.append(x[0] + rng.normal(0.0, math.sqrt(kf.r_tilt)))
    return omega, np.array(zs)


def test_kalman_nis_is_chi2_on_a_consistent_signal_and_large_after_an_unseen_tilt_step():
    kf = TiltGyroKalman()
    rng = np.random.default_rng(7)
    omega, zs = simulate_consistent(kf, 6000, rng)
    state = kf.initial_state(0.0, 0.01)
    nis = []
    for w, z in zip(omega, zs):
        state, est = kf.step(state, float(w), float(z))
        nis.append(est.nis)
    nis = np.array(nis[1000:])
    assert abs(nis.mean() - 1.0) < 0.1          # std of the mean ≈ sqrt(2/5000) = 0.02
    assert 0.001 < (nis > scipy.stats.chi2.ppf(0.99, 1)).mean() < 0.02
    # the tilt reading jumps 5° (about 9 σ of the innovation) while the gyro sees nothing
    _, est = kf.step(state, float(omega[-1]), float(zs[-1]) + math.radians(5.0))
    assert est.nis > scipy.stats.chi2.ppf(0.9999, 1)


def test_kalman_estimates_a_constant_gyro_bias_within_10_percent_in_30_s():
    kf = TiltGyroKalman(rate_hz=200.0)
    rng = np.random.default_rng(11)
    n = 30 * 200
    t = np.arange(n) / 200.0
    theta = 0.05 * np.sin(2 * np.pi * 0.5 * t)
    omega_true = 0.05 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)
    gyro = omega_true + 0.02 + rng.normal(0.0, 0.01, n)
    tilt = theta + rng.normal(0.0, 0.01, n)
    state = kf.initial_state(float(tilt[0]), 0.0)
    biases, thetas = [], []
    for g, z in zip(gyro, tilt):
        state, est = kf.step(state, float(g), float(z))
        biases.append(est.bias)
        thetas.append(est.theta)
    biases = np.array(biases)
    assert np.all(np.abs(biases[-2000:] - 0.02) < 0.002)   # the last 10 s, not one sample
    # and the fused angle is better than the raw tilt reading
    assert np.std(np.array(thetas[-2000:]) - theta[-2000:]) < 0.2 * np.std(tilt - theta)


def test_kalman_tilt_only_mode_uses_the_tilt_and_its_filtered_derivative():
    kf = TiltGyroKalman(tilt_rate_cutoff_hz=5.0)
    derivative = DerivativeFilter(5.0, kf.rate_hz)
    rng = np.random.default_rng(5)
    zs = 0.1 * np.sin(np.arange(600) / 40.0) + rng.normal(0, 0.002, 600)
    state = kf.initial_state(float(zs[0]), 0.004)
    dstate = derivative.initial_state(float(zs[0]))
    for k, z in enumerate(zs):
        gyro_valid = k < 300
        bias_before, p_bb_before = state.bias, state.p_bb
        state, est = kf.step(state, 123.0 if not gyro_valid else 0.0, float(z),
                             gyro_valid=gyro_valid)
        dstate, rate = derivative.step(dstate, float(z))
        if not gyro_valid:
            assert est.theta == z and est.omega == rate
            assert est.bias == bias_before
            assert (state.p_tt, state.p_tb) == (kf.r_tilt, 0.0)
            assert state.p_bb == p_bb_before + kf.q_bb
            assert math.isnan(est.innovation) and math.isnan(est.innovation_var)
    # the gyro comes back: the filter resumes from θ̂ = z, P = [[r, 0], [0, p_bb]]
    theta_last, bias, p_bb = state.theta, state.bias, state.p_bb
    state, est = kf.step(state, 0.05, float(zs[-1]))
    predicted = theta_last + kf.period_s * (0.05 - bias)
    assert est.innovation == float(zs[-1]) - predicted
    p_pred = kf.r_tilt + kf.period_s ** 2 * p_bb + kf.q_tt
    assert abs(est.innovation_var - (p_pred + kf.r_tilt)) < 1e-15


def test_kalman_tilt_derivative_follows_the_prediction_through_a_tilt_dropout():
    kf = TiltGyroKalman()
    derivative = DerivativeFilter(kf.tilt_rate_cutoff_hz, kf.rate_hz)
    state, dstate = kf.initial_state(0.0), derivative.initial_state(0.0)
    for k in range(300):
        tilt_valid = not 100 <= k < 200
        z = 0.001 * k
        state, est = kf.step(state, 0.2, z if tilt_valid else float("nan"),
                             tilt_valid=tilt_valid)
        dstate, _ = derivative.step(dstate, z if tilt_valid else est.theta)
        assert state.tilt_rate == dstate


def test_kalman_both_sensors_invalid_is_a_device_fault():
    kf = TiltGyroKalman()
    with pytest.raises(DeviceFault, match="both gyro and tilt"):
        kf.step(kf.initial_state(), 0.0, 0.0, gyro_valid=False, tilt_valid=False)


def test_kalman_predict_only_grows_the_angle_variance():
    kf = TiltGyroKalman()
    state = kf.initial_state()
    for _ in range(200):
        state, _ = kf.step(state, 0.0, 0.0)
    settled = state.p_tt
    for _ in range(50):
        state, est = kf.step(state, 0.1, float("nan"), tilt_valid=False)
    assert state.p_tt > settled
    assert est.omega == 0.1 - est.bias


@pytest.mark.parametrize("kwargs, name", [
    ({"r_tilt": 0.0}, "r_tilt"), ({"r_tilt": -1e-4}, "r_tilt"),
    ({"q_theta": -1e-6}, "q_theta"), ({"q_bias": float("nan")}, "q_bias"),
    ({"p0_theta": -1.0}, "p0_theta"), ({"rate_hz": 0.0}, "rate_hz"),
    ({"tilt_rate_cutoff_hz": 100.0}, "tilt_rate_cutoff_hz"),
])
def test_kalman_rejects_bad_parameters_naming_them(kwargs, name):
    with pytest.raises(ConfigError, match=rf"TiltGyroKalman\.{name}"):
        TiltGyroKalman(**kwargs)


def test_kalman_works_on_candidate_arrays_bit_identically():
    kf = TiltGyroKalman()
    rng = np.random.default_rng(9)
    gyro, tilt = rng.normal(0, 0.2, (400, 2)), rng.normal(0, 0.05, (400, 2))
    flags = rng.random(400) > 0.1
    theta0 = np.array([0.01, -0.02])
    start = kf.initial_state(0.0)
    state = start._replace(theta=theta0.copy(), bias=np.zeros(2),
                           p_tt=np.full(2, start.p_tt), p_tb=np.zeros(2),
                           p_bb=np.full(2, start.p_bb),
                           tilt_rate=kf.tilt_rate.initial_state(theta0.copy()))
    thetas = []
    for k in range(400):
        state, est = kf.step(state, gyro[k], tilt[k], tilt_valid=bool(flags[k]))
        thetas.append(est.theta)
    for j in range(2):
        s = kf.initial_state(float(theta0[j]))
        for k in range(400):
            s, e = kf.step(s, float(gyro[k, j]), float(tilt[k, j]), tilt_valid=bool(flags[k]))
            assert e.theta == thetas[k][j]


def test_default_cutoffs_are_valid_at_the_default_rate_and_monotone():
    for cutoff in (DEFAULT_THETA_CUTOFF_HZ, DEFAULT_OMEGA_CUTOFF_HZ, DEFAULT_DELTA_DOT_CUTOFF_HZ):
        lpf = FirstOrderLowPass(cutoff, DEFAULT_RATE_HZ)
        assert -1.0 < lpf.a1 < 0.0   # pole −a1 in (0, 1): monotone step response


@pytest.mark.parametrize("cls", [FirstOrderLowPass, DerivativeFilter, TiltGyroKalman])
def test_parameter_fields_carry_loader_metadata_with_defaults_in_range(cls):
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        meta = f.metadata
        assert {"max", "unit", "doc"} <= set(meta) and ("min" in meta) != ("gt" in meta), f.name
        if f.default is not dataclasses.MISSING and f.default is not None:
            assert f.default <= meta["max"], f.name
            assert f.default >= meta["min"] if "min" in meta else f.default > meta["gt"]
