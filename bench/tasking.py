"""Gaze tasking on the running stack (`make bench-tasking`): fixation onset -> selection, measured.

The demo's stack (router, simulator facing an organism, vehicle gateway, control plane, the
shipped detector on one torch thread, the fuzzy servo, the gaze tracker's simulated operator and
gaze tasking), all real processes at real time. This process stands in for the pilot's intent:
every ``--dwell`` seconds it names another organism in the picture on ``gaze/target`` (the
simulated operator then mostly looks at it, as `trepang gaze demos`' scripted pilot makes it),
and records every ``gaze/fixation``, ``gaze/selection`` and ``gaze/truth``.

For each new selection: **onset -> selection** on the gaze clock (the selection's stamp minus its
fixation's first sample: the I-DT's 200 ms, the 300 ms look, the crop's round trip and the
bus; target p95 under 400 ms), and the **crop's share** on this host's clock (the selection's
receipt minus the receipt of its fixation's onset event). Beside them the detector's crop
inference time from its stats, and whether each selection was the organism the eye was on
(``gaze/truth``, for the report).

    python bench/tasking.py [--seconds 120] [--dwell 6]

Exits 1 when the target is missed.
"""

from __future__ import annotations

import argparse
import json
import secrets
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import verdict  # noqa: E402

STACK = ["simulator", "vehicle_gateway", "control_plane", "detector", "fuzzy_servo", "gaze_tracker", "gaze_tasking"]
TARGET_P95_MS = 400.0


def run(seconds: float, dwell_s: float, seed: int) -> dict:
    from shared import topics
    from shared.bus import open_bus
    from shared.launcher import Launcher, free_port
    from shared.registry import discover
    from shared.schemas import SelectedTarget
    from shared.settings import BusSettings

    specs = discover()
    router = f"tcp/127.0.0.1:{free_port()}"
    mavlink = free_port()
    env = {"TREPANG_CONTROL_PLANE_PORT": str(free_port()), "TREPANG_CONTROL_PLANE_TOKEN": secrets.token_urlsafe(24),
           "TREPANG_STATE_DIR": tempfile.mkdtemp(prefix="trepang-bench-tasking-"),
           "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{mavlink}"]),
           "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mavlink}", "TREPANG_SIMULATOR_SEED": str(seed),
           "TREPANG_SIMULATOR_START_NEAR": "facing", "TREPANG_DETECTOR_THREADS": "1",
           "TREPANG_DETECTOR_SCORE_THRESHOLD": "0.1", "TREPANG_GAZE_TRACKER_SOURCE": "sim"}
    launcher = Launcher([specs[n] for n in STACK], router, env=env, vehicle="benchtask", quiet=True)
    onsets, selections, truths, stats = {}, [], [], {}
    launcher.start()
    bus = None
    try:
        bus = open_bus(BusSettings(connect=[router]), "benchtask", "bench")
        truth = bus.latest(topics.SIM_TRUTH)
        bus.subscribe(topics.GAZE_FIXATION, lambda f: f.phase == "onset" and onsets.setdefault(
            f.start_ns, time.monotonic()))
        bus.subscribe(topics.GAZE_SELECTION, lambda s: selections.append((time.monotonic(), s)))
        bus.subscribe(topics.GAZE_TRUTH, truths.append)
        bus.subscribe(topics.STATS, lambda st: stats.__setitem__(st.service, st), "**")
        intent = bus.publisher(topics.GAZE_TARGET)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (truth.get() and "detector" in stats
                                                   and stats["detector"].detail.get("model")):
            time.sleep(0.2)
        if not truth.get():
            raise SystemExit("no simulator truth in 120 s: the stack did not come up")
        selections.clear()
        start = time.monotonic()
        chosen, next_switch = None, 0.0
        while time.monotonic() - start < seconds:
            boxes = truth.get().boxes if truth.get() else []
            if boxes and (chosen is None or time.monotonic() >= next_switch
                          or not any(b.object_id == chosen for b in boxes)):
                others = [b for b in boxes if b.object_id != chosen] or boxes
                chosen = others[int(time.monotonic() * 7) % len(others)].object_id
                next_switch = time.monotonic() + dwell_s
            box = next((b for b in boxes if b.object_id == chosen), None)
            if box is not None:
                intent.put(SelectedTarget(image_seq=0, box=box, reason="bench: look at it"))
            time.sleep(0.1)
        load = __import__("os").getloadavg()
        crop_stats = stats.get("detector").detail if "detector" in stats else {}
        tasking_stats = stats.get("gaze_tasking").detail if "gaze_tasking" in stats else {}
    finally:
        if bus is not None:
            bus.close()
        launcher.stop()
    return summarise(onsets, selections, truths, seconds, load, crop_stats, tasking_stats)


def summarise(onsets: dict, selections: list, truths: list, seconds: float, load, detector: dict,
              tasking: dict) -> dict:
    new, seen = [], set()
    for host_s, sel in selections:
        if sel.state == "selected" and sel.track_id not in seen:
            seen.add(sel.track_id)
            new.append((host_s, sel))
    gaze_ms = [(s.selected_stamp_ns - s.fixation_start_ns) / 1e6 for _, s in new]
    host_ms = [(h - onsets[s.fixation_start_ns]) * 1000 for h, s in new if s.fixation_start_ns in onsets]
    looked = Counter()
    for _, s in new:
        during = [t for t in truths if s.fixation_start_ns <= t.stamp_ns <= s.fixation_start_ns + 200_000_000]
        looked[Counter(t.looking_at for t in during).most_common(1)[0][0] if during else "unknown"] += 1
    p95 = float(np.percentile(gaze_ms, 95)) if gaze_ms else float("nan")
    return {"seconds": seconds, "selections": len(new), "looked_at": dict(looked),
            "onset_to_selection_ms": _stats(gaze_ms), "onset_event_to_selection_host_ms": _stats(host_ms),
            "via": dict(Counter(s.via for _, s in new)), "load_average": list(load),
            "detector_detail": {k: detector.get(k) for k in ("crops", "latency_p50_ms", "latency_p99_ms", "fps")},
            "tasking_detail": tasking, "met": bool(gaze_ms) and p95 < TARGET_P95_MS}


def _stats(values: list[float]) -> dict:
    if not values:
        return {}
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95)),
            "max": float(np.max(values)), "n": len(values)}


def table(r: dict) -> str:
    g, h = r["onset_to_selection_ms"], r["onset_event_to_selection_host_ms"]
    rows = ["| figure | measured | target |", "| --- | --- | --- |",
            f"| selections in {r['seconds']:.0f} s | {r['selections']} (looking at: {r['looked_at']}; via {r['via']}) | - |",
            f"| fixation onset -> selection p50 / p95 / max (gaze clock) | {g.get('p50', float('nan')):.0f} / "
            f"{g.get('p95', float('nan')):.0f} / {g.get('max', float('nan')):.0f} ms | p95 < {TARGET_P95_MS:.0f} ms: "
            f"{verdict(r['met'])} |",
            f"| onset event -> selection received p50 / p95 (host) | {h.get('p50', float('nan')):.0f} / "
            f"{h.get('p95', float('nan')):.0f} ms | - |",
            f"| detector frame inference p50 / p99 | {r['detector_detail'].get('latency_p50_ms')} / "
            f"{r['detector_detail'].get('latency_p99_ms')} ms | - |",
            f"| load average (1, 5, 15 min) at the end | {', '.join(f'{x:.1f}' for x in r['load_average'])} | - |"]
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=120.0, help="how long the pilot looks around (default 120)")
    parser.add_argument("--dwell", type=float, default=6.0, help="seconds on each organism before the next (default 6)")
    parser.add_argument("--seed", type=int, default=6, help="scene seed (default 6: eight organisms in view)")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    result = run(args.seconds, args.dwell, args.seed)
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0 if result["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
