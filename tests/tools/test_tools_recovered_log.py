"""`htv identify`, `htv tune` and `htv inspect` on an identification ride truncated at
50 % and recovered (`htv log recover`): they use the data before the gap and say where
it ends; inspect lists the gap.  With its first chunk lost instead, they use the data
from the first checkpoint after the gap (ride time still counted from cycle 0)."""

import io
import json

from mcap.reader import make_reader

import pytest
from cli_runner import htv


@pytest.fixture(scope="module")
def recovered(excited_ride_log, tmp_path_factory):
    """(the recovered log, the sample time [ns] where its gap starts)."""
    folder = tmp_path_factory.mktemp("recovered")
    data = excited_ride_log.read_bytes()
    (folder / "half.mcap").write_bytes(data[:len(data) // 2])
    done = htv("log", "recover", folder / "half.mcap", folder / "fixed.mcap", "--json")
    assert done.returncode == 0, done.stderr
    [gap] = json.loads(done.stdout)["gaps"]
    assert gap["after_sample_ns"] is None
    return folder / "fixed.mcap", gap["before_sample_ns"]


def test_identify_on_a_recovered_log_uses_the_data_before_the_gap_and_says_where_it_ends(recovered):
    path, gap_ns = recovered
    done = htv("identify", path, "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    ends = out["data_ends"]
    # ride time starts at the first cycle, 5 ms of sample time at 200 Hz; the excitation runs 8-30 s
    assert 8.0 < ends["data_ends_s"] < 30.0 and ends["gaps"] == [[pytest.approx(gap_ns / 1e9 - 0.005), None]]
    assert out["window_s"] == [8.0, pytest.approx(ends["data_ends_s"])]
    assert ends["data_ends_s"] == pytest.approx(out["cycles"] / 200.0)
    assert ends["later_stretches"] == 0
    text = htv("identify", path).stdout.splitlines()[0]
    assert text == (f"{path}: identified over 8 to {ends['data_ends_s']:g} s of ride time; data ends at "
                    f"{ends['data_ends_s']:.3f} s (recovered log; gap {ends['gaps'][0][0]:.3f} s-the end)")


def tune_report(path, tmp_path) -> tuple:
    """A short ``htv tune`` of ``path`` with a report: (the run, tune.json, its data_ends text)."""
    done = htv("tune", path, "--out", tmp_path / "tuned.toml", "--maxiter", "2", "--popsize", "4",
               "--report", tmp_path / "report")
    assert done.returncode == 0, done.stderr
    doc = json.loads((tmp_path / "report" / "tune.json").read_text())
    return done, doc, doc["data_ends"]["text"]


def test_tune_on_a_recovered_log_says_where_the_data_ends(recovered, tmp_path):
    path, _ = recovered
    done, doc, text = tune_report(path, tmp_path)
    assert text.startswith("data ends at ") and f"  {text}" in done.stdout.splitlines()
    assert text in (tmp_path / "report" / "tune.md").read_text()
    # the window holds the cycles from 8 s to where the data ends, the cycle at either end in or out
    assert abs(doc["window_steps"] - (doc["data_ends"]["data_ends_s"] - 8.0) * 200.0) < 2.0


def test_inspect_lists_the_gaps_of_a_recovered_log_in_sample_time(recovered):
    path, gap_ns = recovered
    lines = htv("inspect", path).stdout.splitlines()
    assert lines[1] == "RECOVERED by `htv log recover`, with 1 gap (the data lost there is not in this file):"
    assert f"(sample time {gap_ns / 1e9:.3f} s to the end)" in lines[2]
    assert json.loads(htv("inspect", path, "--json").stdout)["recovery_gaps"][0]["before_sample_ns"] == gap_ns


def test_a_window_beyond_the_data_of_a_recovered_log_says_where_the_data_ends(recovered):
    path, _ = recovered
    done = htv("identify", path, "--window", "8", "30")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert "is not within the ride's data" in done.stderr and "; data ends at " in done.stderr


def test_identify_on_a_log_cut_short_and_not_recovered_says_where_the_data_ends(excited_ride_log, tmp_path):
    data = excited_ride_log.read_bytes()
    (tmp_path / "half.mcap").write_bytes(data[:len(data) // 2])
    done = htv("identify", tmp_path / "half.mcap", "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    ends = out["data_ends"]
    assert out["window_s"] == [8.0, pytest.approx(ends["data_ends_s"])] and 8.0 < ends["data_ends_s"] < 30.0
    assert "the log stops being readable there, at byte" in ends["text"] and "htv log recover" in ends["text"]


@pytest.fixture(scope="module")
def start_lost(excited_ride_log, tmp_path_factory):
    """The identification ride with bytes flipped in its first chunk, recovered."""
    folder = tmp_path_factory.mktemp("start_lost")
    data = bytearray(excited_ride_log.read_bytes())
    first = min(make_reader(io.BytesIO(data)).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = first.chunk_start_offset + first.chunk_length // 2
    data[middle:middle + 20] = bytes(b ^ 0xFF for b in data[middle:middle + 20])
    (folder / "broken.mcap").write_bytes(bytes(data))
    done = htv("log", "recover", folder / "broken.mcap", folder / "fixed.mcap", "--json")
    assert done.returncode == 0, done.stderr
    [gap] = json.loads(done.stdout)["gaps"]
    assert gap["before_sample_ns"] is None and gap["after_sample_ns"] < 8e9  # the excitation's window is kept
    return folder / "fixed.mcap", gap["after_sample_ns"]


def test_identify_on_a_log_whose_start_is_lost_uses_the_data_from_its_first_checkpoint(start_lost,
                                                                                       excited_ride_log):
    path, gap_ns = start_lost
    done = htv("identify", path, "--json")
    assert done.returncode == 0, done.stderr
    out, whole = json.loads(done.stdout), json.loads(htv("identify", excited_ride_log, "--json").stdout)
    ends = out["data_ends"]
    # the checkpoints are one a second (200 cycles); ride time counts from cycle 0, 5 ms of sample time
    start = ends["data_starts_s"]
    assert start == round(start) and gap_ns / 1e9 - 0.005 < start < 8.0
    assert out["cycles"] == whole["cycles"] - round(start * 200.0)
    assert ends["gaps"] == [[None, pytest.approx(gap_ns / 1e9 - 0.005)]] and ends["later_stretches"] == 0
    assert ends["data_ends_s"] == pytest.approx(30.5)
    # the same window as the whole log's, and the same plant within the fit's precision
    assert out["window_s"] == whole["window_s"] == [8.0, 30.0]
    for channel in ("pitch", "yaw"):
        for name, c in out[channel]["coefficients"].items():
            assert c["estimate"] == pytest.approx(whole[channel]["coefficients"][name]["estimate"], rel=1e-4)
    text = htv("identify", path).stdout.splitlines()[0]
    assert text == (f"{path}: identified over 8 to 30 s of ride time; data starts at {start:.3f} s (cycle "
                    f"{round(start * 200)}, its first checkpoint after the lost start), data ends at 30.500 s "
                    f"(recovered log; gap the start-{ends['gaps'][0][1]:.3f} s)")


def test_tune_on_a_log_whose_start_is_lost_says_where_its_data_starts(start_lost, tmp_path):
    path, _ = start_lost
    done, doc, text = tune_report(path, tmp_path)
    assert text.startswith("data starts at ") and f"  {text}" in done.stdout.splitlines()
    assert abs(doc["window_steps"] - 22.0 * 200.0) < 2.0  # the excitation's 8-30 s, all of it after the gap
