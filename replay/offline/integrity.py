"""The integrity of a ride log's replay inputs: what ``htv replay --check`` finds wrong
with the logged samples themselves, beyond what a rerun recomputes.

A rerun compares what the pipeline makes of the logged inputs; it cannot see an input
that was edited to something the pipeline ignores (a timestamp; the counts of a sensor
already marked failed are caught by the measurements, :mod:`replay.offline.engine`).  So every
logged sample is also checked against what the ride loop can have logged:

- **checksum** — each /htv/sample message carries the CRC-32 of its fields as recorded
  (:func:`replay.format.sample_checksum`; logs before it have none): an edit or damage
  after recording no longer matches;
- **sequence** — by the rule of :mod:`htv_hw.sequence`: a sample that repeats the previous
  cycle's number or lies just behind it is one the ride loop drops, never logs as a
  cycle (the ``samples_missed`` it logged are compared with the rule's by the engine);
- **timestamp** — the microcontroller stamps each sample on its own clock at the sample
  rate, so consecutive samples are (1 + missed) periods T apart, to within
  :data:`TIMESTAMP_TOLERANCE` of T; never equal or backwards (except across a restarted
  counter, where the device's clock restarted too);
- **status** — only the defined :class:`~htv_hw.hal.Status` bits may be set (the wire
  refuses the reserved ones), and never ARMED with WATCHDOG_TRIPPED unless FALLBACK (a
  watchdog trip disarms, or hands the motors to the device's fallback: docs/protocol.md);
- **input** — ``late_periods`` ≥ 0 and ``stop_request`` a :class:`~htv_ctrl.supervisor.StopRequest`.

Each :class:`Finding` says what was found in one line.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from htv_ctrl.supervisor import StopRequest
from htv_hw.hal import Sample, Status
from htv_hw.sequence import RESTART_THRESHOLD, SEQ_MODULUS, SequenceTracker, Step
from htv_hw.transport.framing import STATUS_MASK

#: how far consecutive timestamps may be from (1 + missed) sample periods apart [fraction of T]
TIMESTAMP_TOLERANCE = 0.01
_ARMED_AND_TRIPPED = int(Status.ARMED | Status.WATCHDOG_TRIPPED)
_ARMED_TRIPPED_FALLBACK = _ARMED_AND_TRIPPED | int(Status.FALLBACK)
_STOP_REQUESTS = frozenset(int(r) for r in StopRequest)


class Finding(NamedTuple):
    """Something wrong with the logged inputs of ``cycle`` (sample time ``t_ns`` [ns]):
    ``kind`` (checksum, sequence, timestamp, status, input) and ``text``, one line."""

    cycle: int
    t_ns: int
    kind: str
    text: str

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return self._asdict()


def _all_plausible(samples: list[Sample], period_ns: int, late_periods: list[int], stop_requests: list[int],
                   intact: list[bool]) -> bool:
    """Whether a log passes every check at a glance, in numpy: every sample intact, every
    sequence step a NEXT or a GAP, its timestamp step the step's periods, every status
    and input plausible.  Only a log that does not is walked sample by sample."""
    if not all(intact):
        return False
    seq = np.fromiter((s.seq for s in samples), np.int64, len(samples))
    t = np.fromiter((s.t_ns for s in samples), np.int64, len(samples))
    status = np.fromiter((s.status for s in samples), np.int64, len(samples))
    d = np.diff(seq) % SEQ_MODULUS
    return bool(((d >= 1) & (d <= RESTART_THRESHOLD)).all()
                and (np.abs(np.diff(t) - d * period_ns) <= period_ns * TIMESTAMP_TOLERANCE).all()
                and not (status & ~STATUS_MASK).any()
                and not ((status & _ARMED_TRIPPED_FALLBACK) == _ARMED_AND_TRIPPED).any()
                and min(late_periods, default=0) >= 0 and set(stop_requests) <= _STOP_REQUESTS)


def findings(samples: list[Sample], period_ns: int, late_periods: list[int], stop_requests: list[int],
             intact: list[bool], first_cycle: int = 0) -> list[Finding]:
    """Every integrity finding of the logged ``samples`` (sample period ``period_ns``
    [ns]), the loop's logged inputs and whether each sample message matched its
    checksum (``intact``), in cycle order (module docstring); the samples are those of
    cycles ``first_cycle``, ``first_cycle + 1``, … (a stretch of a recovered log)."""
    if _all_plausible(samples, period_ns, late_periods, stop_requests, intact):
        return []
    found: list[Finding] = []
    sequence = SequenceTracker()
    tolerance = period_ns * TIMESTAMP_TOLERANCE
    previous_t = None
    for k, s in enumerate(samples):
        last = sequence.last
        c = sequence.step(s.seq)

        def add(kind: str, text: str) -> None:
            found.append(Finding(first_cycle + k, s.t_ns, kind, f"cycle {first_cycle + k}: {text}"))

        if not intact[k]:
            add("checksum", "the sample message does not match its checksum (crc): changed after it was recorded")
        if not c.accepted:
            how = "repeats" if c.step is Step.DUPLICATE else "is just behind"
            add("sequence", f"sample seq {s.seq} {how} the last accepted one ({last}): the ride loop drops "
                            "such a sample, it cannot have been a cycle")
        if previous_t is not None and c.step is not Step.RESTART:
            dt = s.t_ns - previous_t
            expected = (1 + c.missed) * period_ns
            if dt <= 0:
                add("timestamp", f"sample t_ns {s.t_ns} is not after the previous sample's ({previous_t})")
            elif abs(dt - expected) > tolerance:
                add("timestamp", f"sample t_ns {s.t_ns} is {dt} ns after the previous sample's, not the "
                                 f"{expected} ns of its sequence step ({1 + c.missed} period(s))")
        if s.status & ~STATUS_MASK:
            add("status", f"sample status {s.status:#04x} has reserved bits {s.status & ~STATUS_MASK:#04x} set")
        elif s.status & _ARMED_TRIPPED_FALLBACK == _ARMED_AND_TRIPPED:
            add("status", f"sample status {s.status:#04x} is ARMED and WATCHDOG_TRIPPED at once without FALLBACK "
                          "(a watchdog trip disarms or hands over to the fallback)")
        if late_periods[k] < 0:
            add("input", f"late_periods {late_periods[k]} is negative")
        if stop_requests[k] not in _STOP_REQUESTS:
            add("input", f"stop_request {stop_requests[k]} is not a StopRequest (0, 1, 2)")
        previous_t = s.t_ns
    return found
