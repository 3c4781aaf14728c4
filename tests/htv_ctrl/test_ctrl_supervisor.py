"""The safety supervisor, pure: modes, thresholds, events, determinism; and the controller
inputs it drives (θ_ref, steering, disengaged cycles, the tilt observer)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from htv_ctrl.config import ControllerConfig
from htv_ctrl.controller import Controller, Measurements, TiltObserver
from htv_ctrl.errors import ConfigError
from htv_ctrl.model import G, RIDERS, linearise, vehicle_params
from htv_ctrl.supervisor import ENGAGED, Fault, Level, Mode, Supervisor, SupervisorInputs

CFG = ControllerConfig()
SUP = CFG.supervisor
T = CFG.period_s
CTRL = Controller(CFG)
BASE = CTRL.output(CTRL.initial_state(), Measurements(0.0, 0.0, 0.0, 25.0))
OK = Measurements(0.0, 0.0, 0.0, 25.0)


def cycles(seconds):
    return math.ceil(seconds * CFG.rate_hz - 1e-9)


def cycle(theta=0.0, omega=0.0, nis=0.0, speed=0.0, duty=0.1, finite=True):
    """A controller output with the given estimates, NIS, speed [m/s] and duties."""
    wheel = speed / CFG.drive.wheel_radius
    return BASE._replace(theta=theta, omega=omega, nis=nis, omega_left=wheel, omega_right=wheel,
                         duty_left=duty, duty_right=duty, finite=finite)


class Run:
    """Steps a supervisor and checks, every cycle, that each mode change comes with its
    event and that no non-engaged decision lets a duty through.  The measurements are
    healthy (a gyro that is not frozen, 25 V) unless told: ``battery`` [V] and the
    ``*_ok`` flags, or ``meas`` as given."""

    def __init__(self, *settings):
        self.cfg = ControllerConfig().with_settings(list(settings))
        self.sup = Supervisor.for_controller(self.cfg)
        self.state = self.sup.initial_state()
        self.decisions = []
        self._k = 0

    def step(self, n=1, cyc=None, missed=0, meas=None, battery=25.0, **flags):
        for _ in range(n):
            self._k += 1
            m = meas if meas is not None else Measurements(1e-4 * (self._k % 5), 1e-4 * (self._k % 7), 0.0, battery,
                                                           **flags)
            before = self.state.mode
            self.state, d = self.sup.step(self.state, SupervisorInputs(m, cyc or cycle(), missed))
            self.decisions.append(d)
            mode_events = [e for e in d.events if e.name == d.mode.name.lower()]
            if d.mode != before:
                assert len(mode_events) == 1 and f"{before.name} → {d.mode.name}" in mode_events[0].message
            else:
                assert not [e for e in d.events if "→" in e.message]
            assert d.engaged == (d.mode in ENGAGED)
            if not d.engaged:
                assert (d.duty_left, d.duty_right, d.brake) == (0.0, 0.0, True)
        return d

    def events(self):
        return [e.name for d in self.decisions for e in d.events]

    def arm(self):
        self.step(n=cycles(self.cfg.supervisor.arm_s) + 1)
        assert self.state.mode == Mode.RUNNING
        return self


# -- arming -------------------------------------------------------------------------------
def test_motors_engage_only_after_upright_and_still_for_arm_s():
    run = Run()
    n = cycles(SUP.arm_s)
    d = run.step(n=n)
    assert d.mode == Mode.ARMING and run.events() == ["arming"]
    d = run.step()
    assert d.mode == Mode.RUNNING and d.engaged and not d.brake and d.duty_left == 0.1
    assert run.decisions[0].events[0].level == Level.INFO


@pytest.mark.parametrize("theta,omega,reason", [
    (math.radians(4.0), 0.0, "|pitch| 4.0° not below 3°"),
    (0.0, math.radians(8.0), "|pitch rate| 8.0°/s not below 5°/s"),
    (math.nan, 0.0, "no pitch estimate"),
])
def test_arming_restarts_when_the_vehicle_tips_or_moves(theta, omega, reason):
    run = Run()
    run.step(n=50)
    d = run.step(cyc=cycle(theta=theta, omega=omega, finite=math.isfinite(theta)))
    assert d.mode == Mode.DISARMED and reason in d.events[0].message
    run.step(n=cycles(SUP.arm_s))
    assert run.state.mode == Mode.ARMING         # the full arm_s again
    assert run.step().mode == Mode.RUNNING


# -- falls, lost streams, faults: motors off in the same cycle ---------------------------------
@pytest.mark.parametrize("sign", [1, -1])
def test_a_fall_cuts_the_motors_at_once_and_latches_until_rearmed_upright(sign):
    run = Run().arm()
    assert run.step(cyc=cycle(theta=sign * (SUP.fall_pitch + 1e-3))).engaged   # one cycle may be an outlier
    d = run.step(cyc=cycle(theta=sign * (SUP.fall_pitch + 1e-3)))            # off in the second
    assert d.mode == Mode.FALLEN and d.events[-1].level == Level.ERROR and "beyond 15°" in d.events[-1].message
    d = run.step(n=400, cyc=cycle(omega=math.radians(30.0)))   # upright again but moving: latched
    assert d.mode == Mode.FALLEN
    run.step(n=cycles(SUP.arm_s) + 1)
    assert run.state.mode == Mode.RUNNING
    assert run.events() == ["arming", "running", "fallen", "arming", "running"]


def test_a_lost_stream_zeroes_the_duty_in_the_same_cycle():
    run = Run().arm()
    assert run.step(missed=SUP.stream_lost_periods - 1).engaged
    d = run.step(missed=SUP.stream_lost_periods)
    assert d.mode == Mode.STREAM_LOST and f"no sample for {SUP.stream_lost_periods} periods" in d.events[0].message
    run.step(n=cycles(SUP.arm_s) + 1)            # samples again, upright and still: re-armed
    assert run.state.mode == Mode.RUNNING


@pytest.mark.parametrize("bad,why", [
    (cycle(theta=math.nan, finite=False), "no pitch estimate"),
    (cycle(duty=math.inf), "non-finite controller output"),
])
def test_a_cycle_without_a_usable_output_is_a_fault(bad, why):
    run = Run().arm()
    d = run.step(cyc=bad)
    assert d.mode == Mode.FAULT and why in d.events[0].message and not d.engaged


# -- sensor faults -----------------------------------------------------------------------------
@pytest.mark.parametrize("sensor,remaining", [("tilt", "balancing on the gyro"),
                                              ("gyro", "balancing on the tilt sensor")])
def test_a_flagged_pitch_sensor_must_persist_for_sensor_fault_s_then_degrades(sensor, remaining):
    n = cycles(SUP.sensor_fault_s)
    bad = {f"{sensor}_ok": False}
    run = Run().arm()
    run.step(n=n - 1, **bad)
    assert run.step().mode == Mode.RUNNING                  # a break resets the count
    run.step(n=n - 1, **bad)
    d = run.step(**bad)
    assert d.mode == Mode.DEGRADED and [e.name for e in d.events] == [f"{sensor}_fault", "degraded"]
    assert remaining in d.events[1].message and d.events[0].level == Level.ERROR
    trusted = run.sup.trusted(run.state, OK)                # latched: masked even when it reads fine
    assert getattr(trusted, f"{sensor}_ok") is False and trusted.pot_ok
    assert run.sup.trusted(Run().state, OK) is OK


def test_disagreement_distrusts_the_gyro_after_nis_s_of_slow_motion():
    n = cycles(SUP.nis_s)
    high = SUP.nis_threshold * 1.01
    run = Run("supervisor.nis_filter_s=0", "supervisor.disagreement_masks_gyro=true").arm()   # format 2 rules
    run.step(n=n - 1, cyc=cycle(nis=high))
    run.step()
    run.step(n=3 * n, cyc=cycle(nis=high, omega=SUP.nis_rate_max * 1.01))   # fast pitch motion: not counted
    run.step(n=3 * n, cyc=cycle(nis=math.nan))                            # no tilt update: not counted
    assert run.state.mode == Mode.RUNNING
    run.step(n=n - 1, cyc=cycle(nis=high))
    d = run.step(cyc=cycle(nis=high))
    assert [e.name for e in d.events] == ["sensor_disagreement", "degraded"]
    assert run.sup.trusted(run.state, OK).gyro_ok is False


def test_the_averaged_nis_rides_out_single_outliers_and_catches_a_lasting_disagreement():
    run = Run().arm()
    for _ in range(5):                                    # a rider's swing: one huge sample in 2 s
        run.step(cyc=cycle(nis=20.0 * SUP.nis_threshold))
        run.step(n=399, cyc=cycle(nis=0.2))
    assert run.state.mode == Mode.RUNNING and not run.state.faults
    run.step(n=cycles(SUP.nis_filter_s * 3 + SUP.nis_s), cyc=cycle(nis=2.0 * SUP.nis_threshold))
    assert run.state.mode == Mode.DEGRADED and "sensor_disagreement" in run.events()
    assert run.sup.trusted(run.state, OK).gyro_ok       # stopping on both sensors (disagreement_masks_gyro false)


def test_a_frozen_tilt_reading_while_the_vehicle_pitches_counts_as_failed():
    n = cycles(SUP.tilt_stuck_s)
    run = Run().arm()
    for k in range(3 * n):                                     # unchanged and still: not a fault
        run.step(meas=Measurements(0.0123, 1e-4 * (k % 7), 0.0, 25.0), cyc=cycle(omega=0.0))
    assert run.state.mode == Mode.RUNNING
    for k in range(n):                                         # 10°/s for tilt_stuck_s, reading frozen
        run.step(meas=Measurements(0.0123, 1e-4 * (k % 7), 0.0, 25.0), cyc=cycle(omega=math.radians(10.0)))
    assert run.state.mode == Mode.DEGRADED and "tilt_fault" in run.events()
    assert run.sup.trusted(run.state, OK).tilt_ok is False


def test_a_lost_battery_reading_limits_the_speed_with_an_event():
    run = Run().arm()
    run.step(n=cycles(0.5), battery=25.0)
    run.step(n=cycles(SUP.sensor_fault_s), battery=math.nan)
    assert run.state.mode == Mode.LIMITED and "battery_sensor_fault" in run.events()


def test_a_fall_needs_the_pitch_heading_away_until_fall_pitch_certain():
    beyond = SUP.fall_pitch + 1e-3
    run = Run().arm()
    run.step(n=5, cyc=cycle(theta=beyond, omega=-0.5))   # beyond, but coming back upright: riding on
    assert run.state.mode == Mode.RUNNING
    run.step(n=2, cyc=cycle(theta=SUP.fall_pitch_certain + 1e-3, omega=-0.5))
    assert run.state.mode == Mode.FALLEN


@pytest.mark.parametrize("stop,why", [(1, "ride time over"), (2, "operator stop")])
def test_a_stop_request_brings_the_vehicle_to_rest_then_disarms(stop, why):
    from htv_ctrl.supervisor import StopRequest

    run = Run().arm()
    sup_inputs = SupervisorInputs(OK, cycle(speed=1.0), 0, 0, int(StopRequest(stop)))
    run.state, d = run.sup.step(run.state, sup_inputs)
    assert d.mode == Mode.SAFETY_SHUTDOWN and d.engaged and why in d.events[-1].message
    for _ in range(cycles(SUP.stop_hold_s) + 1):         # stopped and upright
        run.state, d = run.sup.step(run.state, sup_inputs._replace(cycle=cycle()))
    assert d.mode == Mode.DISARMED and d.brake
    for _ in range(cycles(SUP.arm_s) * 2):               # no re-arming while the stop is asked for
        run.state, d = run.sup.step(run.state, sup_inputs._replace(cycle=cycle()))
    assert d.mode == Mode.DISARMED


def test_device_status_changes_are_events_and_its_fallback_is_not_fought():
    from htv_ctrl.device_status import Status

    run = Run().arm()
    armed = int(Status.ARMED)
    run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=armed))
    run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=armed | int(Status.ADC_OVERRUN)))
    assert d.engaged and [e.name for e in d.events] == ["device_status"] and "ADC overrun" in d.events[0].message
    fallback = armed | int(Status.WATCHDOG_TRIPPED | Status.FALLBACK)
    run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=fallback))
    assert d.mode == Mode.DEVICE_FALLBACK and not d.engaged and not d.brake      # hands off, no brake
    for _ in range(cycles(SUP.arm_s) * 2):                                       # the device does not hear us
        run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=fallback))
    assert d.mode == Mode.DEVICE_FALLBACK
    fallback &= ~int(Status.WATCHDOG_TRIPPED)                                    # it does again: take over
    for _ in range(cycles(SUP.arm_s) + 2):
        run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=fallback))
    assert d.mode == Mode.RUNNING
    run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=fallback | int(Status.BROWNOUT)))
    assert "brownout" in [e.name for e in d.events] and d.mode == Mode.SAFETY_SHUTDOWN


def test_no_arming_while_the_device_reports_an_adc_overrun():
    from htv_ctrl.device_status import Status

    run = Run()
    overrun = int(Status.ARMED | Status.ADC_OVERRUN)
    for _ in range(cycles(SUP.arm_s) * 2):
        run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=overrun))
    assert d.mode == Mode.DISARMED
    for _ in range(cycles(SUP.arm_s) + 2):
        run.state, d = run.sup.step(run.state, SupervisorInputs(OK, cycle(), device_status=int(Status.ARMED)))
    assert d.mode == Mode.RUNNING


def test_a_yaw_error_the_drive_cannot_take_out_is_a_logged_drive_fault():
    run = Run().arm()
    run.step(n=cycles(SUP.steer_error_s) - 1, cyc=cycle()._replace(delta=SUP.steer_error_max * 1.1, steering=True))
    run.step(cyc=cycle()._replace(delta=-0.5 * SUP.steer_error_max, steering=True))     # back within: the count restarts
    assert not run.state.faults
    run.step(n=cycles(SUP.steer_error_s), cyc=cycle()._replace(delta=SUP.steer_error_max * 1.1, steering=True))
    assert run.events()[-1] == "drive_fault" and run.state.mode == Mode.RUNNING      # logged, riding on


def test_a_frozen_gyro_reading_while_riding_counts_as_failed():
    frozen = Measurements(0.0, 0.0123, 0.0, 25.0)
    n = cycles(SUP.gyro_stuck_s)
    run = Run()
    run.step(n=3 * n, meas=frozen, cyc=cycle(theta=0.2))   # quiet while not riding: not counted
    run.arm()
    run.step(n=n, meas=frozen)                       # the first reading, then n − 1 periods unchanged
    assert run.state.mode == Mode.RUNNING
    d = run.step(meas=frozen)
    assert d.mode == Mode.DEGRADED and "frozen at 0.0123 rad/s" in d.events[0].message


def test_a_pot_fault_stops_steering_and_limits_speed_but_rides_on():
    run = Run().arm()
    d = run.step(n=cycles(SUP.sensor_fault_s), pot_ok=False)
    assert d.mode == Mode.LIMITED and not d.steer and run.events()[-2:] == ["pot_fault", "limited"]
    assert run.decisions[-1].events[0].level == Level.WARNING
    d = run.step(n=cycles(60.0), cyc=cycle(speed=0.8))
    assert d.mode == Mode.LIMITED and d.engaged and not d.steer
    assert d.speed_limit == SUP.limited_speed_max


# -- the safety shutdown -------------------------------------------------------------------------
def test_safety_shutdown_ramps_the_speed_limit_to_zero_stops_and_disarms_for_good():
    run = Run().arm()
    run.step(n=10, cyc=cycle(speed=1.6))
    d = run.step(n=cycles(SUP.sensor_fault_s), tilt_ok=False, cyc=cycle(speed=1.6))
    assert d.mode == Mode.DEGRADED
    entry = d.speed_limit
    assert entry == pytest.approx(1.6 - SUP.shutdown_decel * T)          # a ramp from the speed, not a step
    d = run.step(n=20, tilt_ok=False, cyc=cycle(speed=1.6))
    assert d.speed_limit == pytest.approx(entry - 20 * SUP.shutdown_decel * T)
    assert d.theta_ref < 0.0                                             # pushback: tilt back
    d = run.step(n=cycles(SUP.warning_s) - 21, tilt_ok=False, cyc=cycle(speed=1.0))
    assert d.mode == Mode.DEGRADED
    d = run.step(tilt_ok=False, cyc=cycle(speed=1.0))
    assert d.mode == Mode.SAFETY_SHUTDOWN and d.events[0].level == Level.WARNING
    d = run.step(n=cycles(1.0 / SUP.shutdown_decel), tilt_ok=False, cyc=cycle(speed=0.5))
    assert d.speed_limit == 0.0 and d.engaged and d.theta_ref < 0.0
    d = run.step(n=cycles(SUP.stop_hold_s) - 1, tilt_ok=False, cyc=cycle(speed=0.05))
    assert d.mode == Mode.SAFETY_SHUTDOWN
    d = run.step(tilt_ok=False, cyc=cycle(speed=0.05))
    assert d.mode == Mode.DISARMED and "shutdown complete" in d.events[0].message
    run.step(n=cycles(5.0))                                              # the fault is latched: no arming
    assert run.state.mode == Mode.DISARMED
    assert run.events() == ["arming", "running", "tilt_fault", "degraded", "safety_shutdown", "disarmed"]


def test_a_shutdown_that_does_not_stop_raises_an_error_and_keeps_balancing():
    run = Run().arm()
    run.step(n=cycles(SUP.sensor_fault_s), gyro_ok=False, cyc=cycle(speed=1.0))
    run.step(n=cycles(SUP.shutdown_s) - 1, gyro_ok=False, cyc=cycle(speed=1.0))
    assert "shutdown_overdue" not in run.events()
    d = run.step(gyro_ok=False, cyc=cycle(speed=1.0))
    assert [e.name for e in d.events] == ["shutdown_overdue"] and d.events[0].level == Level.ERROR
    assert d.mode == Mode.SAFETY_SHUTDOWN and d.engaged


# -- pushback ------------------------------------------------------------------------------------------
def test_pushback_tilts_back_above_the_limit_bounded_and_rate_limited_and_lets_go_within_it():
    run = Run("supervisor.speed_max=1.0").arm()
    refs = [run.step(cyc=cycle(speed=3.0)).theta_ref for _ in range(cycles(10.0))]
    steps = np.diff([0.0] + refs)
    assert np.all(steps <= 0.0) and np.all(-steps <= SUP.pushback_rate * T + 1e-15)
    assert refs[-1] == -SUP.pushback_max
    refs = [run.step(cyc=cycle(speed=0.5)).theta_ref for _ in range(cycles(10.0))]
    assert abs(refs[-1]) < 1e-3
    refs = [run.step(cyc=cycle(speed=-2.0)).theta_ref for _ in range(cycles(2.0))]
    assert refs[-1] > 0.0                      # too fast backwards: tilt forward


# -- battery ---------------------------------------------------------------------------------------------
def test_the_battery_is_filtered_then_limits_speed_then_shuts_down():
    run = Run().arm()
    run.step(n=cycles(0.2), battery=22.0)               # a load sag: ridden out
    run.step(n=cycles(2.0))
    run.step(n=cycles(SUP.sensor_fault_s) - 1, battery=math.nan)   # a glitch shorter than sensor_fault_s
    assert run.state.mode == Mode.RUNNING
    assert run.state.mode == Mode.RUNNING
    v0 = run.state.battery_v
    crossing = -SUP.battery_filter_s * math.log((SUP.battery_low_v - 23.6) / (v0 - 23.6))
    run.step(n=cycles(crossing) - 2, battery=23.6)
    assert run.state.mode == Mode.RUNNING
    d = run.step(n=3, battery=23.6)
    assert d.mode == Mode.LIMITED and run.events()[-2:] == ["battery_low", "limited"]
    run.step(n=cycles(5.0), battery=23.0)
    assert run.events()[-3:] == ["battery_empty", "safety_shutdown", "disarmed"]
    shutdown = [e for d in run.decisions for e in d.events if e.name == "safety_shutdown"][0]
    assert "LIMITED → SAFETY_SHUTDOWN: battery 23.40 V below 23.4 V" in shutdown.message


def test_an_empty_battery_refuses_to_arm():
    run = Run()
    d = run.step(n=cycles(5.0), battery=23.0)
    assert d.mode == Mode.DISARMED and run.events() == ["battery_low", "battery_empty"]


# -- determinism and finiteness ----------------------------------------------------------------------------
def _random_inputs(seed, n=3000):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        meas = Measurements(0.0, float(rng.normal(0, 0.01)), 0.0, float(rng.uniform(22.5, 25.5)),
                            bool(rng.random() > 0.01), bool(rng.random() > 0.01), bool(rng.random() > 0.01))
        cyc = cycle(theta=float(rng.normal(0, 0.05)), omega=float(rng.normal(0, 0.05)),
                    nis=float(rng.exponential(0.2)), speed=float(rng.normal(0.5, 1.0)))
        out.append(SupervisorInputs(meas, cyc, int(rng.random() < 0.002) * (SUP.stream_lost_periods + 2)))
    return out


def test_same_inputs_give_the_same_decisions():
    inputs = _random_inputs(4)

    def run():
        sup = Supervisor.for_controller(CFG)
        state, decisions = sup.initial_state(), []
        for i in inputs:
            state, d = sup.step(state, i)
            decisions.append(d)
        return state, decisions

    (s1, d1), (s2, d2) = run(), run()
    assert s1 == s2 and d1 == d2
    assert len({d.mode for d in d1}) > 2          # the inputs did exercise the machine


_value = st.one_of(st.floats(-0.1, 0.1), st.sampled_from([math.nan, math.inf, -math.inf]),
                   st.floats(allow_nan=True, allow_infinity=True))
_measurements = st.builds(Measurements, _value, _value, _value, st.one_of(st.floats(20.0, 26.0), _value),
                          st.booleans(), st.booleans(), st.booleans())


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_measurements, st.integers(0, 10)), min_size=1, max_size=60))
def test_no_non_finite_duty_ever_leaves_the_supervisor(steps):
    """Armed on healthy measurements, then anything: NaN, ±inf, huge values, any flags."""
    sup = Supervisor.for_controller(CFG)
    ctrl_state, sup_state = CTRL.initial_state(), sup.initial_state()
    healthy = [(Measurements(0.0, 1e-4 * (k % 7), 0.0, 25.0), 0) for k in range(cycles(SUP.arm_s) + 1)]
    for k, (meas, missed) in enumerate(healthy + steps):
        out = CTRL.output(ctrl_state, sup.trusted(sup_state, meas), sup_state.theta_ref, sup_state.steer)
        sup_state, d = sup.step(sup_state, SupervisorInputs(meas, out, missed))
        assert k != len(healthy) - 1 or d.mode == Mode.RUNNING
        assert math.isfinite(d.duty_left) and math.isfinite(d.duty_right)
        assert abs(d.duty_left) <= CFG.limits.duty_max and abs(d.duty_right) <= CFG.limits.duty_max
        assert math.isfinite(d.theta_ref) and abs(d.theta_ref) <= SUP.pushback_max
        ctrl_state = CTRL.advance(ctrl_state, out, d.engaged)


# -- the controller's inputs from the supervisor -------------------------------------------------------------
def test_theta_ref_shifts_the_regulated_pitch_and_steer_off_holds_yaw():
    state = CTRL.initial_state()
    meas = Measurements(0.03, 0.1, 0.2, 24.0)
    ref = math.radians(-2.0)
    out = CTRL.output(state, meas, theta_ref=ref)
    assert out.theta_ref == ref
    assert out.c_theta == pytest.approx(CTRL.pitch.control(state.pitch, out.theta - ref, out.omega), rel=1e-12)
    assert out.s_pitch == pytest.approx(CTRL.pitch.switching(out.theta - ref, out.omega), rel=1e-12)
    assert out.c_theta != pytest.approx(CTRL.output(state, meas).c_theta)
    held = CTRL.output(state, meas, steer=False)
    assert held.c_delta == 0.0 and held.c_left == held.c_right and not held.steering
    assert CTRL.advance(state, held).yaw == state.yaw          # no yaw adaptation without steering
    assert CTRL.output(state, meas._replace(pot_ok=False)).c_delta == 0.0


def test_a_disengaged_cycle_adapts_nothing_and_puts_the_wheel_commands_at_rest():
    ctrl = Controller(CFG.with_settings(["pitch.gamma=-1e6"]))
    state = ctrl.initial_state()
    out = ctrl.output(state, Measurements(0.05, 0.2, 0.1, 24.0))
    idle = ctrl.advance(state, out, engaged=False)
    assert (idle.pitch.kp_hat, idle.pitch.kd_hat, idle.pitch.k_robust) == \
        (state.pitch.kp_hat, state.pitch.kd_hat, state.pitch.k_robust)
    assert (idle.pitch.x_prev, idle.pitch.xdot_prev) == (out.theta, out.omega)
    assert idle.omega_left == idle.omega_right == idle.accel == 0.0 and idle.observer.torque == 0.0
    assert ctrl.advance(state, out).pitch.kp_hat != state.pitch.kp_hat


def test_without_any_pitch_sensor_the_cycle_has_no_estimate_and_zero_duty():
    state = CTRL.initial_state()
    out = CTRL.output(state, Measurements(0.1, 0.1, 0.0, 24.0, tilt_ok=False, gyro_ok=False))
    assert not out.finite and math.isnan(out.theta) and out.duty_left == out.duty_right == 0.0
    assert out.estimator == state.estimator and CTRL.advance(state, out).pitch == state.pitch


def test_the_tilt_observer_tracks_pitch_rate_and_lean_from_the_accelerometer_alone():
    """A linearised vehicle (the nominal rider's A23, A43, B2, B4) leaning λ, balanced by
    state feedback on its true state; the observer sees only what an accelerometer at
    the tilt height reads, sin θ − (v̇ + h θ̈)/g, and the torque."""
    lin = linearise(vehicle_params(RIDERS["85"]))
    a23, a43, b2, b4 = lin.A[1, 2], lin.A[3, 2], lin.B[1, 0], lin.B[3, 0]
    h = CFG.tilt_observer.tilt_height
    obs = TiltObserver(CFG.tilt_observer, CFG.pitch.a_pos, CFG.pitch.b, CFG.rate_hz)
    lean = math.radians(2.0)
    theta, omega = math.radians(1.0), 0.0
    state = obs.initial_state(0.0)
    kp, kd = CTRL.pitch.kp_matched, CTRL.pitch.kd_matched
    rng = np.random.default_rng(1)
    errors = []
    for k in range(int(4.0 / T)):
        torque = -kp * theta - kd * omega - a43 * lean / b4           # holds θ + λ at rest
        sub = 10
        for _ in range(sub):                                           # the plant, finely
            theta_acc = a43 * (theta + lean) + b4 * torque
            omega += theta_acc * T / sub
            theta += omega * T / sub
        axle_acc = a23 * (theta + lean) + b2 * torque
        reading = math.sin(theta) - (axle_acc + h * (a43 * (theta + lean) + b4 * torque)) / G
        est = obs.estimate(state, math.asin(reading) + rng.normal(0, 1e-3), True)
        state = state._replace(theta=est[0], omega=est[1], disturbance=est[2], torque=torque)
        if k * T > 2.0:
            errors.append((est[0] - theta, est[1] - omega, est[2] - a43 * lean))
    err = np.abs(np.array(errors)).max(axis=0)
    assert err[0] < math.radians(0.3) and err[1] < math.radians(2.0) and err[2] < 0.05 * a43 * lean


# -- configuration -------------------------------------------------------------------------------------------
def test_the_supervisor_section_round_trips_and_is_settable():
    cfg = ControllerConfig().with_settings(["supervisor.fall_pitch=0.4", "supervisor.stream_lost_periods=8"])
    assert cfg.supervisor.fall_pitch == 0.4 and cfg.supervisor.stream_lost_periods == 8
    assert ControllerConfig.from_toml(cfg.to_toml()) == cfg
    assert Supervisor.for_controller(cfg).rate_hz == cfg.rate_hz


@pytest.mark.parametrize("setting,message", [
    ("supervisor.battery_shutdown_v=24", "supervisor.battery_shutdown_v must be below supervisor.battery_low_v"),
    ("supervisor.fall_pitch=0.04", "supervisor.arm_pitch must be below supervisor.fall_pitch"),
    ("supervisor.shutdown_s=3", "supervisor.shutdown_s 3.0 s is shorter than"),
    ("supervisor.stream_lost_periods=0", "supervisor.stream_lost_periods must be >= 1"),
    ("supervisor.stream_lost_periods=2.5", "supervisor.stream_lost_periods must be int"),
    ("supervisor.nis_threshold=-1", "supervisor.nis_threshold must be > 0"),
    ("supervisor.speed=1", "unknown config key supervisor.speed"),
    ("tilt_observer.r_tilt=0", "tilt_observer.r_tilt must be > 0"),
])
def test_bad_supervisor_settings_name_the_key(setting, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ControllerConfig().with_settings([setting])


# -- the wheel encoders' speed --------------------------------------------------------------
R = CFG.drive.wheel_radius


def test_the_speed_comes_from_the_encoders_where_valid_and_from_the_commands_otherwise():
    run = Run().arm()
    # the commands say 1 m/s, the wheels turn at 0.3 m/s relative, the chassis pitches at 0.1 rad/s
    rel = 0.3 / R
    d = run.step(cyc=cycle(speed=1.0, omega=0.1), meas=Measurements(0.0, 0.1, 0.0, 25.0, wheel_left=rel,
                                                                    wheel_right=rel))
    assert d.speed == pytest.approx(R * (rel + 0.1))                 # spin over ground = relative + pitch rate
    d = run.step(cyc=cycle(speed=1.0), meas=OK)                       # no valid encoder reading: the commands
    assert d.speed == pytest.approx(1.0)
    legacy = Run("supervisor.speed_source=commands").arm()
    d = legacy.step(cyc=cycle(speed=1.0), meas=Measurements(0.0, 0.0, 0.0, 25.0, wheel_left=rel, wheel_right=rel))
    assert d.speed == pytest.approx(1.0)


def test_a_stop_ends_on_the_encoders_speed_not_on_the_commands():
    # held on a slope: the commands read 0.9 m/s, the wheels stand still (the chassis wobbles: counts change)
    from htv_ctrl.supervisor import StopRequest

    def stop(wheel, n):
        run = Run().arm()
        for k in range(n):
            meas = Measurements(0.0, 1e-4 * (k % 7), 0.0, 25.0, wheel_left=wheel + 0.01, wheel_right=wheel - 0.01)
            run.state, d = run.sup.step(run.state, SupervisorInputs(meas, cycle(speed=0.9), 0, 0,
                                                                    int(StopRequest.RIDE_END)))
        return run, d

    run, d = stop(0.0, cycles(SUP.stop_hold_s) + 2)
    assert d.mode == Mode.DISARMED and run.state.faults == 0
    run, d = stop(-0.5 / R, cycles(SUP.stop_hold_s) * 4)            # rolling back: no stop
    assert d.mode == Mode.SAFETY_SHUTDOWN and d.speed == pytest.approx(-0.5, abs=1e-3)


@pytest.mark.parametrize("side", ["left", "right"])
def test_a_frozen_encoder_while_the_commands_say_its_wheel_turns_falls_back_to_the_commands(side):
    run = Run().arm()
    turning = {"wheel_left": 1.0 / R, "wheel_right": 1.0 / R}
    frozen = {**turning, f"wheel_{side}": 0.0}
    n = cycles(SUP.encoder_frozen_s)
    run.step(n - 1, cyc=cycle(speed=1.0), **frozen)
    assert run.state.faults == 0 and "encoder_fault" not in run.events()
    run.step(cyc=cycle(speed=0.4), **frozen)                          # the commands below the speed: a break
    run.step(n - 1, cyc=cycle(speed=1.0), **frozen)
    assert run.state.faults == 0
    d = run.step(cyc=cycle(speed=1.0), **frozen)
    assert run.state.faults == Fault.ENCODER and d.mode == Mode.RUNNING          # riding on
    event = next(e for e in d.events if e.name == "encoder_fault")
    assert event.level == Level.WARNING and f"{side} encoder counter frozen" in event.message
    d = run.step(cyc=cycle(speed=1.2), **turning)
    assert d.speed == pytest.approx(1.2)                              # the commands from now on


def test_implausible_encoder_readings_for_sensor_fault_s_are_an_encoder_fault():
    run = Run().arm()
    run.step(cycles(SUP.sensor_fault_s) - 1, wheel_ok=False)
    assert run.state.faults == 0
    run.step(wheel_ok=True)                                           # a break restarts the count
    run.step(cycles(SUP.sensor_fault_s), wheel_ok=False)
    assert run.state.faults == Fault.ENCODER and "encoder_fault" in run.events() and run.state.mode == Mode.RUNNING
