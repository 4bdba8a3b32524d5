"""Streaming I-DT against ground truth and against pymovements 0.28's ``idt``.

With ``invalid="split"`` (the default) blinks are treated as pymovements treats NaN with
``include_nan=False``: onsets identical on sequences with blinks, the simulated operator's
included. With ``invalid="close"`` a blink ends the fixation.

pymovements implements Salvucci & Goldberg's pseudocode literally: the sample whose addition
takes the dispersion over the threshold is reported as the fixation's last sample (its
``offset``), so its offsets are ONE SAMPLE LATE wherever a fixation ends on a movement; where
it ends on the data's end or on missing data (NaN), offsets agree (and also where its window
bridged a blink: its NaN-splitting path leaves the breaking sample out). Onsets are identical: both
drop the breaking sample from the next window.
"""

import math
import warnings

import numpy as np
import pytest

from services.gaze_tracker.idt import StreamingIDT, range_dispersion, std_dispersion
from services.gaze_tracker.samples import RawSample

W, H = 1920, 1080
RATE_HZ = 90.0
T0_NS = 1_700_000_000_000_000_000
WINDOW_SAMPLES = 18  # 200 ms at 90 Hz


def stamps(n):
    return [T0_NS + round(i * 1e9 / RATE_HZ) for i in range(n)]


def fixations_and_saccades(seed, n_fix=8, jitter_px=1.5, drift_px_s=0.0):
    """Pixel positions: fixations of 300-650 ms with Gaussian jitter (and an optional slow
    drift), joined by 4-sample saccades of at least 600 px. Returns positions and the true fixations (first, last)."""
    rng = np.random.default_rng(seed)
    points, truth = [], []
    pos = rng.uniform([200, 200], [W - 200, H - 200])
    for _ in range(n_fix):
        n = int(rng.integers(27, 60))
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        truth.append((len(points), len(points) + n - 1))
        for i in range(n):
            points.append(pos + direction * drift_px_s * i / RATE_HZ + rng.normal(0, jitter_px, 2))
        target = rng.uniform([200, 200], [W - 200, H - 200])
        while np.linalg.norm(target - pos) < 600:  # saccades of 600 px or more
            target = rng.uniform([200, 200], [W - 200, H - 200])
        points += [pos + (target - pos) * k / 5 for k in range(1, 5)]
        pos = target
    return np.array(points), truth


def run_stream(points, valid, t=None, **kwargs):
    """Feed the samples; return (first index, last index, event) per fixation."""
    detector = StreamingIDT(screen_px=(W, H), **kwargs)
    t = stamps(len(points)) if t is None else t
    index = {stamp: i for i, stamp in enumerate(t)}
    events = []
    for i, (p, ok) in enumerate(zip(points, valid)):
        u, v = (p[0] / W, p[1] / H) if ok else (0.0, 0.0)
        events += detector.push(RawSample(t[i], float(u), float(v), bool(ok)))
    events += detector.flush()
    return [(index[e.start_ns], index[e.end_ns], e) for e in events]


@pytest.fixture(scope="module")
def pymovements_idt():
    from pymovements.events.detection.idt import idt  # polars: a slow import, once
    return idt


def sequences():
    jitter, _ = fixations_and_saccades(1)
    blinks, _ = fixations_and_saccades(3)
    blink_valid = np.ones(len(blinks), bool)
    for start in (10, 90, 150, 250):  # 130 ms blinks, inside and at the ends of fixations
        blink_valid[start:start + 12] = False
    drift, _ = fixations_and_saccades(2, jitter_px=1.0, drift_px_s=40.0)
    return {"jitter+saccades": (jitter, np.ones(len(jitter), bool)),
            "blinks": (blinks, blink_valid),
            "slow drift": (drift, np.ones(len(drift), bool))}


@pytest.mark.parametrize("name", ["jitter+saccades", "blinks", "slow drift"])
def test_range_dispersion_matches_pymovements(name, pymovements_idt):
    points, valid = sequences()[name]
    ours = run_stream(points, valid, max_dispersion_px=25.0, dispersion="range")
    with_nan = points.copy()
    with_nan[~valid] = np.nan  # pymovements' missing data
    theirs = pymovements_idt(with_nan, minimum_duration=WINDOW_SAMPLES, dispersion_threshold=25.0).frame
    onsets, offsets = theirs["onset"].to_list(), theirs["offset"].to_list()
    assert len(ours) >= 5
    assert [first for first, _, _ in ours] == onsets
    for (first, last, _), their_last in zip(ours, offsets):
        ended_on_movement = last + 1 < len(points) and valid[last + 1]
        if not ended_on_movement:  # the data's end or a blink: the same last sample
            assert their_last == last, (first, last, their_last)
        elif name == "blinks":
            # Where pymovements' window bridged a blink (its dispersion ignores NaN) it splits
            # the window at the NaNs without the breaking sample, and agrees with us.
            assert their_last in (last, last + 1), (first, last, their_last)
        else:
            assert their_last == last + 1, (first, last, their_last)  # one sample late
    if name == "slow drift":
        assert any(first == prev_last + 2 for (_, prev_last, _), (first, _, _) in zip(ours, ours[1:])), \
            "the drift should split a fixation into back-to-back ones"


def test_std_dispersion_finds_the_true_fixations():
    points, truth = fixations_and_saccades(5, jitter_px=3.0)
    events = run_stream(points, np.ones(len(points), bool))  # paper 001: 10 px std, 200 ms
    assert [(first, last) for first, last, _ in events] == truth
    for (first, last, event) in events:
        centre = points[first:last + 1].mean(axis=0)
        assert math.isclose(event.u * W, centre[0], abs_tol=1e-6)
        assert math.isclose(event.v * H, centre[1], abs_tol=1e-6)
        assert event.samples == last - first + 1
        assert 0 < event.dispersion_px <= 10.0
        assert event.duration_ms == pytest.approx((last - first) * 1e3 / RATE_HZ, abs=0.01)


def test_events_are_emitted_by_the_sample_that_closes_them():
    detector = StreamingIDT(screen_px=(W, H))
    t = stamps(40)
    for i in range(30):
        assert detector.push(RawSample(t[i], 0.5, 0.5)) == []
    closed = detector.push(RawSample(t[30], 0.9, 0.5))  # a saccade's first sample
    assert len(closed) == 1 and closed[0].end_ns == t[29] and closed[0].samples == 30
    assert detector.flush() == []


def test_each_fixation_is_announced_once_at_its_onset_by_the_sample_that_fills_the_window():
    """Paper 001 starts its detector when the window first spans 200 ms inside sigma_0: the
    onset comes with the 18th sample (200 ms at 90 Hz), long before the fixation closes."""
    points, truth = fixations_and_saccades(5, jitter_px=3.0)
    detector = StreamingIDT(screen_px=(W, H))
    t = stamps(len(points))
    onsets, closed = [], []
    for i, p in enumerate(points):
        closed += detector.push(RawSample(t[i], float(p[0] / W), float(p[1] / H)))
        onsets += [(i, e) for e in detector.take_onsets()]
    closed += detector.flush()
    assert [t.index(e.start_ns) for _, e in onsets] == [first for first, _ in truth]
    assert [i - t.index(e.start_ns) for i, e in onsets] == [WINDOW_SAMPLES - 1] * len(truth)
    assert [e.start_ns for _, e in onsets] == [e.start_ns for e in closed]
    assert all(e.samples == WINDOW_SAMPLES and e.dispersion_px <= 10.0 for _, e in onsets)


def test_short_stares_are_not_fixations():
    detector = StreamingIDT(screen_px=(W, H))
    t = stamps(WINDOW_SAMPLES)
    for i in range(WINDOW_SAMPLES - 1):  # 189 ms
        detector.push(RawSample(t[i], 0.5, 0.5))
    assert detector.flush() == []


def test_invalid_with_close_garbage_and_gaps_close_a_fixation():
    t = stamps(200)
    cases = {
        "invalid": lambda: RawSample(t[40], 0.5, 0.5, valid=False),
        "garbage": lambda: RawSample(t[40], math.nan, 0.5),
    }
    for name, breaker in cases.items():
        detector = StreamingIDT(screen_px=(W, H), invalid="close")
        for i in range(40):
            detector.push(RawSample(t[i], 0.5, 0.5))
        closed = detector.push(breaker())
        assert len(closed) == 1 and closed[0].end_ns == t[39], name
        for i in range(41, 80):
            assert detector.push(RawSample(t[i], 0.5, 0.5)) == []
        after = detector.flush()
        assert len(after) == 1 and after[0].start_ns == t[41], name
    assert detector.garbage == 1 and "NaN" in detector.last_problem

    detector = StreamingIDT(screen_px=(W, H))
    for i in range(40):
        detector.push(RawSample(t[i], 0.5, 0.5))
    closed = detector.push(RawSample(t[43], 0.5, 0.5))  # two samples lost: 33 ms > 2 periods
    assert len(closed) == 1 and closed[0].end_ns == t[39]
    for i in range(44, 80):
        detector.push(RawSample(t[i], 0.5, 0.5))
    assert detector.flush()[0].start_ns == t[43]


def test_one_lost_sample_does_not_split_a_fixation():
    t = stamps(60)
    detector = StreamingIDT(screen_px=(W, H))
    for i in [*range(30), *range(31, 60)]:
        assert detector.push(RawSample(t[i], 0.5, 0.5)) == []
    events = detector.flush()
    assert len(events) == 1 and events[0].samples == 59


def test_dispersion_measures():
    xs, ys = [-1.0, 1.0, -1.0, 1.0], [-1.0, -1.0, 1.0, 1.0]
    assert std_dispersion(xs, ys) == pytest.approx(math.sqrt(2))
    assert range_dispersion(xs, ys) == pytest.approx(4.0)


@pytest.mark.parametrize("kwargs", [{"dispersion": "max"}, {"max_dispersion_px": 0}, {"window_ms": -1},
                                    {"screen_px": (0, 1080)}, {"invalid": "skip"}, {"max_invalid_ms": 0}])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        StreamingIDT(**kwargs)


# ---------------------------------------------------------------------------- blinks: split
def pymovements_events(pymovements_idt, points, valid, threshold):
    with_nan = np.array(points, float)
    with_nan[~np.asarray(valid)] = np.nan  # pymovements' missing data
    with warnings.catch_warnings():  # its nanmax over an all-NaN window: a window that is no fixation
        warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
        frame = pymovements_idt(with_nan, minimum_duration=WINDOW_SAMPLES, dispersion_threshold=threshold).frame
    return frame["onset"].to_list(), frame["offset"].to_list()


def assert_matches_pymovements(ours, onsets, offsets):
    assert [first for first, _, _ in ours] == onsets
    for (first, last, _), their_last in zip(ours, offsets):
        assert their_last in (last, last + 1), (first, last, their_last)


def blinky_sequence(seed):
    """Fixations with 1.5 px jitter and blinks of 100-300 ms anywhere: inside fixations (splitting
    them into pieces, some too short), over saccades, at fixations' ends. Blinks, not losses:
    they never merge into a run over ``max_invalid_ms``, where streaming closes the fixation."""
    points, _ = fixations_and_saccades(seed, n_fix=14)
    rng = np.random.default_rng(seed + 100)
    valid = np.ones(len(points), bool)
    for start in rng.choice(np.arange(0, len(points) - 30, 30), size=9, replace=False):
        valid[start:start + int(rng.integers(9, 28))] = False
    return points, valid


@pytest.mark.parametrize("seed", [11, 12, 13, 14])
def test_split_matches_pymovements_with_blinks(seed, pymovements_idt):
    points, valid = blinky_sequence(seed)
    ours = run_stream(points, valid, max_dispersion_px=25.0, dispersion="range")
    assert len(ours) >= 8
    assert all(valid[first:last + 1].all() for first, last, _ in ours)  # pieces hold no blink
    onsets, offsets = pymovements_events(pymovements_idt, points, valid, 25.0)
    assert_matches_pymovements(ours, onsets, offsets)
    close = run_stream(points, valid, max_dispersion_px=25.0, dispersion="range", invalid="close")
    assert [first for first, _, _ in close] != onsets, "the sequence should tell split from close"


def test_split_matches_pymovements_on_the_simulated_operator(pymovements_idt):
    from services.gaze_tracker.operator import OperatorSettings, SimulatedOperator, scripted_scenes

    operator, samples = SimulatedOperator(OperatorSettings(seed=4)), []
    for scene in scripted_scenes(4, 30.0):
        operator.observe(scene)
        samples += [sample for sample, _ in operator.advance(scene.t_ns + round(1e9 / 30) - 1)]
    valid = np.array([s.valid for s in samples])
    assert (~valid).sum() > 50, "the operator should blink"
    points = np.array([(s.u * W, s.v * H) for s in samples])
    ours = run_stream(points, valid, t=[s.t_ns for s in samples], max_dispersion_px=50.0, dispersion="range")
    assert len(ours) >= 40
    assert_matches_pymovements(ours, *pymovements_events(pymovements_idt, points, valid, 50.0))


def test_a_blink_inside_a_fixation_splits_it_into_its_long_pieces():
    t = stamps(120)
    detector = StreamingIDT(screen_px=(W, H))
    events = []
    for i in range(120):  # 0-39 fixated, 40-54 a blink, 55-69 fixated, 70-72 a blink, 73-119 fixated
        blink = 40 <= i < 55 or 70 <= i < 73
        events += detector.push(RawSample(t[i], 0.5, 0.5, valid=not blink))
    assert events == [], "a blink does not close the fixation"
    events = detector.flush()
    assert [(e.start_ns, e.end_ns, e.samples) for e in events] == [(t[0], t[39], 40), (t[73], t[119], 47)]
    assert all(e.u == pytest.approx(0.5) and e.dispersion_px == 0.0 for e in events)  # 55-69: 15 samples, dropped


def test_a_blink_neither_breaks_the_window_nor_starts_a_fixation():
    t = stamps(80)
    detector = StreamingIDT(screen_px=(W, H))
    for i in range(30):  # a blink first: the window holds 18 placeholders, no fixation
        assert detector.push(RawSample(t[i], 0.0, 0.0, valid=False)) == []
    for i in range(30, 80):  # as in pymovements the window [placeholders, first sample] opens a fixation
        assert detector.push(RawSample(t[i], 0.3, 0.7)) == []
    (event,) = detector.flush()
    assert (event.start_ns, event.samples) == (t[30], 50)


def test_a_loss_longer_than_max_invalid_ms_closes_the_fixation():
    t = stamps(200)
    for loss_samples, closes in ((36, False), (37, True)):  # 36 samples span 400 ms at 90 Hz
        detector = StreamingIDT(screen_px=(W, H), max_invalid_ms=400.0)
        events = []
        for i in range(40):
            events += detector.push(RawSample(t[i], 0.5, 0.5))
        for i in range(40, 40 + loss_samples):
            events += detector.push(RawSample(t[i], 0.0, 0.0, valid=False))
        assert [e.end_ns for e in events] == ([t[39]] if closes else []), loss_samples
        for i in range(40 + loss_samples, 120):
            events += detector.push(RawSample(t[i], 0.5, 0.5))
        events += detector.flush()
        assert [(e.start_ns, e.end_ns) for e in events] == [(t[0], t[39]), (t[40 + loss_samples], t[119])]
