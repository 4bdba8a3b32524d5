"""The hybrid goto (waypoint.py through the arbiter), closed round Trepang's in-process simulator:
the arbiter's command drives ``World`` every 40 ms of simulated time, as the gateway's 25 Hz loop
drives the MAVLink simulator."""

from __future__ import annotations

import math

import pytest

from services.simulator.scene import SceneConfig
from services.simulator.world import World, WorldConfig
from services.vehicle_gateway.arbitration import Arbiter, Inputs
from services.vehicle_gateway.waypoint import WaypointConfig, WaypointController
from shared.schemas import Command, ModeState, OperatingMode, Waypoint

PERIOD = 0.04
INF = math.inf


class Loop:
    """A world, an arbiter in hybrid with a waypoint, and the 25 Hz loop between them."""

    def __init__(self, waypoint: Waypoint, dvl: bool = True, heading_deg: float = 30.0, currents: bool = False):
        self.world = w = World(WorldConfig(seed=2, camera=False, currents=currents, dvl=dvl, physics_dt=PERIOD,
                                           start_heading_deg=heading_deg, start_position_ne=(0.0, 0.0),
                                           scene=SceneConfig(floor_depth_m=6.0, cage_size_m=20.0)))
        w.arm()
        w.set_mode("ALT_HOLD")
        w.step(2.5)   # settled, and the DVL locked
        self.start = (w.pose.north, w.pose.east)
        self.arbiter = Arbiter()
        self.revision = 1
        self.state = ModeState(mode=OperatingMode.hybrid, revision=1, depth_m=round(w.depth_m, 2),
                               heading_deg=round(w.heading_deg, 1) % 360, waypoint=waypoint)
        self.arbiter.follow(self.state, w.time_s, True)
        self.decisions = []

    def step(self, seconds: float, pilot: Command | None = None, link: bool = True) -> list:
        w, out = self.world, []
        end = w.time_s + seconds
        while w.time_s < end - 1e-9:
            self.arbiter.follow(self.state, w.time_s, link)
            estimate = w.position_estimate
            position = estimate if estimate is not None and estimate.valid else None
            commands = {"pilot": (pilot, 0.0 if pilot is not None else INF), "servo": (None, INF),
                        "policy": (None, INF)}
            d = self.arbiter.step(w.time_s, Inputs(commands, link, w.depth_m, w.heading_deg, 0.0, position))
            c = d.command
            w.set_pilot_input(c.surge, c.sway, c.heave, c.yaw)
            w.step(PERIOD)
            out.append((w.time_s, d, (w.pose.north, w.pose.east)))
        self.decisions += out
        return out


def truth_distance(point, target) -> float:
    return math.hypot(point[0] - target[0], point[1] - target[1])


def test_a_ned_waypoint_is_reached_nose_first_and_held_within_arrive_m():
    target = (2.5, -1.5)
    loop = Loop(Waypoint(frame="ned", north_m=target[0], east_m=target[1]))
    arrive = loop.arbiter.config.waypoint.arrive_m
    first = loop.step(4.0)
    assert {d.goto_state for _, d, _ in first} == {"driving"} and first[-1][1].source == "goto"
    bearing = math.degrees(math.atan2(target[1] - loop.start[1], target[0] - loop.start[0])) % 360
    assert abs((first[0][1].heading_setpoint_deg - bearing + 180) % 360 - 180) < 2, "heading towards it"
    setpoint = first[-1][1].heading_setpoint_deg   # the bearing from where it is now
    assert abs((loop.world.heading_deg - setpoint + 180) % 360 - 180) < 10, "turned nose first"
    rest = loop.step(16.0)
    arrived_at = next(t for t, d, _ in rest if d.goto_state == "arrived")
    held = [(d, p) for t, d, p in rest if t > arrived_at + 2.0]
    assert len(held) > 50, f"arrived too late, at {arrived_at:.1f} s"
    assert all(d.goto_distance_m <= arrive for d, _ in held), "the estimate stays within arrive_m"
    assert max(truth_distance(p, target) for _, p in held) < arrive + 0.1, "and so does the vehicle"
    assert all(d.goto_state == "arrived" and d.changes == [] for d, _ in held)
    assert abs(loop.world.depth_m - loop.state.depth_m) < 0.1, "depth held all along"


def test_a_pilot_stick_ends_the_goto_and_the_pilot_drives():
    loop = Loop(Waypoint(frame="ned", north_m=3.0, east_m=0.0))
    loop.step(2.0)
    inside = loop.step(0.5, pilot=Command(surge=0.1, yaw=-0.1))   # inside the override dead band: ignored
    assert all(d.source == "goto" and d.changes == [] for _, d, _ in inside)
    took = loop.step(PERIOD, pilot=Command(sway=-0.4))[0][1]
    assert [(c.from_mode, c.to_mode) for c in took.changes] == [(OperatingMode.hybrid, OperatingMode.hybrid)]
    assert took.changes[0].reason.startswith("pilot took over the goto (sway -0.40")
    assert took.source == "pilot+hold" and took.command.sway == -0.4 and took.goto_state == "none"
    assert took.heading_setpoint_deg == pytest.approx(loop.world.heading_deg, abs=2.0), "the heading of then"
    # the same revision republished does not start it again; the pilot lets go: hybrid holds
    after = loop.step(1.0)
    assert all(d.goto_state == "none" and d.source == "hold" and d.command.surge == 0 for _, d, _ in after)
    assert loop.arbiter.mode is OperatingMode.hybrid


def test_without_a_position_the_body_frame_run_ends_at_the_place_and_holds():
    loop = Loop(Waypoint(frame="body", north_m=1.5, east_m=1.0, heading_deg=None), dvl=False, heading_deg=30.0)
    heading0 = math.radians(loop.state.heading_deg)
    f, r = 1.5, 1.0
    target = (loop.start[0] + f * math.cos(heading0) - r * math.sin(heading0),
              loop.start[1] + f * math.sin(heading0) + r * math.cos(heading0))
    run = loop.step(18.0)
    states = [d.goto_state for _, d, _ in run]
    assert states[0] == "driving" and states[-1] == "arrived"
    assert "no_position" not in states
    surging = [d for _, d, _ in run if d.command.surge > 0]
    assert surging and all(d.command.surge == loop.arbiter.config.waypoint.body_surge for d in surging)
    arrived_at = next(t for t, d, _ in run if d.goto_state == "arrived")
    for _, d, _ in (x for x in run if x[0] > arrived_at):
        assert d.command.surge == 0 and d.command.sway == 0 and d.goto_distance_m == 0.0
    assert truth_distance(run[-1][2], target) < 0.3, "dead reckoning in still water"
    bearing = (math.degrees(heading0) + math.degrees(math.atan2(r, f))) % 360
    assert abs((loop.world.heading_deg - bearing + 180) % 360 - 180) < 3, "holding the bearing's heading"


def test_link_loss_ends_hybrid_and_the_goto_with_it():
    loop = Loop(Waypoint(frame="ned", north_m=2.0, east_m=0.0))
    loop.step(1.0)
    lost = loop.step(PERIOD, link=False)[0][1]
    assert [c.to_mode for c in lost.changes] == [OperatingMode.pilot] and lost.command.is_neutral()
    assert lost.goto_state == "none" and loop.arbiter.goto is None


def test_a_ned_waypoint_without_a_valid_position_stops_and_holds_depth_and_heading():
    goto = WaypointController(Waypoint(frame="ned", north_m=5.0, east_m=0.0), WaypointConfig(), 0.0, 0.0, None)
    out = goto.step(0.04, 0.0, None)
    assert (out.surge, out.sway, out.heading_deg, out.state, out.distance_m) == (0.0, 0.0, None, "no_position", None)
    out = goto.step(0.08, 0.0, (0.0, 0.0))
    assert out.state == "driving" and out.surge == WaypointConfig().max_stick and out.distance_m == 5.0
    # a body waypoint given while a position exists is placed in its frame and closed on
    placed = WaypointController(Waypoint(frame="body", north_m=2.0, east_m=0.0, heading_deg=90.0), WaypointConfig(),
                                0.0, 90.0, (1.0, 1.0))
    assert placed.closed_loop and placed.target_ne == (pytest.approx(1.0), pytest.approx(3.0))
