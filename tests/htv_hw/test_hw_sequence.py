"""The one sequence rule (htv_hw.sequence): each step kind, the bounds, the wrap, and a tracker's counts."""

import pytest

from htv_hw.hal import LinkStats
from htv_hw.sequence import LATE_WINDOW, RESTART_THRESHOLD, SequenceTracker, Step, classify


@pytest.mark.parametrize("last, seq, step, missed", [
    (None, 1234, Step.NEXT, 0),
    (7, 8, Step.NEXT, 0),
    (65535, 0, Step.NEXT, 0),                                        # the wrap is the next number
    (65534, 1, Step.GAP, 2),                                         # a gap across the wrap
    (100, 100 + RESTART_THRESHOLD, Step.GAP, RESTART_THRESHOLD - 1),  # the longest gap
    (100, 101 + RESTART_THRESHOLD, Step.RESTART, 0),                 # one beyond: a restart
    (100, 100, Step.DUPLICATE, 0),
    (100, 99, Step.LATE, 0),                                         # a swapped pair's second
    (100, 100 - LATE_WINDOW, Step.LATE, 0),
    (100, 99 - LATE_WINDOW, Step.RESTART, 0),                        # further back: a restart
    (3, 65535, Step.LATE, 0),                                        # behind, across the wrap
    (5000, 0, Step.RESTART, 0),                                      # a reset microcontroller
])
def test_each_step_of_the_rule(last, seq, step, missed):
    c = classify(last, seq)
    assert (c.step, c.missed) == (step, missed)
    assert c.accepted == (step in (Step.NEXT, Step.GAP, Step.RESTART))


def test_tracker_drops_a_duplicate_and_a_late_number_and_counts_into_link_stats():
    stats = LinkStats()
    tracker = SequenceTracker(stats)
    seqs = [10, 11, 11, 13, 12, 14, 40000, 40001]
    accepted = [s for s in seqs if tracker.step(s).accepted]
    assert accepted == [10, 11, 13, 14, 40000, 40001]
    assert (stats.frames_lost, stats.duplicates, stats.late, stats.restarts) == (1, 1, 1, 1)
    assert tracker.last == 40001
