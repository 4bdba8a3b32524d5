"""Streaming dispersion-threshold fixation detection (I-DT), paper 001 sec. IV-D.

Paper 001 declares a fixation "when the standard deviation of gaze points, sigma_g, accumulated
during a time window of length Delta t, is less than a certain threshold sigma_0", with
sigma_0 = 10 px and Delta t = 200 ms, and cites the dispersion-based family of Salvucci &
Goldberg (2000, "Identifying fixations and saccades in eye-tracking protocols", ETRA).

Two dispersion measures, both in pixels of ``screen_px`` (normalised coordinates times the
screen size):

``"std"`` (paper 001)
    The standard deviation of the 2-D points about their centroid, sqrt(s_x^2 + s_y^2) with
    population variances: the RMS distance to the centroid. The paper gives one number for 2-D
    points and this is the usual 2-D "STD" precision measure (Holmqvist, Nystrom & Mulvey 2012,
    "Eye tracker data quality: what it is and how to measure it", ETRA). It is rotation
    invariant, unlike max(s_x, s_y).
``"range"`` (Salvucci & Goldberg; pymovements' ``idt``)
    (max x - min x) + (max y - min y).

The algorithm is Salvucci & Goldberg's: a window spanning ``window_ms`` slides one sample at
a time until its dispersion is at most the threshold; then it grows one sample at a time
while the dispersion stays at most the threshold. Events are emitted as they close, which is
one of:

* a sample that would take the dispersion over the threshold. That sample is not part of the
  fixation (its dispersion would exceed the threshold) and does not start the next window
  either: it is the first sample of the movement that ended the fixation. This keeps the
  segmentation of Salvucci's pseudocode ("remove window points from points") and of
  pymovements, which differs only in reporting that sample as the fixation's last;
* an invalid sample (a blink, tracking lost), with ``invalid="close"``; with ``"split"``
  only a run of them longer than ``max_invalid_ms`` (see below);
* a garbage sample (see ``samples.check_sample``);
* a time gap of more than two sample periods (dropped samples: nothing is known in between);
* ``flush()`` at the end of the stream.

Onsets: the moment a window first spans ``window_ms`` inside the threshold is when paper 001
"decides a fixation has occurred" and starts its detector. :meth:`StreamingIDT.take_onsets`
hands over each fixation at that moment (its samples so far), before it closes: gaze tasking
acts on onsets, so a long fixation selects as fast as a short one.

Invalid samples (blinks) have two treatments:

``"split"`` (the default; pymovements' ``idt`` with ``include_nan=False``)
    An invalid sample stays in the window as a placeholder: it counts towards the window's
    span (pymovements counts samples, NaN or not) but not towards its dispersion (pymovements
    takes nanmax/nanmin), so a blink neither breaks a fixation nor starts one. When the
    fixation closes, it is emitted as its valid pieces between invalid runs, each at least
    ``window_ms`` long in samples (a piece is contiguous: "spanning" as for the window);
    shorter pieces are dropped. Streaming adds one rule pymovements does not have: a run of
    invalid samples spanning more than ``max_invalid_ms`` (default 400 ms, the longest
    ordinary blink) closes the fixation in progress, as a time gap does, so that a lost
    eye cannot hold a fixation open for ever; the window then restarts on the samples that
    follow, placeholders included, as pymovements' does after a fixation.
``"close"``
    An invalid sample closes the fixation (as the end of the stream does) and is not part of
    any window: the fixation before a blink and the one after it are separate events.

The sample period is given (``sample_period_ms``) or estimated as the median of the recent
sample intervals (gaps left out). "Spanning window_ms" means the samples cover it when each
stands for one period: ``count * period >= window_ms`` to half a period, so 200 ms at 90 Hz
is 18 samples, pymovements' ``minimum_duration`` in samples.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from services.gaze_tracker.samples import RawSample, sample_problem

Dispersion = Literal["std", "range"]
DISPERSIONS = ("std", "range")
InvalidTreatment = Literal["split", "close"]
INVALID_TREATMENTS = ("split", "close")
INTERVALS_FOR_PERIOD = 31  # recent intervals whose median is the sample period
MAX_GAP_PERIODS = 2.0


@dataclass
class FixationEvent:
    start_ns: int  # first sample's stamp
    end_ns: int  # last sample's stamp
    u: float  # centroid, normalised
    v: float
    dispersion_px: float
    samples: int

    @property
    def duration_ms(self) -> float:
        return (self.end_ns - self.start_ns) / 1e6


def std_dispersion(xs, ys) -> float:
    """RMS distance of the points to their centroid (population std in 2-D), as ``"std"``."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    return math.sqrt(sum((x - mx) ** 2 for x in xs) / n + sum((y - my) ** 2 for y in ys) / n)


def range_dispersion(xs, ys) -> float:
    """(max x - min x) + (max y - min y), as ``"range"``."""
    return (max(xs) - min(xs)) + (max(ys) - min(ys))


Entry = tuple[int, float, float, float, float] | tuple[int, None, None, None, None]  # t, x, y, u, v


class _Window:
    """The current window's samples in pixels, with running sums and extremes so that testing
    one more sample costs O(1) however long the fixation has grown. Invalid samples are held
    as placeholders (``t, None, None, None, None``): they count for the span, not the statistics."""

    def __init__(self, measure: Dispersion) -> None:
        self.measure = measure
        self.samples: deque[Entry] = deque()
        self.clear()

    def clear(self) -> None:
        self.samples.clear()
        # Sums of offsets from the first sample's position: no cancellation in the variance.
        self.x0 = self.y0 = 0.0
        self.n = 0  # valid samples
        self.sx = self.sy = self.sxx = self.syy = 0.0
        self.su = self.sv = 0.0
        self.xmin = self.ymin = math.inf
        self.xmax = self.ymax = -math.inf

    def add(self, t_ns: int, x: float | None, y: float | None, u: float | None, v: float | None) -> None:
        self.samples.append((t_ns, x, y, u, v))
        if x is None or y is None or u is None or v is None:
            return
        if not self.n:
            self.x0, self.y0 = x, y
        dx, dy = x - self.x0, y - self.y0
        self.n += 1
        self.sx += dx
        self.sy += dy
        self.sxx += dx * dx
        self.syy += dy * dy
        self.su += u
        self.sv += v
        self.xmin, self.xmax = min(self.xmin, x), max(self.xmax, x)
        self.ymin, self.ymax = min(self.ymin, y), max(self.ymax, y)

    def add_invalid(self, t_ns: int) -> None:
        self.add(t_ns, None, None, None, None)

    def drop_first(self) -> None:
        rest = list(self.samples)[1:]
        self.clear()
        for item in rest:
            self.add(*item)

    def dispersion_with(self, x: float | None = None, y: float | None = None) -> float:
        """The window's dispersion, or what it would be with (x, y) added; infinite without a
        valid sample (pymovements' all-NaN window is no fixation)."""
        n, sx, sy, sxx, syy = self.n, self.sx, self.sy, self.sxx, self.syy
        xmin, xmax, ymin, ymax = self.xmin, self.xmax, self.ymin, self.ymax
        if x is not None and y is not None:
            if not n:
                return 0.0
            dx, dy = x - self.x0, y - self.y0
            n, sx, sy, sxx, syy = n + 1, sx + dx, sy + dy, sxx + dx * dx, syy + dy * dy
            xmin, xmax, ymin, ymax = min(xmin, x), max(xmax, x), min(ymin, y), max(ymax, y)
        if not n:
            return math.inf
        if self.measure == "range":
            return (xmax - xmin) + (ymax - ymin)
        var = (sxx / n - (sx / n) ** 2) + (syy / n - (sy / n) ** 2)
        return math.sqrt(max(var, 0.0))

    def spans(self, window_ns: float, period_ns: float | None) -> bool:
        if not self.samples:
            return False
        return _spans(self.samples[-1][0] - self.samples[0][0], window_ns, period_ns)

    def has_invalid(self) -> bool:
        return self.n < len(self.samples)

    def event(self) -> FixationEvent:
        return FixationEvent(start_ns=self.samples[0][0], end_ns=self.samples[-1][0],
                             u=self.su / self.n, v=self.sv / self.n,
                             dispersion_px=self.dispersion_with(), samples=self.n)

    def valid_pieces(self) -> list[list[Entry]]:
        """The runs of valid samples between the placeholders, in order."""
        pieces: list[list[Entry]] = [[]]
        for entry in self.samples:
            if entry[1] is None:
                if pieces[-1]:
                    pieces.append([])
            else:
                pieces[-1].append(entry)
        return [piece for piece in pieces if piece]


def _spans(extent_ns: float, window_ns: float, period_ns: float | None) -> bool:
    """Whether samples from first to last ``extent_ns`` apart cover ``window_ns`` when each
    stands for one period (see the module doc)."""
    if period_ns is None:
        return extent_ns >= window_ns
    return extent_ns + period_ns >= window_ns - period_ns / 2


class StreamingIDT:
    """I-DT on a stream of samples: ``push`` returns the fixations that closed with it."""

    def __init__(self, max_dispersion_px: float = 10.0, window_ms: float = 200.0,
                 screen_px: tuple[int, int] = (1920, 1080), dispersion: Dispersion = "std",
                 sample_period_ms: float | None = None, invalid: InvalidTreatment = "split",
                 max_invalid_ms: float = 400.0) -> None:
        if dispersion not in DISPERSIONS:
            raise ValueError(f"dispersion must be one of {DISPERSIONS}, not {dispersion!r}")
        if invalid not in INVALID_TREATMENTS:
            raise ValueError(f"invalid must be one of {INVALID_TREATMENTS}, not {invalid!r}")
        if max_dispersion_px <= 0 or window_ms <= 0 or max_invalid_ms <= 0:
            raise ValueError("max_dispersion_px, window_ms and max_invalid_ms must be positive")
        if len(screen_px) != 2 or min(screen_px) <= 0:
            raise ValueError(f"screen_px must be (width, height) in pixels, not {screen_px!r}")
        self.max_dispersion_px = float(max_dispersion_px)
        self.window_ns = window_ms * 1e6
        self.invalid = invalid
        self.max_invalid_ns = max_invalid_ms * 1e6
        self.width, self.height = float(screen_px[0]), float(screen_px[1])
        self.fixed_period_ns = None if sample_period_ms is None else sample_period_ms * 1e6
        self._intervals: deque[int] = deque(maxlen=INTERVALS_FOR_PERIOD)
        self._window = _Window(dispersion)
        self._in_fixation = False
        self._last_t_ns: int | None = None
        self._invalid_since_ns: int | None = None  # the current run of invalid samples' first stamp
        self.garbage = 0  # samples check_sample refused
        self.last_problem = ""
        self._onsets: list[FixationEvent] = []

    def period_ns(self) -> float | None:
        if self.fixed_period_ns is not None:
            return self.fixed_period_ns
        if not self._intervals:
            return None
        ordered = sorted(self._intervals)
        return float(ordered[len(ordered) // 2])

    def push(self, sample: RawSample) -> list[FixationEvent]:
        problem = sample_problem(sample, self._last_t_ns)
        if problem:
            self.garbage += 1
            self.last_problem = problem
            return self._close()
        events: list[FixationEvent] = []
        if self._last_t_ns is not None:
            events += self._note_interval(sample.t_ns - self._last_t_ns)
        self._last_t_ns = sample.t_ns
        if not sample.valid:
            return events + self._push_invalid(sample.t_ns)
        self._invalid_since_ns = None
        x, y = sample.u * self.width, sample.v * self.height
        window = self._window
        if self._in_fixation:
            if window.dispersion_with(x, y) <= self.max_dispersion_px:
                window.add(sample.t_ns, x, y, sample.u, sample.v)
            else:
                events += self._close()  # the breaking sample is dropped: see the module doc
            return events
        window.add(sample.t_ns, x, y, sample.u, sample.v)
        self._slide()
        return events

    def _push_invalid(self, t_ns: int) -> list[FixationEvent]:
        if self.invalid == "close":
            return self._close()
        if self._invalid_since_ns is None:
            self._invalid_since_ns = t_ns
        events: list[FixationEvent] = []
        if self._in_fixation and self._longer_than(t_ns - self._invalid_since_ns, self.max_invalid_ns):
            events = self._close()  # a long loss: the window restarts on this placeholder
        self._window.add_invalid(t_ns)
        if not self._in_fixation:
            self._slide()
        return events

    def _longer_than(self, extent_ns: float, limit_ns: float) -> bool:
        """Whether samples ``extent_ns`` apart from first to last, each standing for one period,
        cover more than ``limit_ns`` (by over half a period: 37 samples at 90 Hz exceed 400 ms, 36 do not)."""
        period = self.period_ns()
        if period is None:
            return extent_ns > limit_ns
        return extent_ns + period > limit_ns + period / 2

    def _slide(self) -> None:
        """Outside a fixation: drop the window's first samples while it spans the window but is
        too dispersed (or all placeholders); a fixation starts when it spans and is not."""
        window, period = self._window, self.period_ns()
        while window.spans(self.window_ns, period) and window.dispersion_with() > self.max_dispersion_px:
            window.drop_first()
        self._in_fixation = window.spans(self.window_ns, period)
        if self._in_fixation and window.n:
            self._onsets.append(window.event())

    def take_onsets(self) -> list[FixationEvent]:
        """The fixations detected since the last call, each as it stood at its onset."""
        out, self._onsets = self._onsets, []
        return out

    def _note_interval(self, interval_ns: int) -> list[FixationEvent]:
        period = self.period_ns()
        if period is not None and interval_ns > MAX_GAP_PERIODS * period:
            return self._close()  # a gap: what happened in between is unknown
        self._intervals.append(interval_ns)
        return []

    def _close(self) -> list[FixationEvent]:
        events = self._fixation_events() if self._in_fixation else []
        self._window.clear()
        self._in_fixation = False
        return events

    def _fixation_events(self) -> list[FixationEvent]:
        """The closing fixation: whole, or (with placeholders in it) its valid pieces that span
        the window on their own."""
        window = self._window
        if not window.has_invalid():
            return [window.event()]
        period, events = self.period_ns(), []
        for piece in window.valid_pieces():
            if _spans(piece[-1][0] - piece[0][0], self.window_ns, period):
                part = _Window(window.measure)
                for entry in piece:
                    part.add(*entry)
                events.append(part.event())
        return events

    def flush(self) -> list[FixationEvent]:
        """The end of the stream: the fixation in progress, if any."""
        return self._close()
