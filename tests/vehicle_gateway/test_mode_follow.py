"""ArduSub's mode following Trepang's: which mode, when to (re)try, what a refusal means."""

from services.vehicle_gateway.mode_follow import RETRY_S, ArduSubModeFollower
from shared.schemas import OperatingMode as M

TABLE = {M.pilot: "MANUAL", M.hybrid: "ALT_HOLD", M.autonomous: "POSHOLD"}


def test_the_table_gives_each_trepang_mode_its_ardusub_mode():
    f = ArduSubModeFollower(TABLE)
    assert [f.desired(m) for m in (M.pilot, M.hybrid, M.autonomous)] == ["MANUAL", "ALT_HOLD", "POSHOLD"]


def test_nothing_to_do_when_off_unknown_right_or_link_down():
    assert ArduSubModeFollower(TABLE, enabled=False).due(10.0, M.hybrid, True, "MANUAL", False) is None
    f = ArduSubModeFollower(TABLE)
    assert f.due(10.0, M.hybrid, False, "MANUAL", False) is None        # link down
    assert f.due(10.0, M.hybrid, True, None, False) is None             # the vehicle's mode not heard yet
    assert f.due(10.0, M.hybrid, True, "ALT_HOLD", False) is None       # already right
    assert f.due(10.0, M.hybrid, True, "MANUAL", True) is None          # an attempt in flight
    assert f.due(10.0, M.hybrid, True, "MANUAL", False) == "ALT_HOLD"


def test_attempts_are_paced_and_a_mode_change_skips_the_pause():
    f = ArduSubModeFollower(TABLE)
    assert f.due(10.0, M.hybrid, True, "MANUAL", False) == "ALT_HOLD"
    assert f.due(10.0 + RETRY_S / 2, M.hybrid, True, "MANUAL", False) is None
    assert f.due(10.0 + RETRY_S, M.hybrid, True, "MANUAL", False) == "ALT_HOLD"
    f.mode_changed()
    assert f.due(10.0 + RETRY_S + 0.04, M.pilot, True, "ALT_HOLD", False) == "MANUAL"


def test_an_operator_override_holds_until_the_trepang_mode_changes():
    f = ArduSubModeFollower(TABLE)
    f.set_override("STABILIZE")
    assert f.desired(M.pilot) == "STABILIZE"
    assert f.due(5.0, M.pilot, True, "STABILIZE", False) is None        # left as the operator set it
    f.mode_changed()
    assert f.desired(M.pilot) == "MANUAL"


def test_outcomes_accepted_unanswered_refused():
    f = ArduSubModeFollower(TABLE)
    assert f.outcome("ALT_HOLD", M.hybrid, True, "MAV_RESULT_ACCEPTED") == "set"
    assert f.outcome("ALT_HOLD", M.hybrid, False, "TIMEOUT") == "resend_set_mode"
    assert f.take_refusal() is None
    assert f.outcome("ALT_HOLD", M.hybrid, False, "MAV_RESULT_DENIED") == "refused"
    reason = f.take_refusal()
    assert reason == "the vehicle refused ALT_HOLD (MAV_RESULT_DENIED): hybrid suspended"
    assert f.take_refusal() is None                                     # handed back once


def test_a_refusal_in_pilot_mode_suspends_nothing():
    f = ArduSubModeFollower(TABLE)
    assert f.outcome("MANUAL", M.pilot, False, "MAV_RESULT_FAILED") == "refused"
    assert f.take_refusal() is None
