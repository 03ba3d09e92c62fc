"""From the operator's TipReference to a reference trajectory over the horizon, in the rig frame.

Teleop sends velocity references in the FOB camera frame (x right, y down, z forward in the
image). The MPC's model works in the rig frame, so the velocity is rotated by the camera's
orientation, estimated from the shape sensor's backbone:

- forward (camera z) is the tangent of the distal end of the backbone;
- the roll cannot be read off points, but a FOB does not twist about its axis: a frame is
  carried from the proximal end of the sensed segment, where the scope's orientation in the
  rig is fixed by its mount (``base_up``, the image-up direction there), to the tip by
  parallel transport (the rotation-minimising frame of the backbone curve);
- once the FOB is in, the sensed segment's proximal end lies inside the airway and its
  tangent turns with the anatomy — in the trachea it points along ``base_up`` itself, where
  projecting ``base_up`` degenerates and then flips the image 180° (found in the last 4–5 cm
  before the carina of both built-in airways). :class:`ProximalUp` therefore projects
  ``base_up`` once, at the start, and from then on carries the proximal up over time by the
  minimal rotation between successive proximal tangents;
- the sensor's noise (0.5 mm a point, 2 mm apart) turns each interval's direction by about
  0.3 rad, and parallel transport over 47 noisy intervals accumulates a random roll (median
  34°, 90th percentile 88° in a recorded trial: the MPC then pulled the wrong tendon).
  :class:`FrameBackbone` therefore estimates the frame from a smoothed backbone: a short
  exponential average over samples, then a low-order polynomial along the fibre (median 9°,
  the interquartile range within ±10° while navigating). The learned model's history keeps
  the raw samples it was trained on.

A velocity reference is integrated into a position anchor (``p* += v dt`` each period), so
a centred hat (v = 0) holds the tip where the operator left it, against disturbances; the
anchor is leashed to within ``leash_m`` of the tip (no wind-up while the tip is held by a
wall). Stage k's reference is ``p*(t + k dt)`` and ``v``. A position reference (rig frame)
holds ``p`` over the horizon with zero velocity.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from bris.services.mpc.problem import Reference

CAMERA_FRAME = "fob_camera"
RIG_FRAME = "rig"


def _unit(v: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise ValueError("cannot normalise a zero vector")
    out: np.ndarray = v / norm
    return out


def _rotate_minimal(v: np.ndarray, from_t: np.ndarray, to_t: np.ndarray) -> np.ndarray:
    """``v`` turned by the smallest rotation taking unit ``from_t`` onto unit ``to_t``."""
    axis = np.cross(from_t, to_t)
    sin = float(np.linalg.norm(axis))
    if sin < 1e-12:
        return v
    k = axis / sin
    cos = float(from_t @ to_t)
    out: np.ndarray = v * cos + np.cross(k, v) * sin + k * float(k @ v) * (1.0 - cos)
    return out


def smooth_backbone(backbone_m: np.ndarray, degree: int) -> np.ndarray:
    """The least-squares polynomial of ``degree`` (Legendre basis) through the points along
    the fibre, each coordinate against the sample index (the sensor's points are evenly
    spaced in arc length). ``degree`` 0 … n−1; ≥ n−1 gives the points back."""
    pts = np.asarray(backbone_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
        raise ValueError("a backbone is an (n, 3) array of at least 2 points")
    if degree < 0:
        raise ValueError("the polynomial degree is 0 or more")
    if degree >= len(pts) - 1:
        return pts.copy()
    out: np.ndarray = _fit_projection(len(pts), degree) @ pts
    return out


@functools.lru_cache(maxsize=8)
def _fit_projection(points: int, degree: int) -> np.ndarray:
    """The (points × points) matrix taking samples to their least-squares polynomial."""
    basis = np.polynomial.legendre.legvander(np.linspace(-1.0, 1.0, points), degree)
    out: np.ndarray = basis @ np.linalg.pinv(basis)
    return out


@dataclass
class FrameBackbone:
    """The backbone the camera frame is estimated from: each sample averaged into the last
    (gain ``gain`` per sample, 1 = no averaging), then fitted by :func:`smooth_backbone`."""

    degree: int
    gain: float
    _average: np.ndarray | None = None

    def reset(self) -> None:
        self._average = None

    def update(self, backbone_m: np.ndarray) -> np.ndarray:
        pts = np.asarray(backbone_m, dtype=float)
        if self._average is None or self._average.shape != pts.shape:
            self._average = pts.copy()
        else:
            self._average = self._average + self.gain * (pts - self._average)
        return smooth_backbone(self._average, self.degree)


def proximal_tangent(backbone_m: np.ndarray, span: int = 8) -> np.ndarray:
    """The unit tangent at the backbone's proximal end, over its first ``span`` intervals
    (≈ 17 mm of a 10 cm sensor: one interval's direction is mostly the sensor's noise)."""
    pts = np.asarray(backbone_m, dtype=float)
    for k in range(min(span, len(pts) - 1), 0, -1):
        d = pts[k] - pts[0]
        if float(np.linalg.norm(d)) > 1e-9:
            return _unit(d)
    raise ValueError("backbone has no length")


@dataclass
class ProximalUp:
    """Image-up at the proximal end of the sensed segment, followed over time (see the
    module notes). Each update projects ``base_up`` onto the plane across the tangent and
    takes the sign that continues the last estimate (a bend in the plane of ``base_up``
    turns the true up into minus the projection past 90°); where the tangent lies within
    ``degenerate`` (sine) of ``base_up`` the projection says nothing and the last estimate
    is carried by the minimal rotation between the tangents instead. Projecting wherever
    it can keeps the sensor's noise from accumulating into a drift of the roll."""

    base_up: np.ndarray
    degenerate: float = 0.3
    _tangent: np.ndarray | None = None
    _up: np.ndarray | None = None

    def reset(self) -> None:
        self._tangent = self._up = None

    @property
    def up(self) -> np.ndarray | None:
        """The current estimate (None before the first update)."""
        return self._up

    def update(self, tangent: np.ndarray) -> np.ndarray:
        t = _unit(np.asarray(tangent, dtype=float))
        base = np.asarray(self.base_up, dtype=float)
        projected = base - float(base @ t) * t
        if self._up is None or self._tangent is None:
            up = projected
            if float(np.linalg.norm(up)) < 1e-6:  # the scope along base_up from the start
                axis = np.zeros(3)
                axis[int(np.argmin(np.abs(t)))] = 1.0
                up = np.cross(t, axis)
        else:
            carried = _rotate_minimal(self._up, self._tangent, t)
            carried = carried - float(carried @ t) * t
            if float(np.linalg.norm(projected)) >= self.degenerate * float(np.linalg.norm(base)):
                up = projected if float(projected @ carried) >= 0.0 else -projected
            else:
                up = carried
        up = _unit(up)
        self._tangent, self._up = t, up
        return up


def camera_rotation(
    backbone_m: np.ndarray, base_up: np.ndarray, tail_points: int = 3
) -> np.ndarray:
    """``R`` (3×3, columns = camera x right, y down, z forward in the rig frame).

    ``base_up``: image-up at the proximal end (any vector not along the scope there)."""
    pts = np.asarray(backbone_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < tail_points + 1:
        raise ValueError("a backbone is an (n, 3) array of at least 4 points")
    seg = np.diff(pts, axis=0)
    norms = np.linalg.norm(seg, axis=1)
    seg = seg[norms > 1e-9] / norms[norms > 1e-9, None]
    if len(seg) < 2:
        raise ValueError("backbone has no length")
    t0 = seg[0]
    up0 = _unit(base_up - float(base_up @ t0) * t0)
    # rotate ``up`` by the minimal rotation taking each tangent onto the next (Rodrigues);
    # plain floats: 47 small steps cost ≈ 50 µs this way, 7 ms through numpy calls
    ux, uy, uz = (float(c) for c in up0)
    tx, ty, tz = (float(c) for c in t0)
    for nx, ny, nz in seg[1:].tolist():
        ax, ay, az = ty * nz - tz * ny, tz * nx - tx * nz, tx * ny - ty * nx
        sin = math.sqrt(ax * ax + ay * ay + az * az)
        if sin > 1e-12:
            cos = tx * nx + ty * ny + tz * nz
            kx, ky, kz = ax / sin, ay / sin, az / sin
            kxu = (ky * uz - kz * uy, kz * ux - kx * uz, kx * uy - ky * ux)
            kdu = (kx * ux + ky * uy + kz * uz) * (1.0 - cos)
            ux, uy, uz = (
                ux * cos + kxu[0] * sin + kx * kdu,
                uy * cos + kxu[1] * sin + ky * kdu,
                uz * cos + kxu[2] * sin + kz * kdu,
            )
        tx, ty, tz = nx, ny, nz
    up = np.array([ux, uy, uz])
    forward = _unit(pts[-1] - pts[-1 - tail_points])
    up = _unit(up - float(up @ forward) * forward)
    down = -up
    right = np.cross(down, forward)
    return np.column_stack([right, down, forward])


def tendon_sides(rotation: np.ndarray) -> np.ndarray:
    """``(4, 3)``: each tendon's side of the image (0..3 = up, right, down, left; the
    schema's order) as a rig-frame unit vector, from :func:`camera_rotation`'s ``R``: the
    way pulling that tendon bends the tip."""
    right, down = rotation[:, 0], rotation[:, 1]
    return np.stack([-down, right, down, -right])


@dataclass
class ReferenceTracker:
    """Turns each period's TipReference into a :class:`Reference` over the horizon."""

    horizon: int
    dt_s: float
    leash_m: float = 0.003
    _anchor: np.ndarray | None = None

    def reset(self) -> None:
        self._anchor = None

    def position(self, target_m: np.ndarray) -> Reference:
        self._anchor = None
        return Reference.hold(np.asarray(target_m, dtype=float), self.horizon)

    def velocity(self, velocity_rig_m_s: np.ndarray, tip_m: np.ndarray) -> Reference:
        v = np.asarray(velocity_rig_m_s, dtype=float)
        if self._anchor is None:
            self._anchor = np.asarray(tip_m, dtype=float).copy()
        anchor = self._anchor + v * self.dt_s
        gap = anchor - tip_m
        dist = float(np.linalg.norm(gap))
        if dist > self.leash_m:
            anchor = tip_m + gap * (self.leash_m / dist)
        self._anchor = anchor
        k = np.arange(1, self.horizon + 1)[:, None] * self.dt_s
        return Reference(anchor[None, :] + k * v[None, :], np.tile(v, (self.horizon, 1)))
