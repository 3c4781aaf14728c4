"""The log holds the regulators' every input: Cθ and Cδ recomputed from the logged fields alone.

A speed-limited ride (supervisor.speed_max = 0.3 m/s, so the supervisor's pushback tilts the
setpoint θ_ref back) that loses its handlebar pot at 7 s (no steering from then on) is
recorded, and both laws (30)/(28) and (32)/(29) are evaluated with numpy from nothing but
the log: the estimates, θ_ref, the steering flag, the gains and t logged at the cycle before
(Step 5 adapts them after the output), and the logged configuration's P and tanh
parameters.  No htv code computes any of it."""

import dataclasses
import math
import pathlib

import numpy as np
import pytest

from cli_runner import htv
from replay.offline import engine
from replay.log.reader import RideLog

#: the pitch law's setpoint moves only while the supervisor pushes back
SPEED_MAX = 0.3
TOLERANCE = 1e-9  # [N·m], and for s [rad·s²]
DATA = pathlib.Path(__file__).resolve().parent.parent / "data"


@pytest.fixture(scope="module")
def pushback_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("pushback") / "ride.mcap"
    # on the commands' speed (supervisor.speed_source): the ride-end stop does not end within --stop-time and is
    # cut, so every disengaged cycle is one before the motors first engaged (on the encoders it ends at rest)
    proc = htv("ride", "--duration", "10", "--fast", "--set", f"supervisor.speed_max={SPEED_MAX}",
               "--set", "supervisor.speed_source=commands",
               "--fault", "pot:disconnect@7", "--out", str(path), "--stop-time", "2")
    assert proc.returncode == 3, proc.stderr  # without the pot the stop is cut after --stop-time
    log = RideLog.open(path)
    return log, engine.load_ride(log)


def _column(ride, name):
    return np.asarray(ride.values[name])


def _law(config: dict, x, xdot, kp, kd, k, t):
    """u = −K̂P·x − K̂D·ẋ + u_s (6)/(17) with the robust term of the logged configuration
    (``config``: one channel of the log's ``htv.config``), and s = P12·x + P22·ẋ with P of
    Remark 1 (P12 = 1/(2ωn²), P22 = (ωn² + 1)/(4ξωn³))."""
    wn, xi = config["omega_n"], config["xi"]
    s = x / (2.0 * wn ** 2) + xdot * (wn ** 2 + 1.0) / (4.0 * xi * wn ** 3)
    if config["robust"] == "tanh":            # (28)/(29)
        u_s = -k * np.tanh(np.minimum(config["tanh_a"] + config["tanh_b"] * t, config["tanh_cap"]) * s)
    elif config["robust"] == "sign":          # (14)/(24)
        u_s = -k * np.sign(s)
    else:
        u_s = np.zeros_like(s)
    return -kp * x - kd * xdot + u_s, s


def _previous(ride, channel: str, key: str):
    """The logged ``regulator.CHANNEL.KEY`` of the cycle before each cycle 1, 2, …"""
    return _column(ride, f"regulator.{channel}.{key}")[:-1]


def test_the_pitch_torque_follows_from_the_logged_inputs(pushback_log):
    log, ride = pushback_log
    theta_ref = _column(ride, "regulator.theta_ref")
    engaged = _column(ride, "regulator.engaged")
    assert np.abs(theta_ref[engaged]).max() > math.radians(1.0)   # the pushback acted
    assert engaged.sum() > 1000
    x = (_column(ride, "estimate.theta") - theta_ref)[1:]
    omega, gains = _column(ride, "estimate.omega")[1:], [_previous(ride, "pitch", key)
                                                           for key in ("kp_hat", "kd_hat", "k_robust", "t")]
    c_theta, s = _law(log.config["pitch"], x, omega, *gains)
    finite = _column(ride, "finite")[1:]
    assert finite.all()
    assert np.abs(s - _column(ride, "regulator.pitch.s")[1:]).max() < TOLERANCE
    assert np.abs(c_theta - _column(ride, "c_theta")[1:]).max() < TOLERANCE
    # θ_ref is needed: regulating θ̂ to 0 misses the logged torque where the setpoint moved;
    # and t: the robust slope a + b·t with t = 0 misses it too (by 0.13 N·m)
    wrong, _ = _law(log.config["pitch"], x + theta_ref[1:], omega, *gains)
    assert np.abs(wrong - _column(ride, "c_theta")[1:]).max() > 1.0
    wrong, _ = _law(log.config["pitch"], x, omega, *gains[:3], 0.0 * gains[3])
    assert np.abs(wrong - _column(ride, "c_theta")[1:]).max() > 1e-3


def test_the_yaw_torque_follows_from_the_logged_inputs_and_is_zero_without_steering(pushback_log):
    log, ride = pushback_log
    steering = _column(ride, "regulator.steering")[1:]
    engaged = _column(ride, "regulator.engaged")[1:]
    assert (engaged & steering).sum() > 500 and (engaged & ~steering).sum() > 500   # the pot failed at 7 s
    c_delta, s = _law(log.config["yaw"], _column(ride, "estimate.delta")[1:], _column(ride, "estimate.delta_dot")[1:],
                      *(_previous(ride, "yaw", key) for key in ("kp_hat", "kd_hat", "k_robust", "t")))
    logged = _column(ride, "c_delta")[1:]
    assert np.abs(s - _column(ride, "regulator.yaw.s")[1:]).max() < TOLERANCE
    assert np.abs(c_delta[steering] - logged[steering]).max() < TOLERANCE
    assert np.all(logged[~steering] == 0.0)
    # without steering the yaw regulator keeps its gains and its time
    kept = np.flatnonzero(~steering) + 1
    for key in ("kp_hat", "kd_hat", "k_robust", "t"):
        column = _column(ride, f"regulator.yaw.{key}")
        assert np.all(column[kept] == column[kept - 1]), key


def test_disengaged_cycles_are_flagged_and_hold_the_motors(pushback_log):
    _, ride = pushback_log
    engaged = _column(ride, "regulator.engaged")
    changes = sorted(ride.supervisor)
    modes = np.empty(ride.cycles, dtype=object)
    for k, until in zip(changes, changes[1:] + [ride.cycles]):
        modes[k:until] = ride.supervisor[k][0]
    assert set(modes[~engaged]) == {"ARMING"} and (~engaged).sum() > 50
    assert set(modes[engaged]) == {"RUNNING", "LIMITED", "SAFETY_SHUTDOWN"}
    brake, left, right = _column(ride, "brake"), _column(ride, "duty_left"), _column(ride, "duty_right")
    assert brake[~engaged].all() and not np.any(left[~engaged]) and not np.any(right[~engaged])
    assert not brake[engaged].any()
    # no adaptation while disengaged: the gains and the time stay at their initial values
    arming = np.flatnonzero(~engaged)
    for channel in ("pitch", "yaw"):
        for key in ("kp_hat", "kd_hat", "k_robust", "t"):
            column = _column(ride, f"regulator.{channel}.{key}")
            assert np.all(column[arming] == column[0]), (channel, key)
    assert _column(ride, "regulator.pitch.t")[-1] > 5.0


def test_the_check_compares_the_new_fields(pushback_log):
    _, ride = pushback_log
    result = engine.replay(ride)
    assert engine.compare(ride, result).exact
    flags = list(ride.values["regulator.engaged"])
    flags[7] = not flags[7]
    edited = dataclasses.replace(ride, values={**ride.values, "regulator.engaged": tuple(flags)})
    report = engine.compare(edited, result)
    first = report.first_mismatch
    assert report.mismatches == 1 and (first.field, first.cycle) == ("regulator.engaged", 7)


def test_a_log_recorded_before_the_fields_loads_without_them():
    ride = engine.load_ride(RideLog.open(DATA / "fmt2-excited.mcap"))
    assert not set(engine.OPTIONAL_FIELDS) & set(ride.values)
    assert set(ride.values) == set(engine.FIELDS) - set(engine.OPTIONAL_FIELDS)
