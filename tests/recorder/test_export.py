"""Export rules on recordings written directly (no bus): labels file, servo phases, no gaze, no capture."""

import json

import numpy as np
import pytest

from shared import dataset as ds
from services.recorder.export import ExportError, ExportOptions, export
from tests.recorder.synthetic import Rates, Scene
from services.recorder.writer import McapRecorder, RecorderConfig
from shared import schemas as s, topics as t

V = "rov7"
T0 = 1_800_000_000_000_000_000
MS = 1_000_000


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    return Scene(Rates(width=160, height=120), variants=1).frames[0]


def write(path, jpeg, seconds=6.0, gaze=True, captures=(), servo=None, camera_gap=None):
    rec = McapRecorder(RecorderConfig(path=path, metadata={"vehicle": V, "recording_id": path.stem}))
    rec.start()
    header = s.ImageHeader(width=160, height=120)
    events = []
    for ms in range(0, int(seconds * 1000)):
        ns = T0 + ms * MS
        if ms % 33 == 0 and not (camera_gap and camera_gap[0] <= ms / 1000 < camera_gap[1]):
            events.append((ns, t.CAMERA_FORWARD.key(V), jpeg, header.model_copy(update={"stamp_ns": ns})
                           .model_dump_json().encode()))
        if ms % 20 == 0:
            events.append((ns, t.TELEMETRY.key(V), s.Telemetry(depth_m=ms / 1000, stamp_ns=ns).model_dump_json()
                           .encode(), None))
        if ms % 40 == 0:
            events.append((ns, t.CMD_PILOT.key(V), s.Command(surge=0.5, heave=-0.5 if ms > 4000 else 0.0,
                                                             stamp_ns=ns).model_dump_json().encode(), None))
        if gaze and ms % 11 == 0:
            events.append((ns, t.GAZE_SAMPLE.key(V), s.GazeSample(u=0.25, v=0.75, valid=ms % 2 == 0, stamp_ns=ns)
                           .model_dump_json().encode(), None))
        if servo and ms % 100 == 0:
            phase = servo(ms / 1000)
            events.append((ns, t.SERVO_STATE.key(V), s.ServoState(phase=phase, stamp_ns=ns).model_dump_json()
                           .encode(), None))
        if ms / 1000 in captures:
            events.append((ns, t.CAPTURE.key(V), s.CaptureEvent(label="scallop").model_dump_json().encode(), None))
    for ns, key, payload, attachment in events:
        rec.add(key, payload, attachment, received_ns=ns)
    rec.stop()
    return path


def test_labels_file_sets_episodes_and_phases(tmp_path, jpeg):
    rec = write(tmp_path / "a.mcap", jpeg)
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({"version": 1, "episodes": [
        {"file": "a.mcap", "start_s": 0.5, "end_s": 2.5, "approaching_s": 1.0, "landing_s": 2.0},
        {"file": "a.mcap", "start_s": 3.0, "end_s": 5.5, "success": False},
        {"file": "other.mcap", "start_s": 0.0, "end_s": 1.0}]}))
    info = export([rec], tmp_path / "ds", ExportOptions(labels=labels, test_fraction=0.0, progress=False, fps=10))
    assert info["total_episodes"] == 2 and info["splits"] == {"train": "0:2"}
    episodes = ds.read_episodes(tmp_path / "ds")
    assert [e["phase_source"] for e in episodes] == ["labels", "labels"]
    assert [e["success"] for e in episodes] == [True, False]
    first = ds.load_episode(tmp_path / "ds", 0)
    assert len(first["phase"]) == 21  # 0.5 .. 2.5 s at 10 fps
    assert list(first["phase"][:5]) == [0] * 5 and list(first["phase"][-6:]) == [2] * 6
    second = ds.load_episode(tmp_path / "ds", 1)
    assert set(second["phase"]) == {1}  # no approaching_s: approaching from the start
    # depth follows the recording (depth_m = seconds)
    assert np.allclose(first["observation.depth"][:, 0], np.arange(0.5, 2.55, 0.1), atol=0.021)
    # gaze: the last valid sample at most 0.1 s old
    assert np.all(first["observation.gaze"][first["observation.gaze_valid"][:, 0] > 0] == [0.25, 0.75])


def test_servo_phases_captures_and_missing_streams(tmp_path, jpeg):
    def servo(ts):
        return "search" if ts % 3 < 1 else "approach" if ts % 3 < 2 else "absorb"

    rec = write(tmp_path / "b.mcap", jpeg, gaze=False, captures=(3.0,), servo=servo, camera_gap=(1.0, 1.5))
    info = export([rec], tmp_path / "ds", ExportOptions(progress=False, keep_incomplete=True, seed=3))
    assert "observation.gaze" not in info["features"] and info["gaze_path"] is None
    assert info["total_episodes"] == 2 and info["splits"] == {"train": "0:1", "test": "1:2"}
    episodes = ds.read_episodes(tmp_path / "ds")
    by_success = {e["success"]: e for e in episodes}
    assert by_success[True]["phase_source"] == "servo_state"
    assert 7 <= by_success[True]["skipped_ticks"]["no_image"] <= 10  # 0.5 s gap, frames held 0.25 s
    ep = ds.load_episode(tmp_path / "ds", by_success[True]["episode_index"])
    assert set(np.unique(ep["phase"])) == {0, 1, 2} and np.all(np.diff(ep["phase"]) >= 0)
    assert ep["next.done"][-1] and not ep["next.done"][:-1].any()
    # --phases keeps only what is asked
    info = export([rec], tmp_path / "ds2", ExportOptions(progress=False, phases=("approaching", "landing")))
    ep = ds.load_episode(tmp_path / "ds2", 0)
    assert 0 not in ep["phase"] and info["exported_phases"] == ["approaching", "landing"]


def test_no_capture_is_one_unsuccessful_episode_and_errors_are_clear(tmp_path, jpeg):
    rec = write(tmp_path / "c.mcap", jpeg, seconds=3.0)
    export([rec], tmp_path / "ds", ExportOptions(progress=False))
    (episode,) = ds.read_episodes(tmp_path / "ds")
    assert episode["success"] is False and episode["phase_source"] == "heuristic"
    with pytest.raises(ExportError, match="not empty"):
        export([rec], tmp_path / "ds", ExportOptions(progress=False))
    with pytest.raises(ExportError, match="no camera/down"):
        export([rec], tmp_path / "ds3", ExportOptions(progress=False, camera="down"))
    with pytest.raises(ValueError, match="unknown phase"):
        ExportOptions(phases=("flying",))
    with pytest.raises(ds.DatasetError, match="not a Trepang dataset"):
        ds.read_info(tmp_path)
    frames = list(ds.iter_frames(tmp_path / "ds", "train", decode_images=True))
    assert len(frames) == episode["length"] and frames[0]["observation.image"].shape == (120, 160, 3)
    assert frames[-1]["next.done"] and frames[0]["action"].shape == (4,)
    assert list(ds.iter_frames(tmp_path / "ds", "test")) == []


def test_action_axes_are_surge_sway_heave_yaw_and_version_1_datasets_read_the_same(tmp_path, jpeg):
    rec = write(tmp_path / "d.mcap", jpeg, gaze=False)          # surge 0.5; heave -0.5 after 4 s; no yaw
    info = export([rec], tmp_path / "ds", ExportOptions(progress=False, test_fraction=0.0))
    assert info["format_version"] == 2 and info["features"]["action"]["names"] == ["surge", "sway", "heave", "yaw"]
    path = ds.data_path(tmp_path / "ds", 0)
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    on_disk = arrays["action"]
    assert np.all(on_disk[:, 0] == 0.5) and np.all(on_disk[:, 3] == 0.0)
    assert on_disk[:, 2].min() == -0.5 and on_disk[:, 2].max() == 0.0
    current = ds.load_episode(tmp_path / "ds", 0)["action"]
    assert np.array_equal(current, on_disk)
    # the same dataset as version 1 wrote it: the paper's J order on disk, named so in info.json
    info_path = tmp_path / "ds" / "meta" / "info.json"
    old = json.loads(info_path.read_text())
    old["format_version"] = 1
    old["features"]["action"]["names"] = ["surge", "sway", "yaw", "heave"]
    info_path.write_text(json.dumps(old))
    np.savez(path, **{**arrays, "action": on_disk[:, [0, 1, 3, 2]]})
    assert np.array_equal(ds.load_episode(tmp_path / "ds", 0)["action"], current)
    assert np.array_equal(next(ds.iter_frames(tmp_path / "ds"))["action"], current[0])
    old["features"]["action"]["names"] = ["surge", "sway", "yaw", "throttle"]
    info_path.write_text(json.dumps(old))
    with pytest.raises(ds.DatasetError, match="action axes"):
        ds.load_episode(tmp_path / "ds", 0)


def test_each_frame_takes_the_gaze_map_of_its_own_image(tmp_path, jpeg):
    """Maps are matched to the image a frame row uses by the image's stamp, not held like a
    stream; a frame whose image has an empty map (a blink) is invalid, never NaN."""
    path = write(tmp_path / "m.mcap", jpeg, seconds=2.0)
    rec = McapRecorder(RecorderConfig(path=tmp_path / "maps.mcap", metadata={"vehicle": V, "recording_id": "m"}))
    rec.start()
    from mcap.reader import make_reader

    with open(path, "rb") as f:   # the same recording, plus one map per camera frame
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("camera/forward"):
                frame_ns = json.loads(message.data)["timestamp"]
                stamp = frame_ns["sec"] * 1_000_000_000 + frame_ns["nsec"]
                index = (stamp - T0) // (33 * MS)
                values = [] if index % 5 == 4 else [0.0] * 16
                if values:
                    values[index % 16] = 1.0     # the map's peak cell names its frame
                gaze_map = s.GazeMap(image_seq=int(index), frame_stamp_ns=stamp, size=4, values=values, stamp_ns=stamp)
                rec.add(t.GAZE_MAP.key(V), gaze_map.model_dump_json().encode(), None, received_ns=stamp + 5 * MS)
    rec.stop()
    info = export([path, tmp_path / "maps.mcap"], tmp_path / "ds", ExportOptions(test_fraction=0.0, progress=False))
    assert info["features"]["observation.gaze_map"]["shape"] == [4, 4]
    episode = ds.load_episode(tmp_path / "ds", 0)
    index = (episode["observation.image_stamp_ns"] - T0) // (33 * MS)
    valid = episode["observation.gaze_map_valid"][:, 0] > 0
    assert list(valid) == list(index % 5 != 4)
    peaks = episode["observation.gaze_map"].reshape(len(index), 16).argmax(axis=1)
    assert np.all(peaks[valid] == (index % 16)[valid])
    assert np.all(episode["observation.gaze_map"][~valid] == 0) and np.isfinite(episode["observation.gaze_map"]).all()


def test_the_approached_organism_is_exported_normalised_and_goes_stale(tmp_path, jpeg):
    """``gaze/target`` (pixels) becomes ``annotation.approach_target`` in normalised image
    coordinates; frames before the first target, or after it is older than 0.5 s, are invalid."""
    path = write(tmp_path / "g.mcap", jpeg, seconds=4.0)
    rec = McapRecorder(RecorderConfig(path=tmp_path / "target.mcap", metadata={"vehicle": V, "recording_id": "g"}))
    rec.start()
    for ms in range(1000, 2500, 100):       # 1.0-2.4 s: the box's centre at (40, 90) px of 160 x 120
        box = s.BoundingBox(x_min=30, y_min=80, x_max=50, y_max=100, label="scallop")
        target = s.SelectedTarget(image_seq=ms, box=box, reason="approach", stamp_ns=T0 + ms * MS)
        rec.add(t.GAZE_TARGET.key(V), target.model_dump_json().encode(), None, received_ns=T0 + ms * MS)
    rec.stop()
    info = export([path, tmp_path / "target.mcap"], tmp_path / "ds", ExportOptions(test_fraction=0.0, progress=False))
    assert info["features"]["annotation.approach_target"]["names"] == ["u", "v"]
    episode = ds.load_episode(tmp_path / "ds", 0)
    seconds = (episode["observation.stamp_ns"] - T0) / 1e9
    valid = episode["annotation.approach_target_valid"][:, 0] > 0
    assert np.array_equal(valid, (seconds >= 1.0) & (seconds <= 2.4 + 0.5))
    assert np.allclose(episode["annotation.approach_target"][valid], [0.25, 0.75])
    assert np.all(episode["annotation.approach_target"][~valid] == 0)
