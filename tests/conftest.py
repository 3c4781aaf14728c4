"""Fixtures shared across the test tree."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))  # for cli_runner (tests are not a package)

from cli_runner import htv  # noqa: E402


@pytest.fixture(scope="session")
def sim_ride_log(tmp_path_factory):
    """A 5 s recorded ride on the simulated vehicle (simulated time), made once per run."""
    path = tmp_path_factory.mktemp("sim_ride") / "ride.mcap"
    # --stop-time 0: the ride ends when its time is over, the motors cut (exit status 3), no controlled stop
    proc = htv("ride", "--duration", "5", "--fast", "--out", str(path), "--force", "--stop-time", "0")
    assert proc.returncode == 3, proc.stderr
    return path


#: the excitation of :func:`excited_ride_log` as `htv ride --json` reports it
EXCITED_RIDE = {"pitch_torque_rms": 6.0, "yaw_torque_rms": 3.0, "band_hz": [0.3, 4.0],
                "start_s": 8.0, "stop_s": 30.0, "ramp_s": 0.5, "seed": 3}


@pytest.fixture(scope="session")
def excited_ride_log(tmp_path_factory):
    """`htv ride --excite`: 30.5 s of the 85 kg rider at 200 Hz, excited over 8-30 s
    (an identification ride), made once per run."""
    import json

    path = tmp_path_factory.mktemp("excited_ride") / "ride.mcap"
    proc = htv("ride", "--duration", "30.5", "--fast", "--seed", "1", "--excite", "--excite-window", "8", "30",
               "--excite-seed", "3", "--out", str(path), "--force", "--json", "--stop-time", "0")
    assert proc.returncode == 3, proc.stderr  # cut when the ride time is over
    assert json.loads(proc.stdout)["excitation"] == EXCITED_RIDE
    return path
