"""The sequence rule: what a received uint16 sequence number says about the stream.

Every sample (and every serial frame type) carries a 16-bit counter that the sender
increments by one per message and lets wrap.  One rule, here, classifies a received
number ``seq`` against the last *accepted* one ``last``, by the forward distance
``d = (seq − last) mod 65536``:

=============================  =============  ===============================================
``d``                          :class:`Step`  meaning; what the receiver does
=============================  =============  ===============================================
1                              NEXT           the next message: accept
2 … RESTART_THRESHOLD          GAP            ``d − 1`` messages missed: accept, count them
0                              DUPLICATE      the same message again: drop, count
65536 − LATE_WINDOW … 65535    LATE           a message just behind the last one (a swapped
                                              pair, a late copy): drop, count
anything else                  RESTART        the sender's counter restarted (a reset
                                              microcontroller): accept, count, no loss
=============================  =============  ===============================================

The bound between "a gap of a few periods" and "not a gap at all" is
:data:`RESTART_THRESHOLD` = 1024 sequence numbers: 1.0 s at the fastest control rate
(1000 Hz), 5.1 s at 200 Hz.  A live link cannot lose that many samples in a row, because
the ride loop gives up on a stream that has been silent for its read timeout (0.5 s by
default, :class:`replay.vehicle.ride.RideLoop`) long before; so a longer forward jump can only be a
restarted counter.  :data:`LATE_WINDOW` = 8: a number up to 8 behind the last accepted one
is a reordered or repeated message (real links reorder by one or two); further back it is
a restart.  A counter that restarts within 8 of the number it had reached reads as late,
and its messages are dropped until it passes that number (at most 8 periods).

Users: the serial framing decoder (:mod:`htv_hw.transport.framing`) and the CAN sample
assembler (:mod:`htv_hw.transport.can_codec`) count with it into
:class:`~htv_hw.hal.LinkStats`; the ride loop (:mod:`replay.vehicle.ride`) drops what it says to
drop before the pipeline and passes the GAP count as ``samples_missed``; the replay engine
and ``htv inspect`` recompute those counts from a log with it.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

from htv_hw.hal import LinkStats

SEQ_MODULUS = 0x10000
#: forward steps beyond this are a restarted counter, not a loss [sequence numbers]
RESTART_THRESHOLD = 1024
#: a number at most this far behind the last accepted one is late (reordered or repeated) [sequence numbers]
LATE_WINDOW = 8


class Step(enum.IntEnum):
    """How a received sequence number relates to the last accepted one (module docstring)."""

    NEXT = 0
    GAP = 1
    DUPLICATE = 2
    LATE = 3
    RESTART = 4


#: the steps whose message is accepted (the others are dropped)
ACCEPTED = frozenset((Step.NEXT, Step.GAP, Step.RESTART))
_ACCEPTED = tuple(step in ACCEPTED for step in Step)  # indexed by step


class Classified(NamedTuple):
    """A received number's :class:`Step` and the messages ``missed`` before it (> 0 only
    for GAP) [1]."""

    step: Step
    missed: int

    @property
    def accepted(self) -> bool:
        """The message is taken (NEXT, GAP or RESTART); a DUPLICATE or LATE one is dropped."""
        return _ACCEPTED[self.step]


_NEXT = Classified(Step.NEXT, 0)
_DUPLICATE = Classified(Step.DUPLICATE, 0)
_LATE = Classified(Step.LATE, 0)
_RESTART = Classified(Step.RESTART, 0)


def classify(last: int | None, seq: int) -> Classified:
    """``seq`` against the last accepted number ``last`` (None before the first message,
    which is NEXT): the rule of the module docstring."""
    if last is None:
        return _NEXT
    d = (seq - last) % SEQ_MODULUS
    if d == 1:
        return _NEXT
    if d == 0:
        return _DUPLICATE
    if d <= RESTART_THRESHOLD:
        return Classified(Step.GAP, d - 1)
    if d >= SEQ_MODULUS - LATE_WINDOW:
        return _LATE
    return _RESTART


class SequenceTracker:
    """The rule applied to a stream: :meth:`step` classifies each received number against
    the last accepted one and remembers it when accepted, counting into ``stats`` (a
    :class:`~htv_hw.hal.LinkStats`, its own by default): ``frames_lost`` the GAP counts,
    ``duplicates``, ``late`` and ``restarts`` [1]."""

    __slots__ = ("last", "stats")

    def __init__(self, stats: LinkStats | None = None) -> None:
        self.last: int | None = None
        self.stats = stats if stats is not None else LinkStats()

    def step(self, seq: int) -> Classified:
        """Classify ``seq``; count it; accept it (it becomes ``last``) unless dropped."""
        c = classify(self.last, seq)
        step, stats = c.step, self.stats
        if step is Step.GAP:
            stats.frames_lost += c.missed
        elif step is Step.DUPLICATE:
            stats.duplicates += 1
        elif step is Step.LATE:
            stats.late += 1
        elif step is Step.RESTART:
            stats.restarts += 1
        if _ACCEPTED[step]:
            self.last = seq
        return c
