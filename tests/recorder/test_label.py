"""`trepang record label`: a recording's timeline, its phases labelled by hand, and the export
taking them: a synthetic demonstration (tests/recorder/synthetic.py) written straight to MCAP."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from services.recorder.export import ExportOptions, export
from services.recorder.timeline import read_timeline, runs
from services.recorder.writer import McapRecorder, RecorderConfig
from shared import dataset as ds
from shared.cli import main
from tests.recorder import synthetic

V = "rov9"
EPISODE_S = 3.0   # synthetic: searching to 0.9 s, approaching to 2.1 s, landing to 3.0 s, then the capture


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """3.3 s of the synthetic demonstration (small frames), one capture at 3 s."""
    path = tmp_path_factory.mktemp("label") / "demo.mcap"
    rec = McapRecorder(RecorderConfig(path=path, metadata={"vehicle": V, "recording_id": "demo"}))
    rec.start()

    def publish(topic, message):
        rec.add(topic.key(V), message.model_copy(update={"stamp_ns": time.time_ns()}).model_dump_json().encode())

    def publish_image(topic, header, jpeg):
        rec.add(topic.key(V), jpeg, header.model_copy(update={"stamp_ns": time.time_ns()}).model_dump_json().encode())

    synthetic.run(publish, publish_image, EPISODE_S + 0.3, EPISODE_S,
                  synthetic.Rates(width=160, height=120, camera_hz=15.0, detections_hz=5.0))
    rec.stop()
    return path


def label(*argv) -> int:
    try:
        return main(["record", "label", *map(str, argv)])
    except SystemExit as exc:   # argparse's own refusals
        return int(exc.code)


def test_the_timeline_shows_the_descent_the_detections_and_the_capture(recording, capsys):
    timeline = read_timeline([recording])
    assert timeline.name == "demo.mcap" and EPISODE_S <= timeline.duration_s <= EPISODE_S + 1.0
    ((captured_at, what),) = [(timeline.seconds(t), label) for t, label in timeline.captures]
    assert what == "sea_cucumber" and captured_at == pytest.approx(EPISODE_S, abs=0.3)
    (descent,) = runs(timeline.heave_down_t)
    assert timeline.seconds(descent[0]) == pytest.approx(0.7 * EPISODE_S, abs=0.3)
    assert timeline.seconds(runs(timeline.detection_t)[0][0]) == pytest.approx(0.3 * EPISODE_S, abs=0.3)

    assert label(recording) == 0
    out = capsys.readouterr().out
    for line in ("start", "cmd/pilot: heave down", "detector/detections: a box", "capture/event: sea_cucumber",
                 "end", f"labels: none in {recording.parent / 'labels.json'}"):
        assert line in out, out
    assert not (recording.parent / "labels.json").exists(), "printing the timeline writes nothing"


def test_the_labelled_phases_are_the_exported_phase_column(recording, tmp_path, capsys):
    labels = tmp_path / "labels.json"
    assert label(recording, "--approach", 1.0, "--landing", 2.2, "--labels", labels) == 0
    (entry,) = json.loads(labels.read_text())["episodes"]
    timeline = read_timeline([recording])
    capture_s = timeline.seconds(timeline.captures[0][0])
    assert entry == {"file": "demo.mcap", "start_s": 0.0, "end_s": round(capture_s, 3), "approaching_s": 1.0,
                     "landing_s": 2.2, "success": True}

    export([recording], tmp_path / "ds", ExportOptions(labels=labels, fps=10, test_fraction=0.0, progress=False))
    (episode,) = ds.read_episodes(tmp_path / "ds")
    assert episode["phase_source"] == "labels"
    frames = ds.load_episode(tmp_path / "ds", 0)
    t = (frames["observation.stamp_ns"].ravel() - timeline.start_ns) / 1e9
    phase = frames["phase"].ravel()
    assert set(phase) == {0, 1, 2}
    assert np.array_equal(phase, (t >= 1.0).astype(int) + (t >= 2.2).astype(int))

    # labelled again: the overlapping entry is replaced, not added to
    assert label(recording, "--approach", 0.8, "--landing", 2.0, "--labels", labels) == 0
    assert "replaced 1 entry" in capsys.readouterr().out
    (entry,) = json.loads(labels.read_text())["episodes"]
    assert (entry["approaching_s"], entry["landing_s"]) == (0.8, 2.0)


@pytest.mark.parametrize("args, reason", [
    (("--approach", 2.0, "--landing", 1.0), "--landing 1 s must come after --approach 2 s"),
    (("--approach", 1.0, "--landing", 99.0), "--landing 99 s is beyond the recording's end"),
    (("--approach", -1.0, "--landing", 1.0), "--approach -1 s is before the recording's start"),
    (("--approach", 1.0), "give both --approach and --landing"),
    (("--approach", "nan", "--landing", 1.0), "--approach must be a number of seconds"),
    (("--approach", 1.0, "--landing", 2.0, "--end", 1.5), "the episode's end (1.5 s) must come after --landing"),
])
def test_a_bad_label_exits_2_with_the_reason_and_writes_nothing(recording, tmp_path, capsys, args, reason):
    labels = tmp_path / "labels.json"
    assert label(recording, *args, "--labels", labels) == 2
    assert reason in capsys.readouterr().err
    assert not labels.exists()


def test_a_missing_recording_or_a_broken_labels_file_exits_2(recording, tmp_path, capsys):
    assert label(tmp_path / "none.mcap", "--approach", 1, "--landing", 2) == 2
    assert "none.mcap does not exist" in capsys.readouterr().err
    (tmp_path / "text.mcap").write_text("not a recording")
    assert label(tmp_path / "text.mcap") == 2
    assert "is not an MCAP file" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text("{\"episodes\": [")
    assert label(recording, "--approach", 1, "--landing", 2, "--labels", broken) == 2
    assert "cannot read the labels file" in capsys.readouterr().err
    assert broken.read_text() == "{\"episodes\": [", "a file it cannot read is left as it was"


def test_episodes_that_meet_at_a_capture_are_kept_apart(tmp_path):
    from services.recorder.labels import PhaseLabel, write_label

    labels = tmp_path / "labels.json"
    assert write_label(labels, "a.mcap", PhaseLabel(3.0, 6.0, 3.9, 5.1, True)) == 0
    assert write_label(labels, "a.mcap", PhaseLabel(0.0, 3.0004, 0.9, 2.1, True)) == 0
    assert write_label(labels, "b.mcap", PhaseLabel(0.0, 3.0, 0.9, 2.1, False)) == 0
    assert write_label(labels, "a.mcap", PhaseLabel(0.0, 2.9, 1.0, 2.0, True)) == 1
    episodes = json.loads(labels.read_text())["episodes"]
    assert [(e["file"], e["start_s"], e["approaching_s"]) for e in episodes] == [
        ("a.mcap", 0.0, 1.0), ("a.mcap", 3.0, 3.9), ("b.mcap", 0.0, 0.9)]
