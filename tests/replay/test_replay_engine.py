"""The replay engine: exact reruns of logs recorded on the simulator and over a pty, and
the comparison failing where a parameter or a logged value was changed."""

import subprocess
import sys

import pytest

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import LogFormatError
from htv_hw.hal import open_hal
from replay.offline import engine
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop

from log_rewrite import rewrite

RATE = 200.0


def record(path, hal, config, duration_s, scenario):
    """Ride ``hal`` with ``config`` for ``duration_s``, recorded to ``path``; the summary."""
    pipeline = Pipeline(config)
    with Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": scenario},
                  background=False) as recorder:
        summary = RideLoop(hal, pipeline, recorder, read_timeout_s=1.0, stop_timeout_s=0.0).run(duration_s)
    assert recorder.drops == 0 and recorder.errors == 0
    return summary


def sim_log(path, rider="85", filter_kind="kalman", duration_s=6.0, faults=()):
    config = ControllerConfig().with_settings([f"filter.kind={filter_kind}"])
    with open_hal("sim", rate_hz=RATE, paced=False, rider=rider, scenario="lean-and-turn", seed=3,
                  faults=list(faults)) as hal:
        summary = record(path, hal, config, duration_s, {"backend": "sim", "rider": rider})
    return RideLog.open(path), summary


@pytest.fixture(scope="module")
def kalman_log(tmp_path_factory):
    return sim_log(tmp_path_factory.mktemp("engine") / "kalman85.mcap")


@pytest.mark.parametrize("rider,filter_kind", [("60", "kalman"), ("85", "lpf")])
def test_a_sim_log_replays_exactly(tmp_path, rider, filter_kind):
    log, summary = sim_log(tmp_path / "ride.mcap", rider, filter_kind, duration_s=4.0)
    report = engine.check(log)
    assert report.cycles == summary["cycles"] > 0
    assert report.exact and report.mismatches == 0 and report.first_mismatch is None
    assert report.max_abs_diff == 0.0 and report.truncated_at is None
    assert engine.replay(engine.load_ride(log)).modes[-1] == summary["final_mode"]


def test_a_log_with_lost_frames_replays_exactly_with_the_samples_missed(tmp_path):
    log, summary = sim_log(tmp_path / "lossy.mcap", duration_s=3.0, faults=["frames:drop=0.03@0"])
    ride = engine.load_ride(log)
    assert sum(ride.samples_missed) == summary["frames_lost"] > 0
    report = engine.compare(ride, engine.replay(ride))
    assert report.exact and report.cycles == 600, report.first_mismatch


def test_the_replay_recomputes_what_was_logged(kalman_log):
    log, summary = kalman_log
    ride = engine.load_ride(log)
    result = engine.replay(ride)
    assert ride.cycles == result.cycles == summary["cycles"] == 1200
    assert result.values["c_theta"] == ride.values["c_theta"]
    assert result.values["regulator.pitch.kp_hat"] == ride.values["regulator.pitch.kp_hat"]
    assert result.modes[0] == "ARMING" and "RUNNING" in result.modes
    assert ride.supervisor[0][0] == "ARMING"
    assert any(name == "running" for events in result.events.values() for _, name, _ in events)
    assert result.expected_missed == ride.samples_missed == [0] * ride.cycles


def first_engaged_cycle(ride):
    return min(k for k, (mode, _, _) in ride.supervisor.items() if mode == "RUNNING")


def test_a_changed_adaptation_rate_fails_at_the_first_engaged_cycle(kalman_log):
    log, _ = kalman_log
    ride = engine.load_ride(log)
    engaged = first_engaged_cycle(ride)
    assert engaged > 0
    config = ride.config.with_settings([f"pitch.gamma={2 * ride.config.pitch.gamma}"])
    report = engine.compare(ride, engine.replay(ride, config))
    assert not report.exact
    # Step 5 runs only while engaged: the gains differ after the first engaged cycle's adaptation
    assert report.first_mismatch.cycle == engaged
    assert report.first_mismatch.field == "regulator.pitch.kp_hat"
    assert report.first_by_field["c_theta"].cycle == engaged + 1


def test_a_changed_natural_frequency_changes_the_torque_at_once_and_the_duty_only_once_engaged(kalman_log):
    log, _ = kalman_log
    ride = engine.load_ride(log)
    engaged = first_engaged_cycle(ride)
    report = engine.check(log, ride.config.with_settings(["pitch.omega_n=6"]))
    first = report.first_mismatch
    # Cθ is computed from the first cycle on, engaged or not; the duties reach the bridges only when engaged
    assert (first.cycle, first.field) == (0, "c_theta")
    assert first.logged == ride.values["c_theta"][0] and first.recomputed != first.logged
    assert min(report.first_by_field["duty_left"].cycle, report.first_by_field["duty_right"].cycle) >= engaged
    assert report.first_by_field["regulator.pitch.k_robust"].cycle == engaged
    assert report.max_abs_diff > 0.0


def test_a_logged_value_changed_is_found_at_its_cycle(kalman_log):
    log, _ = kalman_log
    ride = engine.load_ride(log)
    result = engine.replay(ride)
    values = list(ride.values["duty_right"])
    values[321] = values[321] + 1e-12
    ride.values["duty_right"] = tuple(values)
    report = engine.compare(ride, result)
    assert report.mismatches == 1 and report.mismatched_fields == {"duty_right": 1}
    assert (report.first_mismatch.cycle, report.first_mismatch.field) == (321, "duty_right")
    assert report.first_mismatch.t_ns == ride.samples[321].t_ns
    assert report.max_abs_diff == pytest.approx(1e-12, rel=0.01)


def test_samples_missed_is_checked_against_the_sequence_numbers(kalman_log):
    log, _ = kalman_log
    ride = engine.load_ride(log)
    ride.samples_missed[500] = 2
    report = engine.compare(ride, engine.replay(ride))
    assert report.first_by_field["sample.samples_missed"].cycle == 500
    assert report.first_mismatch.cycle == 500  # fed as logged, the supervisor decides differently too


def test_a_log_recorded_over_a_pty_from_sim_device_replays_exactly(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "sim-device", "--serial", "pty", "--lockstep",
                             "--watchdog-ms", "300", "--scenario", "lean-and-turn", "--rider", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        device = proc.stdout.readline().strip()
        assert device.startswith("/dev/"), proc.stderr.read()
        with open_hal(f"serial:{device}", rate_hz=RATE) as hal:
            summary = record(tmp_path / "pty.mcap", hal, ControllerConfig(), 5.0, {"backend": "serial"})
    finally:
        proc.kill()
        proc.wait(5)
    assert summary["faults"] == [] and summary["cycles"] == 1000
    report = engine.check(RideLog.open(tmp_path / "pty.mcap"))
    assert report.cycles == 1000 and report.exact, report.first_mismatch


def test_a_log_without_cycles_is_refused(tmp_path):
    empty = tmp_path / "empty.mcap"
    with Recorder(empty, {"config": ControllerConfig(), "devices": Pipeline(ControllerConfig()).devices,
                          "scenario": {}}, background=False):
        pass
    with pytest.raises(LogFormatError, match="no complete cycle"):
        engine.load_ride(RideLog.open(empty))


@pytest.mark.parametrize("topic", ["/htv/regulator", "/htv/command", "/htv/estimate"])
def test_a_damaged_message_is_named_in_one_line(kalman_log, tmp_path, topic):
    log, _ = kalman_log
    damaged = tmp_path / "damaged.mcap"
    rewrite(log.path, damaged, lambda t, seq, data: b"{not json" if t == topic and seq == 77 else data)
    with pytest.raises(LogFormatError) as err:
        engine.load_ride(RideLog.open(damaged))
    message = str(err.value)
    assert f"the {topic} message at log time" in message and "not valid JSON" in message, message
    assert "\n" not in message
