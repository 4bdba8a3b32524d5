"""Runs, windows and their masks, class balancing."""

import numpy as np
import pytest

from services.policy import data as pd
from shared import dataset as ds


def test_runs_keep_approach_and_landing_and_split_by_episode(policy_dataset):
    runs = pd.load_runs(policy_dataset)
    assert len(runs) == 6 and all(len(r) == 36 for r in runs)            # 4 search frames left out
    assert all(set(np.unique(r.phase)) <= {1, 2} for r in runs)
    train, test = pd.split_runs(runs)
    assert [r.episode for r in test] == [4, 5] and len(train) == 4
    assert runs[0].features.shape == (36, 16)


def test_a_run_breaks_where_the_kept_phases_break():
    assert pd.consecutive_runs(np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)) == [(1, 3), (4, 5), (7, 8)]


def test_windows_cover_each_run_once_and_never_cross_runs():
    lengths = [10, 3]
    for offset in range(8):
        spans = pd.windows(lengths, 8, offset)
        covered = [[] for _ in lengths]
        for r, a, b in spans:
            assert 0 < b - a <= 8
            covered[r] += list(range(a, b))
        assert covered == [list(range(10)), list(range(3))]
    arrays = [np.arange(10), np.arange(100, 103)]
    out, mask = pd.pad_windows(arrays, pd.windows(lengths, 8, 3), 8)
    assert out.shape == (3, 8) and mask.sum() == 13                        # [0, 3) [3, 10) of the first, the second
    assert out[0, :3].tolist() == [0, 1, 2] and not mask[0, 3:].any()      # padding at the run's edge is masked
    assert out[-1, :3].tolist() == [100, 101, 102] and not mask[-1, 3:].any()


def test_balancing_keeps_all_of_the_rare_class_and_as_many_of_the_other():
    decisions = [np.array([0] * 30 + [1] * 5), np.array([0] * 10 + [1] * 3)]
    keep = pd.balanced_decision_mask(decisions, np.random.default_rng(0))
    flat, kept = np.concatenate(decisions), np.concatenate(keep)
    assert kept[flat == 1].all() and kept[flat == 0].sum() == 8
    one_class = pd.balanced_decision_mask([np.zeros(5, np.int64)], np.random.default_rng(0))
    assert one_class[0].all()


def test_depth_is_mapped_onto_minus_one_to_one_and_clipped():
    depth = pd.DepthRange(2.0, 6.0)
    np.testing.assert_allclose(depth.normalise([2.0, 4.0, 6.0, 9.0, 0.0]), [-1, 0, 1, 1, -1])


def test_a_dataset_without_features_says_to_make_them(tmp_path):
    from tests.policy.dataset_maker import make_policy_dataset

    root = make_policy_dataset(tmp_path / "d", episodes=2, frames=12, test_episodes=1)
    (root / "features" / ds.GAZE_FEATURES_KEY / "info.json").unlink()
    with pytest.raises(ds.DatasetError, match="trepang encoder features"):
        pd.load_runs(root)
    assert len(pd.load_runs(root, features=False)) == 2                    # the image baseline needs none


def test_several_datasets_train_together_unless_their_rates_or_feature_models_differ(tmp_path):
    import json

    from tests.policy.dataset_maker import make_policy_dataset

    calm = make_policy_dataset(tmp_path / "calm", episodes=2, frames=12, test_episodes=1)
    pushed = make_policy_dataset(tmp_path / "pushed", episodes=3, frames=12, test_episodes=1, seed=1)
    runs, fps, info = pd.load_datasets([calm, pushed])
    assert len(runs) == 5 and fps == 10 and info["model"] == "synthetic"
    assert [r.split for r in runs].count("test") == 2
    features_info = pushed / "features" / ds.GAZE_FEATURES_KEY / "info.json"
    features_info.write_text(json.dumps({**json.loads(features_info.read_text()), "checkpoint_sha256": "1" * 64}))
    with pytest.raises(ds.DatasetError, match="different gaze models"):
        pd.load_datasets([calm, pushed])
    meta = pushed / "meta" / "info.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "fps": 33}))
    with pytest.raises(ds.DatasetError, match="different rates"):
        pd.load_datasets([calm, pushed], features=False)
