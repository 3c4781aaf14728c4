"""`htv bench loop`: the writer stopped mid-run and busy processes beside the loop, drops
reported per channel (the numbers themselves are benchmarks, not tested here)."""

import json

from cli_runner import htv

CHANNELS = {"/htv/sample", "/htv/measurements", "/htv/estimate", "/htv/regulator", "/htv/command", "/htv/timing",
            "/htv/events", "/htv/supervisor", "/htv/truth", "/htv/checkpoint"}


def test_a_stalled_writer_and_a_loaded_machine_lose_nothing_and_are_reported_per_channel(tmp_path):
    out = tmp_path / "loop.mcap"
    proc = htv("bench", "loop", "--cycles", "600", "--stall-writer", "0.3", "--load", "1", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["stall_writer_s"] == 0.3 and result["load"] == 1 and result["cycles"] == 600
    assert set(result["drops_by_channel"]) == CHANNELS and not any(result["drops_by_channel"].values())
    assert result["drops"] == 0 and result["log_errors"] == 0 and 0 < result["ring_peak"] < 1
    assert result["ring_bytes"] >= 60 * 1000 * 464  # a minute at 1 kHz, at least
    words = htv("bench", "loop", "--cycles", "200", "--load", "2")
    assert words.returncode == 0, words.stderr
    assert "2 busy processes" in words.stdout and "drops 0 on every channel" in words.stdout


def test_live_serves_the_run_and_refuses_other_addresses(tmp_path):
    proc = htv("bench", "loop", "--cycles", "200", "--live", "0", "--json")
    assert proc.returncode == 0, proc.stderr
    port = json.loads(proc.stdout)["live_port"]
    assert port > 0 and f"live view on ws://127.0.0.1:{port}" in proc.stderr
    assert json.loads(htv("bench", "loop", "--cycles", "100", "--json").stdout)["live_port"] is None
    public = htv("bench", "loop", "--cycles", "100", "--live", "0.0.0.0:0")
    assert public.returncode == 2 and "loopback only" in public.stderr
