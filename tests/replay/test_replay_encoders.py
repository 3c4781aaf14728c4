"""The wheel encoders in closed loop on the simulator: the ride-end stop on a slope ends at
rest (the command-based speed reads the torque-holding slip as speed and disarms rolling
back), a disconnected encoder is found and ridden on, and a ride with encoders replays
bit for bit."""

from __future__ import annotations

import dataclasses

import pytest

from htv_ctrl.config import ControllerConfig
from htv_hw.hal import open_hal
from replay.offline import engine
from replay import format as lf
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop


def recorded(tmp_path, scenario, seconds, faults=(), speed_source="encoders"):
    """Ride the 85 kg rider for ``seconds``, then the ride-end stop; (summary, log)."""
    base = ControllerConfig()
    config = dataclasses.replace(base, supervisor=dataclasses.replace(base.supervisor, speed_source=speed_source))
    pipeline = Pipeline(config)
    path = tmp_path / f"{scenario}-{speed_source}.mcap"
    with open_hal("sim", paced=False, rider="85", scenario=scenario, seed=0, faults=list(faults)) as hal, \
            Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": {"backend": "sim"}},
                     background=False) as recorder:
        hal.vehicle.on_sample = recorder.record_truth
        summary = RideLoop(hal, pipeline, recorder, read_timeout_s=1.0, stop_timeout_s=15.0).run(seconds)
    return summary, RideLog.open(path)


def disarm_speed(log):
    """The true speed [m/s] when the ride-end stop disarmed (from /htv/truth)."""
    disarmed = [t for t, m in log.messages(lf.TOPIC_SUPERVISOR) if m["mode"] == "DISARMED"][-1]
    truth = {m["t_ns"]: m["speed"] for _, m in log.messages(lf.TOPIC_TRUTH)}
    sample_t = [m["t_ns"] for t, m in log.messages(lf.TOPIC_SAMPLE) if t <= disarmed][-1]
    return truth[sample_t]


def test_the_ride_end_stop_on_a_slope_disarms_at_rest_on_the_encoders(tmp_path):
    summary, log = recorded(tmp_path, "slope", 12.0)
    assert summary["stop"] == "completed" and summary["faults"] == []
    assert abs(disarm_speed(log)) < 0.15
    samples = [m for _, m in log.messages(lf.TOPIC_SAMPLE)]
    assert all(0 <= m["wheel_left"] < 65536 and 0 <= m["wheel_right"] < 65536 for m in samples)
    report = engine.check(log)
    assert report.exact and report.cycles == len(samples), report.first_mismatch
    assert "measurements.wheel_left.value" in engine.load_ride(log).values     # compared, not skipped
    # the same ride stopping on the commands' speed disarms rolling back
    _, legacy = recorded(tmp_path, "slope", 12.0, speed_source="commands")
    assert abs(disarm_speed(legacy)) > 0.3


def test_a_disconnected_encoder_falls_back_to_the_commands_and_rides_on_to_rest(tmp_path):
    summary, log = recorded(tmp_path, "lean-and-turn", 16.0, faults=["encoder_left:disconnect@10"])
    events = [(t, m["name"]) for t, m in log.messages(lf.TOPIC_EVENTS)]
    names = [name for _, name in events]
    assert "encoder_fault" in names and "fallen" not in names and "degraded" not in names
    assert names.index("encoder_fault") < names.index("safety_shutdown")       # found while riding, rode on
    assert summary["stop"] == "completed" and summary["faults"] == []
    assert abs(disarm_speed(log)) < 0.15
    assert engine.check(log).exact
