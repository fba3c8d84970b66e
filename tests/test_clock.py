"""The setpoint deadline meter on streams whose misses and gaps are counted by hand."""

from __future__ import annotations

import pytest

from swarm_companion.clock import DeadlineMeter, missed_deadlines

P = 1.0 / 64.0  # a period exactly representable in binary: the hand counts are exact


@pytest.mark.parametrize(
    ("gap_periods", "misses"),
    [(0.0, 0), (1.0, 0), (1.5, 0), (1.5 + 1 / 64, 1), (2.5, 1), (2.75, 2), (10.0, 9)],
)
def test_missed_deadlines_allows_half_a_period_then_one_per_period(
    gap_periods: float, misses: int
) -> None:
    assert missed_deadlines(gap_periods * P, P) == misses


def test_missed_deadlines_names_bad_arguments() -> None:
    with pytest.raises(ValueError, match="period_s"):
        missed_deadlines(1.0, 0.0)
    with pytest.raises(ValueError, match="gap_s"):
        missed_deadlines(float("nan"), P)


def test_a_perfect_stream_misses_nothing() -> None:
    m = DeadlineMeter(P)
    m.due(0.0)
    for k in range(1, 129):
        m.sent(k * P)
    m.not_due(128 * P)
    assert (m.misses, m.gap_max_s, m.sent_count) == (0, P, 128)


def test_an_outage_while_due_counts_every_deadline_and_the_gap() -> None:
    m = DeadlineMeter(P)
    m.due(0.0)
    m.sent(P)
    m.sent(2 * P)
    # the frontal UAV goes silent: no setpoint for 32 periods (0.5 s), then the stream resumes
    m.sent(34 * P)
    assert m.misses == 31  # ceil(32 - 1.5) = 31
    assert m.gap_max_s == 32 * P
    # and an outage that lasts to the end of the run counts when it ends: 10 periods, 9 misses
    m.not_due(44 * P)
    assert m.misses == 31 + 9
    assert not m.is_due


def test_nothing_is_missed_while_no_setpoint_is_due() -> None:
    m = DeadlineMeter(P)
    m.sent(0.0)  # (a leader's stray setpoint: not due)
    m.not_due(100 * P)
    m.due(200 * P)  # engaged: from here on the deadlines count
    m.sent(201 * P)
    assert (m.misses, m.gap_max_s) == (0, P)
    # a follower engaged but silent from the start misses from the moment it was due
    m2 = DeadlineMeter(P)
    m2.due(0.0)
    m2.not_due(4 * P)
    assert (m2.misses, m2.gap_max_s, m2.sent_count) == (3, 4 * P, 0)
