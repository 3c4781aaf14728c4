"""Logs are forever: every kept ride log in tests/data replays bit for bit.

The files were recorded once, each by the code of its format's time, and are never
regenerated (see tests/data/README.md).  Each must load under the current code, have
its own logged configuration rebuilt, and pass the exact check with every cycle."""

import pathlib

import pytest

from replay.engine import check
from replay.logreader import RideLog

DATA = pathlib.Path(__file__).resolve().parent.parent / "data"
KEPT = sorted(DATA.glob("fmt*.mcap"))


def test_there_are_kept_logs():
    assert len(KEPT) >= 5


@pytest.mark.parametrize("path", KEPT, ids=[p.name for p in KEPT])
def test_kept_log_replays_exactly(path):
    report = check(RideLog.open(path))
    assert report.cycles > 100
    assert report.truncated_at is None
    assert report.exact, report.to_dict()["first_mismatch"]
