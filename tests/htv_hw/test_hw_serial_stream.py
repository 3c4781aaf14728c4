"""Stream anomalies over a real pseudo-terminal: the microcontroller emulator (in a thread,
paced to the wall clock) serves the simulated vehicle through a pty, with one edit of
:mod:`stream_edits` made to the frames it sends (a duplicated frame, a swapped pair, a
restarted counter, a 200 ms stall then burst); the host rides it with SerialHal and the
ride loop, recorded.  None reads as 65 535 missed samples; the link's counters and the ride
loop apply the same sequence rule; the log replays bit for bit."""

from __future__ import annotations

import threading

import pytest

from htv_ctrl.config import ControllerConfig
from htv_hw.emulator import DeviceLink, McuEmulator
from htv_hw.sim.vehicle import SimVehicle
from htv_hw.transport.pty import PtyDeviceLink, open_pty
from htv_hw.transport.serial_hal import SerialHal
from replay.offline import engine
from replay import format as lf
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop

from stream_edits import AT, duplicate, restart, stall, swap

RATE = 200.0


class EditingLink(DeviceLink):
    """A pty device link that sends each sample's ``edit`` instead of the sample."""

    def __init__(self, inner: PtyDeviceLink, edit) -> None:
        self.inner, self.edit = inner, edit

    def send_sample(self, sample) -> None:
        for s in self.edit(sample):
            self.inner.send_sample(s)

    def send_corrupted(self, sample) -> None:
        self.inner.send_corrupted(sample)

    def poll(self):
        return self.inner.poll()

    def close(self) -> None:
        self.inner.close()


def ride_over_pty(tmp_path, edit, seconds=1.5):
    """(summary, the logged /htv/sample messages, the log, the host link's LinkStats)."""
    master, slave = open_pty()
    link = EditingLink(PtyDeviceLink(master), edit)
    emulator = McuEmulator(SimVehicle(scenario="stand", stand_until_armed=True), link, watchdog_s=0.3)
    config = ControllerConfig()
    pipeline = Pipeline(config)
    path = tmp_path / "pty.mcap"
    try:
        with SerialHal(slave, rate_hz=RATE) as hal:
            thread = threading.Thread(target=emulator.serve, daemon=True)
            thread.start()
            with Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": {"backend": "pty"}},
                          background=False) as recorder:
                summary = RideLoop(hal, pipeline, recorder, read_timeout_s=1.0, stop_timeout_s=0.0).run(seconds)
            emulator.stop()
            thread.join(5)
    finally:
        link.close()
    log = RideLog.open(path)
    return summary, [m for _, m in log.messages(lf.TOPIC_SAMPLE)], log, hal.stats


@pytest.mark.parametrize("edit,duplicates,late,missed", [(duplicate, 1, 0, 0), (swap(), 0, 1, 1)])
def test_a_duplicated_frame_or_a_swapped_pair_is_dropped_not_65535_missed(tmp_path, edit, duplicates, late, missed):
    summary, samples, log, link = ride_over_pty(tmp_path, edit)
    assert summary["faults"] == [] and summary["stop"] == "cut"
    assert (summary["samples_duplicated"], summary["samples_late"], summary["samples_missed"]) == \
        (duplicates, late, missed)
    assert (link.duplicates, link.late, link.frames_lost) == (duplicates, late, missed)  # the same rule
    seqs = [m["seq"] for m in samples]
    assert seqs == sorted(set(seqs)) and max(m["samples_missed"] for m in samples) == missed
    assert sum(m["samples_dropped"] for m in samples) == duplicates + late
    assert engine.check(log).exact


def test_a_restarted_device_counter_over_the_pty_is_a_restart(tmp_path):
    summary, samples, log, link = ride_over_pty(tmp_path, restart)
    assert summary["faults"] == [] and summary["samples_missed"] == 0
    assert summary["sequence_restarts"] == link.restarts == 1 and link.frames_lost == 0
    assert max(m["samples_missed"] for m in samples) == 0
    assert engine.check(log).exact


def test_a_stall_then_burst_over_the_pty_is_late_then_live_again(tmp_path):
    summary, samples, log, link = ride_over_pty(tmp_path, stall, seconds=2.0)
    assert summary["faults"] == [] and summary["samples_missed"] == 0 and link.frames_lost == 0
    late = [m["late_periods"] for m in samples]
    at = [m["seq"] for m in samples].index(AT)
    assert late[at] >= 35 and late[at] > max(late[:at]) + 30   # 200 ms = 40 periods late
    assert late.index(0, at) < at + 60 and late[-1] <= 1       # caught up: live again
    assert engine.check(log).exact
