"""`trepang encoder features`: the encoder's bottleneck stored beside a dataset for the policy."""

import numpy as np
import pytest

from services.gaze_encoder.features import distinct_images
from services.gaze_encoder.models import GazeModel, ModelConfig
from shared import dataset as ds
from shared.cli import main as trepang
from tests.gaze_encoder.conftest import TINY
from tests.gaze_encoder.dataset_maker import make_dataset


def test_frames_holding_one_camera_frame_share_its_features():
    episode = {"frame_index": np.arange(6), "observation.image_stamp_ns": np.array([[5], [5], [9], [9], [9], [12]])}
    firsts, owner = distinct_images(episode)
    assert firsts.tolist() == [0, 2, 5] and owner.tolist() == [0, 0, 1, 1, 1, 2]


def test_features_of_every_frame_are_stored_and_match_the_encoder(tmp_path, capsys):
    from services.gaze_encoder.checkpoint import save_checkpoint
    from services.gaze_encoder.inference import GazeEncoder
    from shared.jpeg import decode_image

    root = make_dataset(tmp_path / "dataset", episodes=2, frames=5, test_episodes=1)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, GazeModel(ModelConfig(kind="a", **TINY)), [0.4, 0.4, 0.4], [0.2, 0.2, 0.2], epoch=1)
    assert trepang(["encoder", "features", "--data", str(root), "--model", str(ckpt), "--no-progress"]) == 0
    assert "2 episodes" in capsys.readouterr().out
    info = ds.read_features_info(root, ds.GAZE_FEATURES_KEY)
    assert info["size"] == 64 and info["kind"] == "a" and len(info["checkpoint_sha256"]) == 64
    episode = ds.load_episode(root, 1, ds.read_info(root))
    features = ds.load_features(root, ds.GAZE_FEATURES_KEY, episode, 1)
    assert features.shape == (5, 64) and features.dtype == np.float32
    one = GazeEncoder(ckpt, "cpu").encode(decode_image(open(episode["image_paths"][3], "rb").read(), order="rgb"))
    np.testing.assert_allclose(features[3], one.features, atol=1e-4)


def test_missing_or_stale_features_say_what_to_run(tmp_path, capsys):
    root = make_dataset(tmp_path / "dataset", episodes=1, frames=4, test_episodes=0)
    with pytest.raises(ds.DatasetError, match="trepang encoder features"):
        ds.read_features_info(root, ds.GAZE_FEATURES_KEY)
    episode = ds.load_episode(root, 0, ds.read_info(root))
    with pytest.raises(ds.DatasetError, match="trepang encoder features"):
        ds.load_features(root, ds.GAZE_FEATURES_KEY, episode, 0)
    path = ds.features_path(root, ds.GAZE_FEATURES_KEY, 0)
    path.parent.mkdir(parents=True)
    np.savez(path, features=np.zeros((3, 8), np.float32), frame_index=np.arange(3))
    with pytest.raises(ds.DatasetError, match="exported again"):
        ds.load_features(root, ds.GAZE_FEATURES_KEY, episode, 0)
    assert trepang(["encoder", "features", "--data", str(tmp_path / "nowhere"), "--no-progress"]) == 2
    assert "no meta/info.json" in capsys.readouterr().err
