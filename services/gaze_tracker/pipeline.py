"""From gaze samples to what the bus carries: fixation events and one gaze map per camera frame.

Plain code, no bus: :mod:`.service` feeds it samples from a source and camera frame stamps
from the bus, and publishes what comes out.

* Every sample goes through :func:`.samples.check_sample` (garbage is counted by kind and
  dropped), then through paper 000's window filter (:class:`.fixation_filter.WindowFilter`,
  sec. II.B) and the fixation detector the settings name (paper 001's I-DT, sec. IV-D, or
  runs of accepted paper-000 windows).
* **Frame alignment.** A camera frame stamped F gets the map of the windows that ended in
  ``[F - frame_window_ms, F]`` (paper 000 aligns images, depth, gaze and joystick at 33 Hz;
  here the camera's own stamps are the reference, whatever its rate). The map is built once
  the gaze has caught up with the frame (a sample stamped at or after F has arrived), so a
  frame never gets a map from half its window; if no sample comes for ``max_wait_s`` of
  camera time the frame gets an empty map (tracking lost), never a NaN one.
* **Clocks.** Samples and frames must be stamped on one clock (the sources convert their
  tracker's clock to the host's; the simulated operator stamps on the camera's). When the
  newest sample and a frame differ by more than ``clock_tolerance_s`` the frame is refused
  (counted, reason said in :attr:`GazePipeline.clock_problem`): a map from the wrong second
  of gaze would teach the encoder the wrong thing, which is worse than no map.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from services.gaze_tracker.fixation_filter import FrameMapper, Paper000Fixations, Paper000Settings, WindowFilter
from services.gaze_tracker.idt import FixationEvent, StreamingIDT
from services.gaze_tracker.samples import RawSample, garbage_kind


@dataclass
class PipelineSettings:
    filter: Paper000Settings = field(default_factory=Paper000Settings)
    fixation_method: str = "idt"          # "idt" (paper 001) or "paper000"
    idt_dispersion_px: float = 10.0
    idt_window_ms: float = 200.0
    idt_dispersion: str = "std"
    idt_invalid: str = "split"            # blinks: "split" (pymovements) or "close"
    video_px: tuple[int, int] = (1920, 1080)
    max_wait_s: float = 0.5
    clock_tolerance_s: float = 1.0
    max_pending_frames: int = 64


@dataclass
class FrameGazeMap:
    """The map of one camera frame (``values`` None: no accepted window in its time)."""

    image_seq: int
    frame_stamp_ns: int
    values: object | None
    samples: int
    accepted_windows: int
    peak_u: float | None
    peak_v: float | None


class GazePipeline:
    def __init__(self, settings: PipelineSettings | None = None) -> None:
        self.settings = s = settings or PipelineSettings()
        self.window_filter = WindowFilter(s.filter)
        self.mapper = FrameMapper(s.filter)
        if s.fixation_method == "idt":
            self.fixations = StreamingIDT(max_dispersion_px=s.idt_dispersion_px, window_ms=s.idt_window_ms,
                                          screen_px=s.video_px, dispersion=s.idt_dispersion,
                                          invalid=s.idt_invalid)
        elif s.fixation_method == "paper000":
            self.fixations = Paper000Fixations(s.filter, s.video_px)
        else:
            raise ValueError(f"fixation_method must be 'idt' or 'paper000', not {s.fixation_method!r}")
        self._frames: collections.deque[tuple[int, int]] = collections.deque()
        self._sample_times: collections.deque[int] = collections.deque()
        self.newest_t_ns: int | None = None
        self.dropped: collections.Counter[str] = collections.Counter()
        self.samples = self.valid_samples = 0
        self.clock_problem = ""

    # ------------------------------------------------------------------ samples
    def push(self, sample: RawSample) -> tuple[bool, list[FixationEvent]]:
        """One sample: (kept, fixation events that closed). Garbage is counted, not kept."""
        kind = garbage_kind(sample, self.newest_t_ns)
        if kind is not None:
            self.dropped[kind] += 1
            return False, []
        self.newest_t_ns = sample.t_ns
        self.samples += 1
        self.valid_samples += bool(sample.valid)
        if sample.valid:
            self._sample_times.append(sample.t_ns)
        fit = self.window_filter.push(sample)
        if fit is not None:
            self.mapper.add(fit)
        return True, self.fixations.push(sample)

    def take_onsets(self) -> list[FixationEvent]:
        """Fixations detected (onset) since the last call: I-DT only; paper 000's runs of
        accepted windows have no onset of their own and report only when they close."""
        take = getattr(self.fixations, "take_onsets", None)
        return take() if take is not None else []

    def flush(self) -> list[FixationEvent]:
        """The fixation still open (the source ended)."""
        return self.fixations.flush()

    # ------------------------------------------------------------------ frames
    def frame(self, image_seq: int, stamp_ns: int) -> None:
        """A camera frame: its map is built by :meth:`ready_maps` once its gaze is in."""
        if len(self._frames) >= self.settings.max_pending_frames:
            self._frames.popleft()
            self.dropped["frame waited too long for gaze (queue full)"] += 1
        self._frames.append((image_seq, stamp_ns))

    def ready_maps(self) -> list[FrameGazeMap]:
        """The maps of the frames whose gaze window is complete (or given up on), oldest first."""
        s = self.settings
        out: list[FrameGazeMap] = []
        while self._frames:
            image_seq, stamp = self._frames[0]
            newest_frame = self._frames[-1][1]
            if self.newest_t_ns is not None and abs(self.newest_t_ns - stamp) > s.clock_tolerance_s * 1e9:
                self._frames.popleft()
                self.dropped["gaze and camera clocks disagree"] += 1
                self.clock_problem = (
                    f"gaze samples are stamped {(self.newest_t_ns - stamp) / 1e9:+.2f} s from the camera frames "
                    f"(more than {s.clock_tolerance_s:g} s): the tracker's clock is not the host's; sync it "
                    "(LSL: time_correction, Tobii: system time stamps) or set the source's clock offset")
                continue
            caught_up = self.newest_t_ns is not None and self.newest_t_ns >= stamp
            given_up = newest_frame - stamp > s.max_wait_s * 1e9
            if not (caught_up or given_up):
                break
            self._frames.popleft()
            self.clock_problem = ""
            out.append(self._map_for(image_seq, stamp))
        return out

    def _map_for(self, image_seq: int, stamp_ns: int) -> FrameGazeMap:
        window_ns = int(self.settings.filter.frame_window_ms * 1e6)
        begin = stamp_ns - window_ns
        while self._sample_times and self._sample_times[0] < begin:
            self._sample_times.popleft()
        samples = sum(1 for t in self._sample_times if t <= stamp_ns)
        fm = self.mapper.map_for_frame(stamp_ns, window_ns)
        return FrameGazeMap(image_seq, stamp_ns, fm.values, samples, fm.accepted_windows, fm.peak_u, fm.peak_v)

