"""Logs are forever: every kept ride log in tests/data replays bit for bit.

The files were recorded once, each by the code of its format's time, and are never
regenerated (see tests/data/README.md).  Each must load under the current code, have
its own logged configuration rebuilt, and pass the exact check with every cycle."""

import pathlib

import numpy as np
import pytest

from replay.offline.engine import check, load_ride
from replay.log.reader import RideLog

DATA = pathlib.Path(__file__).resolve().parent.parent / "data"
KEPT = sorted(DATA.glob("fmt*.mcap"))


def test_there_are_kept_logs():
    assert len(KEPT) >= 6


def test_the_regulator_inputs_log_keeps_what_it_was_recorded_for():
    # θ_ref of the pushback, disengaged and non-steering cycles, and K held at its bound: the
    # fields and the law the exact check below then covers
    ride = load_ride(RideLog.open(DATA / "fmt2-regulator-inputs.mcap"))
    v = ride.values
    assert np.max(np.abs(v["regulator.theta_ref"])) > np.radians(3.0)
    assert not all(v["regulator.engaged"]) and not all(v["regulator.steering"])
    bound = ride.config.pitch.k_robust_max
    assert bound > 0 and np.count_nonzero(np.abs(v["regulator.pitch.k_robust"]) >= bound) > 100


@pytest.mark.parametrize("path", KEPT, ids=[p.name for p in KEPT])
def test_kept_log_replays_exactly(path):
    report = check(RideLog.open(path))
    assert report.cycles > 100
    assert report.truncated_at is None
    assert report.exact, report.to_dict()["first_mismatch"]
