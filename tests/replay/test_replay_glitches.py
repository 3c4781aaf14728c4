"""Issue 9's glitch rows on the simulated vehicle: a glitch is no fall (gyro spikes, one
sample with both pitch sensors out of range), and a heavy rider's own sway is no sensor
disagreement."""

import math

from htv_ctrl.config import ControllerConfig
from htv_ctrl.model import rider_of
from htv_ctrl.supervisor import Mode
from htv_hw.hal import open_hal
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.ride import RideLoop


def _ride(rider, faults, duration, hal_wrapper=None):
    hal = open_hal("sim", scenario="lean-and-turn", rider=rider, seed=0, faults=faults)
    vehicle = hal.vehicle
    seen = {"modes": set(), "events": [], "max_pitch": 0.0, "fell": False}

    def watch(t_ns, out):
        s = vehicle.state()
        seen["modes"].add(out.decision.mode)
        seen["events"] += [e.name for e in out.decision.events]
        seen["max_pitch"] = max(seen["max_pitch"], abs(s.pitch))
        seen["fell"] |= s.fallen

    RideLoop(hal_wrapper(hal) if hal_wrapper else hal, Pipeline(ControllerConfig()), on_cycle=watch,
             stop_timeout_s=0.0).run(duration)
    return seen


def test_gyro_spikes_are_held_logged_and_ridden_through():
    seen = _ride(rider_of(85, 1.75), ["gyro:spikes=0.05@8"], 14.0)
    assert Mode.FALLEN not in seen["modes"] and not seen["fell"]
    assert "gyro_spikes" in seen["events"] and Mode.LIMITED in seen["modes"]
    assert seen["max_pitch"] < math.radians(8.0)


def test_one_sample_with_both_pitch_sensors_out_of_range_is_bridged():
    class BothRailsOnce:
        """A real SimHal whose sample at 8 s reads both pitch lines at the low rail."""

        def __init__(self, hal):
            self._hal, self._n = hal, 0

        def __getattr__(self, name):
            return getattr(self._hal, name)

        def read(self, timeout_s=None):
            sample = self._hal.read(timeout_s)
            self._n += 1
            return sample._replace(gyro=0, tilt=0) if self._n == 1600 else sample

    seen = _ride(rider_of(85, 1.75), [], 10.0, BothRailsOnce)
    assert Mode.FAULT not in seen["modes"] and Mode.FALLEN not in seen["modes"] and not seen["fell"]


def test_a_heavy_riders_sway_is_no_sensor_disagreement():
    seen = _ride(rider_of(120, 1.75), [], 20.0)
    assert "sensor_disagreement" not in seen["events"] and not seen["fell"]
    assert seen["modes"] <= {Mode.DISARMED, Mode.ARMING, Mode.RUNNING}


def test_a_weak_motor_is_found_by_the_steering_it_cannot_follow_and_logged():
    seen = _ride(rider_of(45, 1.75), ["motor_left:weak=0.3@8"], 11.0)
    assert "drive_fault" in seen["events"] and Mode.FALLEN not in seen["modes"] and not seen["fell"]
    assert Mode.LIMITED not in seen["modes"]     # ridden through: a speed limit would ask the weak drive for more


def test_a_light_riders_shutdown_after_a_gyro_fault_finishes_at_rest():
    seen = _ride(rider_of(50, 1.75), ["gyro:disconnect@8"], 22.0)
    assert seen["events"].count("disarmed") == 1 and not seen["fell"]
    assert Mode.SAFETY_SHUTDOWN in seen["modes"] and Mode.FALLEN not in seen["modes"]
