"""The wheel encoders: counts → relative wheel spin (wrap, missed samples, −1, jumps), and
the simulated vehicle's counters against its true motion."""

from __future__ import annotations

import math

import pytest

from htv_ctrl.errors import ConfigError
from htv_hw.devices import EncoderParams, Encoders, EncoderState, SensorFlag
from htv_hw.devices.encoder import COUNTS_PER_REV
from htv_hw.sim.vehicle import SimVehicle

T = 0.005
P = EncoderParams()
ENC = Encoders(P, T)
PER_COUNT = 2.0 * math.pi / COUNTS_PER_REV / T        # [rad/s] of one count per period


def test_the_resolution_is_a_256_line_quadrature_encoder_behind_a_16_to_1_gear():
    assert COUNTS_PER_REV == 256 * 4 * 16 == P.counts_per_rev
    assert P.counts(2.0 * math.pi) == 16384 and P.counts(-1e-9) == 65535 and P.counts(4 * 2.0 * math.pi) == 0


def test_the_rate_is_the_count_step_per_period_across_the_wrap_both_ways():
    state, left, right = ENC.step(EncoderState(65530, 10), 4, 65526)
    assert state == EncoderState(4, 65526)
    assert left == (pytest.approx(10 * PER_COUNT), 0) and right == (pytest.approx(-20 * PER_COUNT), 0)


def test_missed_samples_divide_the_step_by_the_periods_that_passed():
    _, left, right = ENC.step(EncoderState(1000, 1000), 1300, 700, samples_missed=2)
    assert left.value == pytest.approx(100 * PER_COUNT) and right.value == pytest.approx(-100 * PER_COUNT)


def test_no_encoders_the_first_sample_a_jump_or_a_long_gap_give_no_value():
    _, left, right = ENC.step(EncoderState(), -1, -1)
    assert left.flags == right.flags == SensorFlag.NOT_MEASURED and math.isnan(left.value)
    _, left, _ = ENC.step(EncoderState(), 100, 100)                    # first sample: nothing to difference
    assert left.flags == SensorFlag.OUT_OF_RANGE and math.isnan(left.value)
    jump = math.ceil(P.max_rate * P.counts_per_rad * T) + 1
    _, left, right = ENC.step(EncoderState(0, 0), jump, jump - 2)
    assert left.flags == SensorFlag.OUT_OF_RANGE and right.ok
    _, left, _ = ENC.step(EncoderState(0, 0), 0, 0, samples_missed=100)  # the counter may have wrapped meanwhile
    assert left.flags == SensorFlag.OUT_OF_RANGE


def test_bad_parameters_name_their_key():
    with pytest.raises(ConfigError, match="devices.encoder.counts_per_rev"):
        EncoderParams(counts_per_rev=0)


def test_the_simulated_counters_give_the_true_speed_over_ground_with_the_pitch_rate():
    vehicle = SimVehicle("85", "stand", seed=0)
    vehicle.plant.reset(pitch=0.02, speed=1.0, yaw_rate=0.5)           # coasting, turning, pitching forward
    vehicle.next_sample()
    state, speeds = EncoderState(), []
    sample = vehicle.next_sample()
    state, _, _ = ENC.step(state, sample.wheel_left, sample.wheel_right)
    R, half = vehicle.plant.params.vehicle.R, vehicle.plant.params.vehicle.D / 2.0
    for _ in range(40):
        before = vehicle.state()
        sample = vehicle.next_sample()
        after = vehicle.state()
        state, left, right = ENC.step(state, sample.wheel_left, sample.wheel_right)
        pitch_rate = (after.pitch - before.pitch) / T                  # the chassis over this period
        v = 0.5 * (before.speed + after.speed)
        yaw_rate = 0.5 * (before.yaw_rate + after.yaw_rate)
        assert R * (left.value + pitch_rate) == pytest.approx(v + half * yaw_rate, abs=R * PER_COUNT * 1.01)
        assert R * (right.value + pitch_rate) == pytest.approx(v - half * yaw_rate, abs=R * PER_COUNT * 1.01)
        speeds.append(R * (0.5 * (left.value + right.value) + after.pitch_rate))
    assert abs(sum(speeds) / len(speeds) - vehicle.state().speed) < 0.05


def test_a_disconnected_encoder_freezes_its_counter_and_the_other_counts_on():
    vehicle = SimVehicle("85", "stand", seed=0, faults="encoder_left:disconnect@0.1")
    vehicle.plant.reset(speed=1.0)
    samples = [vehicle.next_sample() for _ in range(60)]
    after = [s for s in samples if s.t_ns > 100_000_000]
    assert len({s.wheel_left for s in after}) == 1 and len({s.wheel_right for s in after}) == len(after)
    with pytest.raises(ConfigError, match="no magnitude"):
        SimVehicle("85", "stand", faults="encoder_right:disconnect=1@2")
