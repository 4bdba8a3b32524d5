"""Target "gaze": the capture controller goes for the pilot's gaze selection and no other."""

from __future__ import annotations

import pytest

from services.fuzzy_servo.controller import Box, CaptureController, Frame, FuzzyPolicy, GazeTarget, ServoConfig, \
    VehicleView
from services.fuzzy_servo.rules import fixed_rules
from shared.schemas import BoundingBox

WAITING = "waiting for the pilot's gaze selection"


def box(u, v, size=40.0, label="sea_urchin", score=0.9):
    return BoundingBox(x_min=u - size / 2, y_min=v - size / 2, x_max=u + size / 2, y_max=v + size / 2,
                       label=label, score=score)


def selection(b, track=1, seq=None, t=None, range_m=None, state="selected"):
    return GazeTarget(track_id=track, box=Box.of(b), width=640, height=480, image_seq=seq, image_stamp_s=t,
                      range_m=range_m, state=state)


class Run:
    """Frames at 10 Hz with the selection of the same frame (``gaze(seq, t)``) or a fixed one."""

    def __init__(self, controller, vehicle=None):
        self.c, self.t, self.seq = controller, 0.0, 0
        self.vehicle = vehicle or VehicleView(5.0, 90.0, 0.0)

    def frame(self, boxes, gaze=None, dt=0.1):
        self.t += dt
        self.seq += 1
        g = gaze(self.seq, self.t) if callable(gaze) else gaze
        return self.c.step(self.t, Frame(boxes, 640, 480, self.t, self.seq, image_seq=self.seq), self.vehicle, g)


def controller(mode="gaze", **overrides):
    c = CaptureController(FuzzyPolicy(fixed_rules()), ServoConfig(**overrides))
    c.enable(0.0, VehicleView(5.0, 90.0, 0.0))
    c.set_target_mode(mode)
    return c


# A weaker organism high in the image, and a nearer, stronger, more central one inside the
# servo's own tracking gate (0.22 of the diagonal, 176 px): the one target "any" takes.
SELECTED = dict(u=380.0, v=240.0, size=30.0, score=0.6)
OTHER = dict(u=330.0, v=330.0, size=60.0, score=0.95)


def scene(shift=0.0):
    a = box(SELECTED["u"] + shift, SELECTED["v"] + shift, SELECTED["size"], score=SELECTED["score"])
    b = box(OTHER["u"], OTHER["v"], OTHER["size"], label="sea_cucumber", score=OTHER["score"])
    return a, b


def test_target_any_takes_the_nearer_stronger_organism():
    run = Run(controller("any"))
    for _ in range(3):
        out = run.frame(list(scene()))
    assert out.phase == "approach" and out.target.center == pytest.approx((OTHER["u"], OTHER["v"]))


def test_the_selected_organism_is_approached_and_a_nearer_stronger_one_ignored():
    c = controller()
    run = Run(c)
    outs = []
    for k in range(12):
        a, b = scene(shift=4.0 * k)     # the selected one moves in the image as the vehicle turns
        # the selection comes from the frame before (gaze tasking answers each frame after the servo)
        prev = box(SELECTED["u"] + 4.0 * (k - 1), SELECTED["v"] + 4.0 * (k - 1), SELECTED["size"])
        outs.append(run.frame([b, a], selection(prev, seq=run.seq, t=run.t)))
    assert outs[-1].phase == "approach"
    assert all(o.target is None or o.target.label == "sea_urchin" for o in outs)
    assert outs[-1].target.center == pytest.approx((SELECTED["u"] + 44.0, SELECTED["v"] + 44.0))
    assert outs[-1].axes[3] > 0      # steering right, towards it (the other one is left of it)
    assert "gaze selection acquired (track 1)" in outs[-1].reason

    # gaze tasking loses it (state lost): the servo never takes the other one, nearer and stronger
    lost = selection(scene(44.0)[0], state="lost", seq=run.seq, t=run.t)
    outs = [run.frame([scene()[1]], lost) for _ in range(20)]
    assert all(o.target is None or o.target.label == "sea_urchin" for o in outs)
    assert outs[-1].phase == "search" and outs[-1].target is None
    assert "lost" in outs[-1].reason


def test_the_match_is_the_box_itself_in_the_selections_frame_else_the_nearest_in_the_gate():
    c = controller()
    a, b = scene()
    frame = Frame([a, b], 640, 480, 1.0, 7, image_seq=7)
    boxes = c.sanitize(frame)
    same = selection(a, seq=7, t=1.0)
    assert c.match_selection(boxes, frame, same).center == pytest.approx((SELECTED["u"], SELECTED["v"]))
    # from an older frame, moved by less than the gate (0.75 x 30 px, but at least 4 % of 800 px)
    older = selection(box(SELECTED["u"] + 25, SELECTED["v"], SELECTED["size"]), seq=6, t=0.9)
    assert c.match_selection(boxes, frame, older).center == pytest.approx((SELECTED["u"], SELECTED["v"]))
    # far from every box: nothing; too old, or lost: nothing, even on the box itself
    assert c.match_selection(boxes, frame, selection(box(100, 100, 30), seq=6, t=0.9)) is None
    assert c.match_selection(boxes, frame, selection(a, seq=1, t=0.2)) is None
    assert c.match_selection(boxes, frame, selection(a, seq=7, t=1.0, state="lost")) is None
    # a selection in another image size is scaled to the servo's grid
    big = GazeTarget(1, Box(2 * a.x_min, 2 * a.y_min, 2 * a.x_max, 2 * a.y_max, "sea_urchin"), 1280, 960, 7, 1.0)
    assert c.match_selection(boxes, frame, big).center == pytest.approx((SELECTED["u"], SELECTED["v"]))


def test_without_a_selection_it_searches_acquires_nothing_and_says_it_waits():
    run = Run(controller())
    outs = [run.frame(list(scene())) for _ in range(30)]
    assert all(o.phase == "search" and o.target is None for o in outs)
    assert all(WAITING in o.reason for o in outs)
    assert any(abs(o.axes[0]) > 0 or abs(o.axes[3]) > 0 for o in outs)   # it moves on: new ground for the pilot


def test_a_new_selection_switches_the_target():
    c = controller()
    run = Run(c)
    a, b = scene()
    for _ in range(3):
        out = run.frame([a, b], lambda seq, t: selection(a, track=1, seq=seq, t=t))
    assert out.phase == "approach" and out.target.label == "sea_urchin"
    outs = [run.frame([a, b], lambda seq, t: selection(b, track=2, seq=seq, t=t)) for _ in range(3)]
    assert outs[-1].phase == "approach" and outs[-1].target.label == "sea_cucumber"
    assert "new gaze selection (track 2): switching to it" in [why for *_, why in c.transitions]


def test_a_released_selection_goes_back_to_search():
    c = controller()
    run = Run(c)
    a, b = scene()
    for _ in range(3):
        out = run.frame([a, b], lambda seq, t: selection(a, seq=seq, t=t))
    assert out.phase == "approach"
    outs = [run.frame([a, b], None) for _ in range(10)]
    assert all(o.phase == "search" and o.target is None for o in outs)
    assert "the gaze selection was released" in outs[0].reason and WAITING in outs[-1].reason


def test_the_absorption_run_finishes_whatever_the_selection_does():
    c = controller()
    c.phase, c.phase_since, c.absorb_run_s = "absorb", 0.0, 1.0
    assert c.step(0.5, None, VehicleView(5.0, 90.0, 0.0), None).phase == "absorb"
    c.notify_capture()
    c.step(0.6, None, VehicleView(5.0, 90.0, 0.0), selection(box(100, 100), track=5))
    out = c.step(0.7, None, VehicleView(5.0, 90.0, 0.0), None)
    assert out.phase == "search" and c.captured == 1


@pytest.mark.parametrize("size, selection_range, pump", [
    (20.0, 0.5, True),     # box range 1.43 m: too far for the pump by itself; the selection says 0.5 m
    (60.0, 1.5, False),    # box range 0.48 m: the pump would run; the selection says 1.5 m
    (20.0, None, False),   # no range in the selection: the box's range
    (60.0, None, True),
])
def test_the_selections_range_replaces_the_box_range_for_the_pump(size, selection_range, pump):
    cfg = ServoConfig()
    # At capture depth over a DVL-measured floor: depth + 0.127 m + altitude - 0.29 m = depth.
    altitude = cfg.mouth_clearance_m + cfg.mouth_below_center_m - cfg.altitude_sensor_below_center_m
    vehicle = VehicleView(5.0, 90.0, 0.0, 0.0, altitude_m=altitude)
    target = box(320, 300, size)      # central, above the desirable area: "approaching"
    probe = CaptureController(FuzzyPolicy(fixed_rules()), cfg)
    assert probe.range_estimate(probe.sanitize(Frame([target], 640, 480, 0, 0))[0]) == \
        pytest.approx(1.43 if size == 20 else 0.48, abs=0.01)

    def run(mode):
        c = controller(mode)
        r = Run(c, vehicle)
        outs = [r.frame([target], lambda seq, t: selection(target, seq=seq, t=t, range_m=selection_range))
                for _ in range(6)]
        assert outs[-1].phase == "approach" and outs[-1].area == "approaching" and abs(outs[-1].e_d) < 0.02
        return outs[-1].pump

    assert run("gaze") is pump
    assert run("any") is (size == 60.0)    # target any: the box's range, whatever the selection says


def test_a_bad_target_mode_is_refused():
    with pytest.raises(ValueError):
        controller("nearest")


def test_the_early_pump_waits_while_another_organism_lies_nearer():
    """The approach's early pump would take an organism the vehicle runs over on its way to the
    selected one: it waits while one was seen lower in the image within gaze_clear_s."""
    cfg = ServoConfig()
    altitude = cfg.mouth_clearance_m + cfg.mouth_below_center_m - cfg.altitude_sensor_below_center_m
    run = Run(controller(), VehicleView(5.0, 90.0, 0.0, 0.0, altitude_m=altitude))
    target, nearer = box(320, 300, 60), box(200, 440, 30, label="scallop")
    gaze = lambda seq, t: selection(target, seq=seq, t=t)   # noqa: E731
    outs = [run.frame([target, nearer], gaze) for _ in range(6)]
    assert outs[-1].phase == "approach" and outs[-1].target.label == "sea_urchin" and not any(o.pump for o in outs)
    outs = [run.frame([target], gaze) for _ in range(13)]      # gone under the bow: 1.3 s more of waiting
    assert not any(o.pump for o in outs)
    assert run.frame([target], gaze, dt=0.3).pump               # 1.6 s since it was seen
    assert run.frame([target], gaze).pump
