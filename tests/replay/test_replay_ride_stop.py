"""The ride loop's controlled stop, in process on the simulator: the stop request reaches
the pipeline and the log on every stop cycle, the replay feeds it back, and the stop ends
as the summary says.  (The supervisor's answer to the request — bring the vehicle to rest,
then disarm — is the supervisor's; here a vehicle that never arms is at rest and disarmed.)"""

from __future__ import annotations

import pytest

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.supervisor import StopRequest
from htv_hw.hal import open_hal
from replay.offline import engine
from replay import format as lf
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop

RATE = 200.0


def recorded(tmp_path, faults, seconds, stop_at=None, stops=1, stop_timeout_s=1.0):
    """Ride the simulator, calling ``loop.stop()`` ``stops`` times at cycle ``stop_at``;
    (summary, the log)."""
    config = ControllerConfig()
    pipeline = Pipeline(config)
    path = tmp_path / f"stop-{stop_at}-{stops}.mcap"
    with open_hal("sim", rate_hz=RATE, paced=False, rider="85", scenario="stand", seed=2, faults=faults) as hal, \
            Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": {"backend": "sim"}},
                     background=False) as recorder:
        cycle = iter(range(10**9))

        def on_cycle(t_ns, out):
            if next(cycle) == stop_at:
                for _ in range(stops):
                    loop.stop()
        loop = RideLoop(hal, pipeline, recorder, read_timeout_s=1.0, on_cycle=on_cycle,
                        stop_timeout_s=stop_timeout_s)
        summary = loop.run(seconds)
    return summary, RideLog.open(path)


def requests(log):
    return [m["stop_request"] for _, m in log.messages(lf.TOPIC_SAMPLE)]


def test_an_operator_stop_of_a_vehicle_at_rest_completes_on_the_next_cycle(tmp_path):
    # the tilt sensor is disconnected from the start: the supervisor never arms
    summary, log = recorded(tmp_path, ["tilt:disconnect@0"], 5.0, stop_at=99)
    assert (summary["stop"], summary["stop_cycles"], summary["cycles"]) == ("operator", 1, 101)
    assert requests(log) == [0] * 100 + [StopRequest.OPERATOR]
    ride = engine.load_ride(log)
    assert ride.stop_requests == requests(log)                      # fed back to the pipeline
    assert engine.check(log).exact


def test_a_stop_not_answered_in_time_is_cut_with_the_request_on_every_cycle(tmp_path):
    summary, log = recorded(tmp_path, [], 2.0, stop_timeout_s=0.5)
    assert (summary["stop"], summary["stop_cycles"], summary["cycles"]) == ("cut", 100, 500)
    assert requests(log) == [0] * 400 + [StopRequest.RIDE_END] * 100
    events = [m["message"] for _, m in log.messages(lf.TOPIC_EVENTS) if m["name"] == "loop"]
    assert "ride end requested: ride time over; controlled stop, at most 0.5 s" in events
    assert "controlled stop cut short: not at rest and disarmed after 0.5 s; motors off with brake" in events
    assert engine.check(log).exact


def test_an_operator_stop_during_a_ride_end_stop_takes_over_and_a_second_one_cuts(tmp_path):
    summary, log = recorded(tmp_path, [], 2.0, stop_at=420, stop_timeout_s=1.0)
    assert summary["stop"] == "cut" and summary["stop_cycles"] == 200     # the stop time, not restarted
    assert requests(log)[400:] == [1] * 21 + [2] * 179
    summary, log = recorded(tmp_path, [], 2.0, stop_at=100, stops=2)
    assert (summary["stop"], summary["cycles"]) == ("cut", 101)           # cut at once
    assert requests(log)[-1] == StopRequest.NONE


def test_a_stop_time_that_is_not_a_time_is_refused(tmp_path):
    with open_hal("sim", rate_hz=RATE, paced=False) as hal:
        with pytest.raises(ConfigError, match="stop time"):
            RideLoop(hal, Pipeline(ControllerConfig()), stop_timeout_s=float("nan"))
