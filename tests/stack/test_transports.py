"""The link over UDP both ways against the simulator (BlueOS-style udpin, SITL-style udpout)."""

from __future__ import annotations

import json

import pytest

from services.vehicle_gateway.link import MavlinkLink, mavlink2
from shared.launcher import free_port
from tests.helpers import wait_until

pytestmark = pytest.mark.slow


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udpout_and_udpin_links_to_the_simulator(spawn):
    sim_listens, gateway_listens = free_udp_port(), free_udp_port()
    spawn(["services.simulator.service"], name="simulator", env={
        "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"udp:127.0.0.1:{sim_listens}",
                                                 f"udpout:127.0.0.1:{gateway_listens}",
                                                 f"tcp:127.0.0.1:{free_port()}"]),
        "TREPANG_SIMULATOR_CAMERA": "false"})
    out = MavlinkLink(f"udpout:127.0.0.1:{sim_listens}")      # we speak first (SITL's udp port)
    inn = MavlinkLink(f"udpin:127.0.0.1:{gateway_listens}")   # the vehicle speaks first (BlueOS endpoint)
    out.start()
    inn.start()
    try:
        wait_until(lambda: out.state() == "up" and inn.state() == "up", 20, message="both UDP links up")
        for link in (out, inn):
            outcome = link.command_long(mavlink2.MAV_CMD_DO_SET_MODE,
                                        (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0.0), timeout_s=3.0)
            assert outcome.ok, outcome
        assert out.target_system == 1 and inn.target_system == 1
    finally:
        out.stop()
        inn.stop()
