"""Batch replay (replay/offline/batch.py): three recorded sim rides and a corrupt file give the same
results serially, in a process pool and on a local Dask cluster; the corrupt log is
reported and the others still run; outputs are written per log; a bad or unreachable
scheduler and a missing Dask are one-line ConfigErrors."""

import json
import socket
import sys

import pytest
from dask.distributed import LocalCluster
from mcap.reader import make_reader

from htv_ctrl.errors import ConfigError
from replay.offline import batch, engine
from replay.log.reader import RideLog

from cli_runner import htv


@pytest.fixture(scope="module")
def fleet(sim_ride_log, tmp_path_factory):
    """([log paths], {path: cycles recorded}): the shared 5 s ride, two 2 s rides (60 kg
    rider; standing still) and, third of four, a copy of the shared ride with its
    magic bytes destroyed."""
    d = tmp_path_factory.mktemp("fleet")
    cycles = {str(sim_ride_log): 1000}
    for name, options in (("light", ("--rider", "60")), ("stand", ("--scenario", "stand"))):
        path = d / f"{name}.mcap"
        proc = htv("ride", "--duration", "2", "--fast", "--out", str(path), "--json", "--stop-time", "0", *options)
        assert proc.returncode == 3, proc.stderr  # cut when the ride time is over
        cycles[str(path)] = json.loads(proc.stdout)["cycles"]
    corrupt = d / "corrupt.mcap"
    corrupt.write_bytes(b"\0" * 8 + sim_ride_log.read_bytes()[8:])
    logs = [str(sim_ride_log), str(d / "light.mcap"), str(corrupt), str(d / "stand.mcap")]
    return logs, cycles


@pytest.fixture(scope="module")
def cluster():
    """A local Dask cluster of two single-threaded worker processes, on loopback."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as c:
        yield c


def without_timing(results):
    """The results without their wall-clock timing (the only values that vary by run)."""
    return [{key: value for key, value in r.items() if key != "timing"} for r in results]


def test_serial_pool_and_dask_runners_give_the_same_results_in_input_order(fleet, cluster):
    logs, cycles = fleet
    tasks = batch.plan(logs, check=True)
    serial = batch.run_serial(tasks, show=False)
    pooled = batch.run_pool(tasks, 2, show=False)
    on_dask = batch.run_dask(tasks, cluster.scheduler_address, show=False)
    assert without_timing(serial) == without_timing(pooled) == without_timing(on_dask)
    assert [r["path"] for r in serial] == logs
    for r in serial:
        if r["path"].endswith("corrupt.mcap"):
            assert r == {"path": r["path"], "status": 2, "error": f"ride log {r['path']} is not an MCAP file "
                                                                  "(bad magic bytes)"}
        else:
            assert r["cycles"] == cycles[r["path"]] and r["mismatches"] == 0 and r["status"] == 0
            assert r["first_mismatch"] is None and r["max_abs_diff"] == 0.0
    total = batch.totals(serial)
    assert total["logs"] == 4 and total["failed"] == 1 and total["mismatched"] == 0 and total["status"] == 2
    assert total["cycles"] == sum(cycles.values())


def test_a_whatif_batch_writes_each_logs_file_named_after_it(fleet, cluster, tmp_path):
    logs, cycles = fleet
    good = [log for log in logs if not log.endswith("corrupt.mcap")]
    out = tmp_path / "whatif"
    results = batch.run_dask(batch.plan(good, settings=["pitch.omega_n=4"], out=str(out)),
                             cluster.scheduler_address, show=False)
    alone = batch.run_serial(batch.plan(good, settings=["pitch.omega_n=4"]), show=False)
    for r, a, log in zip(results, alone, good):
        name = log.rsplit("/", 1)[-1].removesuffix(".mcap")
        assert r["out"] == str(out / f"{name}{batch.WHATIF_SUFFIX}") and r["messages_written"] > 0
        assert {k: v for k, v in r.items() if k not in ("out", "messages_written")} == \
               {k: v for k, v in a.items() if k not in ("out", "messages_written")}
        logged = RideLog.open(log).controller_config().pitch.omega_n
        assert r["changed"] == {"pitch.omega_n": [logged, 4.0]} and r["cycles"] == cycles[log]
        assert r["max_abs_diff"]["c_theta"] > 0
        with open(r["out"], "rb") as f:
            reader = make_reader(f)
            replayed = sum(1 for _, channel, _ in reader.iter_messages(topics=["/replayed/htv/command"]))
        assert replayed == cycles[log]


def test_one_job_equals_the_engine_check_and_a_bad_setting_is_that_logs_error(sim_ride_log):
    [task] = batch.plan([str(sim_ride_log)], check=True)
    result = batch.replay_log(task)
    report = engine.check(RideLog.open(sim_ride_log))
    assert {k: v for k, v in result.items() if k not in ("timing", "status")} == report.to_dict()
    [task] = batch.plan([str(sim_ride_log)], settings=["pitch.omega_n=-1"])
    failed = batch.replay_log(task)
    assert failed["status"] == 2 and "pitch.omega_n" in failed["error"] and "cycles" not in failed


def test_outputs_of_two_logs_with_one_name_are_refused(sim_ride_log, tmp_path):
    copy = tmp_path / "ride.mcap"
    copy.write_bytes(sim_ride_log.read_bytes())
    with pytest.raises(ConfigError, match="share the name 'ride'"):
        batch.plan([str(sim_ride_log), str(copy)], settings=["pitch.omega_n=4"], out=str(tmp_path / "out"))
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="is a file"):
        batch.output_paths(["a.mcap", "b.mcap"], str(tmp_path / "file"), None)
    with pytest.raises(ConfigError, match="nothing to do"):
        batch.plan([str(sim_ride_log)])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, words", [("127.0.0.1:8786", "not tcp://HOST:PORT"),
                                            ("tcp://127.0.0.1", "not tcp://HOST:PORT"),
                                            ("http://127.0.0.1:8786", "not tcp://HOST:PORT"),
                                            ("tcp://127.0.0.1:{port}", "cannot reach the Dask scheduler")])
def test_a_bad_or_unreachable_scheduler_is_a_config_error(sim_ride_log, address, words):
    tasks = batch.plan([str(sim_ride_log)], check=True)
    with pytest.raises(ConfigError, match=words):
        batch.run_dask(tasks, address.format(port=free_port()), show=False, timeout_s=0.5)


def test_without_dask_the_scheduler_names_the_extra(sim_ride_log, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import dask.distributed fails
    tasks = batch.plan([str(sim_ride_log)], check=True)
    with pytest.raises(ConfigError, match=r"pip install 'htv\[cluster\]'"):
        batch.run_batch(tasks, scheduler="tcp://127.0.0.1:8786")


def test_jobs_below_one_and_jobs_with_a_scheduler_are_refused(sim_ride_log):
    tasks = batch.plan([str(sim_ride_log)], check=True)
    with pytest.raises(ConfigError, match="--jobs 0"):
        batch.run_batch(tasks, jobs=0)
    with pytest.raises(ConfigError, match="exclude each other"):
        batch.run_batch(tasks, jobs=2, scheduler="tcp://127.0.0.1:8786")


def test_a_replay_draws_a_bar_over_its_cycles_only_when_asked(sim_ride_log, capsys):
    ride = engine.load_ride(RideLog.open(sim_ride_log))
    shown = engine.replay(ride, show_progress=True)
    drawn = capsys.readouterr().err
    assert "replay:" in drawn and "/1000 [" in drawn and "cycle/s" in drawn
    quiet = engine.replay(ride)
    assert capsys.readouterr().err == ""
    assert shown.values == quiet.values and shown.modes == quiet.modes
