"""Selection by fixation (paper 001 sec. IV-D): the organism the pilot looks at, chosen and kept.

Paper 001 runs its detector only when a fixation is detected, on a 300 x 300 crop centred on
the gaze, and "cross check[s] the bounding box position with the gaze to reject false positive
predictions"; the drone it finds is then selected. On the ROV the pilot looks at organisms on
the video; this module is the selection's state machine, plain Python on plain values (no bus):

* a fixation **onset** (the I-DT's 200 ms window inside sigma_0) asks for a crop around the gaze
  (:meth:`GazeSelector.onset` returns a :class:`CropPlan`), so that its answer is there when the
  look has lasted ``select_dwell_ms`` (300 ms; the gaze samples' stamps say when,
  :meth:`GazeSelector.gaze_time`): a shorter look (a scan, a glance) selects nothing;
* the crop's boxes (:meth:`GazeSelector.crop_answered`) are cross-checked against the gaze: a box
  that contains the gaze point, or lies within ``tolerance_px`` of it, is the organism looked at
  (the nearest such box, then the highest score); a crop with none selects nothing;
* the selection is then **kept on track** by the detector's full-frame boxes
  (:meth:`GazeSelector.detections`): the box nearest the last one inside a gate;
* it ends (``none``) when released: by a fixation that selects **another organism** (at once,
  unless a capture run is going for the current one: then only a second look at the other one
  within ``switch_window_s``, or one look lasting ``switch_dwell_ms``, since a glance at a
  neighbour must not turn the vehicle mid-approach), by a **long look away** (no fixation on it
  for ``look_away_s`` while no capture run goes for it), when it has been **out of view**
  ``lost_release_s``, when it was **captured** (a capture while it is out of view, under the
  bow), or by the pilot (:meth:`GazeSelector.release`, the REST call).

A crop that is never answered (the detector is down or busy) selects nothing and says so in
:attr:`GazeSelector.reason`: a selection never rests on an old picture. With
``use_frame_detections`` the newest full-frame boxes, when fresh, stand in for the crop then.

Times are nanoseconds on the camera's clock (the gaze samples, fixations and detections share it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from services.gaze_tasking.geometry import crop_box, gaze_on_box
from shared.boxes import Box


@dataclass(frozen=True)
class FrameBoxes:
    """The detector's boxes of one camera frame, full-frame pixels."""

    image_seq: int
    stamp_ns: int
    width: int
    height: int
    boxes: tuple[Box, ...]


@dataclass(frozen=True)
class CropPlan:
    """A crop to detect in: around the gaze (``u_px``, ``v_px``) of fixation ``start_ns``."""

    request_id: int
    start_ns: int
    onset_ns: int
    u_px: float
    v_px: float
    box: tuple[int, int, int, int]
    image_seq: int
    width: int
    height: int


@dataclass(frozen=True)
class Selection:
    state: str = "none"            # none | selected | lost
    track_id: int = 0
    box: Box | None = None
    image_seq: int = 0
    image_stamp_ns: int = 0
    width: int = 0
    height: int = 0
    fixation_start_ns: int = 0
    selected_ns: int = 0
    via: str = ""
    reason: str = ""
    crop: tuple[int, int, int, int] | None = None   # the crop it was found in


# A sample this much past the dwell proves the fixation lasted it: the sample that ends a fixation
# reaches the bus just before the fixation's close (two 90 Hz periods).
DWELL_MARGIN_MS = 22.0


@dataclass
class SelectionSettings:
    # The gaze within this of a box still looks at it (camera pixels): a screen tracker is accurate
    # to 0.5-1 deg, and 1 deg of the pilot's view is 16 px of a 640 px picture on a 60 cm screen at
    # 65 cm (the simulated operator's geometry); a fixation also scatters about the organism.
    tolerance_px: float = 24.0
    # A look selects once it has lasted this long: the I-DT's 200 ms onset starts the crop, and
    # a scan of the seabed (fixations of 200-300 ms that land near an organism by chance) selects
    # nothing. A pilot who means an organism looks at it longer.
    select_dwell_ms: float = 300.0
    # The cross-check with the gaze is the filter against false positives, so a box may be weaker than
    # the servo needs to acquire a target on its own (0.5): the shipped detector scores organisms at
    # 1-2 m 0.2-0.6 in crops, and its clutter boxes (rocks, shells, large smears) mostly under 0.2.
    min_score: float = 0.15
    strong_score: float = 0.5            # from this score on, the whole tolerance (weaker: less, see _tolerance)
    gate_fraction: float = 0.08          # tracking gate: this share of the image diagonal ...
    gate_box_sizes: float = 0.75         # ... or this many box sizes, whichever is larger
    lost_after_s: float = 0.6            # unseen this long: lost (still held)
    lost_release_s: float = 10.0         # out of view this long: released
    look_away_s: float = 6.0             # no fixation on it this long (no capture run going): released
    switch_window_s: float = 3.0         # during a capture run: a second look at another organism within this
    switch_dwell_ms: float = 700.0       # ... or one look this long switches to it
    frame_max_age_s: float = 0.5         # full-frame boxes older than this never stand in for a crop
    use_frame_detections: bool = True    # the newest full-frame boxes stand in for an unanswered crop


@dataclass
class _Pending:
    box: Box
    start_ns: int
    first_ns: int
    crop: tuple[int, int, int, int] | None = None


@dataclass
class GazeSelector:
    settings: SelectionSettings = field(default_factory=SelectionSettings)
    selection: Selection = field(default_factory=Selection)
    reason: str = "no fixation yet"
    engaged: bool = False                # a capture run goes for the selection (the servo approaches it)
    # A box an organism of its class could make where it lies (its size against its range on the
    # seabed): the service gives one that knows the vehicle's pose; None takes every box.
    plausible: Callable[[Box, int, int], bool] | None = None
    counts: dict = field(default_factory=lambda: {"onsets": 0, "crops": 0, "crop_failures": 0, "selections": 0,
                                                  "empty_fixations": 0, "releases": 0, "switch_waits": 0})
    _frame: FrameBoxes | None = None
    _picture: tuple[int, int, int, int] | None = None   # the newest camera frame: seq, stamp, width, height
    _next_request: int = 1
    _track_counter: int = 0
    _last_seen_ns: int = 0
    _last_look_ns: int = 0
    _pending: _Pending | None = None
    _candidate: tuple[CropPlan, Box, str] | None = None   # an organism looked at, waiting for the dwell
    _gaze_ns: int = 0                                      # the newest gaze sample's stamp
    last_looked_at: Box | None = None    # the organism the last answered crop found at the gaze (None: none)

    # ------------------------------------------------------------------ fixations
    def onset(self, u: float, v: float, start_ns: int, onset_ns: int) -> CropPlan | None:
        """A fixation was detected at normalised (u, v): the crop to detect in, or None when no
        frame has been seen yet (its size is unknown)."""
        self.counts["onsets"] += 1
        picture = self._picture
        if picture is None:
            self.reason = "fixation before any camera frame: nothing to crop"
            return None
        seq, _, width, height = picture
        u_px, v_px = u * width, v * height
        plan = CropPlan(self._next_request, start_ns, onset_ns, u_px, v_px, crop_box(u, v, width, height), seq,
                        width, height)
        self._next_request += 1
        return plan

    def crop_answered(self, plan: CropPlan, boxes: list[Box] | None, now_ns: int, error: str = "") -> Selection:
        """The crop's boxes (full-frame pixels), or None with the ``error`` when it went unanswered."""
        via = "crop"
        self.last_looked_at = None
        if boxes is None:
            self.counts["crop_failures"] += 1
            boxes = self._fresh_frame_boxes(now_ns)
            if boxes is None:
                self.reason = f"crop unanswered ({error or 'no reply'}): nothing selected"
                return self.selection
            via = "frame"
        else:
            self.counts["crops"] += 1
        looked_at = self.looked_at(plan.u_px, plan.v_px, boxes)
        self.last_looked_at = looked_at
        if looked_at is None:
            self.counts["empty_fixations"] += 1
            self.reason = "fixation on no organism"
            return self.selection
        dwelt_ms = (max(now_ns, self._gaze_ns) - plan.start_ns) / 1e6
        if dwelt_ms + DWELL_MARGIN_MS < self.settings.select_dwell_ms:
            self._candidate = (plan, looked_at, via)
            self.reason = f"on an organism: selected if the look lasts {self.settings.select_dwell_ms:.0f} ms"
            return self.selection
        self._choose(looked_at, plan, now_ns, via)
        return self.selection

    def gaze_time(self, t_ns: int) -> Selection:
        """A gaze sample's stamp: a look at an organism that has now lasted ``select_dwell_ms``
        (its fixation not closed before) selects it."""
        self._gaze_ns = max(self._gaze_ns, t_ns)
        candidate = self._candidate
        if candidate is not None and (t_ns - candidate[0].start_ns) / 1e6 >= self.settings.select_dwell_ms + DWELL_MARGIN_MS:
            self._candidate = None
            self._choose(candidate[1], candidate[0], t_ns, candidate[2])
        return self.selection

    def closed(self, start_ns: int, duration_ms: float, now_ns: int) -> Selection:
        """A fixation closed: a look too short to select is forgotten; a long look at the organism
        waiting to take over switches to it."""
        candidate = self._candidate
        end_ns = start_ns + int(duration_ms * 1e6)
        # Any fixation closing after the candidate's began ends it: with blinks inside, the I-DT
        # reports a fixation as its pieces, whose first may start later than the onset did.
        if candidate is not None and end_ns >= candidate[0].start_ns:
            self._candidate = None
            duration_ms = (end_ns - candidate[0].start_ns) / 1e6
            if duration_ms >= self.settings.select_dwell_ms:
                self._choose(candidate[1], candidate[0], now_ns, candidate[2])
            else:
                self.counts["short_looks"] = self.counts.get("short_looks", 0) + 1
                self.reason = f"a look of {duration_ms:.0f} ms: too short to select"
        pending = self._pending
        if pending is not None and pending.start_ns == start_ns and duration_ms >= self.settings.switch_dwell_ms:
            self._select(pending.box, start_ns, now_ns, "crop", f"looked at another organism for {duration_ms:.0f} ms",
                         pending.crop)
        return self.selection

    def _tolerance(self, score: float) -> float:
        """The cross-check's reach grows with the box's score: a weak box (clutter as often as an
        organism) needs the gaze on it or a third of ``tolerance_px`` from it (the tracker's own
        accuracy), a strong one takes the gaze within the whole ``tolerance_px``."""
        s = self.settings
        if score >= s.strong_score or s.strong_score <= s.min_score:
            return s.tolerance_px
        floor = s.tolerance_px / 3.0   # the tracker's own accuracy (0.5 deg) for the weakest box
        return floor + (s.tolerance_px - floor) * max(0.0, (score - s.min_score) / (s.strong_score - s.min_score))

    def looked_at(self, u_px: float, v_px: float, boxes: list[Box]) -> Box | None:
        """Paper 001's cross-check: the box the gaze is on (inside, or within the tolerance)."""
        near = []
        frame = self._frame
        for b in boxes:
            if b.score < self.settings.min_score:
                continue
            if self.plausible is not None and frame is not None and not self.plausible(b, frame.width, frame.height):
                self.counts["implausible"] = self.counts.get("implausible", 0) + 1
                continue
            d = gaze_on_box(u_px, v_px, b.corners, self._tolerance(b.score))
            if d is not None:
                near.append((d, -b.score, b))
        return min(near, key=lambda t: (t[0], t[1]))[2] if near else None

    # ------------------------------------------------------------------ choosing
    def _choose(self, box: Box, plan: CropPlan, now_ns: int, via: str) -> None:
        current = self.selection
        if current.state != "none" and current.box is not None and self._same(current.box, box, current.width,
                                                                                current.height):
            self._last_look_ns = now_ns
            self._pending = None
            self.reason = "looked at it again"
            return
        if current.state == "none" or not self.engaged:
            self._select(box, plan.start_ns, now_ns, via, "fixation on it", plan.box)
            return
        pending = self._pending
        if (pending is not None and self._same(pending.box, box, plan.width, plan.height)
                and now_ns - pending.first_ns <= self.settings.switch_window_s * 1e9):
            self._select(box, plan.start_ns, now_ns, via, "looked twice at another organism", plan.box)
            return
        self._pending = _Pending(box, plan.start_ns, now_ns, plan.box)
        self.counts["switch_waits"] += 1
        self.reason = "a capture run goes for the selection: look again to switch"

    def _select(self, box: Box, start_ns: int, now_ns: int, via: str, why: str,
                crop: tuple[int, int, int, int] | None = None) -> None:
        # the crop was cut from the newest picture, so the box is in its pixels
        seq, stamp, width, height = self._picture or (0, 0, 0, 0)
        self._track_counter += 1
        self.counts["selections"] += 1
        self._pending = None
        self._last_seen_ns = self._last_look_ns = now_ns
        self.selection = Selection("selected", self._track_counter, box, seq, stamp, width, height, start_ns, now_ns,
                                   via, why, crop)
        self.reason = why

    def release(self, why: str) -> Selection:
        if self.selection.state != "none":
            self.counts["releases"] += 1
        self.selection = Selection(track_id=self.selection.track_id, reason=why)
        self._pending = None
        self.reason = why
        return self.selection

    # ------------------------------------------------------------------ tracking
    def picture(self, image_seq: int, stamp_ns: int, width: int, height: int) -> None:
        """A camera frame on the pilot's screen: what the next crop is cut from."""
        if self._picture is None or stamp_ns >= self._picture[1]:
            self._picture = (image_seq, stamp_ns, width, height)

    def detections(self, frame: FrameBoxes) -> Selection:
        """A detection frame: keep the selection on the box nearest its last one, inside the gate."""
        self._frame = frame
        self.picture(frame.image_seq, frame.stamp_ns, frame.width, frame.height)
        sel = self.selection
        if sel.state == "none" or sel.box is None:
            return sel
        match = self._track(sel.box, frame)
        if match is not None:
            self._last_seen_ns = frame.stamp_ns
            self.selection = replace(sel, state="selected", box=match, image_seq=frame.image_seq,
                                     image_stamp_ns=frame.stamp_ns, width=frame.width, height=frame.height)
        self.tick(frame.stamp_ns)
        return self.selection

    def _track(self, last: Box, frame: FrameBoxes) -> Box | None:
        s = self.settings
        gate = max(s.gate_fraction * math.hypot(frame.width, frame.height), s.gate_box_sizes * last.size)
        lu, lv = last.center
        near = [(math.hypot(b.center[0] - lu, b.center[1] - lv), b) for b in frame.boxes]
        near = [(d, b) for d, b in near if d <= gate and b.score >= 0.5 * s.min_score]
        return min(near, key=lambda t: t[0])[1] if near else None

    def _same(self, a: Box, b: Box, width: int, height: int) -> bool:
        """Two boxes of one organism (a fresh crop box against the tracked one)."""
        gate = max(self.settings.gate_fraction * math.hypot(width, height) * 0.5, 0.5 * max(a.size, b.size))
        return math.hypot(a.center[0] - b.center[0], a.center[1] - b.center[1]) <= gate

    def tick(self, now_ns: int) -> Selection:
        """Time passes: lost after ``lost_after_s`` unseen, released after ``lost_release_s`` or a long look away."""
        s, sel = self.settings, self.selection
        if sel.state == "none":
            return sel
        unseen_s = (now_ns - self._last_seen_ns) / 1e9
        if unseen_s > s.lost_release_s:
            return self.release(f"out of view for {unseen_s:.0f} s")
        if sel.state == "selected" and unseen_s > s.lost_after_s:
            self.selection = replace(sel, state="lost", reason=f"not seen for {unseen_s:.1f} s")
        elif sel.state == "lost" and unseen_s <= s.lost_after_s:
            self.selection = replace(sel, state="selected", reason="back in view")
        away_s = (now_ns - self._last_look_ns) / 1e9
        if not self.engaged and away_s > s.look_away_s:
            return self.release(f"the pilot looked away for {away_s:.0f} s")
        return self.selection

    def captured(self, now_ns: int) -> Selection:
        """A capture: it took the selection if the selection had left the view just before (under
        the bow, as the pipe passes over it); a capture of something still in view did not."""
        sel = self.selection
        if sel.state == "none":
            return sel
        unseen_s = (now_ns - self._last_seen_ns) / 1e9
        if sel.state == "lost" or unseen_s > self.settings.lost_after_s / 2:
            return self.release("captured")
        return sel

    def _fresh_frame_boxes(self, now_ns: int) -> list[Box] | None:
        frame = self._frame
        if not self.settings.use_frame_detections or frame is None:
            return None
        if (now_ns - frame.stamp_ns) / 1e9 > self.settings.frame_max_age_s:
            return None
        return list(frame.boxes)
