"""Arbitration by mode, hold controllers and command failsafes (pure logic), and the
ArduSub mappings."""

from __future__ import annotations

import math

import pytest

from services.vehicle_gateway import ardusub
from services.vehicle_gateway.arbitration import Arbiter, Inputs
from services.vehicle_gateway.vehicle_state import SecondSourceDetector
from shared.schemas import Command, Controller, ModeState, OperatingMode

INF = math.inf


def inputs(pilot=None, pilot_age=0.0, servo=None, servo_age=0.0, link=True, depth=2.0, heading=90.0, mode_age=0.0):
    commands = {"pilot": (pilot, pilot_age if pilot else INF), "servo": (servo, servo_age if servo else INF),
                "policy": (None, INF)}
    return Inputs(commands, link, depth, heading, mode_age)


def state(mode, revision, **kw):
    return ModeState(mode=OperatingMode(mode), revision=revision, **kw)


# ---------------------------------------------------------------------- ArduSub mapping

def test_manual_control_ranges_and_neutral():
    mc = ardusub.to_manual_control(Command(surge=1.0, sway=-1.0, heave=1.0, yaw=-0.5))
    assert (mc.x, mc.y, mc.z, mc.r) == (1000, -1000, 1000, -500)
    assert ardusub.to_manual_control(Command(heave=-1.0)).z == 0
    assert ardusub.to_manual_control(None) == ardusub.NEUTRAL
    assert ardusub.NEUTRAL.z == 500 and ardusub.NEUTRAL.is_neutral


def test_nan_and_out_of_range_computed_values_never_reach_the_wire():
    bad = Command.model_construct(surge=float("nan"), sway=3.0, heave=float("inf"), yaw=-7.0, pump=False)
    mc = ardusub.to_manual_control(bad)
    assert (mc.x, mc.y, mc.z, mc.r) == (0, 1000, 500, -1000)


def test_mode_numbers_include_the_ones_pymavlink_lacks():
    assert ardusub.mode_number("manual") == 19 and ardusub.mode_number("ALT_HOLD") == 2
    assert ardusub.mode_number("POSHOLD") == 16 and ardusub.mode_name(21) == "SURFTRAK"
    with pytest.raises(ValueError, match="unknown ArduSub mode"):
        ardusub.mode_number("WARP")


def test_pressure_depth_fresh_and_sea():
    # 2 m of fresh water: 997 * 9.80665 * 2 Pa = 195.55 hPa above the surface pressure
    assert ardusub.depth_from_pressure(1013.25 + 195.55, 1013.25, 997.0) == pytest.approx(2.0, abs=1e-3)
    assert ardusub.depth_from_pressure(1013.25 + 195.55, 1013.25, ardusub.water_density("sea")) < 1.95
    assert ardusub.depth_from_pressure(float("nan"), 1013.25, 997.0) is None
    with pytest.raises(ValueError):
        ardusub.water_density(1.2)


# ---------------------------------------------------------------------- pilot mode

def test_pilot_passes_through_and_goes_neutral_when_silent():
    arb = Arbiter()
    cmd = Command(surge=0.4, yaw=-0.2, pump=True)
    d = arb.step(0.0, inputs(pilot=cmd, pilot_age=0.1))
    assert (d.command.surge, d.command.yaw, d.command.pump, d.source) == (0.4, -0.2, True, "pilot")
    d = arb.step(0.5, inputs(pilot=cmd, pilot_age=0.31))
    assert d.command.is_neutral() and not d.command.pump and d.failsafe == "pilot_silent"


# ---------------------------------------------------------------------- hybrid mode

def test_hybrid_holds_depth_towards_the_setpoint_and_ignores_pilot_heave():
    arb = Arbiter()
    assert arb.follow(state("hybrid", 1, depth_m=2.0, heading_deg=90.0), 0.0, True)
    too_shallow = arb.step(0.0, inputs(pilot=Command(surge=0.5, heave=1.0), depth=0.5))
    assert too_shallow.command.heave < 0 and too_shallow.command.surge == 0.5   # dive
    too_deep = arb.step(0.04, inputs(pilot=Command(heave=-1.0), depth=3.0))
    assert too_deep.command.heave > 0                                          # climb
    on_depth = arb.step(0.08, inputs(pilot=Command(), depth=2.01))
    assert on_depth.command.heave == 0.0                                       # ArduSub ALT_HOLD holds
    assert on_depth.depth_setpoint_m == 2.0


def test_hybrid_heading_hold_and_recapture_after_the_pilot_turns():
    arb = Arbiter()
    arb.follow(state("hybrid", 1, depth_m=2.0, heading_deg=90.0), 0.0, True)
    drifted = arb.step(0.0, inputs(pilot=Command(), heading=80.0))
    assert drifted.command.yaw > 0                                             # turn right back to 90
    wraps = arb.step(0.04, inputs(pilot=Command(), heading=100.0))
    assert wraps.command.yaw < 0
    turning = arb.step(0.1, inputs(pilot=Command(yaw=0.6), heading=120.0))
    assert turning.command.yaw == 0.6                                          # the pilot's stick wins
    released = arb.step(0.2, inputs(pilot=Command(), heading=175.0))
    assert released.command.yaw == 0.0                                         # let the turn stop
    captured = arb.step(0.9, inputs(pilot=Command(), heading=180.0))
    assert captured.heading_setpoint_deg == 180.0
    held = arb.step(1.0, inputs(pilot=Command(), heading=178.0))
    assert held.command.yaw > 0                                                # holds 180, not 90


def test_hybrid_heading_error_wraps_through_north():
    arb = Arbiter()
    arb.follow(state("hybrid", 1, depth_m=2.0, heading_deg=350.0), 0.0, True)
    assert arb.step(0.0, inputs(pilot=Command(), heading=10.0)).command.yaw < 0  # 20 deg left, not 340 right


# ---------------------------------------------------------------------- autonomous mode

def test_autonomous_uses_the_selected_controller():
    arb = Arbiter()
    arb.follow(state("autonomous", 3, controller=Controller.fuzzy), 0.0, True)
    d = arb.step(0.1, inputs(servo=Command(surge=0.3, heave=-0.2, source="servo"), servo_age=0.05))
    assert d.source == "servo" and d.command.surge == 0.3 and d.command.heave == -0.2


def test_autonomous_policy_controller_reads_cmd_policy_only():
    arb = Arbiter()
    arb.follow(state("autonomous", 4, controller=Controller.policy), 0.0, True)
    servo_only = inputs(servo=Command(surge=0.9))
    d = arb.step(0.1, servo_only)
    assert d.command.is_neutral() and d.failsafe == "policy_silent"
    servo_only.commands["policy"] = (Command(yaw=-0.4, source="policy"), 0.02)
    d = arb.step(0.14, servo_only)
    assert d.source == "policy" and d.command.yaw == -0.4 and d.command.surge == 0.0


def test_autonomous_pilot_override_hands_back_at_once():
    arb = Arbiter()
    arb.follow(state("autonomous", 3), 0.0, True)
    d = arb.step(0.1, inputs(pilot=Command(sway=0.1), servo=Command(surge=0.3)))
    assert d.source == "servo"                                                 # inside the dead-band
    d = arb.step(0.14, inputs(pilot=Command(sway=-0.4), servo=Command(surge=0.3)))
    assert arb.mode is OperatingMode.pilot and d.source == "pilot" and d.command.sway == -0.4
    assert d.changes[0].from_mode is OperatingMode.autonomous and "pilot override (sway -0.40" in d.changes[0].reason


def test_autonomous_controller_silent_goes_neutral_then_suspends():
    arb = Arbiter()
    arb.follow(state("autonomous", 3), 0.0, True)
    d = arb.step(0.5, inputs(servo=Command(surge=0.5), servo_age=0.35))
    assert d.command.is_neutral() and d.failsafe == "servo_silent" and arb.mode is OperatingMode.autonomous
    d = arb.step(1.6, inputs(servo=Command(surge=0.5), servo_age=1.05))
    assert arb.mode is OperatingMode.pilot and "servo command silent" in d.changes[0].reason
    assert d.command.is_neutral()


def test_link_loss_suspends_and_stale_republish_does_not_resume():
    arb = Arbiter()
    arb.follow(state("autonomous", 5), 0.0, True)
    d = arb.step(0.1, inputs(servo=Command(surge=0.5), link=False))
    assert arb.mode is OperatingMode.pilot and d.failsafe == "link_lost" and "link lost" in d.changes[0].reason
    # the control plane republishes its old state before it sees the event: ignored, even with the link back
    assert not arb.follow(state("autonomous", 5), 1.0, True)
    assert arb.mode is OperatingMode.pilot
    arb.follow(state("pilot", 6, reason="vehicle link lost"), 1.1, True)
    assert arb.follow(state("hybrid", 7, depth_m=1.0), 2.0, True) and arb.mode is OperatingMode.hybrid


def test_control_plane_silence_ends_hybrid():
    arb = Arbiter()
    arb.follow(state("hybrid", 2, depth_m=1.0), 0.0, True)
    d = arb.step(4.0, inputs(pilot=Command(), mode_age=3.6))
    assert arb.mode is OperatingMode.pilot and "no mode from the control plane" in d.changes[0].reason


def test_second_source_warns_once_per_source_and_ignores_our_own():
    det = SecondSourceDetector(255, 190, repeat_s=5.0)
    assert det.observe("MANUAL_CONTROL", 255, 190, 0.0) is None
    assert "system 254" in det.observe("MANUAL_CONTROL", 254, 1, 0.0)
    assert det.observe("MANUAL_CONTROL", 254, 1, 1.0) is None
    assert det.observe("RC_CHANNELS_OVERRIDE", 254, 1, 1.0)
    assert det.observe("MANUAL_CONTROL", 254, 1, 6.0)


# ---------------------------------------------------------------------- vehicle state

def _msg(kind, system=1, **fields):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    cls = getattr(mavlink2, f"MAVLink_{kind.lower()}_message")
    msg = cls(**fields)
    msg._header = mavlink2.MAVLink_header(msg.id, srcSystem=system, srcComponent=1)
    return msg


def test_depth_from_pressure_until_the_estimator_has_an_origin():
    from services.vehicle_gateway.vehicle_state import VehicleState

    v = VehicleState(water_density=1025.0)
    v.update(_msg("HEARTBEAT", type=12, autopilot=3, base_mode=128 | 1, custom_mode=2, system_status=5,
                  mavlink_version=3))
    assert v.armed and v.ardusub_mode == "ALT_HOLD" and v.system_status == "CRITICAL"
    # the EKF without origin reports altitude 0 at 3 m: the pressure sensor wins
    v.update(_msg("VFR_HUD", airspeed=0, groundspeed=0, heading=90, throttle=50, alt=0.0, climb=0))
    v.update(_msg("SCALED_PRESSURE2", time_boot_ms=1, press_abs=1013.25 + 1025 * 9.80665 * 3 / 100,
                  press_diff=0, temperature=1200))
    depth, source = v.depth
    assert source == "pressure" and depth == pytest.approx(3.0, abs=0.01)
    v.update(_msg("GLOBAL_POSITION_INT", time_boot_ms=2, lat=0, lon=0, alt=-3100, relative_alt=-3100,
                  vx=0, vy=0, vz=0, hdg=9000))
    assert v.depth == (pytest.approx(3.1), "altitude")
    # another system's telemetry is not this vehicle's
    assert not v.update(_msg("ATTITUDE", system=42, time_boot_ms=3, roll=1, pitch=0, yaw=0, rollspeed=0,
                             pitchspeed=0, yawspeed=0))
    assert v.update(_msg("ATTITUDE", time_boot_ms=3, roll=0.1, pitch=0, yaw=-math.pi / 2, rollspeed=0,
                         pitchspeed=0, yawspeed=0))
    assert v.heading_deg == pytest.approx(270.0)
    assert not v.update(_msg("ATTITUDE", time_boot_ms=4, roll=float("nan"), pitch=0, yaw=0, rollspeed=0,
                             pitchspeed=0, yawspeed=0)) and v.bad_values == 1


# ---------------------------------------------------------------------- source age on the vehicle clock

def test_a_source_ages_on_the_vehicle_clock_bounded_by_the_host_clock():
    from services.vehicle_gateway.arbitration import Received, command_age_s

    cmd = Command(surge=0.5, source="pilot", stamp_ns=1)
    got = Received(cmd, vehicle_s=10.0, host_s=500.0)
    assert command_age_s(None, 10.0, 500.0, 1.0) == INF
    # 0.35 s of vehicle time in 0.1 s of host time (a sped-up simulator): stale by the 0.3 s timeout
    assert command_age_s(got, 10.35, 500.1, 1.0) == pytest.approx(0.35)
    # a slow simulator: 0.8 s of host time but only 0.1 s of vehicle time: still fresh
    assert command_age_s(got, 10.1, 500.8, 1.0) == pytest.approx(0.1)
    # a frozen vehicle clock: the host bound ends it
    assert command_age_s(got, 10.0, 501.01, 1.0) == INF
    # no vehicle clock at all: the host age
    assert command_age_s(Received(cmd, None, 500.0), None, 500.2, 1.0) == pytest.approx(0.2)
    # a command that arrived 0.2 s late by its stamp (queued on the way) is that much older on both clocks
    late = Received(cmd, vehicle_s=10.0, host_s=500.0, late_s=0.2)
    assert command_age_s(late, 10.15, 500.15, 1.0) == pytest.approx(0.35)
    assert command_age_s(late, 10.0, 500.85, 1.0) == INF


def test_a_command_stamped_on_the_vehicle_clock_is_as_old_as_its_stamp():
    from services.vehicle_gateway.arbitration import Received, command_age_s

    old = Command(surge=0.5, source="servo", stamp_ns=9_000_000_000)   # computed at vehicle 9.0 s
    got = Received(old, vehicle_s=10.0, host_s=500.0)                   # arrived at 10.0 s
    assert command_age_s(got, 10.05, 500.05, 1.0, vehicle_now_ns=10_050_000_000, stamped=True) \
        == pytest.approx(1.05)
    assert command_age_s(got, 10.05, 500.05, 1.0, vehicle_now_ns=10_050_000_000, stamped=False) \
        == pytest.approx(0.05)


def test_the_vehicle_clock_is_time_boot_ms_placed_on_the_epoch_by_system_time():
    from services.vehicle_gateway.vehicle_state import VehicleState

    v = VehicleState()
    v.update(_msg("HEARTBEAT", type=12, autopilot=3, base_mode=1, custom_mode=19, system_status=3,
                  mavlink_version=3))
    assert v.boot_time_s is None and v.stamp_ns() is None
    wall = 1_800_000_000_000_000_000
    v.update(_msg("ATTITUDE", time_boot_ms=2500, roll=0, pitch=0, yaw=0, rollspeed=0, pitchspeed=0, yawspeed=0),
             wall_ns=wall)
    # no SYSTEM_TIME yet: the host's wall clock at the first reading is the epoch
    assert v.boot_time_s == 2.5 and v.stamp_ns() == wall
    # the autopilot knows the time (a simulated epoch here, far from the host's): it wins
    epoch = 1_700_000_000_000_000_000
    v.update(_msg("SYSTEM_TIME", time_unix_usec=(epoch + 3_000_000_000) // 1000, time_boot_ms=3000),
             wall_ns=wall + 10**9)
    assert v.boot_time_s == 3.0 and v.stamp_ns() == epoch + 3_000_000_000
    # a late message never moves the clock back; another system's never moves it at all
    v.update(_msg("SCALED_PRESSURE2", time_boot_ms=2900, press_abs=1100.0, press_diff=0, temperature=0))
    v.update(_msg("ATTITUDE", system=7, time_boot_ms=99_000, roll=0, pitch=0, yaw=0, rollspeed=0, pitchspeed=0,
                  yawspeed=0))
    assert v.boot_time_s == 3.0
    # a reboot (the clock jumps back by more than 5 s): boot time starts again, and so does the epoch
    v.update(_msg("ATTITUDE", time_boot_ms=60_000, roll=0, pitch=0, yaw=0, rollspeed=0, pitchspeed=0, yawspeed=0))
    v.update(_msg("ATTITUDE", time_boot_ms=400, roll=0, pitch=0, yaw=0, rollspeed=0, pitchspeed=0, yawspeed=0),
             wall_ns=wall + 20 * 10**9)
    assert v.boot_time_s == 0.4 and v.stamp_ns() == wall + 20 * 10**9
