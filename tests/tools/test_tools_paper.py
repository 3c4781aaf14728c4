"""``htv paper`` at reduced length, through the real command line."""

import json
import subprocess
import sys

import pytest

from tools.cli import main

METRICS = {"iae", "peak_abs_error", "settling_time_s", "steady_state_error", "control_effort"}


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    assert main(["paper", "--out", str(out), "--duration", "4"]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_summary_has_every_controller_and_rider_with_the_metrics(paper_run):
    out, summary = paper_run
    seen = {(r["study"], r["controller"], r["rider"]) for r in summary["results"]}
    for controller in ("adaptive", "fixed"):        # Table 2's law and its fixed-gain twin
        assert ("table2", controller, "60") in seen
    for controller in ("paper", "fixed", "lqr"):    # the named configurations (replay.offline.controllers)
        for rider in ("60", "85"):
            assert ("riders", controller, rider) in seen
    for r in summary["results"]:
        for channel in ("pitch", "yaw"):
            assert METRICS <= set(r[channel])
            assert r[channel]["iae"] > 0 and r[channel]["peak_abs_error"] > 0


def test_figures_are_written_as_png(paper_run):
    out, summary = paper_run
    assert len(summary["figures"]) >= 6
    for name in summary["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_claims_are_checked_with_numbers(paper_run):
    _, summary = paper_run
    assert len(summary["claims"]) >= 5
    for claim in summary["claims"]:
        assert isinstance(claim["reproduces"], bool) and claim["measured"]
    baseline = next(c for c in summary["claims"] if "LQR" in c["claim"])
    assert set(baseline["measured"]["iae"]) == {"paper", "lqr"}


def test_bad_flags_are_one_line_errors_with_status_2():
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "paper", "--duration", "1"], capture_output=True,
                          text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "--duration" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "paper", "--duration", "abc"], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
