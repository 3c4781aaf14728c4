"""An in-process ride whose host goes silent for 2 s at riding speed (SimHal, host:silent=2@8).

The microcontroller's fallback (htv_hw/mcu.py) takes over after the watchdog time,
brings the vehicle to rest upright and keeps it there; the samples in the ride log carry
the status bits of docs/protocol.md; the log replays bit for bit.  The host here does not
re-arm (answering the status bits is the supervisor's part), so the fallback keeps the
motors to the end."""

import math

from htv_ctrl.config import ControllerConfig
from htv_ctrl.supervisor import Mode
from htv_hw.hal import Status
from htv_hw.sim.hal import SimHal
from htv_hw.sim.vehicle import SimVehicle
from replay.offline import engine
from replay.format import TOPIC_SAMPLE
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop


def test_a_silent_host_at_speed_is_caught_by_the_fallback_and_takes_the_motors_back(tmp_path):
    vehicle = SimVehicle(rider="85", scenario="lean-and-turn", faults=["host:silent=2@8"])
    pipeline = Pipeline(ControllerConfig())
    states, modes = [], []
    path = tmp_path / "silent.mcap"

    def watch(t_ns, out):
        states.append(vehicle.state())
        modes.append((vehicle.state().t, out.decision.mode))

    with Recorder(path, {"config": pipeline.config, "devices": pipeline.devices, "scenario": {}},
                  background=False) as recorder:
        summary = RideLoop(SimHal(vehicle), pipeline, recorder, on_cycle=watch).run(16.0)
    assert summary["faults"] == [] and summary["stop"] == "completed"

    at_8 = next(s for s in states if s.t >= 8.0)
    assert at_8.speed > 1.2                                   # riding when the host fell silent
    after = [s for s in states if s.t >= 8.0]
    assert not any(s.fallen for s in states)
    assert max(abs(s.pitch) for s in after) < math.radians(6.0)
    assert abs(states[-1].pitch) < math.radians(2.0) and abs(states[-1].speed) < 0.1   # the stop at the end

    status = {round(m["t_ns"] * 1e-9, 3): m["status"] for _, m in RideLog.open(path).messages(TOPIC_SAMPLE)}
    assert status[7.995] == Status.ARMED
    assert status[8.1] == Status.ARMED | Status.WATCHDOG_TRIPPED | Status.FALLBACK
    assert status[10.1] == Status.ARMED | Status.FALLBACK                       # heard again, not yet handed back
    assert status[11.0] == Status.ARMED                                         # the host has the motors again
    fallback = next(t for t, m in modes if m == Mode.DEVICE_FALLBACK)
    back = next(t for t, m in modes if t > fallback and m == Mode.RUNNING)
    assert 8.0 < fallback < 8.1 and 10.0 < back < 11.0
    assert engine.check(RideLog.open(path)).exact
