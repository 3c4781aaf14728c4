"""`htv replay RIDE.mcap --set … --report DIR`: PNG figures and a metrics table of the
original, what-if, first-order and Kalman runs of a recorded sim ride."""

import json
import math

import numpy as np
import pytest

from replay.offline import engine, report, whatif
from replay.log.reader import RideLog

from cli_runner import htv

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"






@pytest.fixture(scope="module")
def report_dir(sim_ride_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "out"
    proc = htv("replay", str(sim_ride_log), "--set", "pitch.omega_n=6", "--report", str(out))
    assert proc.returncode == 0, proc.stderr
    assert f"wrote report {out}" in proc.stdout
    return out


def test_report_writes_every_figure_as_png(report_dir):
    for name in report.FIGURES:
        data = (report_dir / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE), name
        assert len(data) > 1000, name


def test_metrics_json_holds_every_run_channel_and_key_as_finite_numbers(report_dir):
    document = json.loads((report_dir / report.METRICS_JSON).read_text())
    assert document["cycles"] == 1000
    assert document["changed"] == {"pitch.omega_n": [5.0, 6.0]}
    assert list(document["runs"]) == list(report.RUN_NAMES)
    for name, run in document["runs"].items():
        for channel in report.CHANNEL_FIELDS:
            assert sorted(run[channel]) == sorted(report.CHANNEL_METRIC_KEYS)
            for key, value in run[channel].items():
                assert isinstance(value, float) and math.isfinite(value), (name, channel, key)
                assert value >= 0.0
        assert set(run["max_abs_duty"]) == set(report.DUTY_FIELDS)
        assert all(0.0 <= v <= 1.0 for v in run["max_abs_duty"].values())
        assert isinstance(run["mode_changes"], int) and run["mode_changes"] >= 1  # ARMING → RUNNING at least
    runs = document["runs"]
    assert (runs["lpf"]["filter"], runs["kalman"]["filter"]) == ("lpf", "kalman")
    # the ride was logged with the Kalman filter: the kalman run is the logged one
    assert runs["kalman"]["source"] == "log" and runs["kalman"]["pitch"] == runs["original"]["pitch"]
    # a stiffer pitch loop changes the pitch torque, the filter change the estimate
    assert runs["replayed"]["pitch"]["control_effort"] != runs["original"]["pitch"]["control_effort"]
    assert runs["lpf"]["pitch"]["iae"] != runs["kalman"]["pitch"]["iae"]


def test_metrics_md_says_which_configuration_each_run_uses(report_dir):
    document = json.loads((report_dir / report.METRICS_JSON).read_text())
    labels = {name: run["configuration"] for name, run in document["runs"].items()}
    assert labels["original"] == "as logged" and labels["replayed"] == "pitch.omega_n=6.0"
    assert labels["lpf"] == "filter.kind='lpf'"
    table = (report_dir / report.METRICS_MD).read_text()
    assert "| configuration |" in table
    for name, label in labels.items():
        assert f"| {name} | {document['runs'][name]['source']} | {label} |" in table


def test_metrics_markdown_is_a_table_with_a_row_per_run_and_channel(report_dir):
    lines = (report_dir / report.METRICS_MD).read_text().splitlines()
    rows = [line for line in lines if line.startswith("|")]
    header = rows[0].strip("|").split("|")
    assert [cell.strip() for cell in header][:3] == ["run", "filter", "channel"]
    assert set(rows[1].replace("|", "").replace(":", "")) == {"-"}
    body = [r for r in rows if r.split("|")[3].strip() in report.CHANNEL_FIELDS]
    assert len(body) == len(report.RUN_NAMES) * len(report.CHANNEL_FIELDS)
    assert all(len(r.strip("|").split("|")) == len(header) for r in body)


def test_metrics_match_a_direct_computation(sim_ride_log):
    ride = engine.load_ride(RideLog.open(sim_ride_log))
    config = whatif.whatif_config(ride.config, ["yaw.gamma=3"])
    result = engine.replay(ride, config)
    runs = report.build_runs(ride, config, result)
    t = np.array([s.t_ns for s in ride.samples]) * 1e-9
    t -= t[0]
    metrics = report.run_metrics(t, runs["replayed"])
    delta = np.array(runs["replayed"].values["estimate.delta"])
    assert metrics["yaw"]["peak_abs"] == np.max(np.abs(delta))
    assert metrics["yaw"]["rms"] == pytest.approx(math.sqrt(np.mean(delta ** 2)))
    assert metrics["yaw"]["iae"] == pytest.approx(np.sum(0.5 * (np.abs(delta[1:]) + np.abs(delta[:-1]))
                                                         * np.diff(t)))
    assert metrics["max_abs_duty"]["duty_left"] == max(abs(d) for d in result.values["duty_left"])


def test_envelope_keeps_every_extreme_of_a_long_series():
    t = np.arange(100_000) * 0.005
    y = np.zeros_like(t)
    y[12_345], y[77_777] = 3.0, -2.0
    te, ye = report.envelope(t, y, buckets=500)
    assert te.size == ye.size <= 1000
    assert ye.max() == 3.0 and ye.min() == -2.0
    assert te[np.argmax(ye)] <= t[12_345] < te[np.argmax(ye)] + 200 * 0.005
    short_t, short_y = report.envelope(t[:800], y[:800], buckets=500)
    assert np.array_equal(short_t, t[:800])
    assert np.array_equal(short_y, y[:800])


def test_filter_runs_replayed_in_a_worker_equal_those_replayed_here(sim_ride_log):
    ride = engine.load_ride(RideLog.open(sim_ride_log))
    config = whatif.whatif_config(ride.config, ["pitch.omega_n=6"])
    result = engine.replay(ride, config)
    started = report.start_filter_runs(ride, config)
    assert list(started) == ["lpf"]  # the Kalman run is the logged one; only the first-order one is replayed
    in_worker, here = report.build_runs(ride, config, result, started), report.build_runs(ride, config, result)
    assert [run.source for run in in_worker.values()] == ["log", "replay", "replay", "log"]
    for name, run in here.items():
        assert in_worker[name].config == run.config and in_worker[name].mode_changes == run.mode_changes
        for field, values in run.values.items():
            assert np.array_equal(in_worker[name].values[field], values, equal_nan=True), (name, field)
    assert not np.array_equal(here["lpf"].values["estimate.theta"], here["kalman"].values["estimate.theta"])
