"""The simulator service publishes each new contact on sim/contact and counts them in sim/truth."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # noqa: E402

import time

from pymavlink import mavutil

from shared import topics
from shared.launcher import free_port
from tests.helpers import wait_port, wait_until

mav = mavutil.mavlink
MANUAL = 19


def test_landing_on_the_seabed_publishes_one_sim_contact(spawn, make_bus):
    port = free_port()
    bus = make_bus("test")
    contacts, truths = [], []
    bus.subscribe(topics.SIM_CONTACT, lambda event, *rest: contacts.append(event))
    bus.subscribe(topics.SIM_TRUTH, lambda truth, *rest: truths.append(truth))
    spawn(["services.simulator.service", "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "3", "--no-currents",
           "--no-camera", "--seabed-depth", "3.5", "--start-depth", "2.9", "--speedup", "2"], name="simulator")
    wait_port("127.0.0.1", port, timeout=30)
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    assert conn.wait_heartbeat(timeout=5)
    wait_until(lambda: truths, 10, message="truth")
    assert truths[-1].position_m[2] < 3.0 and truths[-1].contacts == 0
    conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    conn.mav.set_mode_send(1, 1, MANUAL)

    def dive_until(predicate, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not predicate():
            conn.mav.manual_control_send(1, 0, 0, 0, 0, 0)     # z = 0: full down
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            time.sleep(0.05)

    dive_until(lambda: contacts, 15)
    assert contacts, "a sim/contact event"
    dive_until(lambda: False, 1.0)                               # keep pressing: resting is no new contact
    assert len(contacts) == 1
    event = contacts[0]
    assert event.surface == "seabed" and event.count == 1 and event.normal_speed_mps > 0.1
    assert abs(event.position_m[2] - 3.5) < 1e-6
    wait_until(lambda: truths[-1].contacts == 1, 5, message="the truth to count the contact")
    assert truths[-1].position_m[2] <= 3.5 - 0.127 + 1e-6      # the hull rests on the sand, not in it
    conn.close()
