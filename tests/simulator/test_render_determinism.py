"""The same seed renders the same dataset, byte for byte, in any process.

The renderer caches its per-pixel rays by camera. Keyed by the camera object's address,
a camera freed after one view and a new one allocated at the same address (the export
makes one per view) reused the old camera's rays, so a forward view after a down view
(another field of view) depended on the memory allocator: two runs of the same seed wrote
different JPEGs. Different hash seeds change the allocation pattern of the two processes,
which is how the test makes such a dependence show.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from services.simulator.camera import Camera, CameraConfig, down_camera_config
from services.simulator.render import Renderer
from services.simulator.scene import SceneConfig, generate_scene

REPO = Path(__file__).resolve().parents[2]


def export_in_a_fresh_process(out: Path, hash_seed: str) -> None:
    env = {**os.environ, "PYTHONHASHSEED": hash_seed, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(out), "--images", "24",
                    "--images-per-scene", "3", "--seed", "777"], cwd=REPO, env=env, check=True,
                   capture_output=True, timeout=120)


def folder_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_two_processes_write_byte_identical_datasets(tmp_path):
    export_in_a_fresh_process(tmp_path / "a", "1")
    export_in_a_fresh_process(tmp_path / "b", "2")
    a, b = folder_bytes(tmp_path / "a"), folder_bytes(tmp_path / "b")
    assert sum(name.startswith("JPEGImages") for name in a) == 24
    assert a.keys() == b.keys()
    differing = [name for name in a if a[name] != b[name]]
    assert not differing, differing


def test_the_ray_cache_is_keyed_by_the_intrinsics_not_by_the_camera_object():
    scene = generate_scene(5, SceneConfig(cage_size_m=3.0, floor_depth_m=5.0))
    renderer = Renderer(scene, np.random.default_rng(1), np.random.default_rng(2))
    forward = renderer._grid(Camera(CameraConfig()), 16)
    # another camera object with the same intrinsics (another tilt) shares the rays
    assert renderer._grid(Camera(CameraConfig(tilt_deg=60.0)), 16) is forward
    down = renderer._grid(Camera(down_camera_config()), 16)
    assert not np.allclose(down[0], forward[0])   # 90 deg field of view, not 80


def render_alternating_views(keep_cameras: bool) -> list[np.ndarray]:
    """Forward and down views in turn from one position, each by a new camera, as the export does.

    Without ``keep_cameras`` each camera is freed after its view, and CPython usually gives the
    next camera its address (the configs are made beforehand so that nothing else takes it)."""
    scene = generate_scene(5, SceneConfig(cage_size_m=3.0, floor_depth_m=5.0))
    renderer = Renderer(scene, np.random.default_rng(1), np.random.default_rng(2))
    position, level = np.array([0.0, 0.0, 4.0]), np.eye(3)
    configs = [CameraConfig(width=160, height=120) if k % 2 == 0 else down_camera_config(width=160, height=120)
               for k in range(8)]
    kept, images = [], []
    for config in configs:
        camera = Camera(config)
        images.append(renderer.render(camera, *camera.pose(position, level), 1.0, 4.0))
        if keep_cameras:
            kept.append(camera)
        del camera
    return images


def test_a_view_does_not_depend_on_which_camera_objects_were_freed_before_it():
    kept, freed = render_alternating_views(keep_cameras=True), render_alternating_views(keep_cameras=False)
    assert [k for k, (a, b) in enumerate(zip(kept, freed)) if not np.array_equal(a, b)] == []
