"""`htv replay LOG LOG … --jobs N | --scheduler tcp://HOST:PORT`: a line per log and a
total, the same JSON from one process, two and a local Dask cluster, a corrupt log
reported while the others run, outputs per log into directories, bad flags one line."""

import json

import pytest
from dask.distributed import LocalCluster

from cli_runner import htv


@pytest.fixture(scope="module")
def fleet(sim_ride_log, tmp_path_factory):
    """[log paths]: the shared 5 s ride, a 2 s ride with a 60 kg rider, a file that is not
    a ride log, a 2 s ride standing still."""
    d = tmp_path_factory.mktemp("cli_fleet")
    for name, options in (("light", ("--rider", "60")), ("stand", ("--scenario", "stand"))):
        proc = htv("ride", "--duration", "2", "--fast", "--out", str(d / f"{name}.mcap"), "--stop-time", "0", *options)
        assert proc.returncode == 3, proc.stderr  # cut when the ride time is over
    (d / "corrupt.mcap").write_bytes(b"\0" * 8 + sim_ride_log.read_bytes()[8:])  # magic bytes destroyed
    return [str(sim_ride_log), str(d / "light.mcap"), str(d / "corrupt.mcap"), str(d / "stand.mcap")]


@pytest.fixture(scope="module")
def cluster():
    """A local Dask cluster of two single-threaded worker processes, on loopback."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as c:
        yield c


def batch_json(*args):
    """(exit status, stderr, the --json object with wall-clock values left out)."""
    proc = htv("replay", *args, "--json")
    document = json.loads(proc.stdout)
    for r in document["logs"]:
        r.pop("timing", None)
    document["totals"].pop("wall_s")
    return proc.returncode, proc.stderr, document


def test_jobs_2_checks_each_log_reports_the_corrupt_one_and_exits_2(fleet):
    proc = htv("replay", *fleet, "--check", "--jobs", "2")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == f"{fleet[0]}: 1000 cycles, exact"
    assert lines[1] == f"{fleet[1]}: 400 cycles, exact" and lines[3] == f"{fleet[3]}: 400 cycles, exact"
    assert lines[2].startswith(f"{fleet[2]}: error: ride log {fleet[2]} is not an MCAP file")
    assert lines[4].startswith("total: 4 logs, 1800 cycles, 0 mismatches; 3 ok, 0 mismatched, 1 failed")
    assert proc.stderr.strip() == f"htv replay: error: 1 of 4 logs failed or stop early: {fleet[2]}"


def test_one_process_two_and_a_dask_cluster_print_the_same_json(fleet, cluster):
    serial = batch_json(*fleet, "--check")
    assert batch_json(*fleet, "--check", "--jobs", "2") == serial
    assert batch_json(*fleet, "--check", "--scheduler", cluster.scheduler_address) == serial
    status, _, document = serial
    assert status == 2 and [r["path"] for r in document["logs"]] == fleet
    assert [r["status"] for r in document["logs"]] == [0, 0, 2, 0]
    assert document["totals"] == {"logs": 4, "failed": 1, "mismatched": 0, "cycles": 1800, "mismatches": 0,
                                  "max_abs_diff": 0.0, "status": 2}


def test_whatif_outputs_of_several_logs_go_into_directories(fleet, tmp_path):
    good = [fleet[0], fleet[1]]
    proc = htv("replay", *good, "--set", "yaw.omega_n=3", "--out", str(tmp_path / "out"), "--report",
               str(tmp_path / "report"), "--jobs", "2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for log, name in zip(good, ("ride", "light")):
        assert (tmp_path / "out" / f"{name}.whatif.mcap").stat().st_size > 0
        assert (tmp_path / "report" / name / "metrics.json").is_file()
        assert f"wrote {tmp_path / 'out' / name}.whatif.mcap" in proc.stdout
    assert proc.stdout.strip().splitlines()[-1].startswith("total: 2 logs, 1400 cycles")


@pytest.mark.parametrize("flags, words", [
    (("--check", "--scheduler", "localhost"), ("not tcp://HOST:PORT",)),
    (("--check", "--jobs", "0"), ("argument --jobs: must be from 1", "got '0'")),
    (("--filter", "lpf", "--out", "{taken}"), ("is a file", "directory"))])
def test_bad_scheduler_jobs_and_output_flags_are_one_line_and_exit_2(fleet, tmp_path, flags, words):
    (tmp_path / "taken").write_text("")
    proc = htv("replay", fleet[0], fleet[1], *(flag.format(taken=tmp_path / "taken") for flag in flags))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stdout + proc.stderr
    [line] = proc.stderr.strip().splitlines()
    assert line.startswith("htv replay: error: ") and all(word in line for word in words), line
