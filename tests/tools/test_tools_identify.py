"""`htv ride --excite` and `htv identify`: an identification ride recorded to a real MCAP file."""

import json

import pytest
from cli_runner import htv

from htv_ctrl.model import RIDERS, linearise, vehicle_params


def test_an_excited_ride_log_replays_bit_for_bit(excited_ride_log):
    proc = htv("replay", str(excited_ride_log), "--check", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["exact"] and report["cycles"] == 6100


def test_identify_json_gives_the_true_plant_with_intervals(excited_ride_log):
    proc = htv("identify", str(excited_ride_log), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    truth = linearise(vehicle_params(RIDERS["85"]))
    pitch, yaw = out["pitch"]["coefficients"], out["yaw"]["coefficients"]
    for coefficient, true in ((pitch["A43"], truth.pitch.a_pos), (pitch["B4"], truth.pitch.b),
                              (yaw["B6"], truth.yaw.b)):
        assert coefficient["estimate"] == pytest.approx(true, rel=0.10)
        low, high = coefficient["ci95"]
        assert low < coefficient["estimate"] < high and coefficient["identified"] is True
    assert yaw["A66"]["identified"] is False
    assert out["window_s"] == [8.0, 30.0] and out["cycles"] == 6100 and out["excitation"]["seed"] == 3
    assert out["pitch"]["r2"] > 0.9 and out["yaw"]["r2"] > 0.5
    assert {"bias", "residual_rms", "n_windows", "r2_physical"} <= out["yaw"].keys()
    assert "what_if" not in out and "figure" not in out


def test_identify_prints_the_coefficients_and_writes_the_figure(excited_ride_log, tmp_path):
    figure = tmp_path / "fit.png"
    proc = htv("identify", str(excited_ride_log), "--window", "10", "30", "--figure", str(figure))
    assert proc.returncode == 0, proc.stderr
    assert "identified over 10 to 30 s" in proc.stdout
    for line in ("A43", "B4", "B6"):
        assert any(row.split()[0] == line and row.rstrip().endswith(" identified") for row in proc.stdout.splitlines())
    assert any(row.split()[0] == "A66" and row.endswith("NOT identified") for row in proc.stdout.splitlines())
    assert f"wrote {figure}" in proc.stdout
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_what_if_rides_the_identified_plant_before_and_after(excited_ride_log):
    proc = htv("identify", str(excited_ride_log), "--what-if", "--set", "yaw.omega_n=5", "--duration", "20", "--json")
    assert proc.returncode == 0, proc.stderr
    w = json.loads(proc.stdout)["what_if"]
    assert w["changed"] == {"yaw.omega_n": [10.0, 5.0]}
    assert w["duration_s"] == 20.0 and w["scenario"] == "lean-and-turn"
    assert 75.0 < w["rider"]["mass_kg"] < 100.0
    before, after = w["before"], w["after"]
    assert before["final_mode"] == after["final_mode"] == "RUNNING"
    assert before["faults"] == after["faults"] == []
    assert after["yaw_iae"] > 1.5 * before["yaw_iae"]        # the softer yaw loop follows the handlebar less
    assert after["yaw_effort"] < before["yaw_effort"]
    assert 0.0 < before["max_abs_pitch_deg"] < 10.0


# -- bad input ------------------------------------------------------------------------------
def _one_line_error(proc, message: str) -> None:
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_log_without_excitation_is_one_line_and_status_2(sim_ride_log):
    _one_line_error(htv("identify", str(sim_ride_log)), "has no excitation: an ordinary ride does not identify")


@pytest.mark.parametrize("args,message", [
    (["--what-if", "--set", "pitch.omega=6"], "unknown config key pitch.omega"),
    (["--what-if", "--set", "pitch.omega_n=-1"], "pitch.omega_n"),
    (["--set", "pitch.omega_n=6"], "--set and --filter need --what-if"),
    (["--what-if"], "--what-if needs a change"),
    (["--window", "40", "50"], "identification window 40 to 50 s is not within the ride's data, 0 to 30.5 s"),
    (["--window", "-5", "3"], "identification window \u22125 to 3 s is not within the ride's data"),
])
def test_bad_identify_options_are_one_line_and_status_2(excited_ride_log, args, message):
    _one_line_error(htv("identify", str(excited_ride_log), *args), message)


@pytest.mark.parametrize("args,message", [
    (["--excite-torque", "6", "3"], "--excite-torque needs --excite"),
    (["--excite", "--excite-window", "8", "20"], "--excite-window must satisfy 0 <= T0 < T1 <= --duration"),
    (["--excite", "--excite-band", "4", "1"], "--excite-band must satisfy LOW < HIGH, got 4 1"),
    (["--excite", "--excite-torque", "-1", "3"], "argument --excite-torque: must be at least 0 N*m"),
])
def test_bad_excite_options_are_one_line_and_status_2(args, message):
    _one_line_error(htv("ride", "--duration", "10", "--fast", *args), message)


def test_an_excited_log_stores_the_riders_own_configuration(excited_ride_log):
    """The identification ride's raised NIS threshold is the replay's to rebuild, not the
    configuration's: `htv tune` and the what-if start from what the rider rides."""
    from htv_ctrl.config import ControllerConfig
    from replay.offline import engine
    from replay.vehicle.excitation import IDENTIFICATION_NIS_THRESHOLD, ExcitedPipeline
    from replay.log.reader import RideLog

    ride = engine.load_ride(RideLog.open(excited_ride_log))
    assert ride.config == ControllerConfig()
    assert ride.config.supervisor.nis_threshold < IDENTIFICATION_NIS_THRESHOLD
    assert ExcitedPipeline(ride.config, ride.excitation).config.supervisor.nis_threshold == IDENTIFICATION_NIS_THRESHOLD
