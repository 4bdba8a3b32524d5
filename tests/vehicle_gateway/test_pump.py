"""The pump's demand (controller + operator latch) and its DO_SET_SERVO retries."""

from services.vehicle_gateway.pump import SERVO_RETRY_S, PumpConfig, PumpDriver


def test_the_latch_adds_to_the_controllers_demand_until_released():
    pump = PumpDriver(PumpConfig())
    assert pump.demand(False) is False and pump.demand(True) is True
    pump.latch(True)
    assert pump.demand(False) is True
    pump.latch(False)                      # an operator's "off" does not stop a capture
    assert pump.demand(True) is True and pump.demand(False) is False
    pump.latch(None)
    assert pump.demand(False) is False


def test_button_method_holds_the_configured_button_only_while_on():
    pump = PumpDriver(PumpConfig(method="button", button=9))
    assert pump.buttons(True) == 1 << 9 and pump.buttons(False) == 0
    assert PumpDriver(PumpConfig(method="servo")).buttons(True) == 0
    assert not pump.claim_servo_send(True, link_up=True, now=0.0)   # nothing to send: rides on MANUAL_CONTROL


def test_servo_pwm_is_the_configured_channel_and_pulse():
    pump = PumpDriver(PumpConfig(servo_channel=10, pwm_on=1850, pwm_off=1150))
    assert pump.servo_pwm(True) == (10.0, 1850.0) and pump.servo_pwm(False) == (10.0, 1150.0)


def test_a_change_of_demand_is_sent_once_and_at_once():
    pump = PumpDriver(PumpConfig())
    assert pump.claim_servo_send(False, True, now=100.0)           # unknown state: set it
    pump.servo_result(False, accepted=True)
    assert not pump.claim_servo_send(False, True, now=100.04)      # already set
    assert pump.claim_servo_send(True, True, now=100.08)           # demand changed: no waiting
    assert not pump.claim_servo_send(True, True, now=100.12)       # in flight: not twice


def test_a_refused_command_is_retried_after_the_pause_only():
    pump = PumpDriver(PumpConfig())
    assert pump.claim_servo_send(True, True, now=10.0)
    pump.servo_result(True, accepted=False)
    assert not pump.claim_servo_send(True, True, now=10.0 + SERVO_RETRY_S / 2)
    assert pump.claim_servo_send(True, True, now=10.0 + SERVO_RETRY_S)
    pump.servo_result(True, accepted=True)
    assert pump.sent is True and not pump.claim_servo_send(True, True, now=20.0)


def test_nothing_is_sent_while_the_link_is_down_or_without_a_pump():
    pump = PumpDriver(PumpConfig())
    assert not pump.claim_servo_send(True, link_up=False, now=0.0)
    assert pump.sent is None                                        # still unknown: sent when the link is up
    assert pump.claim_servo_send(True, link_up=True, now=0.1)
    assert not PumpDriver(PumpConfig(method="none")).claim_servo_send(True, True, 0.0)
