"""Solid surfaces: the cage's four net walls and the seabed stop the hull.

Each surface is a plane bounding the water the vehicle may occupy, with its unit normal
``n`` pointing into the solid (NED): free space is ``n . x <= offset``. The hull is a box
of the vehicle's real extent (BlueROV2 Heavy: 0.457 m long, 0.575 m wide, 0.254 m high,
centred on the CG); how far it reaches along ``n`` is the box's support function,
``sum_i half_i |n . R e_i|`` (so a yawed or pitched vehicle reaches further).

After each physics step (:func:`resolve`), a hull that crossed a surface is put back on
it (along the normal) and its velocity into the surface is removed: an inelastic contact,
as a soft net or sand absorbs the blow. Friction acts along the surface as Coulomb's law
in impulse form: the sliding velocity loses at most ``friction`` times the normal velocity
removed in that step, so a vehicle pressed against the net by a force ``F`` is slowed
along it by ``friction * F`` as a dry contact would be. Velocity away from the surface
(a push, a current, thrust) is kept: nothing sticks.

Contact events (:class:`ContactTracker`) are debounced by distance: a contact with a
surface is *new* when the hull touches it after having been more than ``release_m``
(5 cm) clear of that surface since its last contact. Resting on the sand, scraping along
the net, or a vehicle bobbing against either gives one event, not one per physics step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Twine on nylon netting and a ROV's plastic skids on wet sand: a dry-contact estimate (our choice).
DEFAULT_FRICTION = 0.4
RELEASE_M = 0.05


@dataclass(frozen=True)
class Surface:
    """A solid plane: free space is ``normal . x <= offset`` (NED, normal into the solid)."""

    name: str
    normal: tuple[float, float, float]
    offset: float


@dataclass(frozen=True)
class Touch:
    """A surface the hull reached in this step."""

    surface: Surface
    normal_speed_mps: float     # speed into the surface that was removed (>= 0)
    point_ned: tuple[float, float, float]   # the surface point nearest the vehicle's centre


def cage_surfaces(cage_size_m: float, seabed_depth_m: float) -> list[Surface]:
    """The four net walls of a square cage centred on the NED origin, and the flat seabed."""
    half = cage_size_m / 2.0
    return [Surface("net_north", (1.0, 0.0, 0.0), half), Surface("net_south", (-1.0, 0.0, 0.0), half),
            Surface("net_east", (0.0, 1.0, 0.0), half), Surface("net_west", (0.0, -1.0, 0.0), half),
            Surface("seabed", (0.0, 0.0, 1.0), seabed_depth_m)]


def hull_reach(rotation: np.ndarray, half_extents: np.ndarray, normal: np.ndarray) -> float:
    """How far the box hull reaches from its centre along ``normal`` (the box's support function)."""
    return float(np.abs(normal @ rotation) @ half_extents)


def clearance(position: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray, surface: Surface) -> float:
    """Gap between the hull and the surface, m (negative: the hull is through it)."""
    n = np.asarray(surface.normal)
    return surface.offset - float(n @ position) - hull_reach(rotation, half_extents, n)


class Solids:
    """The surfaces as arrays, so that one physics step costs a few microseconds when nothing touches."""

    def __init__(self, surfaces: list[Surface], half_extents: np.ndarray, friction: float) -> None:
        self.surfaces = surfaces
        self.normals = np.array([s.normal for s in surfaces], float)
        self.offsets = np.array([s.offset for s in surfaces], float)
        self.half_extents = np.asarray(half_extents, float)
        self.friction = friction

    def gaps(self, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Gap between the hull and each surface, m (negative: through it)."""
        reach = np.abs(self.normals @ rotation) @ self.half_extents
        return self.offsets - self.normals @ position - reach

    def resolve(self, state, rotation: np.ndarray, h: float) -> list[Touch]:
        """Put a hull that crossed a surface back on it and stop its motion into it (in place).

        ``state`` is a :class:`~services.simulator.vehicle.VehicleState` (position NED, body
        velocity); ``h`` the step, so that the body acceleration the IMU reads includes the
        contact's velocity change. Returns the surfaces touched."""
        gaps = self.gaps(state.position, rotation)
        if gaps.min() >= 0.0:
            return []
        touches = []
        for i in np.flatnonzero(gaps < 0.0):
            touches.append(self._stop(state, rotation, i, float(gaps[i]), h))
        return touches

    def _stop(self, state, rotation: np.ndarray, i: int, gap: float, h: float) -> Touch:
        """Inelastic contact with surface ``i``: back onto it, no velocity into it, Coulomb friction along it."""
        n = self.normals[i]
        state.position = state.position + gap * n
        vel_ned = rotation @ state.velocity[:3]
        removed = max(float(n @ vel_ned), 0.0)
        new_ned = vel_ned - removed * n
        tangential = new_ned - float(n @ new_ned) * n
        sliding = float(np.linalg.norm(tangential))
        if sliding > 0.0 and removed > 0.0:
            new_ned = new_ned - tangential * (min(sliding, self.friction * removed) / sliding)
        new_body = rotation.T @ new_ned
        state.acceleration = state.acceleration.copy()
        state.acceleration[:3] += (new_body - state.velocity[:3]) / h
        state.velocity = np.concatenate([new_body, state.velocity[3:]])
        point = state.position - (float(n @ state.position) - self.offsets[i]) * n
        return Touch(self.surfaces[i], removed, tuple(float(x) for x in point))


class ContactTracker:
    """Turns touches into contact events, debounced by distance (see the module docstring)."""

    def __init__(self, solids: Solids, release_m: float = RELEASE_M) -> None:
        self.solids = solids
        self.release_m = release_m
        self._engaged = np.zeros(len(solids.surfaces), bool)
        self._index = {s.name: i for i, s in enumerate(solids.surfaces)}

    def update(self, touches: list[Touch], position: np.ndarray, rotation: np.ndarray) -> list[Touch]:
        """The touches that start a new contact; call once per physics step, after :meth:`Solids.resolve`."""
        new = [t for t in touches if not self._engaged[self._index[t.surface.name]]]
        for t in touches:
            self._engaged[self._index[t.surface.name]] = True
        if self._engaged.any():
            self._engaged &= self.solids.gaps(position, rotation) <= self.release_m
        return new
