"""An imported airway surface (OBJ/STL with a centreline and a carina): it loads with clear
errors, its collision sections are measured from the surface, ground truth follows the given
centreline, the FOB is steered through it, and it renders from inside."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json
import math
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bris.schemas.messages import Zone
from bris.services.sim.airway import AirwaySpecError, build_geometry, load_spec
from bris.services.sim.mesh_airway import read_surface
from bris.services.sim.world import CentrelineAutopilot, SimWorld

RADIUS_M = 0.009
ORAL_M, BEND_RADIUS_M, TRACHEA_M = 0.06, 0.03, 0.15
GLOTTIS_S_M = 0.13  # along the centreline, 2.3 cm into the straight part


def centreline_m(step_m: float) -> np.ndarray:
    """Along -x from the incisors, a quarter turn down, then straight down to the carina:
    like the oral axis, the oropharyngeal bend and the laryngotracheal axis."""
    points = [np.array([-s, 0.0, 0.0]) for s in np.arange(0.0, ORAL_M, step_m)]
    centre = np.array([-ORAL_M, 0.0, -BEND_RADIUS_M])
    count = math.ceil(BEND_RADIUS_M * math.pi / 2 / step_m)
    for k in range(count):
        a = 0.5 * math.pi * k / count
        points.append(centre + BEND_RADIUS_M * np.array([-math.sin(a), 0.0, math.cos(a)]))
    end = centre + BEND_RADIUS_M * np.array([-1.0, 0.0, 0.0])
    points += [end + np.array([0.0, 0.0, -s]) for s in np.arange(0.0, TRACHEA_M + 1e-9, step_m)]
    return np.array(points)


def tube_mesh(columns: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A tube of RADIUS_M round the centreline: vertices (m) and quads wound outward (as a
    CT segmentation's surface is)."""
    line = centreline_m(0.002)
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.array([0.0, 1.0, 0.0])
    posterior = np.cross(left, tangent)
    phi = np.linspace(0.0, 2.0 * math.pi, columns, endpoint=False)
    ring = np.cos(phi)[None, :, None] * posterior[:, None, :] + np.sin(phi)[None, :, None] * left
    vertices = (line[:, None, :] + RADIUS_M * ring).reshape(-1, 3)
    quads = []
    for i in range(len(line) - 1):
        for j in range(columns):
            jn = (j + 1) % columns
            quads.append(
                (i * columns + j, i * columns + jn, (i + 1) * columns + jn, (i + 1) * columns + j)
            )
    return vertices, np.array(quads)


def write_obj(path: Path, vertices_mm: np.ndarray, quads: np.ndarray) -> None:
    lines = ["# a synthetic airway tube, mm"]
    lines += [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in vertices_mm]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in quad) for quad in quads]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_binary_stl(path: Path, vertices: np.ndarray, quads: np.ndarray) -> None:
    triangles = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
    body = b"".join(
        struct.pack("<3f", 0.0, 0.0, 0.0)
        + b"".join(struct.pack("<3f", *vertices[i]) for i in tri)
        + b"\0\0"
        for tri in triangles
    )
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(triangles)) + body)


def spec_data(**mesh: object) -> dict[str, object]:
    line_mm = centreline_m(0.01) * 1000.0
    glottis_mm = centreline_m(0.001)[round(GLOTTIS_S_M / 0.001)] * 1000.0
    fields: dict[str, object] = {
        "surface_file": "meshes/tube.obj",
        "centreline": line_mm.round(3).tolist(),
        "carina": line_mm[-1].tolist(),
        "glottis": glottis_mm.tolist(),
        "units": "mm",
    }
    return {"name": "tube", "mesh": fields | mesh}


@pytest.fixture(scope="module")
def spec_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("airway")
    (root / "meshes").mkdir()
    vertices, quads = tube_mesh()
    write_obj(root / "meshes" / "tube.obj", vertices * 1000.0, quads)
    write_binary_stl(root / "meshes" / "tube.stl", vertices, quads)
    (root / "tube.json").write_text(json.dumps(spec_data()), encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def world(spec_dir: Path) -> Iterator[SimWorld]:
    w = SimWorld(load_spec(spec_dir / "tube.json"), seed=1)
    yield w
    w.close()


def test_the_surface_reads_as_obj_and_stl_alike(spec_dir: Path) -> None:
    obj = read_surface(spec_dir / "meshes" / "tube.obj", 0.001)
    stl = read_surface(spec_dir / "meshes" / "tube.stl", 1.0)
    assert len(obj.faces) == len(stl.faces) == 2 * len(tube_mesh()[1])  # quads as two triangles
    assert len(obj.vertices_m) == len(stl.vertices_m)  # the STL's corners welded
    assert np.allclose(np.sort(obj.vertices_m, axis=0), np.sort(stl.vertices_m, axis=0), atol=1e-6)


def test_sections_measured_from_the_surface_and_truth_from_the_centreline(spec_dir: Path) -> None:
    geometry = build_geometry(load_spec(spec_dir / "tube.json"))
    imported = geometry.imported
    assert imported is not None
    main = imported.tubes[0]
    assert np.allclose(main.semi_p_m, RADIUS_M, atol=4e-4)
    assert np.allclose(main.semi_l_m, RADIUS_M, atol=4e-4)
    assert geometry.carina_s_m == pytest.approx(
        ORAL_M + BEND_RADIUS_M * math.pi / 2 + TRACHEA_M, abs=2e-3
    )
    assert geometry.glottis_s_m == pytest.approx(GLOTTIS_S_M, abs=2e-3)
    carina = centreline_m(0.001)[-1]
    assert np.allclose(geometry.carina_m, carina, atol=1e-6)  # already in the airway frame
    # the surface was wound outward: it is turned to face the lumen
    k = np.argmin(
        np.linalg.norm(
            imported.surface.vertices_m[:, None] - geometry.centreline_m[None, ::20], axis=2
        ),
        axis=1,
    )
    inward = geometry.centreline_m[::20][k] - imported.surface.vertices_m
    assert float(np.mean((imported.vertex_normals * inward).sum(axis=1) > 0)) > 0.95
    # ground truth along the given centreline
    for s in (0.05, geometry.glottis_s_m + 0.02, geometry.carina_s_m - 0.03):
        where = geometry.locate(geometry.point_at(s))
        assert where.path == "main"
        assert where.carina_distance_m == pytest.approx(geometry.carina_s_m - s, abs=1.5e-3)


def test_a_mesh_in_another_frame_is_aligned(spec_dir: Path, tmp_path: Path) -> None:
    angle = 0.6  # the scan's frame: rotated about z and moved
    rotation = np.array(
        [
            [math.cos(angle), -math.sin(angle), 0.0],
            [math.sin(angle), math.cos(angle), 0.0],
            [0, 0, 1],
        ]
    )
    shift = np.array([0.1, -0.2, 0.3])
    vertices, quads = tube_mesh()
    write_obj(tmp_path / "scan.obj", (vertices @ rotation.T + shift) * 1000.0, quads)
    line = (centreline_m(0.01) @ rotation.T + shift) * 1000.0
    data = spec_data(surface_file="scan.obj", centreline=line.tolist(), carina=line[-1].tolist())
    data["mesh"].pop("glottis")  # type: ignore[attr-defined]
    path = tmp_path / "scan.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    geometry = build_geometry(load_spec(path))
    assert np.allclose(geometry.centreline_m[0], 0.0, atol=1e-9)
    assert np.allclose(geometry.carina_m, centreline_m(0.001)[-1], atol=1e-3)
    assert np.allclose(geometry.imported.tubes[0].semi_l_m, RADIUS_M, atol=4e-4)  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"surface_file": "meshes/absent.obj"}, "mesh.surface_file"),
        ({"surface_file": "tube.json"}, "mesh.surface_file"),  # not a mesh format
        ({"centreline_file": "tube.json"}, "centreline_file"),  # both centrelines
        ({"carina": [0.0, 0.0, 0.0]}, "mesh.carina"),  # nowhere near the centreline's end
        ({"units": "inch"}, "mesh.units"),
        ({"branches": {"left_bronchus": [[0, 0, 0]]}}, "mesh.branches"),
    ],
)
def test_bad_mesh_fields_are_named(spec_dir: Path, change: dict[str, object], field: str) -> None:
    path = spec_dir / "bad.json"
    path.write_text(json.dumps(spec_data(**change)), encoding="utf-8")
    with pytest.raises(AirwaySpecError) as caught:
        build_geometry(load_spec(path))
    assert field in str(caught.value)


def test_an_unreadable_surface_fails_at_load(spec_dir: Path) -> None:
    (spec_dir / "meshes" / "broken.obj").write_text("v 1 2 x\n", encoding="utf-8")
    path = spec_dir / "broken.json"
    path.write_text(json.dumps(spec_data(surface_file="meshes/broken.obj")), encoding="utf-8")
    with pytest.raises(AirwaySpecError, match=r"mesh\.surface_file.*line 1"):
        load_spec(path)


def test_insertion_through_the_imported_airway_reaches_the_trachea(world: SimWorld) -> None:
    world.reset()
    pilot = CentrelineAutopilot(world)
    world.set_insertion_velocity(0.03)
    touched = 0
    while world.truth().tip_carina_distance_m > 0.04 and world.time_s < 14.0:
        pilot.update(10 * world.timestep_s)
        world.step(10)
        touched = max(touched, world.contacts().count)
    truth = world.truth()
    assert truth.zone is Zone.II
    assert truth.tip_location.path == "main"
    assert truth.tip_location.off_axis_m < RADIUS_M
    assert touched > 0  # the walls measured from the surface are felt


def test_the_imported_airway_renders_from_inside(world: SimWorld, tmp_path: Path) -> None:
    world.reset()
    g = world.geometry
    s = 0.5 * (g.trachea_start_s_m + g.carina_s_m)
    world.place_along_airway(s)
    assert world.truth().tip_carina_distance_m == pytest.approx(g.carina_s_m - s, abs=2e-3)
    rgb, depth = world.render("tip", 96, 96)
    assert np.all(np.isfinite(depth)) and np.all(depth > 0.0)
    assert 0.004 < float(np.median(depth)) < 0.03  # the wall of a 9 mm tube
    assert depth[38:58, 38:58].mean() > depth[:10].mean()  # far down the lumen
    assert rgb[38:58, 38:58].mean() < rgb[:10].mean()  # and dark there
    assert rgb.std() > 5.0
    for camera in ("mouthpiece", "cutaway"):
        image, _ = world.render(camera, 64, 64)  # type: ignore[arg-type]
        assert image.std() > 1.0

    from bris.services.sim.snapshot import stations

    names = [station.name for station in stations(world)]
    assert "5_right_bronchus" not in names and len(names) == 4  # no bronchus was given
