"""Identification from a recorded ride log: an excited simulated ride written to a real MCAP file."""

import json

import numpy as np
import pytest

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError, LogFormatError
from htv_ctrl.model import RIDERS, linearise, vehicle_params
from htv_hw.sim.hal import SimHal
from htv_hw.sim.vehicle import SimVehicle
from replay.offline import engine
from replay import format as lf
from replay.vehicle.excitation import Excitation, ExcitedPipeline
from replay.offline.identify import IdentificationError, RideArrays, identify_log
from replay.offline.simulated import what_if_change
from replay.log.reader import RideLog
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop

EXCITATION = Excitation(start_s=8.0, stop_s=30.0, seed=3)


def _record(path, pipeline, duration_s: float, excitation=None, seed: int = 1) -> tuple[list, list]:
    """Ride the simulated 85 kg rider with ``pipeline``, recorded to ``path``; the
    (times, outputs) the ride loop saw."""
    vehicle = SimVehicle(rider="85", scenario="lean-and-turn", seed=seed, rate_hz=pipeline.config.rate_hz)
    metadata = {"config": pipeline.config, "devices": pipeline.devices, "scenario": {"rider": "85", "seed": seed}}
    if excitation is not None:
        metadata["excitation"] = excitation
    times, outputs = [], []
    with Recorder(path, metadata, lossless=True) as recorder:
        summary = RideLoop(SimHal(vehicle), pipeline, recorder, stop_timeout_s=0.0,  # a measurement: no stop
                           on_cycle=lambda t_ns, out: (times.append(t_ns), outputs.append(out))).run(duration_s)
    assert summary["faults"] == []
    return times, outputs


@pytest.fixture(scope="module")
def excited(tmp_path_factory):
    """A 30.5 s identification ride at 200 Hz, excited over 8-30 s, recorded."""
    path = tmp_path_factory.mktemp("excited") / "ride.mcap"
    pipeline = ExcitedPipeline(ControllerConfig(), EXCITATION)
    times, outputs = _record(path, pipeline, 30.5, EXCITATION)
    return path, times, outputs, pipeline.config.rate_hz


def test_the_log_identifies_the_simulators_true_plant_within_10_percent(excited):
    path = excited[0]
    result = identify_log(engine.load_ride(RideLog.open(path)))
    truth = linearise(vehicle_params(RIDERS["85"]))
    assert result.window == EXCITATION.window
    assert result.a43 == pytest.approx(truth.pitch.a_pos, rel=0.10)
    assert result.b4 == pytest.approx(truth.pitch.b, rel=0.10)
    assert result.b6 == pytest.approx(truth.yaw.b, rel=0.10)
    assert result.pitch.identified == (True, True) and result.yaw.identified == (False, True)
    assert result.pitch.r2 > 0.9 and result.yaw.r2 > 0.5


def test_the_arrays_from_the_log_are_what_the_ride_loop_saw(excited):
    path, times, outputs, rate = excited
    from_log = RideArrays.from_log(engine.load_ride(RideLog.open(path)))
    live = RideArrays.from_outputs(times, outputs, rate)
    assert len(from_log) == len(live) == 6100
    for name in RideArrays.__dataclass_fields__:
        if name != "rate_hz":
            assert np.array_equal(getattr(from_log, name), getattr(live, name), equal_nan=True), name
    assert from_log.rate_hz == live.rate_hz
    # the duties carry the excitation: the H-bridge adapter's own output differs from them
    bridge = np.array([o.bridge.duty_left for o in outputs])
    assert np.max(np.abs(from_log.duty_left - bridge)) > 0.01


def test_the_excitation_is_in_the_logs_metadata(excited):
    log = RideLog.open(excited[0])
    record = json.loads(log.metadata[lf.META_EXCITATION]["json"])
    assert Excitation.from_dict(record) == EXCITATION
    assert engine.load_ride(log).excitation == EXCITATION
    assert log.controller_config().supervisor.nis_threshold == 2.0  # the identification ride's configuration


def test_an_excited_log_replays_bit_for_bit_and_not_without_its_excitation(excited):
    log = RideLog.open(excited[0])
    report = engine.check(log)
    assert report.exact and report.cycles == 6100
    ride = engine.load_ride(log)
    ride.excitation = None                                # a plain pipeline: the duties differ
    plain = engine.compare(ride, engine.replay(ride))
    assert set(plain.mismatched_fields) == {"duty_left", "duty_right"}
    assert plain.first_mismatch.t_ns >= ride.samples[0].t_ns + int(EXCITATION.start_s * 1e9)


# -- bad input ------------------------------------------------------------------------------
def _one_line(err: Exception) -> bool:
    return "\n" not in str(err) and len(str(err)) > 10


def test_a_log_without_excitation_is_refused(sim_ride_log):
    ride = engine.load_ride(RideLog.open(sim_ride_log))
    with pytest.raises(IdentificationError, match="has no excitation: an ordinary ride does not identify") as err:
        identify_log(ride)
    assert _one_line(err.value) and str(sim_ride_log) in str(err.value)


def test_a_log_too_short_to_identify_is_refused(tmp_path):
    path = tmp_path / "short.mcap"
    excitation = Excitation(start_s=0.05, stop_s=0.3, ramp_s=0.1, seed=1)
    _record(path, ExcitedPipeline(ControllerConfig(), excitation), 0.3, excitation)
    with pytest.raises(IdentificationError, match="short.mcap: the ride has 60 cycles: identification needs at "
                                                  "least 80") as err:
        identify_log(engine.load_ride(RideLog.open(path)))
    assert _one_line(err.value)


def test_a_window_outside_the_ride_is_refused(excited):
    ride = engine.load_ride(RideLog.open(excited[0]))
    with pytest.raises(ConfigError, match="identification window 40 to 50 s is not within the ride's data, "
                                          "0 to 30.5 s"):
        identify_log(ride, window=(40.0, 50.0))


def test_a_log_that_stops_before_the_excitation_is_refused(tmp_path):
    path = tmp_path / "early.mcap"
    excitation = Excitation(start_s=3.0, stop_s=4.0, ramp_s=0.1, seed=1)
    _record(path, ExcitedPipeline(ControllerConfig(), excitation), 1.0, excitation)
    with pytest.raises(IdentificationError, match=r"its data \(0 to 1 s\) misses the excitation's window "
                                                  "3 to 4 s"):
        identify_log(engine.load_ride(RideLog.open(path)))


def test_a_what_if_of_no_duration_is_refused(excited):
    ride = engine.load_ride(RideLog.open(excited[0]))
    with pytest.raises(ConfigError, match="what-if duration must be > 0 s, got 0"):
        what_if_change(identify_log(ride), ride.config, ride.config, 0.0)


def test_an_invalid_excitation_record_is_a_log_format_error(excited, tmp_path):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    path = tmp_path / "bad.mcap"
    with open(excited[0], "rb") as source, open(path, "wb") as target:
        reader = make_reader(source)
        writer = Writer(target)
        writer.start(profile=lf.PROFILE)
        for record in reader.iter_metadata():
            data = dict(record.metadata)
            if record.name == lf.META_EXCITATION:
                data = {"json": json.dumps({**EXCITATION.to_dict(), "band_hz": [4.0, 1.0]})}
            writer.add_metadata(record.name, data)
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        writer.finish()
    with pytest.raises(LogFormatError, match="htv.excitation metadata record is invalid: .*band_hz") as err:
        engine.load_ride(RideLog.open(path))
    assert _one_line(err.value)


@pytest.mark.parametrize("data,message", [
    ({"seed": 1.5}, r"excitation.seed must be int, got 1.5"),
    ({"band_hz": [1.0]}, r"excitation.band_hz must be 2 values \[float, float\], got \[1.0\]"),
    ({"band_hz": [1.0, "4"]}, r"excitation.band_hz\[1\] must be float, got the string '4'"),
    ({"band_hz": [1.0, float("inf")]}, r"excitation.band_hz must be a finite number"),
    ({"pitch_torque_rms": "6"}, "excitation.pitch_torque_rms must be float"),
    ({"ramp_s": -1.0}, "excitation.ramp_s must be >= 0.0"),
    ({"stop": 30.0}, "unknown config key excitation.stop"),
    ([], "excitation must be a table"),
])
def test_bad_excitation_data_is_refused(data, message):
    with pytest.raises(ConfigError, match=message):
        Excitation.from_dict(data)

