"""The discrete image grid of paper 002, Fig. 12, and the pixel errors the servo uses.

The paper divides its 2048 x 1536 CCD image into a 32 x 24 grid of 64 x 64-pixel
cells and names areas of it: the *desirable* states (the target where the pipe
can absorb it), *approaching* states, *dangerous* states (about to leave the
field of view) and *safe* states. The figure shows the areas but not their exact
cells, so here is our reading of it, for any image size (the same 32 x 24 grid,
cells of ``width / 32`` x ``height / 24`` pixels; 20 x 20 at 640 x 480):

* **desirable** — within ``desirable_cells`` columns of the desired point and
  from ``desirable_rows_above`` rows above it to ``desirable_cells`` rows below
  (the image points from which the final absorption run starts: it covers the
  remaining distance, computed from the row, so the area reaches further up);
* **dangerous** — the outer ``dangerous_cells`` ring of cells: a target there
  may leave the image on the next push;
* **approaching** — the central column band (within ``approach_columns`` cells
  of the desired column) above the desirable area: the target is ahead and
  roughly aligned, the vehicle closes in;
* **safe** — everything else: in view, but off to the side.

Errors: ``e_x, e_y`` are the pixel errors of the target centre to the desired
point, normalised piecewise so that each image edge maps to -1 or +1 whatever
the desired point (the universe of the fuzzy inputs is [-1, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

GRID_COLS, GRID_ROWS = 32, 24


@dataclass(frozen=True)
class ImageGrid:
    width: int = 640
    height: int = 480
    desired_u: float = 0.5        # fraction of the width
    desired_v: float = 0.88       # fraction of the height: low in the image, just ahead of the pipe
    desirable_cells: int = 2
    desirable_rows_above: int = 4
    dangerous_cells: int = 1
    approach_columns: int = 5
    fx: float | None = None       # focal length in pixels (for the bearing error of eq. 8)

    @property
    def cell_w(self) -> float:
        return self.width / GRID_COLS

    @property
    def cell_h(self) -> float:
        return self.height / GRID_ROWS

    @property
    def desired_px(self) -> tuple[float, float]:
        return self.desired_u * self.width, self.desired_v * self.height

    def cell(self, u: float, v: float) -> tuple[int, int]:
        """(column, row) of the grid cell holding pixel (u, v), clamped to the grid."""
        col = min(GRID_COLS - 1, max(0, int(u // self.cell_w)))
        row = min(GRID_ROWS - 1, max(0, int(v // self.cell_h)))
        return col, row

    def area(self, u: float, v: float) -> str:
        col, row = self.cell(u, v)
        dcol, drow = self.cell(*self.desired_px)
        if abs(col - dcol) <= self.desirable_cells and -self.desirable_rows_above <= row - drow <= self.desirable_cells:
            return "desirable"
        ring = self.dangerous_cells
        if col < ring or row < ring or col >= GRID_COLS - ring or row >= GRID_ROWS - ring:
            return "dangerous"
        if abs(col - dcol) <= self.approach_columns and row < drow:
            return "approaching"
        return "safe"

    def pixel_error(self, u: float, v: float) -> tuple[float, float]:
        """Target centre minus desired point, pixels (x right +, y down +)."""
        du, dv = self.desired_px
        return u - du, v - dv

    def normalised_error(self, u: float, v: float) -> tuple[float, float]:
        """Pixel error scaled so the image edges are -1 / +1 (the fuzzy universe)."""
        du, dv = self.desired_px
        ex = (u - du) / (du if u < du else self.width - du)
        ey = (v - dv) / (dv if v < dv else self.height - dv)
        return max(-1.0, min(1.0, ex)), max(-1.0, min(1.0, ey))

    def bearing_error_rad(self, u: float) -> float:
        """Eq. 8's orientation error seen in the image: the angle between the ray to
        the target and the ray to the desired point, about the camera's vertical."""
        fx = self.fx or (self.width / 2.0) / math.tan(math.radians(40.0))
        du, _ = self.desired_px
        cx = self.width / 2.0
        return math.atan((u - cx) / fx) - math.atan((du - cx) / fx)
