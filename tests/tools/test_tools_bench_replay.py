"""`htv bench replay`: the --check timing and the candidates' throughput as JSON, on a
simulated log it makes (and then reuses) and on a given one."""

import json

import pytest

from cli_runner import htv

#: a tiny throughput measurement: the fields, not the speed, are under test
SMALL = ("--candidates", "16", "--candidate-steps", "20")


def bench(*args):
    proc = htv("bench", "replay", "--json", *SMALL, *args)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def assert_sane(result, cycles):
    assert result["cycles"] == cycles
    assert result["log_duration_s"] == pytest.approx(cycles / 200.0)
    assert result["exact"] is True and result["mismatches"] == 0
    for key in ("load_s", "replay_s", "compare_s", "check_cpu_s"):
        assert result[key] > 0.0, key
    assert result["check_s"] >= result["load_s"] + result["replay_s"] + result["compare_s"] - 1e-6
    assert result["speedup"] == pytest.approx(result["log_duration_s"] / result["check_s"])
    assert result["candidate_steps_per_s"] > 0.0
    assert result["candidates"]["n_candidates"] == 16 and result["candidates"]["steps"] == 20
    assert result["candidate_steps_per_s"] == pytest.approx(16 * 20 / result["candidates"]["seconds"])


def test_bench_replay_makes_a_log_once_and_times_its_check(tmp_path):
    out = tmp_path / "bench.mcap"
    made = bench("--seconds", "1", "--out", str(out))
    assert made["made_log"] is True and made["make_s"] > 0.0
    assert made["log"] == str(out) and made["log_bytes"] == out.stat().st_size > 0
    assert_sane(made, 200)
    reused = bench("--seconds", "1", "--out", str(out))
    assert reused["made_log"] is False and reused["make_s"] is None
    assert_sane(reused, 200)


def test_bench_replay_times_a_given_log(sim_ride_log):
    result = bench("--log", str(sim_ride_log))
    assert result["log"] == str(sim_ride_log) and result["made_log"] is False
    assert_sane(result, 1000)


def test_bench_replay_prints_its_numbers_in_words(sim_ride_log):
    proc = htv("bench", "replay", "--log", str(sim_ride_log), *SMALL)
    assert proc.returncode == 0, proc.stderr
    assert "1000 cycles, 5.0 s of ride" in proc.stdout
    assert "x real time" in proc.stdout and "exact" in proc.stdout
    assert "candidate-steps per second" in proc.stdout


@pytest.mark.parametrize("args,words", [
    (("--log", "absent.mcap"), "cannot open"),
    (("--seconds", "0"), "--seconds: must be greater than 0 s (exclusive)"),
    (("--log", "a.mcap", "--out", "b.mcap"), "not both"),
])
def test_bench_replay_refuses_bad_input_in_one_line(args, words):
    proc = htv("bench", "replay", *args, *SMALL)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in proc.stderr
