from __future__ import annotations

import pytest

from tests.policy.dataset_maker import FEATURES, make_policy_dataset

TINY_GAZE = {"encoder": "gaze", "feature_dim": FEATURES, "hidden": 32, "layers": 2}
TINY_SPATIAL = {"encoder": "spatial_softmax", "hidden": 16, "layers": 1, "image_size": 32,
                "channels": [8, 8], "keypoints": 4}


@pytest.fixture(scope="session")
def policy_dataset(tmp_path_factory):
    """6 episodes of 40 frames (2 in the test split): approach then land, features made."""
    return make_policy_dataset(tmp_path_factory.mktemp("policy") / "dataset")
