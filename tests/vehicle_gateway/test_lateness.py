"""Commands late on arrival by their sender's stamp (services/vehicle_gateway/lateness.py):
a burst queued during a link cut, sender clocks ahead, behind, stepping and drifting, and
what the arbiter then sends. Pure logic, on a scripted timeline (seconds on the gateway's
monotonic clock)."""

from __future__ import annotations

import random

import pytest

from services.vehicle_gateway.arbitration import Arbiter, Inputs, Received, command_age_s
from services.vehicle_gateway.lateness import LatenessFilter
from shared.schemas import Command

NS = 1_000_000_000
TIMEOUT_S = 0.3
PERIOD_S = 0.1            # the console sends every 100 ms while the sticks move
WINDOW_S = 5.0


class Sender:
    """A topside computer: its clock is the gateway's plus ``offset_s``, running ``rate`` times as fast."""

    def __init__(self, offset_s: float = 0.0, rate: float = 1.0) -> None:
        self.offset_s, self.rate = offset_s, rate

    def stamp_ns(self, sent_s: float) -> int:
        return round((sent_s * self.rate + self.offset_s + 1000.0) * NS)


class Link:
    """One-way delay 2-8 ms; a cut holds what is sent and delivers it, in order, when it ends."""

    def __init__(self, seed: int = 1) -> None:
        self.random = random.Random(seed)

    def arrival(self, sent_s: float, cut: tuple[float, float] | None = None) -> float:
        if cut is not None and cut[0] <= sent_s < cut[1]:
            return cut[1] + 1e-6 * (sent_s - cut[0]) / PERIOD_S     # the burst: 1 us apart
        return sent_s + self.random.uniform(0.002, 0.008)


def times(start: float, end: float, period: float = PERIOD_S) -> list[float]:
    return [start + i * period for i in range(round((end - start) / period))]


def feed(check: LatenessFilter, sender: Sender, link: Link, sent: list[float], cut=None):
    """(sent, arrival, Lateness) of each command, in arrival order."""
    out = []
    for s in sent:
        arrival = link.arrival(s, cut)
        out.append((s, arrival, check.check(sender.stamp_ns(s), round(arrival * NS))))
    return sorted(out, key=lambda row: row[1])


@pytest.mark.parametrize("offset_s", [0.0, 5.0, -5.0], ids=["same clock", "5 s ahead", "5 s behind"])
def test_a_burst_queued_during_a_cut_is_stale_and_a_fresh_command_after_it_is_on_time(offset_s):
    check, sender, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Sender(offset_s), Link()
    before = feed(check, sender, link, times(0.0, 10.0))
    assert not any(v.stale for _, _, v in before) and max(v.late_s for _, _, v in before) < 0.007
    # the tether is cut from 10 s to 13 s; the pilot drives until 12.5 s, then lets go
    burst = feed(check, sender, link, times(10.0, 12.5), cut=(10.0, 13.0))
    assert [v.stale for _, _, v in burst] == [True] * len(burst)
    assert [v.burst_started for _, _, v in burst].count(True) == 1 and burst[0][2].burst_started
    assert burst[0][2].late_s == pytest.approx(3.0, abs=0.01) and burst[-1][2].late_s > 0.5
    assert check.stale == len(burst)
    # the pilot touches the sticks again: on time at once
    (_, _, fresh), = feed(check, sender, link, [13.05])
    assert not fresh.stale and fresh.late_s < 0.007


def test_after_a_cut_the_vehicle_stays_neutral_until_a_fresh_command_then_it_drives_at_once():
    """The gateway's path: on-time commands held (newest wins), aged by command_age_s, the arbiter."""
    check, sender, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Sender(offset_s=-5.0), Link()
    arbiter = Arbiter()
    held: Received | None = None
    # surge 0.2 before the cut (10 s to 13 s), 0.3 during it until 12.5 s, then nothing until 0.6 at 13.2 s
    arrivals = [(s, link.arrival(s, (10.0, 13.0)), 0.2 if s < 10.0 else 0.3) for s in times(9.0, 12.5)]
    arrivals.append((13.2, link.arrival(13.2), 0.6))
    surge_sent = []
    for tick in times(8.96, 13.6, 0.04):
        for sent, arrival, surge in [a for a in arrivals if tick - 0.04 < a[1] <= tick]:
            lateness = check.check(sender.stamp_ns(sent), round(arrival * NS))
            if not lateness.stale:
                held = Received(Command(surge=surge, stamp_ns=sender.stamp_ns(sent)), arrival, arrival,
                                lateness.late_s)
        age = command_age_s(held, tick, tick, 1.0)
        decision = arbiter.step(tick, Inputs({"pilot": (held.command if held else None, age)}, True, 1.0, 0.0))
        surge_sent.append((round(tick, 2), decision.command.surge))
    assert 0.3 not in {surge for _, surge in surge_sent}, "a command sent during the cut moved the vehicle"
    assert all(surge == 0.2 for tick, surge in surge_sent if 9.05 <= tick <= 10.0), surge_sent
    assert all(surge == 0.0 for tick, surge in surge_sent if 10.4 <= tick < 13.2), surge_sent
    assert all(surge == 0.6 for tick, surge in surge_sent if 13.21 <= tick <= 13.5), surge_sent


def test_of_a_burst_only_the_newest_on_time_command_counts_and_for_what_is_left_of_its_timeout():
    """The pilot drove through a 1 s cut: the commands of its last 300 ms are on time, the newest
    arrives last and is the one held; it goes neutral 300 ms after it was sent, not after it arrived."""
    check, sender, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Sender(), Link()
    feed(check, sender, link, times(0.0, 5.0))
    burst = feed(check, sender, link, times(5.0, 6.0), cut=(5.0, 5.98))
    on_time = [(s, a, v) for s, a, v in burst if not v.stale]
    assert [round(s, 1) for s, _, _ in on_time] == [5.7, 5.8, 5.9]
    newest_sent, arrival, lateness = on_time[-1]                 # the last to arrive: the one held
    assert lateness.late_s == pytest.approx(5.98 - newest_sent, abs=0.01)
    held = Received(Command(surge=0.5), arrival, arrival, lateness.late_s)
    assert command_age_s(held, newest_sent + 0.29, newest_sent + 0.29, 1.0) < TIMEOUT_S
    assert command_age_s(held, newest_sent + 0.31, newest_sent + 0.31, 1.0) > TIMEOUT_S


def test_a_long_cut_or_a_long_silence_never_empties_the_window():
    check, sender, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Sender(offset_s=5.0), Link()
    feed(check, sender, link, times(0.0, 3.0))
    # two minutes of tether cut, the pilot driving all along: the burst is judged against the old floor
    burst = feed(check, sender, link, times(3.0, 123.0), cut=(3.0, 123.0))
    assert sum(not v.stale for _, _, v in burst) == 3         # the last 300 ms only
    assert burst[0][2].stale and burst[0][2].late_s == pytest.approx(120.0, abs=0.01)
    # ten minutes of a pilot not touching the sticks, then a command: on time at once
    (_, _, fresh), = feed(check, sender, link, [723.0])
    assert not fresh.stale and fresh.late_s < 0.01


def test_a_sender_clock_stepping_back_is_refused_for_one_window_of_traffic_then_it_drives_again():
    check, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Link()
    feed(check, Sender(), link, times(0.0, 20.0))
    stepped = feed(check, Sender(offset_s=-2.0), link, times(20.0, 40.0))   # an NTP step of 2 s back
    stale = [s for s, _, v in stepped if v.stale]
    assert stale[0] == pytest.approx(20.0) and [v.burst_started for _, _, v in stepped].count(True) == 1
    recovered = max(stale) + PERIOD_S
    assert recovered <= 20.0 + WINDOW_S + PERIOD_S, f"locked out until {recovered:.1f} s"
    assert not any(v.stale for s, _, v in stepped if s >= recovered)


def test_a_sender_clock_stepping_forward_is_followed_at_once():
    check, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Link()
    feed(check, Sender(), link, times(0.0, 10.0))
    ahead = feed(check, Sender(offset_s=3.0), link, times(10.0, 20.0))
    assert not any(v.stale for _, _, v in ahead) and max(v.late_s for _, _, v in ahead) < 0.007


@pytest.mark.parametrize("rate", [1 - 200e-6, 1 + 200e-6], ids=["slow 200 ppm", "fast 200 ppm"])
def test_a_drifting_sender_clock_is_never_refused(rate):
    check, sender, link = LatenessFilter(TIMEOUT_S, WINDOW_S), Sender(rate=rate), Link()
    hour = feed(check, sender, link, times(0.0, 3600.0))
    assert not any(v.stale for _, _, v in hour)
    assert max(v.late_s for _, _, v in hour) < 0.01           # drift x window (1 ms) + jitter (6 ms)


def test_the_first_command_of_a_source_sets_the_floor():
    check = LatenessFilter(TIMEOUT_S, WINDOW_S)
    assert check.floor_ns is None
    first = check.check(7 * NS, 10 * NS)
    assert not first.stale and first.late_s == 0.0 and check.floor_ns == 3 * NS
    assert check.check(8 * NS, round(11.5 * NS)).late_s == pytest.approx(0.5) and check.stale == 1


def test_a_source_stamping_on_the_gateways_clock_is_as_late_as_its_stamp():
    check = LatenessFilter(TIMEOUT_S, WINDOW_S, same_clock=True)
    assert check.check(10 * NS, round(10.1 * NS)) == check.check(20 * NS, round(20.1 * NS))
    assert check.check(30 * NS, round(30.1 * NS)).late_s == pytest.approx(0.1)
    assert check.check(40 * NS, round(40.5 * NS)).stale
    assert check.check(51 * NS, 50 * NS).late_s == 0.0        # data newer than the gateway's clock


def test_a_filter_without_a_timeout_or_a_window_is_refused():
    with pytest.raises(ValueError, match="must be positive"):
        LatenessFilter(0.0)
    with pytest.raises(ValueError, match="must be positive"):
        LatenessFilter(0.3, window_s=0.0)
