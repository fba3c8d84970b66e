"""The autopilot's clock seen from the companion, and the rate of a message stream.

The daemon's loop runs on the autopilot's clock, so it keeps its rate at any simulator
speed-up, and staleness and loss are judged on it. `ClockEstimator` maps this computer's
monotonic time to autopilot time from the ``time_boot_ms`` stamps of the streamed messages: a
least-squares line (autopilot seconds against local seconds) over the last
`ClockEstimator.window_s` of samples, refitted every `ClockEstimator.RATE_REFIT_S`, gives the
rate (simulated seconds per wall second, 1.0 on real hardware), and the line is anchored on the
upper envelope of the samples of the last `ClockEstimator.envelope_s` (0.1 s), because a stamp
can only be older than the moment its message arrives. The anchor is kept that short so that a
simulator that falls behind its nominal speed-up (a loaded machine) is followed within a tenth
of a second instead of being extrapolated from its fastest moment.

TIMESYNC (which sim-autopilot, ArduPilot and PX4 answer) was the alternative. The stamps were
chosen because they cost no extra traffic, give some 150 samples per second instead of one
round trip per request, also work on one-way radio links and through routers that do not
forward TIMESYNC, and the one-way delay they leave as a bias is small (a fraction of a
millisecond on loopback, under 1 ms for one message at 921600 baud). The test suite uses
TIMESYNC as the independent reference.

Both classes are pure: the caller passes every time in.
"""

from __future__ import annotations

import math
from collections import deque


class ClockEstimator:
    """Autopilot time as a function of local monotonic time, from (local, autopilot) samples.

    Pure: the caller passes both times in. Samples are kept over the last `window_s` local
    seconds, at most one per `window_s / max_samples` (the freshest of each slot). The rate
    (autopilot seconds per local second) is the least-squares slope once the samples span
    `min_span_s`, 1.0 before (after a restart: the rate before it), refitted every
    `RATE_REFIT_S` (at once until measured); the line is then lifted onto the upper envelope
    of the samples of the last `envelope_s` local seconds, because a time stamp can only be
    older than the moment its message arrived.

    A sample more than `reset_jump_s` autopilot seconds ahead of the line (a resumed or
    restarted simulator), or older than the previous sample by as much (an autopilot reboot),
    starts the estimate again from that sample at once. Samples that lag the line by more than
    `reset_jump_s` but still move forward are what a reader held up for a moment reads late
    (at a speed-up of 10, 100 ms of wall time is 1 s of autopilot time), or a paused autopilot:
    they are left out, and they restart the estimate only when the lag lasts `reset_confirm_s`
    local seconds. After a restart the rate measured before it stands until it is measured
    again.
    """

    REFIT_S = 0.05  # local seconds between refits of the line's offset (the envelope)
    RATE_REFIT_S = 0.5  # local seconds between least-squares refits of its slope

    def __init__(
        self,
        window_s: float = 2.0,
        max_samples: int = 200,
        min_span_s: float = 0.2,
        reset_jump_s: float = 1.0,
        envelope_s: float = 0.1,
        reset_confirm_s: float = 0.05,
    ) -> None:
        if not (
            window_s > 0
            and max_samples >= 2
            and min_span_s > 0
            and reset_jump_s > 0
            and reset_confirm_s >= 0
        ) or not (0 < envelope_s <= window_s):
            raise ValueError(
                "ClockEstimator: window, span, jump must be > 0, confirm >= 0,"
                " max_samples >= 2, 0 < envelope_s <= window_s"
            )
        self.reset_confirm_s = reset_confirm_s
        self.window_s = window_s
        self.envelope_s = envelope_s
        self.min_span_s = min_span_s
        self.reset_jump_s = reset_jump_s
        self._slot_s = window_s / max_samples
        self._samples: deque[tuple[float, float]] = deque(maxlen=max_samples + 1)
        self._fit: tuple[float, float, float] | None = None  # (local_ref, autopilot_ref, rate)
        self._rate_hint = 1.0  # the last fitted rate: cheap prediction between fits
        self._rate_prior = 1.0  # the rate until one is measured (the last one, after a restart)
        self._lag_since: float | None = None  # local time the samples began to lag the line
        self._last_slot = -1  # index of the newest sample's slot of local time
        self._rate_fit_s: float | None = None  # local time of the last slope fit
        self._rate_measured = False  # that fit had the samples span min_span_s
        self._last_added: tuple[float, float] | None = None  # the pair `add` was last given
        self.resets = 0

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def span_s(self) -> float:
        """Local seconds between the oldest and the newest sample."""
        if len(self._samples) < 2:
            return 0.0
        return self._samples[-1][0] - self._samples[0][0]

    @property
    def locked(self) -> bool:
        """True once the samples span `min_span_s`, so the rate is measured, not assumed."""
        return self.span_s >= self.min_span_s

    def add(self, local_s: float, autopilot_s: float) -> bool:
        """Fold in one sample; True if it restarted the estimate (a jump in autopilot time)."""
        pair = (local_s, autopilot_s)
        if pair == self._last_added:  # the frames of one datagram share both times: a no-op
            return False
        self._last_added = pair
        if not (math.isfinite(local_s) and math.isfinite(autopilot_s)):
            return False
        reset = False
        s = self._samples
        if s:
            last_l, last_a = s[-1]
            ahead = autopilot_s - (last_a + self._rate_hint * (local_s - last_l))
            if ahead > self.reset_jump_s or autopilot_s < last_a - self.reset_jump_s:
                reset = True  # no delay explains a leap ahead, or time going back
            elif ahead < -self.reset_jump_s:  # late, or the autopilot paused: wait and see
                if self._lag_since is None:
                    self._lag_since = local_s
                if local_s - self._lag_since < self.reset_confirm_s:
                    return False
                reset = True
            self._lag_since = None
            if reset:
                if self._rate_measured:
                    self._rate_prior = self._rate_hint
                s.clear()
                self._rate_hint = self._rate_prior
                self._rate_fit_s = None
                self._rate_measured = False
                self.resets += 1
        slot = math.floor(local_s / self._slot_s)
        if s and slot == self._last_slot:
            last_l, last_a = s[-1]
            if autopilot_s - last_a > self._rate_hint * (local_s - last_l):
                s[-1] = (local_s, autopilot_s)  # fresher than the slot's sample: keep this one
                if self._fit is None or local_s - self._fit[0] >= self.REFIT_S:
                    self._fit = None
            return reset
        s.append((local_s, autopilot_s))
        self._last_slot = slot
        while len(s) > 2 and local_s - s[0][0] > self.window_s:
            s.popleft()
        # refit at most every REFIT_S of local time (the line moves slowly; between refits it
        # extrapolates), or at once when the clock restarted
        if reset or self._fit is None or local_s - self._fit[0] >= self.REFIT_S:
            self._fit = None
        return reset

    def _solve(self) -> tuple[float, float, float]:
        if self._fit is not None:
            return self._fit
        s = self._samples
        l_ref = s[-1][0]
        rate = self._rate_hint
        if (
            self._rate_fit_s is None
            or not self._rate_measured
            or l_ref - self._rate_fit_s >= self.RATE_REFIT_S
        ):
            # least-squares slope over the window, in plain floats (a few hundred samples,
            # a few times a second: cheaper than building arrays on every refit)
            rate = self._rate_prior
            n = len(s)
            self._rate_measured = n >= 2 and l_ref - s[0][0] >= self.min_span_s
            if self._rate_measured:
                a0 = s[0][1]
                mean_l = sum(p[0] for p in s) / n
                mean_a = sum(p[1] - a0 for p in s) / n
                var = cov = 0.0
                for loc, ap in s:
                    dx = loc - mean_l
                    var += dx * dx
                    cov += dx * (ap - a0 - mean_a)
                if var > 0.0:
                    slope = cov / var
                    if math.isfinite(slope) and slope > 0.0:
                        rate = slope
            self._rate_fit_s = l_ref
        # the line through the upper envelope of the recent samples
        cut = l_ref - self.envelope_s
        a_ref = -math.inf
        for loc, ap in reversed(s):
            if loc < cut:
                break
            a_ref = max(a_ref, ap - rate * (loc - l_ref))
        self._fit = (l_ref, a_ref, rate)
        self._rate_hint = rate
        return self._fit

    @property
    def rate(self) -> float:
        """Autopilot seconds per local second (until locked: 1.0, or the rate before a restart)."""
        return self._rate_prior if not self._samples else self._solve()[2]

    def estimate(self, local_s: float) -> float:
        """Autopilot time at local time `local_s`, s; NaN before the first sample."""
        if not self._samples:
            return math.nan
        l_ref, a_ref, rate = self._solve()
        return a_ref + rate * (local_s - l_ref)


class RateMeter:
    """The rate of one message stream in autopilot Hz, over its last `n` time stamps."""

    def __init__(self, n: int = 64) -> None:
        self._stamps: deque[float] = deque(maxlen=n)

    def add(self, autopilot_s: float) -> None:
        if self._stamps and autopilot_s < self._stamps[-1]:
            self._stamps.clear()  # autopilot time went back: start again
        self._stamps.append(autopilot_s)

    def rate_hz(self) -> float:
        """Messages per autopilot second; NaN with fewer than two stamps or no time between."""
        if len(self._stamps) < 2:
            return math.nan
        span = self._stamps[-1] - self._stamps[0]
        return (len(self._stamps) - 1) / span if span > 0 else math.nan


MISS_TOLERANCE = 1e-9
"""Of a period: a gap of exactly k + 1.5 periods misses k (`missed_deadlines`)."""


def missed_deadlines(gap_s: float, period_s: float) -> int:
    """Setpoint deadlines missed in a gap of ``gap_s`` between two setpoints due every ``period_s``.

    A setpoint is due every period, with half a period of slack: a gap of up to 1.5 periods
    misses none, each period beyond that one more: ``max(0, ceil(gap / period - 1.5))``
    (to 1e-9 of a period, so a gap of exactly k + 1.5 periods misses k). The companion counts
    its own stream with it and the run report the stream its autopilot received.
    """
    if not (period_s > 0.0 and math.isfinite(period_s)):
        raise ValueError(f"period_s must be a positive number, got {period_s!r}")
    if not math.isfinite(gap_s):
        raise ValueError(f"gap_s must be finite, got {gap_s!r}")
    return max(0, math.ceil(gap_s / period_s - 1.5 - MISS_TOLERANCE))


class DeadlineMeter:
    """The setpoint stream as its sender sees it: deadlines missed and the longest gap.

    Times are the caller's (the daemon uses the autopilot's clock, seconds). `due(t)` says
    setpoints are expected from ``t`` on (an engaged follower); `sent(t)` records one;
    `not_due(t)` ends the expectation (a leader, a hold, the end of the run), closing the gap
    that is still open. A gap is measured from the last setpoint, or from the moment setpoints
    became due, so a follower that stops sending because its frontal UAV went silent misses
    every deadline of the outage (`missed_deadlines`).
    """

    def __init__(self, period_s: float) -> None:
        missed_deadlines(0.0, period_s)  # checks the period
        self.period_s = period_s
        self.misses = 0
        self.gap_max_s = 0.0
        self.sent_count = 0
        self._since: float | None = None  # last setpoint, or when they became due; None: not due

    @property
    def is_due(self) -> bool:
        return self._since is not None

    def due(self, t_s: float) -> None:
        if self._since is None:
            self._since = t_s

    def sent(self, t_s: float) -> None:
        self.sent_count += 1
        if self._since is not None:
            self._close(t_s)
            self._since = t_s

    def not_due(self, t_s: float) -> None:
        if self._since is not None:
            self._close(t_s)
        self._since = None

    def _close(self, t_s: float) -> None:
        assert self._since is not None
        gap = max(0.0, t_s - self._since)
        self.gap_max_s = max(self.gap_max_s, gap)
        self.misses += missed_deadlines(gap, self.period_s)
