"""`htv tune` on a real MCAP identification ride, and `htv ride --config` with its output."""

import json

import pytest
from cli_runner import htv

from htv_ctrl.config import ControllerConfig


@pytest.fixture(scope="module")
def tuned(excited_ride_log, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("tuned")
    toml, report = out_dir / "tuned.toml", out_dir / "report"
    proc = htv("tune", str(excited_ride_log), "--objective", "iae", "--out", str(toml), "--report", str(report),
               "--maxiter", "3", "--popsize", "4", "--seed", "2")
    assert proc.returncode == 0, proc.stderr
    return json.loads((report / "tune.json").read_text()), toml, report, proc.stdout


def test_tune_writes_a_configuration_no_worse_than_the_original(tuned):
    doc, toml, report, _ = tuned
    assert doc["objective"] == "iae"
    assert doc["before"]["feasible"] and doc["before"]["objective"] == pytest.approx(2.0)
    assert doc["after"]["feasible"] and doc["after"]["objective"] <= doc["before"]["objective"]
    config = ControllerConfig.load(toml)
    assert config.pitch.omega_n == doc["after"]["pitch"]["omega_n"]
    assert config.yaw.gamma == doc["after"]["yaw"]["gamma"]
    assert config.supervisor == ControllerConfig().supervisor   # the identification ride's NIS raise stays behind
    assert (report / "tune.md").read_text().startswith("# htv tune: objective iae")
    assert (report / "tune.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_tuned_configuration_rides_the_simulated_vehicle(tuned):
    _, toml, _, _ = tuned
    for rider in ("85", "60"):
        proc = htv("ride", "--config", str(toml), "--duration", "5", "--fast", "--rider", rider, "--json",
                   "--stop-time", "0")
        assert proc.returncode == 3, proc.stderr  # cut when the ride time is over
        summary = json.loads(proc.stdout)
        assert summary["faults"] == [] and summary["final_mode"] == "RUNNING"


def test_tune_prints_the_before_after_table(tuned):
    doc, toml, report, stdout = tuned
    assert "tuned for iae" in stdout and f"wrote {toml} and the report in {report}" in stdout
    row = next(line.split() for line in stdout.splitlines() if line.split()[:2] == ["pitch", "omega_n"])
    assert float(row[-2]) == doc["before"]["pitch"]["omega_n"]
    assert float(row[-1]) == pytest.approx(doc["after"]["pitch"]["omega_n"], rel=1e-4)


def test_tune_names_every_parameter_on_a_bound_of_the_search_box(tuned):
    doc, _, report, stdout = tuned
    after = doc["after"]
    expected = []
    for name, (low, high) in doc["search"].items():
        channel, key = name.split(".")
        value = after[channel][key]
        for side, bound in (("lower", low), ("upper", high)):
            if abs(value - bound) <= 0.01 * max(abs(bound), high - low):
                expected.append({"parameter": name, "value": value, "bound": bound, "side": side})
    assert doc["on_bounds"] == expected
    for entry in expected:
        assert f"{entry['parameter']} {entry['value']:.4g} ({entry['side']} bound" in stdout
        assert entry["parameter"] in (report / "tune.md").read_text()
    assert ("On a bound of the search box" in stdout) == bool(expected)


def _one_line_error(proc, text):
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and text in proc.stderr and "Traceback" not in proc.stderr


def test_bad_input_is_one_line_and_exit_2(excited_ride_log, sim_ride_log, tmp_path):
    out = str(tmp_path / "t.toml")
    _one_line_error(htv("tune", str(excited_ride_log), "--objective", "speed", "--out", out), "--objective")
    _one_line_error(htv("tune", str(tmp_path / "missing.mcap"), "--out", out), "missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    _one_line_error(htv("tune", str(tmp_path / "junk.mcap"), "--out", out), "junk.mcap")
    _one_line_error(htv("tune", str(sim_ride_log), "--out", out), "no excitation")
    (tmp_path / "exists.toml").write_text("")
    _one_line_error(htv("tune", str(excited_ride_log), "--out", str(tmp_path / "exists.toml")), "--force")


def test_no_candidate_within_the_limits_is_exit_1_and_writes_nothing(excited_ride_log, tmp_path):
    out = tmp_path / "t.toml"
    proc = htv("tune", str(excited_ride_log), "--max-tilt", "0.1", "--out", str(out), "--maxiter", "1", "--popsize", "2")
    assert proc.returncode == 1, proc.stderr
    assert "no candidate keeps within the limits" in proc.stdout and not out.exists()
