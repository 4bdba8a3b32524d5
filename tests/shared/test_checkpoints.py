"""shared.checkpoints: atomic torch checkpoints, their refusals, and the file watch."""

from __future__ import annotations

import os

import pytest

from shared.checkpoints import CheckpointError, FileWatch, load_torch, save_torch


def test_a_saved_checkpoint_loads_back_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "m" / "model.pt"
    save_torch(path, {"format": "f", "format_version": 1, "x": [1, 2]})
    assert load_torch(path, "f", "an f checkpoint", missing="none", version=1)["x"] == [1, 2]
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]


def test_each_unusable_file_is_refused_with_its_reason(tmp_path):
    path = tmp_path / "model.pt"
    with pytest.raises(CheckpointError, match="^train one$"):
        load_torch(path, "f", "an f checkpoint", missing="train one")
    path.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="is not a readable checkpoint"):
        load_torch(path, "f", "an f checkpoint", missing="")
    save_torch(path, {"format": "g"})
    with pytest.raises(CheckpointError, match="is not an f checkpoint"):
        load_torch(path, "f", "an f checkpoint", missing="")
    save_torch(path, {"format": "f", "format_version": 3})
    with pytest.raises(CheckpointError, match="format 3 is newer"):
        load_torch(path, "f", "an f checkpoint", missing="", version=2)


def test_the_watch_sees_a_replaced_file_and_a_file_that_appears(tmp_path):
    path = tmp_path / "model.pt"
    watch = FileWatch(path)
    assert not watch.changed()                  # missing is no change
    path.write_bytes(b"a")
    assert watch.changed() and not watch.changed()
    os.utime(path, (1, 1))
    assert watch.changed()
    path.unlink()
    assert not watch.changed()
