"""``bris sim snapshot``: pictures of the simulated rig, as PNG.

For an airway (a built-in name or a spec file) it poses the FOB along the airway at several
depths - at the mouthpiece exit in the oropharynx, above the glottis, mid-trachea, 2 cm above
the carina and inside the right main bronchus - and writes for each the tip camera as the
endoscope delivers it (vignetting, noise) and its metric depth, colour-mapped; then the
mouthpiece camera and a cut-away of the airway with the FOB and ET tube seen from the
patient's left. The FOB is posed kinematically (these are pictures, not physics).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from bris.services.sim.airway import AirwaySpecError, load_spec
from bris.services.sim.sensors import EndoscopeOptics, endoscope_image
from bris.services.sim.world import SimWorld

TIP_SIZE_PX = 400
VIEW_SIZE_PX = (800, 800)
DEPTH_FAR_M = 0.08


@dataclass(frozen=True)
class Station:
    """A named FOB pose: tip ``s_m`` along ``path`` (main: from the incisors; a branch: past
    its start)."""

    name: str
    path: Literal["main", "right_bronchus", "left_bronchus", "oesophagus"]
    s_m: float


def stations(world: SimWorld) -> list[Station]:
    """The snapshot's poses; an imported airway without a right bronchus has no station 5."""
    g = world.geometry
    spec = g.spec
    if g.imported is None:
        bend_end = spec.oral_length_m + spec.bend_radius_m * math.radians(spec.bend_angle_deg)
    else:
        bend_end = g.imported.channel_exit_s_m  # the mouthpiece's exit, as in the parametric
    out = [
        Station("1_oropharynx", "main", bend_end + 0.004),
        Station("2_glottis", "main", g.glottis_s_m - 0.010),
        Station("3_mid_trachea", "main", 0.5 * (g.trachea_start_s_m + g.carina_s_m)),
        Station("4_above_carina_2cm", "main", g.carina_s_m - 0.02),
    ]
    if g.has_branch("right_bronchus"):
        out.append(Station("5_right_bronchus", "right_bronchus", 0.012))
    return out


def colourise_depth(depth_m: np.ndarray, near_m: float = 0.0, far_m: float = 0.08) -> np.ndarray:
    """Depth as a picture (uint8 H x W x 3, RGB; the turbo colour map): near red, far blue;
    non-finite depth black."""
    t = np.clip((depth_m - near_m) / max(1e-9, far_m - near_m), 0.0, 1.0)
    grey = np.nan_to_num((1.0 - t) * 255.0 + 0.5, nan=0.0).astype(np.uint8)
    bgr = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    rgb: np.ndarray = np.ascontiguousarray(bgr[..., ::-1])
    rgb[~np.isfinite(depth_m)] = 0
    return rgb


def write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


def take(airway: str, out_dir: Path, seed: int = 0) -> list[Path]:
    """Render every picture into ``out_dir``; the paths written."""
    spec = load_spec(airway)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    rng = np.random.default_rng(seed)
    optics = EndoscopeOptics()
    with SimWorld(spec, seed=seed) as world:
        for station in stations(world):
            world.place_along_airway(station.s_m, station.path)
            rgb, depth = world.render("tip", TIP_SIZE_PX, TIP_SIZE_PX)
            truth = world.truth()
            image = endoscope_image(rgb, rng, optics)
            for suffix, picture in (
                ("tip_rgb", image),
                ("tip_depth", colourise_depth(depth, 0.0, DEPTH_FAR_M)),
            ):
                path = out_dir / f"{station.name}_{suffix}.png"
                write_png(path, picture)
                written.append(path)
            print(
                f"{station.name}: tip {np.round(truth.tip_position_m * 1000, 1)} mm, "
                f"{truth.tip_location.path}, carina distance "
                f"{truth.tip_carina_distance_m * 100:.1f} cm, zone {truth.zone.value}",
                file=sys.stderr,
            )
        # The FOB at the placement window, the ET tube railroaded over it part way.
        g = world.geometry
        world.place_along_airway(g.carina_s_m - 0.03, "main", et_behind_tip_m=0.06)
        for name, camera in (("6_mouthpiece", "mouthpiece"), ("7_cutaway", "cutaway")):
            width, height = VIEW_SIZE_PX if camera == "cutaway" else (TIP_SIZE_PX, TIP_SIZE_PX)
            rgb, _ = world.render(camera, width, height)  # type: ignore[arg-type]
            path = out_dir / f"{name}.png"
            write_png(path, rgb)
            written.append(path)
    return written


def main(airway: str, out_dir: Path) -> int:
    """Write the snapshot PNGs; 0 on success, 2 for an airway that does not load."""
    try:
        written = take(airway, Path(out_dir))
    except AirwaySpecError as exc:
        print(f"bris sim snapshot: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0
