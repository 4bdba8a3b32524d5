"""The selection's state machine: cross-check, tracking, switching, release, crop failures."""

from __future__ import annotations

from services.gaze_tasking.selection import Box, FrameBoxes, GazeSelector, SelectionSettings

MS = 1_000_000
W, H = 640, 480
URCHIN = Box(300, 200, 340, 240, "sea_urchin", 0.9)
CUCUMBER = Box(100, 300, 180, 330, "sea_cucumber", 0.95)


def make(settings: SelectionSettings | None = None) -> GazeSelector:
    """A selector that selects on the crop's answer (no dwell): the dwell has its own test."""
    settings = settings or SelectionSettings()
    settings.select_dwell_ms = 0.0
    return GazeSelector(settings)


def frame(seq, t_ms, *boxes):
    return FrameBoxes(seq, t_ms * MS, W, H, tuple(boxes))


def onset_at(sel, box_or_point, t_ms):
    u, v = box_or_point.center if isinstance(box_or_point, Box) else box_or_point
    return sel.onset(u / W, v / H, (t_ms - 200) * MS, t_ms * MS)


def test_a_fixation_on_an_organism_selects_it_and_a_box_away_from_the_gaze_is_rejected():
    sel = make()
    assert onset_at(sel, URCHIN, 0) is None and "before any camera frame" in sel.reason   # nothing on the screen yet
    sel.detections(frame(1, 0, URCHIN, CUCUMBER))
    plan = onset_at(sel, URCHIN, 100)
    assert plan.box == (186, 86, 453, 353)         # the crop centred on the gaze
    chosen = sel.crop_answered(plan, [URCHIN, CUCUMBER], 150 * MS)
    assert chosen.state == "selected" and chosen.box == URCHIN and chosen.via == "crop" and chosen.track_id == 1
    # a fixation 30 px beside the cucumber: the crop finds it, but the gaze is not on it
    other = make()
    other.detections(frame(1, 0, CUCUMBER))
    plan = onset_at(other, (CUCUMBER.x_max + 30, CUCUMBER.y_min), 100)
    assert other.crop_answered(plan, [CUCUMBER], 150 * MS).state == "none"
    assert other.reason == "fixation on no organism"
    noise = Box(*URCHIN.corners, "sea_urchin", 0.1)
    plan = onset_at(other, URCHIN, 300)
    assert other.crop_answered(plan, [noise], 350 * MS).state == "none"   # under min_score: the detector's noise
    # a weak box needs the gaze on it (or 8 px from it); a strong one takes it 24 px away
    beside = (URCHIN.x_max + 15, URCHIN.center[1])
    weak = Box(*URCHIN.corners, "sea_urchin", 0.2)
    assert other.crop_answered(onset_at(other, beside, 500), [weak], 550 * MS).state == "none"
    assert other.crop_answered(onset_at(other, URCHIN, 700), [weak], 750 * MS).state == "selected"
    strong = make()
    strong.detections(frame(1, 0, URCHIN))
    assert strong.crop_answered(onset_at(strong, beside, 100), [URCHIN], 150 * MS).state == "selected"


def test_the_selection_follows_its_organism_and_never_hops_to_a_neighbour():
    sel = make()
    sel.detections(frame(1, 0, URCHIN, CUCUMBER))
    sel.crop_answered(onset_at(sel, URCHIN, 100), [URCHIN], 150 * MS)
    moved = Box(310, 215, 350, 255, "sea_urchin", 0.8)
    near_other = Box(352, 262, 390, 300, "sea_urchin", 0.99)     # stronger, but farther from the track
    now = sel.detections(frame(2, 200, near_other, moved, CUCUMBER))
    assert now.box == moved and now.image_seq == 2
    assert sel.detections(frame(3, 500, CUCUMBER)).state == "selected"   # unseen 0.3 s: still selected
    assert sel.detections(frame(4, 900, CUCUMBER)).state == "lost"       # unseen 0.7 s: lost, held
    back = sel.detections(frame(5, 1000, moved, CUCUMBER))
    assert back.state == "selected" and back.track_id == 1


def test_released_on_a_long_look_away_or_out_of_view_but_not_during_a_capture_run():
    sel = make(SelectionSettings(look_away_s=2.0, lost_release_s=4.0))
    sel.detections(frame(1, 0, URCHIN))
    sel.crop_answered(onset_at(sel, URCHIN, 100), [URCHIN], 100 * MS)
    sel.engaged = True
    assert sel.detections(frame(2, 3000, URCHIN)).state == "selected"   # the servo goes for it
    sel.engaged = False
    released = sel.detections(frame(3, 3100, URCHIN))
    assert released.state == "none" and "looked away" in released.reason
    again = make(SelectionSettings(look_away_s=60.0, lost_release_s=4.0))
    again.detections(frame(1, 0, URCHIN))
    again.crop_answered(onset_at(again, URCHIN, 100), [URCHIN], 100 * MS)
    assert again.tick(4000 * MS).state == "lost"
    assert again.tick(4200 * MS).state == "none" and "out of view" in again.reason


def test_a_fixation_on_another_organism_switches_at_once_but_during_a_capture_run_needs_a_second_look():
    sel = make()
    sel.detections(frame(1, 0, URCHIN, CUCUMBER))
    sel.crop_answered(onset_at(sel, URCHIN, 100), [URCHIN, CUCUMBER], 100 * MS)
    switched = sel.crop_answered(onset_at(sel, CUCUMBER, 400), [URCHIN, CUCUMBER], 400 * MS)
    assert switched.box == CUCUMBER and switched.track_id == 2
    sel.engaged = True                                        # the servo now approaches the cucumber
    glance = sel.crop_answered(onset_at(sel, URCHIN, 800), [URCHIN, CUCUMBER], 800 * MS)
    assert glance.box == CUCUMBER and "look again" in sel.reason
    second = sel.crop_answered(onset_at(sel, URCHIN, 1500), [URCHIN, CUCUMBER], 1500 * MS)
    assert second.box == URCHIN and second.track_id == 3
    # one long look does it too: the close of a fixation of 700 ms or more
    plan = onset_at(sel, CUCUMBER, 2000)
    assert sel.crop_answered(plan, [URCHIN, CUCUMBER], 2000 * MS).box == URCHIN
    assert sel.closed(plan.start_ns, 450.0, 2300 * MS).box == URCHIN
    plan = onset_at(sel, CUCUMBER, 6000)
    sel.crop_answered(plan, [URCHIN, CUCUMBER], 6000 * MS)
    assert sel.closed(plan.start_ns, 900.0, 6700 * MS).box == CUCUMBER


def test_an_unanswered_crop_selects_nothing_unless_fresh_full_frame_boxes_stand_in():
    sel = make(SelectionSettings(use_frame_detections=False))
    sel.detections(frame(1, 0, URCHIN))
    out = sel.crop_answered(onset_at(sel, URCHIN, 100), None, 150 * MS, error="no reply within 1.0 s")
    assert out.state == "none" and "crop unanswered (no reply within 1.0 s)" in sel.reason
    assert sel.counts["crop_failures"] == 1
    stand_in = make()
    stand_in.detections(frame(1, 0, URCHIN))
    assert stand_in.crop_answered(onset_at(stand_in, URCHIN, 100), None, 300 * MS).via == "frame"
    stale = make()
    stale.detections(frame(1, 0, URCHIN))                     # the detector died after this frame
    assert stale.crop_answered(onset_at(stale, URCHIN, 900), None, 900 * MS).state == "none"


def test_a_capture_after_the_selection_left_the_view_ends_it_and_the_pilot_may_release_it():
    sel = make()
    sel.detections(frame(1, 0, URCHIN))
    sel.crop_answered(onset_at(sel, URCHIN, 100), [URCHIN], 100 * MS)
    assert sel.captured(200 * MS).state == "selected"         # still in view: something else was taken
    sel.detections(frame(2, 1200, CUCUMBER))                  # under the bow
    assert sel.captured(1300 * MS).state == "none" and sel.reason == "captured"
    sel.detections(frame(3, 1400, URCHIN))
    sel.crop_answered(onset_at(sel, URCHIN, 1500), [URCHIN], 1500 * MS)
    assert sel.release("released by the pilot").state == "none"


def test_a_look_selects_once_it_has_lasted_300_ms_and_a_shorter_one_never():
    sel = GazeSelector()                       # select_dwell_ms 300
    sel.detections(frame(1, 0, URCHIN, CUCUMBER))
    plan = onset_at(sel, URCHIN, 200)          # the fixation began at 0, detected at 200 ms
    assert sel.crop_answered(plan, [URCHIN], 260 * MS).state == "none" and "lasts 300 ms" in sel.reason
    assert sel.gaze_time(310 * MS).state == "none"             # 310 ms: not proven yet (the margin)
    chosen = sel.gaze_time(323 * MS)
    assert chosen.state == "selected" and chosen.box == URCHIN
    short = GazeSelector()
    short.detections(frame(1, 0, URCHIN))
    plan = onset_at(short, URCHIN, 200)
    short.crop_answered(plan, [URCHIN], 250 * MS)
    assert short.closed(plan.start_ns, 260.0, 270 * MS).state == "none" and "too short" in short.reason
    assert short.gaze_time(600 * MS).state == "none"           # forgotten, not selected later
    late = GazeSelector()                      # the crop answered after the look had lasted 300 ms
    late.detections(frame(1, 0, URCHIN))
    late.gaze_time(400 * MS)
    assert late.crop_answered(onset_at(late, URCHIN, 200), [URCHIN], 400 * MS).state == "selected"
