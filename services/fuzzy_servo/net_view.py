"""How much of the forward camera's view the net cage fills: a plain image measure, no bus.

Why the image: without a DVL the servo knows no position, and its dead-reckoned pattern drifts
with the current; the one thing that tells it the net is near is the net itself. A net cage
seen from within a metre or two is a grid of twine (knotted mesh, 5 cm in the simulator; URPC
cages alike): in a tile of the image the twine gives a periodic brightness profile along *both*
image axes, which sand, ripples (one direction), rocks and organisms do not.

Per tile (``tile_px`` square, on a grey image high-passed by subtracting a box blur): the
spectra of the tile's mean row and mean column; the tile is "net" when each has a peak at
least ``peak_ratio`` times its mean magnitude, at a period of 3 px or more. The net fraction
is the share of net tiles. Beyond 2-3 m the mesh blurs below the pixel grid and its tiles drop
out, so a high fraction means a net close ahead; ``fills_view`` is the fraction the servo turns
away at (measured on rendered frames: ~0.6 at 1 m from the net, 0 in the middle of the cage;
tests/fuzzy_servo/test_net_view.py).
"""

from __future__ import annotations

import numpy as np


def net_fraction(image: np.ndarray, tile_px: int = 64, peak_ratio: float = 4.0, blur_px: int = 7) -> float:
    """Share of the image's tiles that show a two-way periodic grid (0..1). ``image``: HxW grey
    or HxWx3 (any channel order), uint8 or float. A bad image (empty, non-finite) gives 0."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if img.ndim != 2 or min(img.shape) < tile_px:
        return 0.0
    img = img.astype(np.float32)
    if not np.isfinite(img).all():
        return 0.0
    high = img - _box_blur(img, blur_px)
    h, w = high.shape
    rows, cols = h // tile_px, w // tile_px
    tiles = high[:rows * tile_px, :cols * tile_px].reshape(rows, tile_px, cols, tile_px).transpose(0, 2, 1, 3)
    profile_x = tiles.mean(axis=2)   # (rows, cols, tile_px): mean over each tile's rows
    profile_y = tiles.mean(axis=3)
    net = _periodic(profile_x, peak_ratio) & _periodic(profile_y, peak_ratio)
    return float(net.mean())


def _periodic(profiles: np.ndarray, peak_ratio: float) -> np.ndarray:
    n = profiles.shape[-1]
    spectrum = np.abs(np.fft.rfft(profiles - profiles.mean(axis=-1, keepdims=True), axis=-1))[..., 1:]
    lo, hi = 1, n // 3          # periods from n/2 px down to 3 px
    band = spectrum[..., lo:hi]
    mean = spectrum.mean(axis=-1) + 1e-6
    return band.max(axis=-1) >= peak_ratio * mean


def _box_blur(img: np.ndarray, k: int) -> np.ndarray:
    """A k x k box blur with edge padding (separable cumulative sums)."""
    pad = k // 2
    p = np.pad(img, pad, mode="edge")
    c = np.cumsum(np.cumsum(p, axis=0), axis=1)
    c = np.pad(c, ((1, 0), (1, 0)))
    s = c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]
    return s[:img.shape[0], :img.shape[1]] / (k * k)
