"""`trepang gaze demos` records one demonstration end to end: the real stack, the scripted pilot
through the API, the simulated operator, the recorder, and `trepang export` of the recording.

Seed 1: the pilot sees an organism from the start and captures it in about 8 simulated
seconds at the first landing (seeds 0-9 all captured, in 8-71 s; bench/RESULTS.md); the limit of
90 simulated seconds leaves room for a second landing. Limits are simulated time, so a loaded machine takes longer, not fails."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

from shared import dataset as ds
from tests.stack.conftest import REPO

pytestmark = pytest.mark.slow


@pytest.mark.timeout(300)
def test_one_demonstration_is_recorded_with_gaze_and_pilot_actions_and_exported(tmp_path):
    out = tmp_path / "demos"
    proc = subprocess.run([sys.executable, "-m", "shared.cli", "gaze", "demos", "--episodes", "1", "--seed", "1",
                           "--speedup", "2", "--time-limit", "90", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=280)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-4000:]
    assert "[demos] episode 0 (seed 1): captured" in text, text[-4000:]
    assert "[demos] 1 of 1 captured" in text and "export to" in text

    with open(out / "episode-000.mcap", "rb") as handle:
        topics = {c.topic for c in make_reader(handle).get_summary().channels.values()}
    assert {f"trepang/demos/{t}" for t in ("gaze/sample", "gaze/map", "cmd/pilot", "gaze/target",
                                            "capture/event", "camera/forward")} <= topics
    assert not any("servo" in t or "detector" in t for t in topics), "the actions are the pilot's alone"

    episodes = json.loads((out / "episodes.json").read_text())
    assert episodes[0]["captured"] and episodes[0]["samples"] > 0 and episodes[0]["maps"] > 0
    labels = json.loads((out / "labels.json").read_text())["episodes"][0]
    assert labels["file"] == "episode-000.mcap" and labels["success"]
    assert 0 <= labels["approaching_s"] <= labels["landing_s"] < labels["end_s"]

    dataset = out / "dataset"
    info = ds.read_info(dataset)
    assert "observation.gaze_map" in info["features"]
    frames = ds.load_episode(dataset, 0, info)
    phase = frames["phase"].ravel()
    assert (phase == ds.PHASE_INDEX["approaching"]).sum() > 10 and (phase == ds.PHASE_INDEX["landing"]).sum() > 10
    valid = frames["observation.gaze_map_valid"].ravel() == 1
    assert valid.mean() > 0.5
    maps = frames["observation.gaze_map"][valid]
    assert np.allclose(maps.reshape(len(maps), -1).sum(axis=1), 1.0, atol=0.02)
    assert ds.read_episodes(dataset)[0]["success"] is True
