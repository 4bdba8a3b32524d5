import time

from shared import schemas as s, topics as t
from tests.helpers import wait_until


def test_fixture_round_trip(make_bus):
    a, b = make_bus("a"), make_bus("b")
    got = []
    b.subscribe(t.CMD_PILOT, got.append)
    time.sleep(0.2)
    a.publish(t.CMD_PILOT, s.Command(surge=0.25))
    wait_until(lambda: got, 5)
    assert got[0].surge == 0.25
