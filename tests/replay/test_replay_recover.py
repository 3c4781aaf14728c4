"""``htv log recover`` on a sim ride damaged at known places: truncated at 50 %, bytes
flipped inside two chunks, one chunk zeroed.  Every chunk whose CRC passes is kept —
before and after the damage — and each gap is reported and written into the file.

The damage is placed by the chunk offsets of the undamaged file's summary, and the
messages expected are the undamaged file's minus those of the chunks the damage hits
(or, for the truncation, of the chunks it cuts), so the tests are deterministic."""

import io
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from log_rewrite import rewrite
from replay import format as lf
from replay.log.reader import RideLog
from replay.log.recover import META_GAP, META_RECOVERY, recover

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ride(tmp_path_factory):
    """(undamaged log bytes, its chunk indexes, per chunk index the messages per topic)."""
    path = tmp_path_factory.mktemp("recover") / "ride.mcap"
    done = subprocess.run([sys.executable, "-m", "tools.cli", "ride", "--fast", "--duration", "6", "--out", path],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    topics = {cid: channel.topic for cid, channel in summary.channels.items()}
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    per_chunk = []
    for index in chunks:
        record = data[index.chunk_start_offset:index.chunk_start_offset + index.chunk_length]
        chunk = next(iter(StreamReader(io.BytesIO(record), skip_magic=True, emit_chunks=True).records))
        assert isinstance(chunk, Chunk)
        per_chunk.append(Counter(topics[r.channel_id] for r in breakup_chunk(chunk) if isinstance(r, Message)))
    assert len(chunks) >= 5, "the ride should span enough chunks to damage some in the middle"
    total = sum(per_chunk, Counter())
    assert sum(total.values()) == summary.statistics.message_count  # every message sits in a chunk
    return data, chunks, per_chunk, total


def _damage(ride, case):
    """(damaged bytes, the chunk ordinals lost, the gaps expected as (offset, end offset))."""
    data, chunks, _, _ = ride
    broken = bytearray(data)
    if case == "truncated":
        cut = len(data) // 2
        lost = [i for i, c in enumerate(chunks) if c.chunk_start_offset + c.chunk_length > cut]
        return bytes(broken[:cut]), lost, [(chunks[lost[0]].chunk_start_offset, cut)]
    if case == "flipped":
        lost = [1, 3]
        for i in lost:
            middle = chunks[i].chunk_start_offset + chunks[i].chunk_length // 2
            broken[middle:middle + 20] = bytes(b ^ 0xFF for b in broken[middle:middle + 20])
    else:  # one chunk zeroed, record head and all
        lost = [2]
        c = chunks[2]
        broken[c.chunk_start_offset:c.chunk_start_offset + c.chunk_length] = bytes(c.chunk_length)
    return bytes(broken), lost, [(chunks[i].chunk_start_offset, chunks[i + 1].chunk_start_offset) for i in lost]


@pytest.mark.parametrize("case", ["truncated", "flipped", "zeroed"])
def test_recover_keeps_every_intact_chunk_and_lists_the_gaps(ride, case, tmp_path):
    _, chunks, per_chunk, total = ride
    damaged, lost, spans = _damage(ride, case)
    source, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    source.write_bytes(damaged)
    report = recover(source, fixed)

    expected = total - sum((per_chunk[i] for i in lost), Counter())
    assert {t: n for t, n in report.counts.items() if n} == dict(expected)
    assert report.messages == sum(expected.values()) and lost and lost[-1] < len(chunks)
    assert report.stopped_at is not None and report.stopped_at.offset == spans[0][0]
    assert [(g.offset, g.end_offset) for g in report.gaps] == spans
    for gap, i in zip(report.gaps, lost):
        assert gap.cause
        assert gap.before_log_ns is not None and gap.before_log_ns <= chunks[i].message_start_time
        if case == "truncated":
            assert gap.after_log_ns is None and gap.after_sample_ns is None
        else:
            assert gap.after_log_ns >= chunks[i].message_end_time
            assert gap.after_sample_ns - gap.before_sample_ns == gap.after_log_ns - gap.before_log_ns

    # the recovered file opens with the mcap reader and with RideLog, and carries the gaps
    reader = make_reader(io.BytesIO(fixed.read_bytes()))
    assert Counter(channel.topic for _, channel, _ in reader.iter_messages()) == expected
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata[META_RECOVERY]["gaps"] == str(len(spans))
    assert [json.loads(metadata[f"{META_GAP}{n}"]["json"]) for n in range(len(spans))] == \
        [g.to_dict() for g in report.gaps]
    log = RideLog.open(fixed)
    assert log.indexed and log.truncated_at is None
    assert {t: n for t, n in log.counts.items() if n} == dict(expected)
    assert sum(1 for _ in log.raw_messages()) == report.messages and log.truncated_at is None


def test_an_undamaged_log_is_recovered_whole_without_gaps(ride, tmp_path):
    data, _, _, total = ride
    (tmp_path / "ride.mcap").write_bytes(data)
    report = recover(tmp_path / "ride.mcap", tmp_path / "copy.mcap")
    assert report.gaps == [] and report.stopped_at is None
    assert {t: n for t, n in report.counts.items() if n} == dict(total)


def test_the_command_prints_the_gaps_and_its_json_lists_them(ride, tmp_path):
    damaged, _, spans = _damage(ride, "flipped")
    (tmp_path / "broken.mcap").write_bytes(damaged)
    command = [sys.executable, "-m", "tools.cli", "log", "recover", tmp_path / "broken.mcap"]
    done = subprocess.run([*command, tmp_path / "fixed.mcap"], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "2 gaps (recorded in" in done.stdout
    for offset, end in spans:
        assert f"bytes {offset}-{end} lost (sample time " in done.stdout
    done = subprocess.run([*command, tmp_path / "fixed2.mcap", "--json"], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    gaps = json.loads(done.stdout)["gaps"]
    assert [(g["offset"], g["end_offset"]) for g in gaps] == spans and all(g["cause"] for g in gaps)


def _recovered(ride, case, tmp_path) -> Path:
    damaged, _, _ = _damage(ride, case)
    (tmp_path / "broken.mcap").write_bytes(damaged)
    recover(tmp_path / "broken.mcap", tmp_path / "fixed.mcap")
    return tmp_path / "fixed.mcap"


def _replay(*args):
    return subprocess.run([sys.executable, "-m", "tools.cli", "replay", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO)


def test_a_log_truncated_at_half_and_recovered_replays_its_stretch_exactly(ride, tmp_path):
    _, chunks, per_chunk, _ = ride
    fixed = _recovered(ride, "truncated", tmp_path)
    done = _replay(fixed, "--check", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    _, lost, _ = _damage(ride, "truncated")
    kept_samples = sum(per_chunk[i]["/htv/sample"] for i in range(lost[0]))
    assert result["exact"] and result["mismatches"] == 0
    # every cycle before the gap but the one it cuts through
    assert result["cycles"] == kept_samples - 1
    [stretch] = result["stretches"]
    assert stretch["first_cycle"] == 0 and stretch["cycles"] == result["cycles"] and stretch["replayed"]
    [gap] = result["gaps"]
    assert gap["after_sample_ns"] is None and stretch["end_ns"] < gap["before_sample_ns"]
    done = _replay(fixed, "--check")
    assert done.returncode == 0, done.stderr
    assert "1 readable stretch, 1 gap; 1 checked (sample time):" in done.stdout
    assert f"stretch {stretch['start_ns'] / 1e9:.3f} s-{stretch['end_ns'] / 1e9:.3f} s (cycles 0-" in done.stdout
    assert f"gap     {gap['before_sample_ns'] / 1e9:.3f} s-the end" in done.stdout


#: cycles from one checkpoint to the next of the fixture's ride (200 Hz, one a second)
EVERY = 200


def test_a_log_flipped_in_two_chunks_checks_every_stretch_with_a_checkpoint_exactly(ride, tmp_path):
    fixed = _recovered(ride, "flipped", tmp_path)
    done = _replay(fixed, "--check", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    stretches, gaps = result["stretches"], result["gaps"]
    assert len(gaps) == 2 and len(stretches) == 3 and stretches[0]["first_cycle"] == 0
    assert result["exact"] and result["cycles"] == stretches[0]["cycles"]
    checked = 0
    for s in stretches[1:]:
        # the first checkpoint inside the stretch, if any: the ride logs one every EVERY cycles
        first = -(-s["first_cycle"] // EVERY) * EVERY
        if first < s["first_cycle"] + s["cycles"]:
            assert s["replayed"] and s["checkpoint"] == s["checked_from_cycle"] == first and s["exact"]
            assert s["cycles_checked"] == s["first_cycle"] + s["cycles"] - first and s["mismatches"] == 0
            checked += 1
        else:
            assert not s["replayed"] and s["checkpoint"] is None
            assert s["why_not"].startswith("no checkpoint (/htv/checkpoint") and "restart there exactly" in s["why_not"]
    assert checked >= 1, "the damage should leave a later stretch that holds a checkpoint"
    # the stretches and gaps alternate in sample time, each stretch wholly outside the gaps
    for before, gap, after in zip(stretches, gaps, stretches[1:]):
        assert before["end_ns"] < gap["before_sample_ns"] < gap["after_sample_ns"] < after["start_ns"]
        assert after["first_cycle"] > before["first_cycle"] + before["cycles"]
    text = _replay(fixed, "--check").stdout
    assert f"3 readable stretches, 2 gaps; {1 + checked} checked (sample time):" in text
    for s in stretches[1:]:
        if s["replayed"]:
            assert f"checked exactly from cycle {s['checked_from_cycle']} (checkpoint)" in text
    assert text.count("NOT checked: no checkpoint") == 2 - checked
    for gap in gaps:
        assert f"gap     {gap['before_sample_ns'] / 1e9:.3f} s-{gap['after_sample_ns'] / 1e9:.3f} s" in text


def _doctored(source: Path, target: Path, cycle: int, change) -> Path:
    """``source`` with ``change(message)`` applied to the /htv/checkpoint message of ``cycle``."""
    def edit(topic, seq, data):
        if topic != lf.TOPIC_CHECKPOINT or seq != cycle:
            return data
        message = lf.decode_message(data)
        change(message)
        return lf.encode_message(message)

    rewrite(source, target, message=edit)
    return target


def _restarted(result: dict) -> dict:
    return next(s for s in result["stretches"] if s["checkpoint"] is not None)


def test_a_doctored_checkpoint_of_a_recovered_log_is_a_mismatch_of_its_stretch(ride, tmp_path):
    fixed = _recovered(ride, "flipped", tmp_path)
    stretch = _restarted(json.loads(_replay(fixed, "--check", "--json").stdout))

    def nudge(message):
        message["state"]["controller"]["estimator"]["p_tt"] *= 1.5  # the Kalman filter's covariance

    doctored = _doctored(fixed, tmp_path / "doctored.mcap", stretch["checkpoint"], nudge)
    done = _replay(doctored, "--check", "--json")
    assert done.returncode == 1, done.stderr
    result = json.loads(done.stdout)
    assert not result["exact"] and result["mismatches"] == 0  # the first stretch is still exact
    s = _restarted(result)
    assert s["replayed"] and not s["exact"] and s["mismatches"] > 0
    assert s["first_mismatch"]["cycle"] >= stretch["checkpoint"]
    text = _replay(doctored, "--check").stdout
    assert f"MISMATCH from cycle {stretch['checkpoint']} (checkpoint): " in text


def test_a_checkpoint_whose_fields_are_not_this_codes_leaves_its_stretch_unchecked_with_the_reason(ride, tmp_path):
    fixed = _recovered(ride, "flipped", tmp_path)
    stretch = _restarted(json.loads(_replay(fixed, "--check", "--json").stdout))

    def rename(message):
        estimator = message["state"]["controller"]["estimator"]
        estimator["p_tt_old"] = estimator.pop("p_tt")

    doctored = _doctored(fixed, tmp_path / "doctored.mcap", stretch["checkpoint"], rename)
    done = _replay(doctored, "--check", "--json")
    assert done.returncode == 0, done.stderr
    s = _restarted(json.loads(done.stdout))
    assert not s["replayed"] and "exact" not in s
    assert s["why_not"] == (f"its checkpoint at cycle {stretch['checkpoint']} does not fit this code's pipeline "
                            "state: the checkpoint's fields of controller.estimator (TiltGyroState) are not this "
                            "code's: missing p_tt; unknown p_tt_old")
    assert f"NOT checked: its checkpoint at cycle {stretch['checkpoint']} does not fit" in _replay(doctored,
                                                                                                 "--check").stdout


def test_a_whole_log_checks_every_checkpoint_against_the_replayed_state(ride, tmp_path):
    data, _, _, total = ride
    (tmp_path / "ride.mcap").write_bytes(data)
    log = RideLog.open(tmp_path / "ride.mcap")
    cycles = [message["cycle"] for _, message in log.messages(lf.TOPIC_CHECKPOINT)]
    assert cycles == list(range(0, log.counts[lf.TOPIC_SAMPLE], EVERY))  # cycle 0 and one a second
    done = _replay(tmp_path / "ride.mcap", "--check")
    assert done.returncode == 0, done.stdout + done.stderr

    def nudge(message):
        message["state"]["supervisor"]["battery_v"] += 1e-9  # the filtered battery voltage

    doctored = _doctored(tmp_path / "ride.mcap", tmp_path / "doctored.mcap", 2 * EVERY, nudge)
    done = _replay(doctored, "--check", "--json")
    assert done.returncode == 1, done.stderr
    result = json.loads(done.stdout)
    assert result["mismatches"] == 1 and result["mismatched_fields"] == {"checkpoint.state.supervisor.battery_v": 1}
    first = result["first_mismatch"]
    assert first["cycle"] == 2 * EVERY and first["logged"] == first["recomputed"] + 1e-9


def _first_chunk_lost(ride, case, tmp_path) -> Path:
    """The fixture's ride with its first chunk flipped in the middle or zeroed, recovered."""
    data, chunks, _, _ = ride
    broken, first = bytearray(data), chunks[0]
    if case == "flipped":
        middle = first.chunk_start_offset + first.chunk_length // 2
        broken[middle:middle + 20] = bytes(b ^ 0xFF for b in broken[middle:middle + 20])
    else:
        broken[first.chunk_start_offset:first.chunk_start_offset + first.chunk_length] = bytes(first.chunk_length)
    (tmp_path / "broken.mcap").write_bytes(bytes(broken))
    recover(tmp_path / "broken.mcap", tmp_path / "fixed.mcap")
    return tmp_path / "fixed.mcap"


@pytest.mark.parametrize("case", ["flipped", "zeroed"])
def test_a_recovered_log_whose_first_chunk_is_lost_checks_its_stretches_from_their_checkpoints(ride, case,
                                                                                               tmp_path):
    fixed = _first_chunk_lost(ride, case, tmp_path)
    done = _replay(fixed, "--check", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    stretches, gaps = result["stretches"], result["gaps"]
    # one chunk lost: one gap, from the start, and one stretch after it
    assert len(gaps) == len(stretches) == 1 and gaps[0]["before_sample_ns"] is None
    assert stretches[0]["first_cycle"] > 0 and stretches[0]["start_ns"] > gaps[0]["after_sample_ns"]
    # the ride is the stretch after the lost start, from its first checkpoint
    ride_stretch = stretches[0]
    first = -(-ride_stretch["first_cycle"] // EVERY) * EVERY
    assert ride_stretch["checkpoint"] == ride_stretch["from_cycle"] == ride_stretch["checked_from_cycle"] == first
    assert result["first_cycle"] == first and result["exact"] and result["mismatches"] == 0
    assert result["cycles"] == ride_stretch["cycles_checked"] == \
        ride_stretch["first_cycle"] + ride_stretch["cycles"] - first
    assert all(s["replayed"] and s["exact"] for s in stretches if s["checkpoint"] is not None)
    text = _replay(fixed, "--check").stdout
    assert f"{result['cycles']} cycles from cycle {first} (its checkpoint; the log's start is lost) compared" in text
    assert f"checked exactly from cycle {first} (checkpoint)" in text
    lines = text.splitlines()
    listing = lines.index(next(line for line in lines if line.startswith("recovered log: ")))
    # the gap at the start comes first, before the ride's stretch
    assert lines[listing + 1].startswith(f"  gap     the start-{gaps[0]['after_sample_ns'] / 1e9:.3f} s (bytes ")
    assert lines[listing + 2].startswith(f"  stretch {ride_stretch['start_ns'] / 1e9:.3f} s-")
    # a what-if replays the same stretch, and says from where
    whatif = _replay(fixed, "--set", "pitch.omega_n=6", "--json")
    assert whatif.returncode == 0, whatif.stderr
    w = json.loads(whatif.stdout)
    assert w["cycles"] == result["cycles"] and w["stretches"][0]["from_cycle"] == first
    assert all(m["cycle"] >= first for run in w["mode_changes"].values() for m in run)
    assert f"replayed from cycle {first} (checkpoint)" in _replay(fixed, "--set", "pitch.omega_n=6").stdout
    out = tmp_path / "whatif.mcap"
    assert _replay(fixed, "--set", "pitch.omega_n=6", "--out", out).returncode == 0
    with open(out, "rb") as f:
        sequences = [m.sequence for _, c, m in make_reader(f).iter_messages(topics=["/replayed" + lf.TOPIC_COMMAND])]
    assert sequences == list(range(first, first + result["cycles"]))  # the log's cycle numbers
    inspected = subprocess.run([sys.executable, "-m", "tools.cli", "inspect", out, "--json"], capture_output=True,
                               text=True, cwd=REPO)
    assert json.loads(inspected.stdout)["first_cycle"] == first


def test_a_ride_from_a_checkpoint_refuses_in_one_line_what_its_checkpoint_cannot_start(ride, tmp_path):
    fixed = _first_chunk_lost(ride, "zeroed", tmp_path)
    for args, words in ((("--filter", "lpf"), "whose state the changed configuration's pipeline does not hold: "
                                              "the checkpoint's fields of controller.estimator"),
                        (("--report", tmp_path / "report"), "--report: ride log ")):
        done = _replay(fixed, *args)
        assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and words in done.stderr
    assert not any((tmp_path / "report").iterdir())  # made writable beforehand (tools.paths), left empty


def test_a_recovered_log_whose_start_is_lost_and_that_holds_no_checkpoint_is_refused_in_one_line(ride, tmp_path):
    fixed = _first_chunk_lost(ride, "flipped", tmp_path)
    rewrite(fixed, tmp_path / "old.mcap", drop_topic=lf.TOPIC_CHECKPOINT)  # as a log recorded before checkpoints
    done = _replay(tmp_path / "old.mcap", "--check")
    assert done.returncode == 2 and "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert "leaves no readable stretch from cycle 0" in done.stderr
    assert "no later stretch holds a checkpoint (/htv/checkpoint; a log recorded before them has none)" in done.stderr


def test_a_later_stretch_missing_a_message_is_left_unchecked_with_the_reason_and_the_rest_still_checked(ride,
                                                                                                      tmp_path):
    fixed = _recovered(ride, "flipped", tmp_path)
    stretch = _restarted(json.loads(_replay(fixed, "--check", "--json").stdout))
    lost = stretch["checkpoint"] + 3
    rewrite(fixed, tmp_path / "lacking.mcap",
            message=lambda topic, seq, data: None if topic == lf.TOPIC_COMMAND and seq == lost else data)
    done = _replay(tmp_path / "lacking.mcap", "--check", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    s = _restarted(result)
    assert result["exact"] and not s["replayed"]
    assert s["why_not"].startswith(f"from its checkpoint at cycle {stretch['checkpoint']}: ride log ")
    assert f"lacks /htv/command messages of cycles {lost}–{lost}" in s["why_not"]
