"""Fault specs: the string form, and what each kind does to the vehicle's samples."""

import math

import pytest

from htv_ctrl.errors import ConfigError
from htv_hw.devices import DeviceSet, Gyro, GyroParams, Tilt, TiltParams
from htv_hw.hal import PwmCommand
from htv_hw.sim.drive import BridgeMode
from htv_hw.sim.faults import FaultSpec, parse_fault, parse_faults
from htv_hw.sim.scenario import Scenario, pulses
from htv_hw.sim.sensors import SensorModel
from htv_hw.sim.vehicle import SimVehicle

QUIET = DeviceSet(gyro=GyroParams(noise_density_rad_s_per_rthz=0.0),
                  tilt=TiltParams(noise_density_rad_per_rthz=0.0))
FULL_SCALE = QUIET.adc.full_scale


def ride(faults, seconds=1.0, **kw):
    """(time [s], sample) pairs of a noiseless standing vehicle with ``faults``."""
    vehicle = SimVehicle(faults=faults, devices=QUIET, sensor_model=SensorModel.noiseless(), **kw)
    samples = []
    for _ in range(int(seconds * vehicle.rate_hz)):
        s = vehicle.next_sample()
        samples.append((vehicle.t, s, vehicle.frame_fault))
    return vehicle, samples


@pytest.mark.parametrize("text, spec", [
    ("tilt:disconnect@12", FaultSpec("disconnect", "tilt", 12.0)),
    ("gyro:bias=0.05@5", FaultSpec("bias", "gyro", 5.0, None, 0.05)),
    ("gyro:bias=-0.05@5", FaultSpec("bias", "gyro", 5.0, None, -0.05)),
    ("motor_left:weak=0.5@10-20", FaultSpec("weak", "motor_left", 10.0, 20.0, 0.5)),
    ("frames:drop=0.01@0", FaultSpec("drop", "frames", 0.0, None, 0.01)),
    ("pot:stuck=2.6@1.5", FaultSpec("stuck", "pot", 1.5, None, 2.6)),
    ("battery:dropout@3", FaultSpec("dropout", "battery", 3.0, None, 0.1)),
    ("chassis:push=600@8", FaultSpec("push", "chassis", 8.0, None, 600.0)),
    ("chassis:push=-400@8-8.3", FaultSpec("push", "chassis", 8.0, 8.3, -400.0)),
    ("tilt:glitch=35@8-8.2", FaultSpec("glitch", "tilt", 8.0, 8.2, 35.0)),
])
def test_parse_the_compact_form(text, spec):
    assert parse_fault(text) == spec
    assert parse_fault(str(spec)) == spec


def test_parse_several():
    specs = parse_faults("tilt:disconnect@12, frames:corrupt=0.1@0-5")
    assert [s.kind for s in specs] == ["disconnect", "corrupt"]
    assert parse_faults(["gyro:spikes@1", specs[0]])[1] is specs[0]
    assert parse_faults("") == ()


@pytest.mark.parametrize("text, words", [
    ("tilt", "expected TARGET:KIND"),
    ("tilt:disconnect", "expected TARGET:KIND"),
    ("wheel:disconnect@1", "cannot target"),
    ("gyro:melt@1", "unknown fault kind"),
    ("gyro:weak=0.5@1", "cannot target"),
    ("motor_left:weak@1", "needs a magnitude"),
    ("motor_left:weak=1.5@1", "(0, 1]"),
    ("frames:drop=2@0", "probability"),
    ("gyro:bias=abc@1", "malformed"),
    ("gyro:bias=0.1@5-3", "must be after"),
    ("tilt:disconnect=0.5@1", "rail"),
    ("chassis:push@8", "needs a magnitude"),
    ("gyro:push=100@8", "cannot target"),
    ("tilt:glitch=95@1", "±90"),
    ("gyro:glitch=3@1", "cannot target"),
])
def test_bad_strings_raise_one_line_config_errors(text, words):
    with pytest.raises(ConfigError) as err:
        parse_fault(text)
    assert words in str(err.value)
    assert "\n" not in str(err.value)


def test_disconnect_reads_a_rail_from_its_start():
    _, samples = ride("tilt:disconnect@0.5,pot:disconnect=1@0.5")
    for t, s, _ in samples:
        if t < 0.5:
            assert 0 < s.tilt < FULL_SCALE and 0 < s.pot < FULL_SCALE
        else:
            assert s.tilt == 0 and s.pot == FULL_SCALE


def test_dropout_reads_the_rail_on_a_fraction_of_samples():
    _, samples = ride("gyro:dropout=0.5@0", seconds=2.0)
    zeros = sum(s.gyro == 0 for _, s, _ in samples)
    assert 0.35 * len(samples) < zeros < 0.65 * len(samples)
    _, samples = ride("gyro:dropout=1@0")
    assert all(s.gyro == 0 for _, s, _ in samples)


def test_stuck_holds_the_code_while_the_truth_moves():
    _, free = ride((), initial_pitch=math.radians(2.0))
    _, stuck = ride("gyro:stuck@0.2", initial_pitch=math.radians(2.0))
    held = next(s.gyro for t, s, _ in stuck if t >= 0.2)
    assert all(s.gyro == held for t, s, _ in stuck if t >= 0.2)
    assert len({s.gyro for t, s, _ in free if t >= 0.2}) > 10
    _, at_volts = ride("gyro:stuck=1.0@0")
    assert all(s.gyro == QUIET.adc.counts(1.0) for _, s, _ in at_volts)


def test_spikes_jump_to_random_codes():
    _, samples = ride("pot:spikes=1@0")
    assert len({s.pot for _, s, _ in samples}) > 50


def test_gyro_bias_step_shifts_the_rate():
    gyro = Gyro(QUIET.gyro, QUIET.adc)
    _, samples = ride("gyro:bias=0.2@0.5-1.5", seconds=2.0)
    rate = {round(t, 3): gyro.read(s.gyro).value for t, s, _ in samples}
    assert rate[0.4] == pytest.approx(0.0, abs=0.004)
    assert rate[1.4] == pytest.approx(0.2, abs=0.004)       # after the 7 Hz lag has settled
    assert rate[2.0] == pytest.approx(0.0, abs=0.004)       # the fault has ended


def test_weak_motor_scales_one_motor():
    vehicle, _ = ride("motor_right:weak=0.5@0", seconds=0.1)
    assert vehicle.drive.motor_factor == [1.0, 0.5]
    vehicle.apply(PwmCommand(0, 0.1, 0.1), armed=True)
    vehicle.next_sample()
    torque_left, torque_right = vehicle.drive.wheel_torques(0.0, 0.0)
    assert torque_right < 0.6 * torque_left


def test_frame_faults_mark_samples_only():
    _, dropped = ride("frames:drop=0.3@0", seconds=2.0)
    marks = [f for _, _, f in dropped]
    assert set(marks) == {None, "drop"}
    assert 0.2 * len(marks) < marks.count("drop") < 0.4 * len(marks)
    _, corrupt = ride("frames:corrupt=1@0.5")
    assert all((f == "corrupt") == (t >= 0.5) for t, _, f in corrupt)
    clean = [s for _, s, _ in ride((), seconds=2.0)[1]]
    assert [s for _, s, _ in dropped] == clean                # the samples themselves are untouched


def test_tilt_glitch_reads_its_angle_for_its_span_only():
    tilt = Tilt(QUIET.tilt, QUIET.adc)
    _, samples = ride("tilt:glitch=35@0.5-0.7")
    for t, s, _ in samples:
        angle = math.degrees(tilt.read(s.tilt).value)
        if 0.5 <= t < 0.7:
            assert angle == pytest.approx(35.0, abs=0.5)      # one code of a 10-bit converter
        else:
            assert abs(angle) < 0.5


def truths(faults=(), scenario="stand", seconds=1.0):
    """The :class:`SampleTruth` of every sample of a noiseless, unpowered vehicle."""
    vehicle = SimVehicle(scenario=scenario, faults=faults, devices=QUIET, sensor_model=SensorModel.noiseless())
    got = []
    vehicle.on_sample = got.append
    for _ in range(int(seconds * vehicle.rate_hz)):
        vehicle.next_sample()
    return got


def test_a_push_fault_is_the_scenarios_push_pulse():
    as_fault = truths("chassis:push=600@0.1-0.4", Scenario("still", "", 10.0))
    as_scenario = truths((), Scenario("still", "", 10.0, push=pulses((0.1, 0.3, 600.0))))
    assert as_fault == as_scenario
    assert all(s.pitch == 0.0 for s in as_fault if s.t <= 0.1)   # untouched before the push
    assert as_fault[-1].pitch > 0.05                                # then shoved forward
    backwards = truths("chassis:push=-600@0.1", Scenario("still", "", 10.0))
    assert backwards[-1].pitch < -0.05
    assert truths((), Scenario("still", "", 10.0))[-1].pitch == 0.0


def test_a_default_push_lasts_half_a_second():
    assert truths("chassis:push=300@0.1", Scenario("still", "", 10.0)) == truths(
        "chassis:push=300@0.1-0.6", Scenario("still", "", 10.0))


def test_the_truth_comes_with_every_sample_and_says_what_the_bridges_did():
    vehicle = SimVehicle(faults="frames:drop=0.3@0")
    got = []
    vehicle.on_sample = got.append
    vehicle.apply(PwmCommand(0, 0.2, -0.1), armed=True)
    vehicle.next_sample()
    vehicle.apply(PwmCommand(1, 0.2, -0.1, brake=True), armed=True)
    vehicle.next_sample()
    vehicle.apply(PwmCommand(2, 0.2, -0.1), armed=False)
    for _ in range(200):
        vehicle.next_sample()
    assert [s.t_ns for s in got] == [vehicle.period_ns * k for k in range(1, 203)]   # dropped frames too
    assert [(s.bridge, s.duty_left, s.duty_right) for s in got[:3]] == [
        (BridgeMode.DRIVE, 0.2, -0.1), (BridgeMode.BRAKE, 0.0, 0.0), (BridgeMode.COAST, 0.0, 0.0)]
    state = vehicle.state()
    assert (got[-1].pitch, got[-1].speed, got[-1].fallen, got[-1].t) == (state.pitch, state.speed, state.fallen,
                                                                          state.t)
    assert got[-1].yaw_error == state.yaw - state.yaw_ref
