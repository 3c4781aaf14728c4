"""Edits of a sample stream for the stream-anomaly tests: each takes the next real sample
and returns what is delivered in its place (none, one or several samples)."""

import time

PERIOD_NS = 5_000_000  # at 200 Hz
AT = 100  # the edit is made at the sample numbered 100 (0.5 s into the stream)


def duplicate(s):
    return [s, s] if s.seq == AT else [s]


def swap():
    held = []

    def edit(s):
        if s.seq == AT:
            held.append(s)
            return []
        if s.seq == AT + 1:
            return [s, held.pop()]
        return [s]
    return edit


def restart(s):
    """From sample AT on, a reset microcontroller: sequence and clock start again at 0."""
    return [s._replace(seq=s.seq - AT, t_ns=s.t_ns - AT * PERIOD_NS) if s.seq >= AT else s]


def stall(s):
    """200 ms without a sample before sample AT, then the stream goes on (the simulator
    runs faster than real time, so what follows arrives as a burst)."""
    if s.seq == AT:
        time.sleep(0.2)
    return [s]
