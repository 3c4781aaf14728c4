"""`htv sweep`: the JSON object, the report, the exit statuses."""

import json

import jsonschema
import pytest

from replay.offline.sweep import RESULT_SCHEMA
from replay.offline.sweep_report import REPORT_FILES

from tools.cli import main

from cli_runner import htv


def test_a_short_sweep_prints_its_rides_and_totals_and_writes_its_report(tmp_path):
    rider = tmp_path / "heavy.toml"
    rider.write_text("mass = 120\nheight = 1.85\n")
    report = tmp_path / "report"
    args = ["sweep", "--riders", f"45,{rider}", "--heights", "1.55", "--scenarios", "stand", "--faults",
            "none;chassis:push=-800@2", "--seeds", "0", "--duration", "4", "--jobs", "2", "--report", str(report)]
    proc = htv(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    jsonschema.validate(result, RESULT_SCHEMA)
    rides = result["rides"]
    assert [(r["rider_kg"], r["height_m"], r["fault"]) for r in rides] == [
        (45, 1.55, "none"), (45, 1.55, "chassis:push=-800@2"), (120, 1.85, "none"), (120, 1.85, "chassis:push=-800@2")]
    pushed = [r for r in rides if r["fault"] != "none"]
    assert all(r["fell"] and r["fell_at_s"] > 2.0 for r in pushed)
    assert result["totals"]["rides"] == 4 and result["totals"]["falls"] == 2
    assert sorted(p.name for p in report.iterdir()) == sorted(REPORT_FILES)
    assert "| chassis:push=-800@2 | 2 | 2 |" in (report / "sweep.md").read_text()
    # one rider per height: a deviation of the end gains' closed loop, no spread (keys: the rider names' heights)
    assert set(result["totals"]["closed_loop_deviation"]) == {"default/stand/1.55", "default/stand/1.85"}
    assert result["totals"]["spread"] == {}
    assert "| stand/1.85 | - | " in (report / "sweep.md").read_text()
    again = htv(*args)                                   # the report is there: refused before riding
    assert again.returncode == 2 and again.stdout == ""
    assert again.stderr.count("\n") == 1 and "--force" in again.stderr


def test_the_human_form_lists_the_faults(tmp_path):
    proc = htv("sweep", "--riders", "85", "--scenarios", "stand", "--faults", "none;tilt:glitch=35@1-1.2",
               "--duration", "2")
    assert proc.returncode == 0, proc.stderr
    assert "2 rides (0 errors)" in proc.stdout and "tilt:glitch=35@1-1.2" in proc.stdout
    assert "default/stand/1.75: spread of the true-pitch IAE -; largest closed-loop deviation" in proc.stdout
    assert "0 of 1 rides without a wn" in proc.stdout


@pytest.mark.parametrize("args, words", [
    (["--riders", "300"], "mass must be <= 200.0, got 300.0"),
    (["--heights", "2.9"], "height must be <= 2.3, got 2.9"),
    (["--riders", "a:b"], "bad rider mass"),
    (["--faults", "gyro:melt@1"], "unknown fault kind"),
    (["--controllers", "nope"], "unknown controller"),
    (["--scenarios", "moon"], "unknown scenario"),
    (["--seeds", "3:1"], "STOP >= START"),
    (["--set", "pitch.nope=1"], "pitch.nope"),
    (["--duration", "0"], "--duration"),
    (["--jobs", "0"], "--jobs"),
])
def test_bad_arguments_are_one_line_and_status_2(args, words, capsys):
    assert main(["sweep", "--duration", "1", *args]) == 2          # in process: the parse is all there is
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and words in err, err
