"""Stream anomalies ridden end to end on the in-process simulator: a duplicated sample, a
swapped pair, a restarted device counter and a 200 ms stall then burst.  None reads as
65 535 missed samples; the duplicate and the late sample never reach the pipeline; the
log records what was seen and replays bit for bit.

The anomalies are made by :class:`EditedHal`, a HAL that passes a real SimHal's samples on
with one edit of :mod:`stream_edits` (repeat, swap, renumber, hold): the real simulator and
the real ride loop under test, only the stream between them changed."""

from __future__ import annotations

from collections import deque

from htv_ctrl.config import ControllerConfig
from htv_hw.hal import Hal, PwmCommand, Sample, open_hal
from replay.offline import engine
from replay import format as lf
from replay.log.reader import RideLog, summarize
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop

from stream_edits import AT, duplicate, restart, stall, swap

RATE = 200.0


class EditedHal(Hal):
    """``inner``'s samples, each one's ``edit(sample)`` delivered instead (a list: none,
    one or several samples)."""

    def __init__(self, inner: Hal, edit) -> None:
        super().__init__(inner.rate_hz)
        self.inner, self.edit, self.stats = inner, edit, inner.stats
        self._queue: deque[Sample] = deque()

    def _read(self, timeout_s: float) -> Sample:
        while not self._queue:
            self._queue.extend(self.edit(self.inner.read(timeout_s)))
        return self._queue.popleft()

    def _write(self, cmd: PwmCommand) -> None:
        self.inner.write(cmd)

    def _set_armed(self, armed: bool) -> None:
        self.inner.arm() if armed else self.inner.disarm()

    def _close(self) -> None:
        self.inner.close()


def ride(tmp_path, edit, seconds=1.5):
    """Ride the edited stream, recorded; (summary, what the log's /htv/sample says per
    cycle, the log)."""
    config = ControllerConfig()
    pipeline = Pipeline(config)
    path = tmp_path / "ride.mcap"
    inner = open_hal("sim", rate_hz=RATE, paced=False, rider="85", scenario="stand", seed=1)
    with EditedHal(inner, edit) as hal, Recorder(path, {"config": config, "devices": pipeline.devices,
                                                        "scenario": {"backend": "sim"}},
                                                 background=False) as recorder:
        summary = RideLoop(hal, pipeline, recorder, read_timeout_s=1.0, stop_timeout_s=0.0).run(seconds)
    log = RideLog.open(path)
    return summary, [m for _, m in log.messages(lf.TOPIC_SAMPLE)], log


def loop_events(log):
    return [m["message"] for _, m in log.messages(lf.TOPIC_EVENTS) if m["name"] == "loop"]


def test_a_duplicated_sample_is_dropped_and_counted_not_65535_missed(tmp_path):
    summary, samples, log = ride(tmp_path, duplicate)
    seqs = [m["seq"] for m in samples]
    assert len(seqs) == len(set(seqs)) == summary["cycles"]          # the pipeline saw it once
    assert summary["samples_missed"] == 0 and max(m["samples_missed"] for m in samples) == 0
    assert summary["samples_duplicated"] == 1 and summary["samples_late"] == 0
    dropped = [m for m in samples if m["samples_dropped"]]
    assert [(m["seq"], m["samples_dropped"]) for m in dropped] == [(AT + 1, 1)]
    assert any(f"sample seq {AT} dropped: a duplicate of the last accepted one ({AT})" in e
               for e in loop_events(log))
    gaps = summarize(log)["gaps"]                                     # htv inspect: the same rule
    assert (gaps["missing_seq"], gaps["samples_dropped"], gaps["out_of_sequence"]) == (0, 1, 0)
    assert engine.check(log).exact


def test_a_swapped_pair_is_one_missed_then_one_late_sample_dropped(tmp_path):
    summary, samples, log = ride(tmp_path, swap())
    by_seq = {m["seq"]: m for m in samples}
    assert AT not in by_seq and by_seq[AT + 1]["samples_missed"] == 1   # AT came after AT+1: late
    assert by_seq[AT + 2]["samples_dropped"] == 1 and by_seq[AT + 2]["samples_missed"] == 0
    assert summary["samples_missed"] == 1 and summary["samples_late"] == 1
    assert max(m["samples_missed"] for m in samples) == 1
    assert engine.check(log).exact


def test_a_restarted_device_counter_is_a_restart_not_a_gap(tmp_path):
    summary, samples, log = ride(tmp_path, restart)
    seqs = [m["seq"] for m in samples]
    at = seqs.index(AT - 1)
    assert seqs[at:at + 3] == [AT - 1, 0, 1]
    assert max(m["samples_missed"] for m in samples) == 0 and summary["samples_missed"] == 0
    assert summary["sequence_restarts"] == 1
    # the device clock restarted too (0.5 s back): the lateness measurement starts again, not 100 periods late
    assert samples[at + 1]["late_periods"] == 0 and max(m["late_periods"] for m in samples) < 20
    assert any(f"sample sequence restarted: {AT - 1} -> 0" in e for e in loop_events(log))
    assert summarize(log)["gaps"]["sequence_restarts"] == 1 and summarize(log)["gaps"]["missing_seq"] == 0
    assert engine.check(log).exact


def test_a_stall_then_burst_reads_as_late_samples_then_live_again(tmp_path):
    summary, samples, log = ride(tmp_path, stall)
    late = [m["late_periods"] for m in samples]
    assert max(m["samples_missed"] for m in samples) == 0               # no sequence gap at all
    at = [m["seq"] for m in samples].index(AT)
    # 200 ms = 40 periods late (a busy host may make a sample or two a period late before)
    assert late[at] >= 38 and late[at] > max(late[:at]) + 30
    assert summary["max_late_periods"] == late[at]
    back = late.index(0, at)                                            # live again: the burst is caught up
    assert at + 30 < back < at + 60 and late[at + 20] < late[at] - 10   # less late sample after sample
    assert late[-1] == 0
    assert engine.check(log).exact
