"""The net measure on the simulator's rendered frames: the net close ahead fills the view, the
open cage floor does not."""

from __future__ import annotations

import numpy as np

from services.fuzzy_servo.net_view import net_fraction
from services.fuzzy_servo.search import SearchConfig
from services.simulator.world import World, WorldConfig


def frame(seed, north, east, heading, altitude=1.2):
    world = World(WorldConfig(seed=seed, camera=True, currents=False, start_altitude_m=altitude,
                              start_position_ne=(north, east), start_heading_deg=heading))
    return world.render()[0]


def test_the_net_close_ahead_fills_the_view_and_the_open_floor_does_not():
    fills = SearchConfig().net_fills_view
    assert net_fraction(frame(3, 6.5, 0.0, 0.0)) >= fills + 0.2           # the north wall 1 m ahead
    assert net_fraction(frame(1, 0.0, 6.3, 100.0)) >= fills               # the east wall 1.2 m ahead, obliquely
    for seed, heading, altitude in ((0, 0.0, 1.2), (2, 135.0, 0.5), (5, 270.0, 2.5)):
        assert net_fraction(frame(seed, 0.0, 0.0, heading, altitude)) < 0.5 * fills   # mid-cage, net 7 m off


def test_a_bad_image_measures_no_net():
    assert net_fraction(np.zeros((10, 10), np.uint8)) == 0.0
    assert net_fraction(np.full((480, 640), np.nan)) == 0.0
    assert net_fraction(np.zeros((480, 640, 3), np.uint8)) == 0.0
    assert net_fraction(np.zeros((0,))) == 0.0
