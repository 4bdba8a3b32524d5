"""Underwater image formation, vectorised with numpy/OpenCV (a 640x480 frame in a few ms).

Image model (per colour channel c, per pixel at range r along its ray), the simplified
Jaffe-McGlamery model as revised by Akkaynak & Treibitz (CVPR 2018, eq. 1):

    I_c = J_c * exp(-beta_c r) + B_c (1 - exp(-beta_c r))

where the scene radiance J_c is the seabed albedo (a texture) lit by the daylight left at
that depth, ``E0_c exp(-K_c d)``, modulated by caustics near the surface, plus the
vehicle's spotlights, ``S_c cone(theta) exp(-beta_c r) / r^2`` (light travels out and
back). B_c is the veiling light (water colour); the lamps add a forward-lit haze near
the camera. Then vignetting, marine snow (particles lit by the lamps), sensor noise
(Gaussian) and blur: the texture level is chosen one notch coarser than the pixel
footprint (a defocus-like softness at no cost), plus an optional Gaussian blur for
strong forward scattering (``blur`` > 1 px, randomised in the dataset).

How it stays fast: the seabed is a plane, so the textured floor is one
``cv2.warpPerspective`` of a texture pyramid level chosen by the ground sample
distance; every smooth field (range, attenuation, lighting, caustics, haze) is computed
on a 1/16-resolution grid (40 x 30 for 640 x 480) and upsampled; the per-pixel work is a multiply-add.
The far (upper) half of the floor is warped at half resolution and upsampled when its median
range is at least 3 m: at that range forward scattering (a point spread that grows with range,
the "blur" of the model) and the veil leave no detail finer than two pixels there (our
interpretation; the near half, and an upper half that is near — down camera, steep tilt, low
altitude — keep full resolution). The net's veil over the seabed behind it is
folded into the floor's grid fields, so the image gets one blend fewer.

Net walls: the cage's four walls (paper 002's 15 m x 15 m URPC net cage) are vertical
planes rendered where a ray meets one before the seabed: a knotted 5 cm mesh texture
warped by the wall's homography, lit and hazed like the floor at the wall's range; the
seabed seen through the mesh is dimmed by the extra veil. Beyond the walls the seabed
continues as plain sand.

Texture: sand (low-frequency albedo variation, ripples, grain), rocks, empty shells,
organisms drawn at their true size and heading (sea cucumbers: elongated, dark, with
papillae; urchins: dark test with radial spines; scallops: ribbed fan with a hinge), a
buried part covered with sand, and sea-grass tufts drawn last so they occlude. The
texture resolution is 5 mm per pixel (``resolution_m``).

Water and light parameters are a :class:`WaterStyle`; :func:`random_style` draws the
domain-randomised ones the dataset export uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from services.simulator.camera import Camera
from services.simulator.scene import Scene


@dataclass
class WaterStyle:
    """Water optics and lighting. Channel order is BGR throughout."""

    beta: tuple[float, float, float] = (0.13, 0.09, 0.38)        # attenuation 1/m (greenish coastal water)
    veil: tuple[float, float, float] = (0.34, 0.40, 0.12)        # veiling light B_c, 0..1
    daylight: tuple[float, float, float] = (1.15, 1.25, 0.95)    # E0_c at the surface
    daylight_k: tuple[float, float, float] = (0.12, 0.09, 0.40)  # diffuse attenuation of daylight, 1/m
    lamp: float = 2.0                                            # spotlight intensity at 1 m
    lamp_cone_deg: float = 35.0
    lamp_color: tuple[float, float, float] = (0.95, 1.0, 1.0)
    caustics: float = 0.5                                        # strength at the surface
    snow: int = 120                                              # marine-snow particles around the camera
    noise: float = 2.5                                           # sensor noise, 8-bit levels at mid grey
    blur: float = 0.0                                            # extra Gaussian blur, px (applied above 1.0)
    exposure: float = 1.0


def random_style(rng: np.random.Generator) -> WaterStyle:
    """Domain randomisation: water colour, turbidity, light (dataset export)."""
    turbidity = rng.uniform(0.6, 2.2)
    hue = rng.uniform(-1, 1)   # -1 blue ocean .. +1 green coastal
    beta = np.array([0.12 + 0.06 * hue, 0.10, 0.45 + 0.15 * hue]) * turbidity
    veil = np.array([0.50 - 0.12 * hue, 0.48 + 0.05 * hue, 0.12 + 0.06 * rng.uniform()]) * rng.uniform(0.6, 1.2)
    return WaterStyle(
        beta=tuple(float(x) for x in beta),
        veil=tuple(float(np.clip(x, 0.02, 0.9)) for x in veil),
        daylight=tuple(float(x) for x in np.array([0.85, 0.9, 0.6]) * rng.uniform(0.3, 1.3)),
        lamp=float(rng.uniform(0.3, 2.0)),
        lamp_cone_deg=float(rng.uniform(25, 50)),
        caustics=float(rng.uniform(0.0, 0.8)),
        snow=int(rng.integers(0, 300)),
        noise=float(rng.uniform(1.0, 6.0)),
        blur=float(rng.uniform(0.0, 1.8)),
        exposure=float(rng.uniform(0.8, 1.25)),
    )


# Organism albedo palettes (BGR, 0..255) drawn from URPC imagery impressions
_CUCUMBER = [(40, 55, 70), (55, 70, 95), (35, 45, 50), (60, 80, 85)]
_URCHIN = [(45, 25, 40), (30, 20, 25), (60, 35, 55)]
NET_RES_M = 0.01     # net wall texture, m per pixel
NET_ALBEDO = 0.55    # greyish twine
# The upper half of the image is rendered at half resolution only when its seabed is at least
# this far (median range): there forward scattering's range blur and the veil leave no detail
# finer than two pixels (our reading of "blur grows with range"); nearer, full resolution.
FAR_HALF_RES_MIN_RANGE_M = 3.0
GRID_STEP_PX = 16   # the light is computed on rays this many pixels apart, then upsampled
# The camera's highlight knee: where the lamps would light plain sand brighter than KNEE grey
# levels, the exposure is lowered locally (per 16-px cell of the light field) so that sand
# approaches CEILING instead of clipping, as a camera's tone curve compresses highlights.
# Without it the lamp's 1/r^2 spot at 0.3-0.5 m above the sand was pure white and an organism
# in it vanished: the servo lost a scallop it was closing in on, climbed, saw it again, and
# looped for 40 s (a `make demo` recording, 2026-12-14; docs/simulator.md).
HIGHLIGHT_KNEE = 150.0
HIGHLIGHT_CEILING = 205.0   # a scallop shell (up to 1.42x the sand) clips only in the spot's core


def highlight_knee(gain: np.ndarray, offset: np.ndarray, sand_bgr) -> tuple[np.ndarray, np.ndarray]:
    """Scale the (N, 3) gain and offset fields where sand of colour ``sand_bgr`` would be
    brighter than ``HIGHLIGHT_KNEE``: its brightness ``b`` becomes ``knee + (ceiling - knee)
    (1 - exp(-(b - knee) / (ceiling - knee)))``, continuous and smooth at the knee."""
    sand = gain * np.asarray(sand_bgr, float)[None, :] + offset
    peak = sand.max(axis=1)
    over = peak > HIGHLIGHT_KNEE
    if not over.any():
        return gain, offset
    span = HIGHLIGHT_CEILING - HIGHLIGHT_KNEE
    target = HIGHLIGHT_KNEE + span * (1.0 - np.exp(-(peak[over] - HIGHLIGHT_KNEE) / span))
    scale = np.ones(len(peak))
    scale[over] = target / peak[over]
    return gain * scale[:, None], offset * scale[:, None]

_SCALLOP = [(150, 190, 235), (120, 160, 230), (200, 215, 240), (110, 140, 210)]


@dataclass(frozen=True)
class _GridRays:
    """The coarse grid of rays the light is computed on, in the world frame."""

    step: int                 # pixels between grid rays
    gw: int                   # grid columns
    gh: int                   # grid rows
    floor: float              # the seabed's depth, m
    dirs: np.ndarray          # (N, 3) unit directions
    dz: np.ndarray            # (N,) their down component
    hit: np.ndarray           # (N,) the ray meets the seabed
    rng_m: np.ndarray         # (N,) range to the seabed (1 km when it misses)
    cos_axis: np.ndarray      # (N,) cosine to the optical axis (the lamp's beam)
    vignette: np.ndarray      # (N,) lens falloff


@dataclass(frozen=True)
class _LightFields:
    """The grid's light fields as uint8 images, ready to upsample onto the floor texture."""

    gain_u8: np.ndarray       # (gh, gw, 3) gain in 1/64 steps
    offset_u8: np.ndarray     # (gh, gw, 3) veil, 8-bit levels
    range_rows: np.ndarray    # (gh, gw) range to the seabed, NaN where it is not seen
    floor: float
    split: int                # first image row of the near band
    g_split: int              # its grid row


class Renderer:
    def __init__(self, scene: Scene, rng_texture: np.random.Generator, rng_render: np.random.Generator,
                 resolution_m: float = 0.005, quality: str = "full", style: WaterStyle | None = None) -> None:
        self.scene = scene
        self.rng = rng_render
        self.res = resolution_m
        self.quality = quality
        self.style = style or WaterStyle()
        half = scene.half_size + 0.25
        self.origin = (-half, -half)               # texture (row 0, col 0) = (north, east)
        self.size_px = int(math.ceil(2 * half / resolution_m))
        self._rng_tex = rng_texture
        self.base = self._sand(self.size_px)
        self._draw_distractors(self.base, kinds=(0, 1))
        self.texture = self.base.copy()
        self._organism_patches: dict[int, tuple[int, int, int, int, np.ndarray]] = {}
        self._draw_organisms(self.texture)
        self._draw_distractors(self.texture, kinds=(2,))
        self.border = tuple(int(x) for x in self.base[::97, ::97].reshape(-1, 3).mean(axis=0))
        # keep only the sand under each organism (to paint back on capture), not a second full texture
        self._base_patches = {i: self.base[r0:r1, c0:c1].copy()
                              for i, (r0, r1, c0, c1, _) in self._organism_patches.items()}
        del self.base
        self.levels = [self.texture]
        for _ in range(2):
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self._grids: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        noise = self.rng.standard_normal((512 + 64, 640 + 64, 3)) * 2.5
        self._noise_pos = np.clip(np.round(noise), 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(np.round(-noise), 0, 255).astype(np.uint8)
        self._snow = np.zeros((0, 3))
        self._snow_anchor = None
        self._frame = 0
        release_freed_memory()

    # ------------------------------------------------------------------ texture
    def _sand(self, n: int) -> np.ndarray:
        """Sand albedo: patchy low-frequency shading and ripples (made at half resolution), grain."""
        rng = self._rng_tex
        sand = np.asarray(self.scene.sand_color) * 255.0
        m = (n + 1) // 2
        low = cv2.resize(rng.standard_normal((max(4, n // 200),) * 2).astype(np.float32), (m, m),
                         interpolation=cv2.INTER_CUBIC)
        mid = cv2.resize(rng.standard_normal((max(8, n // 25),) * 2).astype(np.float32), (m, m),
                         interpolation=cv2.INTER_LINEAR)
        y = np.arange(m, dtype=np.float32)[:, None] * (2 * self.res)
        x = np.arange(m, dtype=np.float32)[None, :] * (2 * self.res)
        angle = rng.uniform(0, np.pi)
        wavelength = rng.uniform(0.08, 0.2)
        phase = (x * math.cos(angle) + y * math.sin(angle)) * np.float32(2 * np.pi / wavelength) + 1.5 * mid
        ripple = np.sin(phase)
        shade = 1.0 + 0.12 * low + 0.07 * mid + 0.03 * ripple * (0.5 + 0.5 * np.tanh(2 * low))
        half = np.empty((m, m, 3), np.uint8)
        for c in range(3):
            half[..., c] = np.clip(sand[c] * shade, 0, 255).astype(np.uint8)
        tex = cv2.resize(half, (n, n), interpolation=cv2.INTER_LINEAR)
        grain = rng.integers(-12, 13, size=(n, n, 1), dtype=np.int16).astype(np.uint8)
        grain_img = np.repeat(grain, 3, axis=2).view(np.int8)
        return cv2.add(tex, grain_img, dtype=cv2.CV_8U) if False else \
            np.clip(tex.astype(np.int16) + grain_img.astype(np.int16), 0, 255).astype(np.uint8)

    def _px(self, north: float, east: float) -> tuple[float, float]:
        return (east - self.origin[1]) / self.res, (north - self.origin[0]) / self.res

    def _draw_distractors(self, tex: np.ndarray, kinds: tuple[int, ...]) -> None:
        rng = self._rng_tex
        d = self.scene.distractors
        shift = 4
        mul = 1 << shift
        for i in range(len(d.kind)):
            if d.kind[i] not in kinds:
                continue
            cx, cy = self._px(*d.position[i])
            size_px = d.size[i] / self.res
            if d.kind[i] == 0:   # rock: irregular grey-brown polygon, lighter top
                n = int(rng.integers(6, 11))
                ang = np.sort(rng.uniform(0, 2 * np.pi, n))
                rad = size_px / 2 * rng.uniform(0.6, 1.0, n)
                pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)
                g = rng.uniform(70, 140)
                color = (g * rng.uniform(0.9, 1.1), g * rng.uniform(0.9, 1.1), g * rng.uniform(0.9, 1.2))
                cv2.fillPoly(tex, [np.round(pts * mul).astype(np.int32)], color, cv2.LINE_AA, shift)
                inner = np.stack([cx + 0.55 * rad * np.cos(ang) - size_px * 0.08,
                                  cy + 0.55 * rad * np.sin(ang) - size_px * 0.08], axis=1)
                cv2.fillPoly(tex, [np.round(inner * mul).astype(np.int32)], tuple(min(255, c * 1.25) for c in color),
                             cv2.LINE_AA, shift)
            elif d.kind[i] == 1:  # empty shell fragment: small pale ellipse
                axes = (max(1, int(size_px / 2 * mul)), max(1, int(size_px / 3 * mul)))
                color = tuple(float(x) for x in rng.uniform(170, 235, 3))
                cv2.ellipse(tex, (int(cx * mul), int(cy * mul)), axes, float(np.degrees(d.yaw[i])), 0, 360, color,
                            -1, cv2.LINE_AA, shift)
            else:                 # sea-grass tuft: curved green-olive blades
                blades = int(rng.integers(4, 10))
                for _ in range(blades):
                    a = d.yaw[i] + rng.uniform(-0.8, 0.8)
                    length = size_px * rng.uniform(0.5, 1.0)
                    bend = rng.uniform(-0.6, 0.6)
                    t = np.linspace(0, 1, 6)
                    px = cx + length * t * np.cos(a + bend * t)
                    py = cy + length * t * np.sin(a + bend * t)
                    color = (rng.uniform(20, 50), rng.uniform(80, 130), rng.uniform(50, 90))
                    pts = np.round(np.stack([px, py], 1) * mul).astype(np.int32)
                    cv2.polylines(tex, [pts], False, color, max(1, int(0.006 / self.res)), cv2.LINE_AA, shift)

    def _draw_organisms(self, tex: np.ndarray) -> None:
        rng = self._rng_tex
        org = self.scene.organisms
        shift = 4
        mul = 1 << shift
        for i in range(len(org)):
            cx, cy = self._px(*org.position[i])
            half_l = org.length[i] / 2 / self.res
            half_w = org.width[i] / 2 / self.res
            # yaw is the heading of the long axis in NED; texture x = east, y = north
            angle = math.degrees(math.atan2(math.cos(org.yaw[i]), math.sin(org.yaw[i])))
            pad = int(half_l * 1.6) + 4
            r0, r1 = max(0, int(cy) - pad), min(tex.shape[0], int(cy) + pad)
            c0, c1 = max(0, int(cx) - pad), min(tex.shape[1], int(cx) + pad)
            if r1 <= r0 or c1 <= c0:
                continue
            label = org.label_index[i]
            centre = (int(cx * mul), int(cy * mul))
            if label == 0:      # sea cucumber
                color = np.array(_CUCUMBER[rng.integers(len(_CUCUMBER))], float) * rng.uniform(0.8, 1.2)
                cv2.ellipse(tex, centre, (int(half_l * mul), int(half_w * mul)), angle, 0, 360,
                            tuple(color * 0.7), -1, cv2.LINE_AA, shift)
                cv2.ellipse(tex, centre, (int(half_l * 0.85 * mul), int(half_w * 0.6 * mul)), angle, 0, 360,
                            tuple(color), -1, cv2.LINE_AA, shift)
                n = int(8 + half_l * 0.6)
                u = rng.uniform(-0.85, 0.85, n)
                v = rng.uniform(-0.7, 0.7, n)
                ca, sa = math.cos(math.radians(angle)), math.sin(math.radians(angle))
                for k in range(n):
                    px = cx + u[k] * half_l * ca - v[k] * half_w * sa
                    py = cy + u[k] * half_l * sa + v[k] * half_w * ca
                    rad = max(1, int(half_w * rng.uniform(0.12, 0.25) * mul))
                    shade = color * rng.uniform(1.3, 1.8)
                    cv2.circle(tex, (int(px * mul), int(py * mul)), rad, tuple(np.minimum(shade, 255)), -1,
                               cv2.LINE_AA, shift)
            elif label == 1:    # sea urchin: spines then test
                color = np.array(_URCHIN[rng.integers(len(_URCHIN))], float) * rng.uniform(0.8, 1.2)
                spines = int(36 + half_l * 1.5)
                ang = rng.uniform(0, 2 * np.pi, spines)
                length = half_l * rng.uniform(0.7, 1.0, spines)
                for k in range(spines):
                    p1 = (int((cx + length[k] * math.cos(ang[k])) * mul), int((cy + length[k] * math.sin(ang[k])) * mul))
                    cv2.line(tex, centre, p1, tuple(color * rng.uniform(0.8, 1.4)), 1, cv2.LINE_AA, shift)
                cv2.circle(tex, centre, int(half_l * 0.5 * mul), tuple(color * 0.8), -1, cv2.LINE_AA, shift)
                cv2.circle(tex, (int((cx - half_l * 0.12) * mul), int((cy - half_l * 0.12) * mul)),
                           int(half_l * 0.2 * mul), tuple(np.minimum(color * 1.6, 255)), -1, cv2.LINE_AA, shift)
            else:               # scallop: ribbed fan with a hinge at one end of the long axis
                color = np.array(_SCALLOP[rng.integers(len(_SCALLOP))], float) * rng.uniform(0.85, 1.15)
                cv2.ellipse(tex, centre, (int(half_l * mul), int(half_w * mul)), angle, 0, 360,
                            tuple(np.minimum(color, 255)), -1, cv2.LINE_AA, shift)
                cv2.ellipse(tex, centre, (int(half_l * mul), int(half_w * mul)), angle, 0, 360,
                            tuple(color * 0.45), max(1, int(0.004 / self.res)), cv2.LINE_AA, shift)
                ca, sa = math.cos(math.radians(angle)), math.sin(math.radians(angle))
                hx, hy = cx - 0.85 * half_l * ca, cy - 0.85 * half_l * sa
                for t in np.linspace(-1.2, 1.2, 9):
                    ex = cx + half_l * math.cos(t) * ca - half_w * math.sin(t) * sa
                    ey = cy + half_l * math.cos(t) * sa + half_w * math.sin(t) * ca
                    cv2.line(tex, (int(hx * mul), int(hy * mul)), (int(ex * mul), int(ey * mul)),
                             tuple(color * 0.7), 1, cv2.LINE_AA, shift)
                cv2.circle(tex, (int(hx * mul), int(hy * mul)), max(1, int(half_w * 0.25 * mul)),
                           tuple(color * 0.8), -1, cv2.LINE_AA, shift)
            # partly buried: sand over the far part of the body along its long axis
            buried = org.buried[i]
            if buried > 0.02:
                rows, cols = np.mgrid[r0:r1, c0:c1]
                ca, sa = math.cos(math.radians(angle)), math.sin(math.radians(angle))
                along = ((cols - cx) * ca + (rows - cy) * sa) / max(half_l, 1.0)
                edge = 1.0 - 2.0 * buried
                wobble = 0.15 * np.sin((cols - cx) * 0.9 + (rows - cy) * 0.7)
                alpha = np.clip((along - edge + wobble) * 4.0, 0.0, 1.0)[..., None]
                patch = tex[r0:r1, c0:c1].astype(np.float32)
                tex[r0:r1, c0:c1] = (patch * (1 - alpha) + self.base[r0:r1, c0:c1] * alpha).astype(np.uint8)
            mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
            cv2.ellipse(mask, (int((cx - c0) * mul), int((cy - r0) * mul)),
                        (int((half_l * 1.3 + 2) * mul), int((max(half_w, half_l if label else half_w) * 1.3 + 2) * mul)),
                        angle, 0, 360, 255, -1, cv2.LINE_8, shift)
            self._organism_patches[i] = (r0, r1, c0, c1, mask)

    def remove_organism(self, index: int) -> None:
        """Paint the sand back where a captured organism lay (and in the pyramid levels)."""
        if index not in self._organism_patches:
            return
        r0, r1, c0, c1, mask = self._organism_patches.pop(index)
        region = self.texture[r0:r1, c0:c1]
        region[mask > 0] = self._base_patches.pop(index)[mask > 0]
        self._refresh_levels(r0, r1, c0, c1)

    def box_contrast(self, boxes: list, camera: Camera, r_wc: np.ndarray, centre: np.ndarray, time_s: float,
                     vehicle_depth: float, style: WaterStyle | None = None, percentile: float = 90.0) -> list[float]:
        """How visible each box's organism is, in 8-bit grey levels: what a labeller judges by.

        Two noise-free renders of the same view (no sensor noise, no marine snow, the same water,
        light and blur), with and without the boxes' organisms painted on the seabed; a box's
        contrast is the ``percentile`` of ``max_c |with - without|`` over the box's pixels. The
        lighting gain alone (:meth:`visible`) misses organisms that are lit but drown in the
        veiling light, or whose albedo is close to the sand's. ``object_id`` picks the organism.
        Does not touch the render random stream: the frame rendered before stays reproducible.
        """
        if not boxes:
            return []
        s = replace(style or self.style, noise=0.0, snow=0)
        index_of = {int(oid): i for i, oid in enumerate(self.scene.organisms.object_id)}
        wanted = sorted({index_of[b.object_id] for b in boxes
                         if b.object_id is not None and index_of.get(b.object_id) in self._organism_patches})
        frame = self._frame
        with_org = self.render(camera, r_wc, centre, time_s, vehicle_depth, s)
        # every pyramid level's region is saved and put back exactly (a rebuilt level would differ
        # from the pyrDown one in the last bit and change later frames of this scene)
        saved = []
        for i in wanted:
            r0, r1, c0, c1, _ = self._organism_patches[i]
            for level, lvl in enumerate(self.levels):
                f = 1 << level
                lr0, lr1, lc0, lc1 = r0 // f, -(-r1 // f), c0 // f, -(-c1 // f)
                saved.append((lvl, lr0, lc0, lvl[lr0:lr1, lc0:lc1].copy()))
        for i in wanted:
            r0, r1, c0, c1, mask = self._organism_patches[i]
            region = self.texture[r0:r1, c0:c1]
            region[mask > 0] = self._base_patches[i][mask > 0]
        try:
            for i in wanted:
                self._refresh_levels(*self._organism_patches[i][:4])
            without = self.render(camera, r_wc, centre, time_s, vehicle_depth, s)
        finally:
            for lvl, lr0, lc0, patch in reversed(saved):
                lvl[lr0:lr0 + patch.shape[0], lc0:lc0 + patch.shape[1]] = patch
            self._frame = frame
        diff = cv2.absdiff(with_org, without).max(axis=2)
        h, w = diff.shape
        out = []
        for b in boxes:
            x0, y0 = max(0, int(math.floor(b.x_min))), max(0, int(math.floor(b.y_min)))
            x1, y1 = min(w, int(math.ceil(b.x_max))), min(h, int(math.ceil(b.y_max)))
            patch = diff[y0:y1, x0:x1]
            out.append(float(np.percentile(patch, percentile)) if patch.size else 0.0)
        return out

    def _refresh_levels(self, r0: int, r1: int, c0: int, c1: int) -> None:
        """Rebuild the pyramid levels over a changed texture region."""
        for level in range(1, len(self.levels)):
            f = 1 << level
            lr0, lr1, lc0, lc1 = r0 // f, -(-r1 // f), c0 // f, -(-c1 // f)
            src = self.texture[lr0 * f:lr1 * f, lc0 * f:lc1 * f]
            small = cv2.resize(src, (lc1 - lc0, lr1 - lr0), interpolation=cv2.INTER_AREA)
            lvl = self.levels[level]
            lvl[lr0:lr0 + small.shape[0], lc0:lc0 + small.shape[1]] = small[:lvl.shape[0] - lr0, :lvl.shape[1] - lc0]

    # ------------------------------------------------------------------ frames
    @staticmethod
    def _ray_key(camera: Camera, step: int) -> tuple:
        """What the grid rays depend on: the image size and the intrinsics, by value.

        Never ``id(camera)``: a camera freed after one view and a new one allocated at the same
        address (the dataset makes a camera per view) would reuse the old camera's rays, so a
        forward view after a down view (another field of view) depended on the allocator."""
        c = camera.config
        return (c.width, c.height, camera.K.tobytes(), step)

    def _grid(self, camera: Camera, step: int) -> tuple[np.ndarray, np.ndarray]:
        key = ("rays", *self._ray_key(camera, step))
        if key not in self._grids:
            c = camera.config
            us = np.arange(step / 2, c.width, step, dtype=np.float64)
            vs = np.arange(step / 2, c.height, step, dtype=np.float64)
            uu, vv = np.meshgrid(us, vs)
            pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
            rays = pix @ camera.K_inv.T
            norm = np.linalg.norm(rays, axis=-1, keepdims=True)
            dirs = rays / norm
            cos_axis = dirs[..., 2]
            r2 = ((uu - c.width / 2) / (c.width / 2)) ** 2 + ((vv - c.height / 2) / (c.height / 2)) ** 2
            vignette = 1.0 - 0.25 * r2
            self._grids[key] = (dirs.reshape(-1, 3), np.stack([cos_axis.ravel(), vignette.ravel()], 1))
        return self._grids[key]

    def _cone(self, camera: Camera, step: int, cos_axis: np.ndarray, cone_deg: float) -> np.ndarray:
        """Lamp beam profile per grid ray; fixed in the camera frame, so cached per camera."""
        key = ("cone", *self._ray_key(camera, step), cone_deg)
        if key not in self._grids:
            theta = np.arccos(np.clip(cos_axis, -1, 1))
            self._grids[key] = np.exp(-(theta / math.radians(cone_deg)) ** 2)
        return self._grids[key]

    def render(self, camera: Camera, r_wc: np.ndarray, centre: np.ndarray, time_s: float,
               vehicle_depth: float, style: WaterStyle | None = None) -> np.ndarray:
        """One BGR frame of the scene seen by ``camera`` at ``centre`` with rotation ``r_wc``.

        The light is computed on a coarse grid of rays (every ``GRID_STEP_PX`` pixels): per ray a
        gain on the seabed's colour and an additive veil (the image-formation model of the module
        docstring); the textured floor is then warped into the image and lit with the upsampled
        fields, the net walls composited over it, and the sensor's snow, noise and blur added."""
        s = style or self.style
        rays = self._cast_grid_rays(camera, r_wc, centre, GRID_STEP_PX)
        gain, offset, cone, veil_field = self._floor_light(rays, centre, time_s, vehicle_depth, s, camera)
        net = self._net_fields(rays.dirs, rays.dz, centre, rays.rng_m, rays.hit, np.asarray(s.beta), cone,
                               rays.vignette, veil_field, s, rays.floor) if self.quality == "full" else None
        self.last_gain = gain.reshape(rays.gh, rays.gw, 3)
        self.last_step = rays.step
        if net is not None:
            gain, offset = self._dim_behind_net(gain, offset, net)
        gain, offset = highlight_knee(gain, offset, self.border)
        img = self._compose_floor(camera, r_wc, centre, rays, gain, offset)
        c = camera.config
        if net is not None:
            img = self._composite_net(img, net, camera, r_wc, centre, (rays.gh, rays.gw), (c.width, c.height))
        img = self._sensor_effects(img, camera, r_wc, centre, s)
        self._frame += 1
        return img

    def _cast_grid_rays(self, camera: Camera, r_wc: np.ndarray, centre: np.ndarray, step: int) -> _GridRays:
        """The grid rays in the world frame and where they meet the seabed (1 km when they do not)."""
        c = camera.config
        floor = self.scene.floor_depth_m
        dirs_cam, extra = self._grid(camera, step)
        gw, gh = len(np.arange(step / 2, c.width, step)), len(np.arange(step / 2, c.height, step))
        dirs = dirs_cam @ r_wc.T
        dz = dirs[:, 2]
        height = floor - centre[2]
        hit = (dz > 1e-3) & (height > 0)
        rng_m = np.where(hit, height / np.maximum(dz, 1e-3), 1e3)
        rng_m = np.minimum(rng_m, 1e3)
        return _GridRays(step, gw, gh, floor, dirs, dz, hit, rng_m, extra[:, 0], extra[:, 1])

    def _floor_light(self, rays: _GridRays, centre: np.ndarray, time_s: float, vehicle_depth: float,
                     s: WaterStyle, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per grid ray: the gain on the seabed's colour (daylight and lamp, attenuated both ways),
        the additive veil (0..255), the lamp's beam profile and the veiling-light field."""
        rng_m, dz = rays.rng_m, rays.dz
        beta = np.asarray(s.beta)
        trans = np.exp(-rng_m[:, None] * beta[None, :])                    # (N, 3)
        ambient = self._ambient_light(rays, trans, centre, time_s, s)
        vignette = rays.vignette
        cone = self._cone(camera, rays.step, rays.cos_axis, s.lamp_cone_deg)
        lamp = s.lamp * cone / np.maximum(rng_m, 0.3) ** 2
        lamp_rgb = lamp[:, None] * np.asarray(s.lamp_color)[None, :] * trans   # out-leg attenuation
        gain = (ambient + lamp_rgb) * trans * (vignette * s.exposure)[:, None]
        gain[~rays.hit] = 0.0
        veil = np.asarray(s.veil)
        # veiling light brighter towards the surface (rays looking up see the sunlit water)
        up = np.clip(-dz, 0.0, 1.0)
        veil_field = veil[None, :] * (0.75 + 0.5 * up)[:, None] * math.exp(-0.05 * max(vehicle_depth, 0.0))
        haze = 1.0 - trans
        lamp_haze = (s.lamp * 0.06 * cone)[:, None] * (1.0 - np.exp(-np.minimum(rng_m, 4.0)[:, None] * beta))
        offset = (veil_field * haze + lamp_haze) * 255.0 * (vignette * s.exposure)[:, None]
        return gain, offset, cone, veil_field

    def _ambient_light(self, rays: _GridRays, trans: np.ndarray, centre: np.ndarray, time_s: float,
                       s: WaterStyle) -> np.ndarray:
        """Daylight at the seabed's depth, with moving caustics in shallow water ("full" quality)."""
        depth_here = max(0.0, rays.floor)
        day = np.asarray(s.daylight) * np.exp(-np.asarray(s.daylight_k) * depth_here)
        ambient = np.broadcast_to(day, trans.shape).copy()
        caustic_strength = s.caustics * math.exp(-depth_here / 2.5)
        if caustic_strength > 0.01 and self.quality == "full":
            px = centre[0] + rays.rng_m * rays.dirs[:, 0]
            py = centre[1] + rays.rng_m * rays.dirs[:, 1]
            k = 2 * np.pi / 0.35
            wave = (np.sin(k * px + 1.3 * time_s) + np.sin(k * 0.83 * py - 1.1 * time_s)
                    + np.sin(k * 0.61 * (px + py) + 0.7 * time_s))
            caustic = np.maximum(wave, 0.0) ** 2 / 4.5
            ambient *= (1.0 + caustic_strength * (caustic - 0.35))[:, None]
        return ambient

    @staticmethod
    def _dim_behind_net(gain: np.ndarray, offset: np.ndarray, net) -> tuple[np.ndarray, np.ndarray]:
        """Behind the open mesh the longer path's veiling light dims the far seabed: a smooth
        blend towards the wall's veil, folded into the floor's own fields on the grid (one
        full-resolution pass fewer than blending the image)."""
        dim = 0.35 * net[0].astype(np.float64)
        gain = gain * (1.0 - dim)[:, None]
        offset = offset * (1.0 - dim)[:, None] + np.clip(net[3], 0, 255) * dim[:, None]
        return gain, offset

    def _compose_floor(self, camera: Camera, r_wc: np.ndarray, centre: np.ndarray, rays: _GridRays,
                       gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """The lit seabed image: the floor texture times the upsampled gain plus the veil."""
        c = camera.config
        w, h, step, gw, gh = c.width, c.height, rays.step, rays.gw, rays.gh
        # fields to uint8 (gain in 1/64 steps, up to 4x), composed with the floor texture band by band
        gain_u8 = np.clip(gain * 64.0, 0, 255).astype(np.uint8).reshape(gh, gw, 3)
        offset_u8 = np.clip(offset, 0, 255).astype(np.uint8).reshape(gh, gw, 3)
        range_rows = np.where(rays.hit, rays.rng_m, np.nan).reshape(gh, gw)
        img = np.empty((h, w, 3), np.uint8)
        split = h // 2
        g_split = split // step
        banded = (self.quality == "full" and gw * step == w and gh * step == h and split % step == 0
                  and w % 2 == 0 and split % 2 == 0 and 1 <= g_split < gh)
        fields = _LightFields(gain_u8, offset_u8, range_rows, rays.floor, split, g_split)
        if banded:
            self._compose_near_band(img, camera, r_wc, centre, fields, step)
            self._compose_far_band(img, camera, r_wc, centre, fields, step)
        else:
            # any image size, and "fast" quality: whole-image fields; the far band by nearest lookup
            floor = rays.floor
            gain_img = cv2.resize(gain_u8, (w, h), interpolation=cv2.INTER_LINEAR)
            offset_img = cv2.resize(offset_u8, (w, h), interpolation=cv2.INTER_LINEAR)
            tex = np.empty((h, w, 3), np.uint8)
            tex[:split] = self._floor_band(camera, r_wc, centre, floor, range_rows, 0, split, 1, cv2.INTER_NEAREST)
            tex[split:] = self._floor_band(camera, r_wc, centre, floor, range_rows, split, h, 1, cv2.INTER_LINEAR)
            cv2.multiply(tex, gain_img, img, scale=1.0 / 64.0)
            cv2.add(img, offset_img, img)
        return img

    def _compose_near_band(self, img: np.ndarray, camera: Camera, r_wc: np.ndarray, centre: np.ndarray,
                           f: _LightFields, step: int) -> None:
        """The near (lower) half at full resolution. Each band upsamples only its own grid rows
        (plus one each side), which reproduces the whole-image cv2.resize mapping exactly."""
        w, h = camera.config.width, camera.config.height
        gh = f.gain_u8.shape[0]
        near_rows = slice(f.g_split - 1, gh)
        n_pad = step                                  # output rows of the extra grid row above
        near_h = (gh - f.g_split + 1) * step
        gain_near = cv2.resize(f.gain_u8[near_rows], (w, near_h), interpolation=cv2.INTER_LINEAR)[n_pad:]
        offset_near = cv2.resize(f.offset_u8[near_rows], (w, near_h), interpolation=cv2.INTER_LINEAR)[n_pad:]
        tex = self._floor_band(camera, r_wc, centre, f.floor, f.range_rows, f.split, h, 1, cv2.INTER_LINEAR)
        near = img[f.split:]
        cv2.multiply(tex, gain_near, near, scale=1.0 / 64.0)
        cv2.add(near, offset_near, near)

    def _compose_far_band(self, img: np.ndarray, camera: Camera, r_wc: np.ndarray, centre: np.ndarray,
                          f: _LightFields, step: int) -> None:
        """The far (upper) half, composed at half resolution and upsampled: at its range the
        water's forward scattering (a point spread growing with range) and the veil leave no
        detail finer than two pixels, and a quarter of the pixels read a quarter of the texels.
        When the upper half is near too (a down camera, a steep tilt, the vehicle low over the
        seabed) there is no range blur to lean on: full resolution."""
        w = camera.config.width
        split, g_split = f.split, f.g_split
        far_rows = slice(0, g_split + 1)
        far_seen = f.range_rows[:g_split][np.isfinite(f.range_rows[:g_split])]
        if far_seen.size == 0 or float(np.median(far_seen)) >= FAR_HALF_RES_MIN_RANGE_M:
            far_h = (g_split + 1) * step // 2         # half-resolution rows of those grid rows
            gain_far = cv2.resize(f.gain_u8[far_rows], (w // 2, far_h), interpolation=cv2.INTER_LINEAR)
            offset_far = cv2.resize(f.offset_u8[far_rows], (w // 2, far_h), interpolation=cv2.INTER_LINEAR)
            small = self._floor_band(camera, r_wc, centre, f.floor, f.range_rows, 0, split, 2, cv2.INTER_LINEAR)
            small = cv2.multiply(small, np.ascontiguousarray(gain_far[:split // 2]), scale=1.0 / 64.0)
            cv2.add(small, np.ascontiguousarray(offset_far[:split // 2]), small)
            cv2.resize(small, (w, split), dst=img[:split], interpolation=cv2.INTER_LINEAR)
        else:
            far_h = (g_split + 1) * step
            gain_far = cv2.resize(f.gain_u8[far_rows], (w, far_h), interpolation=cv2.INTER_LINEAR)[:split]
            offset_far = cv2.resize(f.offset_u8[far_rows], (w, far_h), interpolation=cv2.INTER_LINEAR)[:split]
            tex = self._floor_band(camera, r_wc, centre, f.floor, f.range_rows, 0, split, 1, cv2.INTER_LINEAR)
            far = img[:split]
            cv2.multiply(tex, np.ascontiguousarray(gain_far), far, scale=1.0 / 64.0)
            cv2.add(far, np.ascontiguousarray(offset_far), far)

    def _sensor_effects(self, img: np.ndarray, camera: Camera, r_wc: np.ndarray, centre: np.ndarray,
                        s: WaterStyle) -> np.ndarray:
        """Marine snow, sensor noise and the optional blur ("full" quality only)."""
        if self.quality != "full":
            return img
        self._marine_snow(img, camera, r_wc, centre, s)
        if s.noise > 0:
            self._add_noise(img, s.noise)
        if s.blur > 1.0:
            # strong forward scattering / defocus; mild blur comes from the texture level bias
            img = cv2.GaussianBlur(img, (3, 3), s.blur - 0.5)
        return img

    def _add_noise(self, img: np.ndarray, noise: float) -> None:
        """Signed Gaussian noise as two saturating uint8 passes from a precomputed bank."""
        h, w = img.shape[:2]
        oy, ox = (int(x) for x in self.rng.integers(0, 64, 2))
        if h <= 512 and w <= 640:
            pos = self._noise_pos[oy:oy + h, ox:ox + w]
            neg = self._noise_neg[oy:oy + h, ox:ox + w]
        else:
            n = self.rng.standard_normal((h, w, 3)) * 2.5
            pos, neg = np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)
        scale = noise / 2.5
        if abs(scale - 1.0) > 0.05:
            pos = cv2.convertScaleAbs(pos, alpha=scale)
            neg = cv2.convertScaleAbs(neg, alpha=scale)
        cv2.add(img, pos, img)
        cv2.subtract(img, neg, img)

    def _floor_band(self, camera: Camera, r_wc: np.ndarray, centre: np.ndarray, floor: float,
                    range_rows: np.ndarray, y0: int, y1: int, scale: int, interp: int) -> np.ndarray:
        """The textured floor seen by image rows y0..y1, warped by the floor homography at 1/scale
        resolution from the pyramid level matching its pixel footprint (far bands read a small level:
        sharp enough and cache-friendly)."""
        w = camera.config.width
        step = self.last_step
        out_size = (w // scale, (y1 - y0) // scale)
        rows = range_rows[y0 // step:max(y0 // step + 1, y1 // step)]
        finite = rows[np.isfinite(rows)]
        if finite.size == 0:
            band = np.empty((out_size[1], out_size[0], 3), np.uint8)
            band[:] = self.border
            return band
        gsd = scale * float(np.median(finite)) / camera.K[0, 0]
        level = int(np.clip(math.floor(math.log2(max(gsd / self.res, 1.0)) + 0.7), 0, len(self.levels) - 1))
        res = self.res * (1 << level)
        hmat = camera.floor_homography(r_wc, centre, floor, (self.origin[0] + 0.5 * (res - self.res),
                                                             self.origin[1] + 0.5 * (res - self.res)), res)
        # the homography maps texture to image: shift to the band's first row, then (scale 2) to the
        # half-resolution pixel whose centre is at full resolution (2u' + 0.5, 2v' + 0.5), cv2.resize's convention
        to_band = np.array([[1.0 / scale, 0.0, 0.5 / scale - 0.5],
                            [0.0, 1.0 / scale, (0.5 - y0) / scale - 0.5], [0.0, 0.0, 1.0]])
        return cv2.warpPerspective(self.levels[level], to_band @ hmat, out_size, flags=interp,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=self.border)

    # ------------------------------------------------------------------ net walls
    def _net_texture(self) -> np.ndarray:
        """The cage net: twine every 5 cm (knotted mesh) on a 1 cm/px wall texture, 0..255 coverage."""
        if getattr(self, "_net", None) is None:
            width = int(round(2 * self.scene.half_size / NET_RES_M))
            height = int(round(self.scene.floor_depth_m / NET_RES_M)) + 1
            net = np.zeros((height, width), np.uint8)
            mesh = int(round(0.05 / NET_RES_M))
            net[:, ::mesh] = 170
            net[::mesh, :] = 170
            net[::mesh, ::mesh] = 255
            self._net = net
        return self._net

    def _net_fields(self, dirs, dz, centre, rng_m, hit, beta, cone, vignette, veil_field, s, floor):
        """Which grid rays see a net wall before the seabed, and the wall's lighting there."""
        half = self.scene.half_size
        t_wall = np.full(len(dz), np.inf)
        which = np.full(len(dz), -1)
        for k, (axis, sign) in enumerate(((0, -1), (0, 1), (1, -1), (1, 1))):
            d = dirs[:, axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (sign * half - centre[axis]) / d
            other = centre[1 - axis] + t * dirs[:, 1 - axis]
            z = centre[2] + t * dz
            ok = (t > 0) & (np.abs(other) <= half) & (z > 0) & (z < floor) & (t < t_wall)
            t_wall = np.where(ok, t, t_wall)
            which = np.where(ok, k, which)
        seen = np.isfinite(t_wall) & (t_wall < np.where(hit, rng_m, np.inf)) & (t_wall < 12.0)
        if not seen.any():
            return None
        tw = np.where(seen, t_wall, 1e3)
        trans = np.exp(-tw[:, None] * beta[None, :])
        z = np.clip(centre[2] + tw * dz, 0.0, floor)
        ambient = np.asarray(s.daylight)[None, :] * np.exp(-np.asarray(s.daylight_k)[None, :] * z[:, None])
        lamp = (s.lamp * cone / np.maximum(tw, 0.3) ** 2)[:, None] * trans
        gain = (ambient + lamp) * trans * (vignette * s.exposure)[:, None] * NET_ALBEDO
        offset = veil_field * (1.0 - trans) * 255.0 * (vignette * s.exposure)[:, None]
        return seen, which, gain, offset, float(tw[seen].min())

    def _composite_net(self, img, net, camera, r_wc, centre, grid_shape, size):
        seen, which, gain, offset, nearest_m = net
        # bilinear when the net is close; nearest (3x cheaper) when it is far and hazy
        interp = cv2.INTER_LINEAR if nearest_m < 3.0 else cv2.INTER_NEAREST
        gh, gw = grid_shape
        w, h = size
        half = self.scene.half_size
        tex = self._net_texture()
        grid_rows = np.flatnonzero(seen.reshape(gh, gw).any(axis=1))
        # work on the grid rows that see a wall (plus one either side), resized to their pixel band
        g0, g1 = max(0, grid_rows[0] - 1), min(gh, grid_rows[-1] + 2)
        step_y = h // gh
        y0, y1 = g0 * step_y, min(h, g1 * step_y)
        band = (w, y1 - y0)
        shift_rows = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        twine = np.zeros((y1 - y0, w), np.uint8)
        for k in np.unique(which[seen]):
            axis, sign = ((0, -1), (0, 1), (1, -1), (1, 1))[int(k)]
            if axis == 0:   # wall x = sign*half: u along east, v down
                a = np.array([[0.0, 0.0, sign * half], [NET_RES_M, 0.0, -half], [0.0, NET_RES_M, 0.0]])
            else:           # wall y = sign*half: u along north
                a = np.array([[NET_RES_M, 0.0, -half], [0.0, 0.0, sign * half], [0.0, NET_RES_M, 0.0]])
            a[:, 2] -= centre
            hmat = shift_rows @ camera.K @ r_wc.T @ a
            part = cv2.warpPerspective(tex, hmat, band, flags=interp, borderMode=cv2.BORDER_CONSTANT,
                                       borderValue=0)
            np.maximum(twine, part, out=twine)

        def up(field: np.ndarray, channels: int, dtype=np.uint8) -> np.ndarray:
            rows = field.reshape(gh, gw, channels)[g0:g1].astype(dtype)
            return cv2.resize(rows, (w, y1 - y0), interpolation=cv2.INTER_LINEAR)

        vis = up(seen.astype(np.float64) * 255.0, 1)                      # 0..255, soft at the wall's edge
        net_px = up(np.clip(gain * 255.0 + offset, 0, 255), 3)            # lit, hazed twine colour
        # (the veil behind the mesh is already in the floor's fields, see render())
        # the twine over it: region * (1 - alpha) + twine colour * alpha, alpha = coverage x visibility,
        # in saturating uint8 passes (fixed-point, 1/255 steps)
        alpha = cv2.cvtColor(cv2.multiply(twine, vis, scale=1.0 / 255.0), cv2.COLOR_GRAY2BGR)
        region = img[y0:y1]
        cv2.multiply(region, cv2.bitwise_not(alpha), region, scale=1.0 / 255.0)
        cv2.add(region, cv2.multiply(net_px, alpha, scale=1.0 / 255.0), region)
        return img

    def visible(self, boxes: list, min_gain: float = 0.1) -> list:
        """The boxes of the last frame whose centre is lit well enough to be seen.

        ``gain`` is the factor from albedo to pixel value (green channel); below ~0.1 an
        organism is darker than 25/255 and drowns in the veiling light and noise.
        """
        if getattr(self, "last_gain", None) is None:
            return boxes
        gh, gw, _ = self.last_gain.shape
        kept = []
        for b in boxes:
            cx, cy = b.center
            i = min(gh - 1, max(0, int(cy // self.last_step)))
            j = min(gw - 1, max(0, int(cx // self.last_step)))
            if self.last_gain[i, j, 1] >= min_gain:
                kept.append(b)
        return kept

    def _marine_snow(self, img: np.ndarray, camera: Camera, r_wc: np.ndarray, centre: np.ndarray,
                     s: WaterStyle) -> None:
        if s.snow <= 0:
            return
        box = 3.0
        if self._snow.shape[0] != s.snow or self._snow_anchor is None:
            self._snow = self.rng.uniform(-box, box, size=(s.snow, 3))
            self._snow_anchor = centre.copy()
        # particles are fixed in the water (they drift slowly); wrap them around the camera
        self._snow += self.rng.standard_normal(self._snow.shape) * 0.003
        rel = self._snow - (centre - self._snow_anchor)
        rel = (rel + box) % (2 * box) - box
        cam = rel @ r_wc
        front = (cam[:, 2] > 0.15) & (cam[:, 2] < 2.5)
        if not front.any():
            return
        cam = cam[front]
        uv = camera.project(cam)
        w, h = camera.config.width, camera.config.height
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        for (u, v), z in zip(uv[inside], cam[inside, 2]):
            brightness = min(255.0, s.lamp * 90.0 / (z * z + 0.3))
            radius = max(1, int(round(2.0 / z)))
            cv2.circle(img, (int(u), int(v)), radius, (brightness, brightness, brightness * 0.95), -1, cv2.LINE_AA)


def release_freed_memory() -> None:
    """Hand the texture build's freed temporaries back to the OS (glibc keeps them otherwise:
    its mmap threshold rises after the first large frees). Idle RSS is a service target."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
