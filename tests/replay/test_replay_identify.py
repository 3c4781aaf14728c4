"""Plant identification from ride data, and the closed-loop what-if on the identified plant."""

import dataclasses
import math

import numpy as np
import pytest

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError, HtvError
from htv_ctrl.model import RIDERS, PlantChannel, linearise, vehicle_params
from htv_ctrl.supervisor import Mode
from htv_hw.sim.hal import SimHal
from htv_hw.sim.vehicle import SimVehicle
from replay.vehicle.excitation import IDENTIFICATION_NIS_THRESHOLD, Excitation, ExcitedPipeline, identification_config
from replay.offline.identify import IdentificationError, KnownParameters, RideArrays, fit_figure, identify
from replay.offline.simulated import rider_for, simulate_ride, what_if
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.ride import ride

RIDES = [("60", 1), ("60", 2), ("85", 1), ("85", 2)]


def _truth(rider: str) -> dict[str, float]:
    lm = linearise(vehicle_params(RIDERS[rider]))
    return {"A43": lm.pitch.a_pos, "B4": lm.pitch.b, "A66": lm.yaw.a_vel, "B6": lm.yaw.b}


@pytest.fixture(scope="module")
def identified():
    """Identification rides: lean-and-turn with the default excitation, identified over
    the excitation's window."""
    out = {}
    for rider, seed in RIDES:
        excitation = Excitation(seed=seed)
        sim = simulate_ride(ControllerConfig(), rider, "lean-and-turn", excitation.stop_s + 1.0, seed=seed,
                            excitation=excitation)
        out[rider, seed] = sim, identify(sim.arrays, window=excitation.window)
    return out


@pytest.mark.parametrize("rider,seed", RIDES)
def test_estimates_land_within_10_percent_of_the_true_linearisation(identified, rider, seed):
    sim, result = identified[rider, seed]
    assert sim.summary["faults"] == []
    truth = _truth(rider)
    assert result.a43 == pytest.approx(truth["A43"], rel=0.10)
    assert result.b4 == pytest.approx(truth["B4"], rel=0.10)
    assert result.b6 == pytest.approx(truth["B6"], rel=0.10)
    assert result.pitch.r2 > 0.9 and result.yaw.r2 > 0.5


def test_the_intervals_contain_the_true_values_in_most_rides(identified):
    for channel, name in (("pitch", "A43"), ("pitch", "B4"), ("yaw", "B6")):
        covered = []
        for (rider, _), (_, result) in identified.items():
            low, high = getattr(result, channel).interval(name)
            covered.append(low <= _truth(rider)[name] <= high)
        assert sum(covered) >= 3, (name, covered)


def test_a66_is_reported_as_not_identifiable(identified):
    for (rider, _), (_, result) in identified.items():
        assert result.pitch.identified == (True, True)
        assert result.yaw.identified == (False, True)
        low, high = result.yaw.interval("A66")
        assert high - low > 2.0 * abs(_truth(rider)["A66"])  # wider than A66 itself


def test_without_excitation_a_ride_does_not_identify_the_plant():
    # the rider's lean and the handlebar are the ride's only excitation, and neither is measured
    sim = simulate_ride(ControllerConfig(), "85", "lean-and-turn", 40.0, seed=1)
    result = identify(sim.arrays, window=(8.0, 39.5))
    truth = _truth("85")
    assert abs(result.b6 / truth["B6"] - 1.0) > 0.3
    assert abs(result.a43 / truth["A43"] - 1.0) > 0.3


def test_to_plants_gives_the_channels_and_takes_unidentified_coefficients_from_a_prior(identified):
    _, result = identified["85", 1]
    pitch, yaw = result.to_plants()
    assert pitch == PlantChannel(a_pos=result.a43, a_vel=0.0, b=result.b4)
    assert yaw == PlantChannel(a_pos=0.0, a_vel=result.a66, b=result.b6)
    prior = linearise(vehicle_params(RIDERS["85"]))
    pitch_p, yaw_p = result.to_plants((prior.pitch, prior.yaw))
    assert pitch_p == pitch
    assert yaw_p == PlantChannel(a_pos=0.0, a_vel=prior.yaw.a_vel, b=result.b6)


def test_summary_is_plain_data(identified):
    import json
    _, result = identified["60", 1]
    summary = json.loads(json.dumps(result.summary()))
    a43 = summary["pitch"]["coefficients"]["A43"]
    assert a43["estimate"] == pytest.approx(result.a43) and a43["identified"] is True
    assert summary["window_s"] == [8.0, 39.5]


def test_fit_figure_is_a_png(identified, tmp_path):
    sim, result = identified["60", 1]
    path = tmp_path / "fit.png"
    fit_figure(result, sim.arrays, path)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_ride_arrays_hold_what_the_ride_loop_saw():
    config = ControllerConfig()
    hal = SimHal(SimVehicle(rider="60", scenario="lean-and-turn", seed=3))
    times, outputs = [], []
    ride(hal, Pipeline(config), 1.0, lambda t_ns, out: (times.append(t_ns), outputs.append(out)), stop_timeout_s=0.0)
    arrays = RideArrays.from_outputs(times, outputs, config.rate_hz)
    assert len(arrays) == len(outputs) == 200
    assert arrays.t[0] == 0.0 and np.allclose(np.diff(arrays.t), 1.0 / config.rate_hz, rtol=0, atol=1e-12)
    last = outputs[-1]
    assert arrays.duty_left[-1] == last.command.duty_left and arrays.duty_right[-1] == last.command.duty_right
    assert arrays.omega_gyro[-1] == last.measurements.omega_gyro and arrays.theta[-1] == last.cycle.theta
    assert arrays.c_theta[-1] == last.cycle.c_theta and arrays.omega_left[-1] == last.cycle.omega_left


def test_the_excited_pipeline_adds_exactly_the_excitation_while_riding_normally():
    config = ControllerConfig()
    vehicle = SimVehicle(rider="85", scenario="lean-and-turn", seed=4)
    plain = Pipeline(identification_config(config))
    samples, first = [], vehicle.next_sample()
    state = plain.initial_state(first)
    sample = first
    for _ in range(int(3.0 * config.rate_hz)):            # a closed-loop ride, its samples kept
        samples.append(sample)
        out = plain.output(state, sample)
        vehicle.apply(out.command, armed=True)
        state = plain.advance(state, out)
        sample = vehicle.next_sample()
    excitation = Excitation(start_s=1.0, stop_s=2.0, ramp_s=0.2, seed=5)
    excited = ExcitedPipeline(config, excitation)
    e_theta, e_delta = excitation.torques(config.rate_hz)
    stall = config.drive.stall_torque
    state_p, state_e = plain.initial_state(first), excited.initial_state(first)
    running = 0
    for k, sample in enumerate(samples):                  # the same samples through both
        out_p, out_e = plain.output(state_p, sample), excited.output(state_e, sample)
        assert out_e.cycle == out_p.cycle                 # the controller does not see it
        on = k < e_theta.size and out_p.decision.mode == Mode.RUNNING
        running += on
        left = (e_theta[k] + e_delta[k]) / (2 * stall) if on else 0.0
        right = (e_theta[k] - e_delta[k]) / (2 * stall) if on else 0.0
        assert out_e.command.duty_left == pytest.approx(out_p.command.duty_left + left, abs=1e-12)
        assert out_e.command.duty_right == pytest.approx(out_p.command.duty_right + right, abs=1e-12)
        state_p, state_e = plain.advance(state_p, out_p), excited.advance(state_e, out_e)
    assert running > 300                                  # it rode normally while excited


def test_the_excitation_is_deterministic_scaled_and_only_on_in_its_window():
    excitation = Excitation(pitch_torque_rms=6.0, yaw_torque_rms=3.0, band_hz=(0.3, 4.0), start_s=2.0,
                            stop_s=12.0, seed=7)
    e_theta, e_delta = excitation.torques(200.0)
    again = excitation.torques(200.0)
    assert np.array_equal(e_theta, again[0]) and np.array_equal(e_delta, again[1])
    t = np.arange(e_theta.size) / 200.0
    full = (t > 2.5) & (t < 11.5)
    assert np.all(e_theta[t < 2.0] == 0.0) and e_theta.size == 12 * 200 + 1
    assert 5.0 < np.sqrt(np.mean(e_theta[full] ** 2)) < 6.5
    assert 2.5 < np.sqrt(np.mean(e_delta[full] ** 2)) < 3.25
    spectrum = np.abs(np.fft.rfft(e_theta[full])) ** 2
    freqs = np.fft.rfftfreq(int(full.sum()), 1 / 200.0)
    assert spectrum[freqs > 12.0].sum() < 0.02 * spectrum.sum()


def test_identification_config_raises_only_the_nis_threshold():
    config = ControllerConfig()
    relaxed = identification_config(config)
    assert relaxed.supervisor.nis_threshold == IDENTIFICATION_NIS_THRESHOLD > config.supervisor.nis_threshold
    assert dataclasses.replace(relaxed, supervisor=config.supervisor) == config
    stricter = config.with_settings(["supervisor.nis_threshold=3.0"])
    assert identification_config(stricter) == stricter


def test_rider_for_reproduces_the_identified_plant(identified):
    _, result = identified["60", 1]
    rider = rider_for(result)
    model = linearise(vehicle_params(rider))
    assert model.pitch.a_pos == pytest.approx(result.a43, rel=1e-3)
    assert model.pitch.b == pytest.approx(result.b4, rel=1e-3)
    assert model.yaw.b == pytest.approx(result.b6, rel=1e-3)
    assert abs(rider.mass - 60.0) < 10.0


def test_rider_for_refuses_a_plant_no_rider_gives(identified):
    _, result = identified["60", 1]
    impossible = dataclasses.replace(result, pitch=dataclasses.replace(result.pitch, estimate=np.array([60.0, result.b4])))
    with pytest.raises(IdentificationError, match="no rider of 20-200 kg"):
        rider_for(impossible)


def test_what_if_responds_to_the_regulators_natural_frequencies_as_expected(identified):
    _, result = identified["60", 1]
    config = ControllerConfig()
    base = what_if(result, config, 30.0)
    soft_yaw = what_if(result, config.with_settings(["yaw.omega_n=5"]), 30.0)
    soft_pitch = what_if(result, config.with_settings(["pitch.omega_n=4"]), 30.0)
    assert base.metrics["faults"] == soft_yaw.metrics["faults"] == soft_pitch.metrics["faults"] == []
    assert base.rider == rider_for(result)
    assert soft_yaw.metrics["yaw_iae"] > 2.0 * base.metrics["yaw_iae"]       # follows the handlebar less closely
    assert soft_yaw.metrics["yaw_effort"] < base.metrics["yaw_effort"]
    assert soft_pitch.metrics["pitch_iae"] > base.metrics["pitch_iae"]       # holds the pitch less tightly
    assert base.ride.truth.t.size == 6000 and math.isfinite(base.metrics["max_abs_pitch_deg"])


# -- bad input ------------------------------------------------------------------------------
def _one_line(err: HtvError) -> bool:
    return "\n" not in str(err) and len(str(err)) > 10


def test_channels_of_different_lengths_are_refused():
    good = np.zeros(10)
    channels = {name: good for name in RideArrays.__dataclass_fields__ if name != "rate_hz"}
    channels["t"] = np.arange(10) * 0.005
    channels["duty_left"] = np.zeros(9)
    with pytest.raises(IdentificationError, match="ride channels differ in length: .*duty_left 9") as err:
        RideArrays(**channels, rate_hz=200.0)
    assert _one_line(err.value)


def test_a_window_where_the_vehicle_does_not_roll_is_refused(identified):
    sim, _ = identified["60", 1]
    with pytest.raises(IdentificationError, match="pitch: only 0 usable windows in 0 to 1.5 s") as err:
        identify(sim.arrays, window=(0.0, 1.5))
    assert _one_line(err.value)


@pytest.mark.parametrize("kwargs,message", [
    (dict(window=(5.0, 5.0)), "window must have start < end"),
    (dict(window_samples=7), "window_samples must be an even integer >= 4"),
    (dict(disturbance_knot_s=0.0), "disturbance_knot_s must be > 0"),
    (dict(min_wheel_speed=-1.0), "min_wheel_speed must be >= 0"),
])
def test_bad_settings_are_refused(identified, kwargs, message):
    sim, _ = identified["60", 1]
    with pytest.raises(ConfigError, match=message) as err:
        identify(sim.arrays, **kwargs)
    assert _one_line(err.value)


def test_bad_excitations_and_drives_are_refused():
    with pytest.raises(ConfigError, match="band_hz must satisfy 0 < low < high"):
        Excitation(band_hz=(4.0, 1.0))
    with pytest.raises(ConfigError, match="above the Nyquist frequency"):
        Excitation(band_hz=(1.0, 60.0)).torques(100.0)
    with pytest.raises(ConfigError, match="drive.stall_torque is 0"):
        KnownParameters.from_config(ControllerConfig().with_settings(["drive.stall_torque=0"]))
