"""``make demo-gaze`` / ``trepang demo --gaze``: task the ROV by looking (paper 001 on the ROV).

The whole stack on the simulator (router, simulator, gateway, control plane, the shipped detector,
the fuzzy servo, the gaze tracker's simulated operator, gaze tasking), flown through the API and
the bus as a pilot with an eye tracker flies it:

1. start the stack; arm; hybrid at the start depth (depth and heading held);
2. **look at an organism**: the pilot picks one of those in the picture that the servo would not
   take by itself (the farthest from where it looks for a new target) and looks at it: the
   simulated operator's eyes are told which (``gaze/target``, its box as the picture shows it, as
   `trepang gaze demos`' scripted pilot tells them). Gaze tasking selects it: the mission waits
   for a ``gaze/selection`` on that organism (the simulator's truth names it: reporting only);
3. **capture it**: ``PUT /api/v1/mode {"mode": "autonomous", "controller": "fuzzy", "target":
   "gaze"}``; the servo goes for the selection and no other; the capture event must name the
   looked-at organism;
4. **look at a spot, go there**: back in hybrid, the pilot looks at a spot on the seabed ahead
   (a fixed place in the picture while depth and heading are held) until gaze tasking offers a
   waypoint (``gaze/waypoint``), confirms it (``POST /api/v1/goto {"source": "gaze"}``) and the
   vehicle drives there and holds; the distance from the waypoint to where the vehicle stops
   (truth) is reported;
5. disarm. A contact sheet of the operator's view (the picture with the gaze, the crop around the
   fixation and the selection drawn) is written to ``runs/demo-gaze-<time>/sheet.png``.

Simulated time throughout (``missions.demo``'s clock); exit 0 only when every phase passed.
"""

from __future__ import annotations

import collections
import json
import secrets
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from missions.demo import STACK_ENV, Mission, PhaseFailed, phase_arm, phase_stack, run_phases, wait_for
from shared.boxes import iou
from shared.launcher import Launcher, free_port
from shared.registry import discover

NEEDED = ["simulator", "vehicle_gateway", "control_plane", "detector", "fuzzy_servo", "gaze_tracker", "gaze_tasking"]
DEFAULT_SEED = 6            # eight organisms in the first picture
SELECT_TIMEOUT_S = 30.0
CAPTURE_TIMEOUT_S = 120.0
WAYPOINT_TIMEOUT_S = 20.0
GOTO_TIMEOUT_S = 60.0
SPOT_PX = (400.0, 330.0)    # where in the 640 x 480 picture the pilot looks for the goto
SHEET_FRAMES = 8
HOLD_S = 5.0                # simulated seconds the vehicle is watched holding at the waypoint
RISE_M = 1.5                # after the capture, up this much before looking at the seabed ahead


class GazeDemo:
    """What the mission sees on the bus (the pilot's screen), kept for the phases and the sheet."""

    def __init__(self, m: Mission) -> None:
        from shared import topics
        from shared.schemas import SelectedTarget

        self.m, self.topics, self.SelectedTarget = m, topics, SelectedTarget
        self.lock = threading.Lock()
        self.truth = m.bus.latest(topics.SIM_TRUTH)
        self.selections: list = []
        self.waypoints: list = []
        self.captures: list = []
        self.gaze = collections.deque(maxlen=60)
        self.frames: list = []            # (stamp, jpeg, gaze points, selection, fixation)
        self.fixation = None
        self.intent = m.bus.publisher(topics.GAZE_TARGET)
        m.bus.subscribe(topics.GAZE_SELECTION, self._on_selection)
        m.bus.subscribe(topics.GAZE_WAYPOINT, self.waypoints.append)
        m.bus.subscribe(topics.CAPTURE, self.captures.append)
        m.bus.subscribe(topics.GAZE_SAMPLE, lambda s: s.valid and self.gaze.append((s.u, s.v)))
        m.bus.subscribe(topics.GAZE_FIXATION, self._on_fixation)
        m.bus.subscribe(topics.CAMERA_FORWARD, self._on_frame)
        self._next_frame = 0.0
        self.look_at = None               # the box the pilot means to look at, refreshed from the truth

    def _on_selection(self, sel) -> None:
        with self.lock:
            self.selections.append(sel)

    def _on_fixation(self, fix) -> None:
        if fix.phase == "onset":
            self.fixation = fix

    def _on_frame(self, header, jpeg: bytes) -> None:
        now = time.monotonic()
        if now < self._next_frame:
            return
        self._next_frame = now + 0.5
        with self.lock:
            sel = self.selections[-1] if self.selections else None
            self.frames.append((header.stamp_ns, jpeg, list(self.gaze)[-27:], sel, self.fixation))
            del self.frames[:-400]

    def look(self, box) -> None:
        self.intent.put(self.SelectedTarget(image_seq=0, box=box, reason="the pilot looks at it"))

    def truth_box(self, object_id: int):
        truth = self.truth.get()
        return None if truth is None else next((b for b in truth.boxes if b.object_id == object_id), None)


def _own_pick_cost(b, width: float = 640.0, height: float = 480.0) -> float:
    """How far a box is from where the servo looks for a new target (low in the picture, central)."""
    u, v = 0.5 * (b.x_min + b.x_max), 0.5 * (b.y_min + b.y_max)
    return abs(u - width / 2) / width + 0.7 * abs(v - 0.88 * height) / height


def _overlaps(a, b) -> bool:
    return iou(a, b) > 0.0


def phase_hold(m: Mission) -> str:
    t = m.tele()
    m.ok("PUT", "mode", {"mode": "hybrid", "depth_m": t.depth_m, "heading_deg": t.heading_deg})
    return f"hybrid at {t.depth_m:.2f} m, heading {t.heading_deg:.0f} deg"


def phase_select(m: Mission) -> str:
    g: GazeDemo = m.results["gaze_demo"]
    wait_for(m, lambda: g.truth.get() is not None and len(g.truth.get().boxes) >= 2, 10.0, "organisms in the picture")
    boxes = [b for b in g.truth.get().boxes if (b.x_max - b.x_min) * (b.y_max - b.y_min) >= 150]
    if len(boxes) < 2:
        raise PhaseFailed("fewer than two organisms big enough to look at in the picture")
    chosen = max(boxes, key=_own_pick_cost)
    g.chosen = chosen.object_id
    m.say(f"  the pilot looks at organism {chosen.object_id} ({chosen.label}) among {len(boxes)}")
    started = m.sim_now()

    def selected() -> bool:
        box = g.truth_box(g.chosen) or chosen
        g.look(box)
        with g.lock:
            sel = g.selections[-1] if g.selections else None
        return sel is not None and sel.state == "selected" and sel.box is not None and _overlaps(sel.box, box)

    wait_for(m, selected, SELECT_TIMEOUT_S, f"gaze tasking to select organism {chosen.object_id}")
    sel = g.selections[-1]
    m.results["selection"] = {"object_id": chosen.object_id, "label": sel.label, "range_m": sel.range_m,
                              "via": sel.via, "after_s": m.sim_now() - started,
                              "onset_to_selection_ms": (sel.selected_stamp_ns - sel.fixation_start_ns) / 1e6}
    return (f"selected organism {chosen.object_id} ({sel.label}, {sel.via}) {m.sim_now() - started:.1f} s after "
            f"the pilot began to look, range {sel.range_m:.2f} m" if sel.range_m else "selected")


def phase_capture(m: Mission) -> str:
    g: GazeDemo = m.results["gaze_demo"]
    before = len(g.captures)
    m.ok("PUT", "mode", {"mode": "autonomous", "controller": "fuzzy", "target": "gaze"})
    started = m.sim_now()

    def captured() -> bool:
        box = g.truth_box(g.chosen)
        if box is not None:
            g.look(box)   # the pilot watches the organism on its way (the operator follows the servo's target)
        mode = m.ok("GET", "mode")
        if mode["mode"] != "autonomous":
            raise PhaseFailed(f"autonomous mode ended: {mode['reason']}")
        return len(g.captures) > before

    wait_for(m, captured, CAPTURE_TIMEOUT_S, "the capture of the looked-at organism")
    event = g.captures[-1]
    m.results["capture"] = {"object_id": event.object_id, "label": event.label, "time_s": m.sim_now() - started}
    if event.object_id != g.chosen:
        raise PhaseFailed(f"captured organism {event.object_id}, not the looked-at {g.chosen}")
    return f"captured the looked-at organism {event.object_id} ({event.label}) in {m.sim_now() - started:.0f} s"


def phase_goto(m: Mission) -> str:
    from shared.schemas import BoundingBox

    g: GazeDemo = m.results["gaze_demo"]
    t = m.tele()
    # up off the sand the capture left it on, to see the seabed ahead (hybrid brings it to depth)
    survey_depth = max(1.0, t.depth_m - RISE_M)
    m.ok("PUT", "mode", {"mode": "hybrid", "depth_m": survey_depth, "heading_deg": t.heading_deg})
    wait_for(m, lambda: abs(m.tele().depth_m - survey_depth) < 0.15, 20.0, f"the vehicle up at {survey_depth:.1f} m")
    m.pause(1.0)
    before = len(g.waypoints)
    u, v = _clear_spot(g.truth.get().boxes if g.truth.get() is not None else [])
    m.say(f"  the pilot looks at the seabed at ({u:.0f}, {v:.0f}) px")
    spot = BoundingBox(x_min=u - 4, y_min=v - 4, x_max=u + 4, y_max=v + 4, label="seabed")

    def offered() -> bool:
        g.look(spot)
        return len(g.waypoints) > before and g.waypoints[-1].clipped is False

    wait_for(m, offered, WAYPOINT_TIMEOUT_S, "a waypoint from a look at the seabed")
    wp = g.waypoints[-1].waypoint
    status, reply = m.call("POST", "goto", {"source": "gaze"})
    if status != 200:
        raise PhaseFailed(f"POST /api/v1/goto -> {status}: {reply.get('detail', reply)}")
    m.say(f"  goto confirmed: {wp.distance_m:.2f} m away ({wp.frame} frame)")
    wait_for(m, lambda: m.tele().goto_state == "arrived", GOTO_TIMEOUT_S, "the vehicle at the waypoint")
    arrived = m.sim_now()
    wait_for(m, lambda: m.sim_now() > arrived + HOLD_S, HOLD_S + 5.0, "the hold")
    t = m.tele()
    position = m.position()
    drift = None   # how far the autopilot's dead reckoning is off the simulator's truth by now (report only)
    if position is not None and t.position is not None and t.position.valid:
        drift = ((position[0] - t.position.north_m) ** 2 + (position[1] - t.position.east_m) ** 2) ** 0.5
    m.results["goto"] = {"distance_m": wp.distance_m, "frame": wp.frame, "held_from_waypoint_m": t.goto_distance_m,
                         "estimate_drift_m": drift, "state": t.goto_state}
    return (f"drove {wp.distance_m:.2f} m to the looked-at spot and holds {t.goto_distance_m or 0.0:.2f} m from it "
            f"by the position estimate" + (f" (which has drifted {drift:.2f} m from the truth)" if drift is not None
                                          else ""))


def _clear_spot(boxes) -> tuple[float, float]:
    """A place on the seabed ahead, in the lower middle of the picture, as far from every organism
    as it can be (a look there must not select one)."""
    candidates = [(u, v) for u in range(200, 460, 20) for v in range(290, 400, 20)]

    def clearance(p) -> float:
        return min([((p[0] - 0.5 * (b.x_min + b.x_max)) ** 2 + (p[1] - 0.5 * (b.y_min + b.y_max)) ** 2) ** 0.5
                    for b in boxes] or [1e9])

    return max(candidates, key=lambda p: (min(clearance(p), 80.0), -abs(p[0] - SPOT_PX[0]) - abs(p[1] - SPOT_PX[1])))


def phase_disarm(m: Mission) -> str:
    m.ok("PUT", "mode", {"mode": "pilot"})
    m.ok("POST", "disarm")
    return "disarmed"


PHASES = [("stack", phase_stack), ("arm", phase_arm), ("hybrid", phase_hold), ("look at an organism", phase_select),
          ("capture it", phase_capture), ("look at a spot, go there", phase_goto), ("disarm", phase_disarm)]


def save_sheet(g: GazeDemo, path: Path) -> str:
    """The operator's view: frames with the last 0.3 s of gaze, the fixation, its crop and the selection."""
    import cv2
    import numpy as np

    with g.lock:
        frames = list(g.frames)
    if not frames:
        return "no frames"
    picks = [frames[round(i * (len(frames) - 1) / max(1, SHEET_FRAMES - 1))] for i in range(min(SHEET_FRAMES, len(frames)))]
    tiles = []
    for stamp, jpeg, gaze, sel, fix in picks:
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        h, w = img.shape[:2]
        for u, v in gaze:
            cv2.circle(img, (int(u * w), int(v * h)), 2, (0, 200, 255), -1)
        if fix is not None:
            cv2.circle(img, (int(fix.u * w), int(fix.v * h)), 14, (0, 255, 255), 1)
        if sel is not None and sel.state != "none" and sel.box is not None:
            b = sel.box
            if sel.crop is not None:
                c = sel.crop
                cv2.rectangle(img, (int(c.x_min), int(c.y_min)), (int(c.x_max), int(c.y_max)), (255, 200, 0), 1)
            cv2.rectangle(img, (int(b.x_min), int(b.y_min)), (int(b.x_max), int(b.y_max)), (0, 255, 0), 2)
            text = f"{sel.label} #{sel.track_id}" + (f" {sel.range_m:.2f} m" if sel.range_m else "")
            cv2.putText(img, text, (int(b.x_min), max(12, int(b.y_min) - 5)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 255, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"t {stamp / 1e9 % 1000:7.1f} s", (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + 4]) for i in range(0, len(tiles), 4)]
    sheet = np.vstack(rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet)
    return str(path)


def main(args) -> int:
    from shared.bus import open_bus
    from shared.settings import BusSettings
    from shared import topics

    specs = discover()
    missing = [name for name in NEEDED if name not in specs]
    if missing:
        print(f"[demo-gaze] cannot fly: {', '.join(missing)} not installed", file=sys.stderr)
        return 2
    port, mavlink_port = free_port(), free_port()
    token = secrets.token_urlsafe(24)
    router = f"tcp/127.0.0.1:{free_port()}"
    seed = DEFAULT_SEED if getattr(args, "seed", None) is None else int(args.seed)
    speedup = float(getattr(args, "speedup", None) or 1.0)
    env = {"TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN": token,
           "TREPANG_STATE_DIR": tempfile.mkdtemp(prefix="trepang-demo-gaze-"),
           "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{mavlink_port}"]),
           "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mavlink_port}",
           "TREPANG_SIMULATOR_SEED": str(seed), "TREPANG_SIMULATOR_START_NEAR": "facing", **STACK_ENV}
    print(f"[demo-gaze] scene seed {seed}; starting {', '.join(NEEDED)}", flush=True)
    launcher = Launcher([specs[n] for n in NEEDED], router, env=env, vehicle="demo", quiet=True, speedup=speedup)
    launcher.start()
    bus = mission = None
    passed = False
    try:
        bus = open_bus(BusSettings(connect=[router]), "demo", "demo")
        mission = Mission(launcher, f"http://127.0.0.1:{port}", token, bus, float(getattr(args, "timeout", 420.0)),
                          seed=seed, speedup=speedup)
        mission.telemetry = bus.latest(topics.TELEMETRY)
        bus.subscribe(topics.TELEMETRY, mission.on_telemetry)
        mission.truth = bus.latest(topics.SIM_TRUTH)
        mission.results["gaze_demo"] = GazeDemo(mission)
        passed = run_phases(mission, PHASES)
    except KeyboardInterrupt:
        print("[demo-gaze] interrupted", file=sys.stderr)
    finally:
        if mission is not None and not passed:
            try:
                mission.call("POST", "disarm", timeout=3.0)
            except Exception:
                pass
        out_dir = Path(getattr(args, "out", None) or "runs") / time.strftime("demo-gaze-%Y%m%d-%H%M%S")
        sheet = save_sheet(mission.results["gaze_demo"], out_dir / "sheet.png") if mission is not None \
            and "gaze_demo" in mission.results else "not drawn"
        if bus is not None:
            bus.close()
        launcher.stop()
    print(summary(mission, passed, sheet))
    return 0 if passed else 1


def summary(m: Mission | None, passed: bool, sheet: str) -> str:
    r: dict[str, Any] = m.results if m is not None else {}
    lines = ["", "=== gaze demo summary ==="]
    sel, cap, goto = r.get("selection"), r.get("capture"), r.get("goto")
    if sel:
        lines.append(f"  selected by looking          organism {sel['object_id']} ({sel['label']}, {sel['via']}), "
                     f"onset to selection {sel['onset_to_selection_ms']:.0f} ms, range "
                     + (f"{sel['range_m']:.2f} m" if sel["range_m"] else "-"))
    if cap:
        lines.append(f"  captured                     organism {cap['object_id']} ({cap['label']}) in {cap['time_s']:.0f} s")
    if goto:
        held = goto["held_from_waypoint_m"]
        lines.append(f"  gaze goto                    {goto['distance_m']:.2f} m; holds "
                     + (f"{held:.2f} m from the waypoint" if held is not None else "(no position estimate)")
                     + (f"; dead reckoning {goto['estimate_drift_m']:.2f} m off the truth"
                        if goto["estimate_drift_m"] is not None else ""))
    lines.append(f"  the operator's view          {sheet}")
    lines.append(f"  result: {'SUCCESS' if passed else 'FAILED' + (' in ' + r['failed_phase'] if 'failed_phase' in r else '')}")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m missions.gaze_demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=None, help=f"scene seed (default {DEFAULT_SEED})")
    parser.add_argument("--speedup", type=float, default=1.0, help="run the stack this many times faster")
    parser.add_argument("--timeout", type=float, default=420.0, help="give up after this many simulated seconds")
    parser.add_argument("--out", default="runs", help="folder for the contact sheet")
    sys.exit(main(parser.parse_args()))
