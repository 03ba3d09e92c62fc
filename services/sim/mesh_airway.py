"""An imported airway: an external surface mesh (STL/OBJ) with its centreline and carina.

A CT-derived airway drops in through ``AirwaySpec.mesh`` (:class:`~.airway.AirwayMesh`).
Pure numpy (no MuJoCo): the surface is read here, aligned into the airway frame, and
measured; :mod:`mjcf` turns the result into the model.

- **Rendering**: the surface itself, as a visual-only mesh (no collision), faces wound to
  face the lumen (a CT surface usually has outward normals, and the renderer culls back
  faces), smooth vertex normals, texture coordinates from the nearest centreline point (the
  mucosa texture; the tracheal one with its C-shaped cartilage bands below the glottis), split
  into the patient's left half and the rest like the parametric airway, for the cut-away.
- **Contact**: MuJoCo collides a mesh by its convex hull, so a hollow tube as one collision
  geom would fill its own lumen. Instead the collision walls are the parametric airway's kind
  (thin static boxes tangent to the wall, :func:`mjcf.wall_boxes`) built along the given
  centreline (and the optional branch centrelines) with cross-sections measured from the
  mesh: every 2 mm along the centreline, 24 rays in the cross-section plane are cast against
  the surface's triangles, and an ellipse (centre offset and two semi-axes in the section's
  posterior/left frame) is fitted to the hits, lightly smoothed along the tube. Where the
  surface is open (a ray misses: the mouth, a branch leaving) the neighbouring sections fill
  in. The main tube is closed by a cap at the carina, with holes where a given bronchus starts;
  with no bronchi given, the FOB stops at the carina. Fine detail of the surface (vocal folds,
  epiglottis, rings) is seen but not felt: the walls follow the fitted ellipses.
- **Ground truth**: the given centreline (resampled to 1 mm) is the main path; the carina
  distance is along it to the given carina point (the centreline is extended or trimmed to
  end there); branches are straight approximations of the given branch centrelines; the
  glottis is the given point or the narrowest measured section between 35 % and 85 % of the
  way; the trachea starts ``subglottis_length_m`` below it.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bris.services.sim.airway import (
    CENTRELINE_STEP_M,
    AirwayGeometry,
    AirwayMesh,
    AirwaySpec,
    AirwaySpecError,
    Branch,
)

#: Cross-sections measured every this far along a tube, with this many rays.
SECTION_STEP_M = 0.002
SECTION_RAYS = 24
#: Fewer hits than this and a section is filled from its neighbours.
SECTION_MIN_HITS = 8
#: Smallest semi-axis of a collision section: the FOB (OD 6 mm) must pass.
MIN_SEMI_AXIS_M = 0.0035
#: Rays reach this far from the centreline.
RAY_REACH_M = 0.05
#: Smoothing of the fitted sections along a tube (moving average over this many sections).
SECTION_SMOOTHING = 3
#: Bronchial tubes start this far back along their direction, inside the trachea, so the
#: union is closed where they meet it.
BRANCH_OVERLAP_M = 0.006
ALIGN_ENTRY_M = 0.010
CHANNEL_TURN_DEG = 80.0
CHANNEL_ORAL_TURN_DEG = 10.0


@dataclass(frozen=True)
class SurfaceMesh:
    """A triangle mesh in metres."""

    vertices_m: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3) int


@dataclass(frozen=True)
class Tube:
    """One tube of an imported airway, measured from the surface: samples along its
    centreline with a frame and a fitted elliptical section (as :class:`mjcf.Lumen`)."""

    name: str
    s_m: np.ndarray  # (K,)
    centre_m: np.ndarray  # (K, 3) the fitted section centres
    tangent: np.ndarray
    axis_p: np.ndarray
    axis_l: np.ndarray
    semi_p_m: np.ndarray
    semi_l_m: np.ndarray


@dataclass(frozen=True)
class ImportedAirway:
    """What :mod:`mjcf` needs of an imported airway (everything in the airway frame)."""

    surface: SurfaceMesh  # faces wound toward the lumen
    vertex_normals: np.ndarray  # (V, 3) into the lumen
    tubes: tuple[Tube, ...]  # the main tube ("airway") first
    oral_end_s_m: float  # where the mouthpiece channel's collision begins (before the bend)
    channel_exit_s_m: float  # where the mouthpiece channel ends


# --- reading --------------------------------------------------------------------------------


def read_surface(path: Path, unit_m: float = 1.0) -> SurfaceMesh:
    """An STL (binary or ASCII) or OBJ file as a triangle mesh in metres."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        vertices, faces = _read_obj(path)
    elif suffix == ".stl":
        vertices, faces = _read_stl(path)
    else:
        raise ValueError(f"{path.name}: not an STL or OBJ file")
    if len(faces) == 0:
        raise ValueError(f"{path.name}: no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{path.name}: a face refers to a vertex that does not exist")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{path.name}: non-finite vertex coordinates")
    return SurfaceMesh(vertices * unit_m, faces)


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    with path.open(encoding="utf-8", errors="replace") as handle:
        for number, line in enumerate(handle, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    vertices.append([float(x) for x in parts[1:4]])
                elif parts[0] == "f":
                    index = [int(p.split("/")[0]) for p in parts[1:]]
                    index = [i - 1 if i > 0 else len(vertices) + i for i in index]
                    faces.extend(
                        (index[0], index[k], index[k + 1]) for k in range(1, len(index) - 1)
                    )
            except ValueError:
                raise ValueError(
                    f"{path.name} line {number}: cannot read {line.strip()!r}"
                ) from None
    return np.array(vertices, dtype=np.float64).reshape(-1, 3), np.array(
        faces, dtype=np.int64
    ).reshape(-1, 3)


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if len(data) == 84 + 50 * count:
            record = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
            corners = np.frombuffer(data, dtype=record, count=count, offset=84)["v"]
            return _weld(corners.astype(np.float64))
    text = data.decode("ascii", errors="replace")
    points = [line.split()[1:4] for line in text.splitlines() if line.strip().startswith("vertex")]
    if not points or len(points) % 3:
        raise ValueError(f"{path.name}: neither a binary nor an ASCII STL")
    try:
        corners = np.array(points, dtype=np.float64).reshape(-1, 3, 3)
    except ValueError:
        raise ValueError(f"{path.name}: unreadable vertex in the ASCII STL") from None
    return _weld(corners)


def _weld(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """STL stores each triangle's corners: shared vertices (to 1e-9 of the file unit)."""
    flat = corners.reshape(-1, 3)
    keys = np.round(flat * 1e9).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return flat[first], inverse.reshape(-1, 3)


def read_centreline(path: Path) -> np.ndarray:
    """A text file of points, one a line (``x y z`` or ``x,y,z``), ``#`` comments."""
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        if len(text) != 3:
            raise ValueError(f"{path.name} line {number}: expected 3 numbers, got {len(text)}")
        try:
            rows.append([float(x) for x in text])
        except ValueError:
            raise ValueError(f"{path.name} line {number}: not numbers: {line.strip()!r}") from None
    if len(rows) < 3:
        raise ValueError(f"{path.name}: at least 3 points, incisors to carina")
    return np.array(rows)


@functools.lru_cache(maxsize=4)
def _cached_surface(path: Path, mtime_ns: int, unit_m: float) -> SurfaceMesh:
    return read_surface(path, unit_m)


def _surface(mesh: AirwayMesh) -> SurfaceMesh:
    path = mesh.surface_file
    return _cached_surface(path, path.stat().st_mtime_ns, mesh.unit_m)


def check_mesh(mesh: AirwayMesh, where: str = "spec") -> None:
    """Read the files of ``mesh``; :class:`AirwaySpecError` naming the field if one fails."""
    try:
        _surface(mesh)
    except (OSError, ValueError) as exc:
        raise AirwaySpecError(f"{where}: mesh.surface_file: {exc}") from None
    if mesh.centreline_file is not None:
        try:
            read_centreline(mesh.centreline_file)
        except (OSError, ValueError) as exc:
            raise AirwaySpecError(f"{where}: mesh.centreline_file: {exc}") from None


# --- geometry -------------------------------------------------------------------------------


def build_imported_geometry(spec: AirwaySpec) -> AirwayGeometry:
    """The geometry of an airway given as a surface mesh (see the module notes)."""
    mesh = spec.mesh
    if mesh is None:
        raise ValueError("the spec has no mesh")
    check_mesh(mesh)
    surface = _surface(mesh)
    unit = mesh.unit_m
    raw_line = (
        read_centreline(mesh.centreline_file) * unit
        if mesh.centreline_file is not None
        else np.array(mesh.centreline, dtype=np.float64) * unit
    )
    carina = np.array(mesh.carina, dtype=np.float64) * unit
    glottis = None if mesh.glottis is None else np.array(mesh.glottis) * unit
    branches_raw = {k: np.array(v, dtype=np.float64) * unit for k, v in mesh.branches.items()}

    rotation, origin = np.eye(3), np.zeros(3)
    if mesh.align:
        rotation, origin = _alignment(raw_line, carina)

    def to_frame(points: np.ndarray) -> np.ndarray:
        out: np.ndarray = (np.asarray(points) - origin) @ rotation.T
        return out

    line = _resample(_end_at(to_frame(raw_line), to_frame(carina)), CENTRELINE_STEP_M)
    carina_f = line[-1].copy()
    arclength = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))))
    carina_s = float(arclength[-1])
    vertices = to_frame(surface.vertices_m)
    frame_surface = SurfaceMesh(vertices, surface.faces)

    main = measure_tube("airway", line, frame_surface)
    radius = np.interp(arclength, main.s_m, np.sqrt(main.semi_p_m * main.semi_l_m))
    if glottis is not None:
        glottis_s = float(
            arclength[int(np.argmin(np.linalg.norm(line - to_frame(glottis), axis=1)))]
        )
    else:
        window = (arclength > 0.35 * carina_s) & (arclength < 0.85 * carina_s)
        glottis_s = float(arclength[window][int(np.argmin(radius[window]))])
    trachea_start_s = min(glottis_s + spec.subglottis_length_m, carina_s - 0.02)
    if not 0.0 < glottis_s < trachea_start_s < carina_s:
        raise AirwaySpecError(
            f"mesh.glottis: the glottis ({glottis_s * 100:.1f} cm along) must lie above the "
            f"trachea and the carina ({carina_s * 100:.1f} cm along)"
        )
    glottis_point = np.array([np.interp(glottis_s, arclength, line[:, k]) for k in range(3)])
    axis = carina_f - glottis_point
    axis /= np.linalg.norm(axis)
    posterior = np.cross(axis, np.array([0.0, 1.0, 0.0]))
    posterior /= np.linalg.norm(posterior)
    if posterior @ np.array([-1.0, 0.0, 0.0]) < 0:
        posterior = -posterior

    tubes = [main]
    branches = []
    for name, points in branches_raw.items():
        path = _resample(to_frame(points), CENTRELINE_STEP_M)
        if len(path) < 3:
            raise AirwaySpecError(f"mesh.branches.{name}: shorter than 2 mm")
        start_dir = path[min(5, len(path) - 1)] - path[0]
        start_dir /= np.linalg.norm(start_dir)
        back = path[0] - BRANCH_OVERLAP_M * start_dir
        tube = measure_tube(
            name, _resample(np.vstack([back, path]), CENTRELINE_STEP_M), frame_surface
        )
        tubes.append(tube)
        chord = path[-1] - path[0]
        length = float(np.linalg.norm(chord))
        branches.append(
            Branch(
                name,
                path[0],
                chord / length,
                length,
                float(np.median(np.sqrt(tube.semi_p_m * tube.semi_l_m))),
            )
        )

    oral_end, channel_exit = _channel_span(line, arclength, glottis_s, mesh.mouthpiece_exit_s_m)
    faces, normals = _inward(frame_surface, line, arclength, radius)
    imported = ImportedAirway(
        surface=SurfaceMesh(vertices, faces),
        vertex_normals=normals,
        tubes=tuple(tubes),
        oral_end_s_m=oral_end,
        channel_exit_s_m=channel_exit,
    )
    return AirwayGeometry(
        spec=spec,
        centreline_m=line,
        arclength_m=arclength,
        radius_m=radius,
        axis=axis,
        posterior=posterior,
        glottis_s_m=glottis_s,
        trachea_start_s_m=trachea_start_s,
        carina_s_m=carina_s,
        branches=tuple(branches),
        imported=imported,
    )


def _alignment(line: np.ndarray, carina: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and origin o with ``(p - o) R^T`` in the airway frame: the entry at the
    origin, along -x, the carina below (-z) in the x-z plane."""
    origin = line[0].copy()
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate(([0.0], np.cumsum(seg)))
    k = min(len(line) - 1, max(1, int(np.searchsorted(arc, ALIGN_ENTRY_M))))
    entry = line[k] - origin
    if np.linalg.norm(entry) < 1e-9:
        raise AirwaySpecError("mesh.centreline: its first points coincide")
    minus_x = entry / np.linalg.norm(entry)
    down = carina - origin
    down = down - (down @ minus_x) * minus_x
    if np.linalg.norm(down) < 1e-6:
        raise AirwaySpecError("mesh.carina: lies on the entry axis; cannot align the airway")
    minus_z = down / np.linalg.norm(down)
    x, z = -minus_x, -minus_z
    y = np.cross(z, x)
    return np.stack([x, y, z]), origin


def _resample(points: np.ndarray, step_m: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate(([True], seg > 1e-12))
    points = points[keep]
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))))
    count = max(2, round(float(arc[-1]) / step_m) + 1)
    s = np.linspace(0.0, float(arc[-1]), count)
    out: np.ndarray = np.stack([np.interp(s, arc, points[:, k]) for k in range(3)], axis=1)
    return out


def _end_at(line: np.ndarray, carina: np.ndarray) -> np.ndarray:
    """The centreline trimmed at its point nearest the carina, then on to the carina."""
    dense = _resample(line, 0.0005)
    k = int(np.argmin(np.linalg.norm(dense - carina, axis=1)))
    if np.linalg.norm(dense[k] - carina) > 0.02:
        raise AirwaySpecError(
            "mesh.carina: more than 2 cm from the centreline; give the ridge point at its end"
        )
    out: np.ndarray = np.vstack([dense[: k + 1], carina])
    return out


def _frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangent, posterior and left unit vectors along a path (left: +y made perpendicular)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.array([0.0, 1.0, 0.0]) - tangent[:, 1:2] * tangent
    norm = np.linalg.norm(left, axis=1, keepdims=True)
    if np.any(norm < 0.2):
        raise AirwaySpecError("mesh.centreline: runs left-right (along y) somewhere")
    left /= norm
    posterior = np.cross(left, tangent)
    return tangent, posterior, left


def measure_tube(name: str, path: np.ndarray, surface: SurfaceMesh) -> Tube:
    """Fitted elliptical sections of the surface along ``path`` (1 mm samples)."""
    tangent, posterior, left = _frames(path)
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))))
    every = max(1, round(SECTION_STEP_M / CENTRELINE_STEP_M))
    rows = np.unique(np.append(np.arange(0, len(path), every), len(path) - 1))
    triangles = surface.vertices_m[surface.faces]
    centroids = triangles.mean(axis=1)
    edges = np.linalg.norm(triangles - np.roll(triangles, 1, axis=1), axis=2)
    slab = 0.5 * float(min(np.max(edges), 0.04)) + 0.001
    phi = np.linspace(0.0, 2.0 * math.pi, SECTION_RAYS, endpoint=False)
    fits = np.full((len(rows), 4), np.nan)  # offset p, offset l, semi p, semi l
    for r, k in enumerate(rows):
        c, t = path[k], tangent[k]
        rel = centroids - c
        along = rel @ t
        near = (np.abs(along) < slab) & (
            np.linalg.norm(rel - along[:, None] * t, axis=1) < RAY_REACH_M
        )
        if not np.any(near):
            continue
        directions = np.cos(phi)[:, None] * posterior[k] + np.sin(phi)[:, None] * left[k]
        hit = _ray_distances(c, directions, triangles[near])
        ok = np.isfinite(hit)
        if int(ok.sum()) < SECTION_MIN_HITS:
            continue
        p = hit[ok] * np.cos(phi[ok])
        lat = hit[ok] * np.sin(phi[ok])
        fits[r] = [
            0.5 * (p.max() + p.min()),
            0.5 * (lat.max() + lat.min()),
            0.5 * (p.max() - p.min()),
            0.5 * (lat.max() - lat.min()),
        ]
    good = np.isfinite(fits[:, 0])
    if not np.any(good):
        raise AirwaySpecError(
            f"mesh.surface_file: the surface does not enclose the {name} centreline anywhere "
            "(check units and the frame of the points)"
        )
    s_rows = arc[rows]
    filled = np.stack([np.interp(s_rows, s_rows[good], fits[good, j]) for j in range(4)], axis=1)
    if SECTION_SMOOTHING > 1 and len(filled) >= SECTION_SMOOTHING:
        kernel = np.ones(SECTION_SMOOTHING) / SECTION_SMOOTHING
        pad = SECTION_SMOOTHING // 2
        padded = np.pad(filled, ((pad, pad), (0, 0)), mode="edge")
        filled = np.stack(
            [np.convolve(padded[:, j], kernel, mode="valid") for j in range(4)], axis=1
        )
    full = np.stack([np.interp(arc, s_rows, filled[:, j]) for j in range(4)], axis=1)
    centre = path + full[:, :1] * posterior + full[:, 1:2] * left
    return Tube(
        name=name,
        s_m=arc,
        centre_m=centre,
        tangent=tangent,
        axis_p=posterior,
        axis_l=left,
        semi_p_m=np.maximum(full[:, 2], MIN_SEMI_AXIS_M),
        semi_l_m=np.maximum(full[:, 3], MIN_SEMI_AXIS_M),
    )


def _ray_distances(origin: np.ndarray, directions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance along each ray (unit ``directions`` from ``origin``) to the nearest triangle
    it crosses, inf for none (Moller-Trumbore, vectorised)."""
    v0 = triangles[:, 0]
    e1 = triangles[:, 1] - v0
    e2 = triangles[:, 2] - v0
    p = np.cross(directions[:, None, :], e2[None, :, :])
    det = np.einsum("tj,atj->at", e1, p)
    valid = np.abs(det) > 1e-18
    inv = 1.0 / np.where(valid, det, 1.0)
    s = origin - v0
    u = np.einsum("tj,atj->at", s, p) * inv
    q = np.cross(s, e1)
    v = (directions @ q.T) * inv
    t = (e2 * q).sum(axis=1)[None, :] * inv
    hit = valid & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 1e-7)
    out: np.ndarray = np.where(hit, t, np.inf).min(axis=1)
    return out


def _channel_span(
    line: np.ndarray, arclength: np.ndarray, glottis_s: float, exit_s: float | None
) -> tuple[float, float]:
    """Where the mouthpiece channel's collision starts (the oral end) and where it ends."""
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    turned = np.degrees(np.arccos(np.clip(tangent @ tangent[0], -1.0, 1.0)))
    latest = max(0.02, glottis_s - 0.015)
    if exit_s is None:
        past = np.nonzero(turned >= CHANNEL_TURN_DEG)[0]
        exit_s = float(arclength[past[0]]) if len(past) else latest
    exit_s = min(exit_s, latest)
    started = np.nonzero(turned >= CHANNEL_ORAL_TURN_DEG)[0]
    oral = float(arclength[started[0]]) if len(started) else 0.5 * exit_s
    return max(0.01, min(oral, exit_s - 0.005)), exit_s


def _inward(
    surface: SurfaceMesh, line: np.ndarray, arclength: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Faces wound toward the lumen (by a vote of the faces near the centreline) and vertex
    normals (area-weighted, into the lumen)."""
    tri = surface.vertices_m[surface.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # twice the area
    centroid = tri.mean(axis=1)
    nearest = _nearest_index(centroid, line)
    toward = line[nearest] - centroid
    distance = np.linalg.norm(toward, axis=1)
    close = distance < 2.0 * np.maximum(radius[nearest], 1e-3)
    votes = np.sign((normal * toward).sum(axis=1))[close]
    faces = surface.faces
    if votes.sum() < 0:
        faces = faces[:, [0, 2, 1]]
        normal = -normal
    vertex_normals = np.zeros_like(surface.vertices_m)
    for corner in range(3):
        np.add.at(vertex_normals, faces[:, corner], normal)
    length = np.linalg.norm(vertex_normals, axis=1, keepdims=True)
    vertex_normals = np.where(length > 0, vertex_normals / np.maximum(length, 1e-30), 0.0)
    return faces, vertex_normals


def _nearest_index(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    out = np.empty(len(points), dtype=np.int64)
    for start in range(0, len(points), 4096):
        chunk = points[start : start + 4096]
        d2 = ((chunk[:, None, :] - line[None, :, :]) ** 2).sum(-1)
        out[start : start + len(chunk)] = np.argmin(d2, axis=1)
    return out


def surface_texcoords(geometry: AirwayGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates of the imported surface's vertices, and whether each lies in the
    trachea (tracheal texture: u once round, v in cartilage-ring spacings) or above it
    (mucosa: three tiles round, a tile every 3 cm)."""
    imported = geometry.imported
    if imported is None:
        raise ValueError("not an imported airway")
    vertices = imported.surface.vertices_m
    line = geometry.centreline_m
    _, posterior, left = _frames(line)
    k = _nearest_index(vertices, line)
    rel = vertices - line[k]
    phi = np.arctan2((rel * left[k]).sum(1), (rel * posterior[k]).sum(1)) % (2.0 * math.pi)
    s = geometry.arclength_m[k]
    in_trachea = s >= geometry.trachea_start_s_m
    rings = max(1, geometry.spec.cartilage_rings)
    spacing = (geometry.carina_s_m - geometry.trachea_start_s_m) / rings
    v = np.where(in_trachea, (s - geometry.trachea_start_s_m) / spacing, s / 0.03)
    u = np.where(in_trachea, phi / (2.0 * math.pi), 3.0 * phi / (2.0 * math.pi))
    return np.stack([u, v], axis=1), in_trachea
