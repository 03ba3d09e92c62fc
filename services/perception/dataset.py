"""Frames the simulator renders along insertion through an airway, with their ground truth.

Used by training (:mod:`bris.services.perception.train`) and evaluation
(:mod:`bris.services.perception.evaluate`), always on disjoint airways and seeds.

For each station the FOB is posed kinematically along the airway (``SimWorld.place_along_airway``),
then the distal hinges are perturbed by a seeded random amount (so the tip looks a little off
axis, as an operator's would), and the tip camera is rendered and passed through the
endoscope's image formation (blur, vignetting, noise at a seeded exposure gain) and a JPEG
round trip at the camera's quality: what the perception service receives on ``camera/fob``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from bris.schemas.messages import Zone
from bris.services.sim.airway import BUILTIN_NAMES, AirwaySpec, load_spec, varied
from bris.services.sim.sensors import EndoscopeOptics, endoscope_image
from bris.services.sim.world import SimWorld

Path = Literal["main", "right_bronchus", "left_bronchus", "oesophagus"]

#: JPEG quality of the simulated FOB camera stream (the sim service's default).
JPEG_QUALITY = 85
#: Depth beyond this is clipped (it only ever means "down a bronchus, far away").
DEPTH_CLIP_M = 0.15


@dataclass(frozen=True)
class Station:
    path: Path
    s_m: float  # main: tip arc length from the incisors; a bronchus, the oesophagus: past its start


@dataclass(frozen=True)
class Sample:
    """One rendered frame and what the simulator knows about it."""

    airway: str
    variant: str
    seed: int
    index: int
    jpeg: bytes
    rgb: np.ndarray  # the decoded JPEG, uint8 H x W x 3
    depth_m: np.ndarray  # metric depth along the view axis, float32 H x W (clipped)
    carina_distance_m: float  # along the airway; negative past the carina
    zone: Zone
    insertion_m: float  # FOB axis position (the LINEAR_STATE odometry)
    trachea_start_carina_m: float
    supraglottic: bool = False  # the tip above the glottis (pharynx): no carina in reach
    in_oesophagus: bool = False  # the tip in the oesophagus: no carina there at all


def airway_for_seed(name: str, seed: int, variation: float) -> AirwaySpec:
    """A built-in airway with seeded anatomical variation; a spec file exactly as it is
    (with only the variation it asks for itself)."""
    spec = load_spec(name)
    if variation <= 0.0 or name not in BUILTIN_NAMES:
        return spec
    return varied(spec.model_copy(update={"variation": variation, "seed": seed}))


#: Supraglottic stations of an evaluation: every ``PHARYNX_STEP_M`` from this far above the
#: glottis down to ``PHARYNX_LOW_M`` above it - the laryngopharynx, where the laryngeal inlet
#: and the oesophagus entrance side by side look like a carina (a false one was seen there in
#: a trial); the truth there is Zone I with no carina.
PHARYNX_HIGH_M = 0.035
PHARYNX_LOW_M = 0.010
PHARYNX_STEP_M = 0.005


def insertion_stations(
    world: SimWorld, step_m: float, start_above_carina_m: float, pharynx: bool = True
) -> list[Station]:
    """Stations along insertion: (with ``pharynx``) a few above the glottis, then from
    ``start_above_carina_m`` above the carina (no higher than just above the glottis) down to
    the carina, then into the right main bronchus."""
    g = world.geometry
    start = max(g.glottis_s_m - 0.005, g.carina_s_m - start_above_carina_m)
    above = (
        np.arange(
            g.glottis_s_m - PHARYNX_HIGH_M, g.glottis_s_m - PHARYNX_LOW_M + 1e-9, PHARYNX_STEP_M
        )
        if pharynx
        else np.zeros(0)
    )
    main = np.arange(start, g.carina_s_m - 0.002 + 1e-9, step_m)
    bronchus = np.arange(0.004, 0.016 + 1e-9, 2 * step_m)
    return (
        [Station("main", float(s)) for s in above]
        + [Station("main", float(s)) for s in main]
        + [Station("right_bronchus", float(t)) for t in bronchus]
    )


#: Oesophagus stations stop this short of its capped far end (the tip cannot be in the cap).
OESOPHAGUS_CAP_CLEARANCE_M = 0.002


def oesophagus_stations(world: SimWorld, step_m: float, pharynx: bool = True) -> list[Station]:
    """Stations of a misplaced insertion: (with ``pharynx``) the supraglottic stations of
    :func:`insertion_stations`, then down the oesophagus from its start to just short of its
    cap, every ``step_m`` - the tip's whole oesophageal run (the simulator models a tube
    behind the larynx, capped at its far end)."""
    g = world.geometry
    stations = insertion_stations(world, step_m, 0.0, pharynx)
    above = [st for st in stations if st.path == "main" and st.s_m < g.glottis_s_m]
    length = g.branch("oesophagus").length_m
    run = np.arange(0.0, length - OESOPHAGUS_CAP_CLEARANCE_M + 1e-9, step_m)
    return above + [Station("oesophagus", float(t)) for t in run]


def perturb_tip(world: SimWorld, rng: np.random.Generator, sigma_rad: float, joints: int) -> None:
    """Bend the distal ``joints`` hinges by N(0, sigma) each: an off-axis view."""
    model, data = world.model, world.data
    import mujoco

    for name in world.document.hinge_names[-joints:]:
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        data.qpos[model.jnt_qposadr[joint]] += rng.normal(0.0, sigma_rad)
    mujoco.mj_forward(model, data)


def jpeg_round_trip(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> tuple[bytes, np.ndarray]:
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    data = bytes(buffer.tobytes())
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if decoded is None:
        raise RuntimeError("JPEG decoding failed")
    return data, np.ascontiguousarray(decoded[..., ::-1])


def render_sequence(
    airway: str,
    seed: int,
    *,
    variation: float = 0.5,
    step_m: float = 0.002,
    start_above_carina_m: float = 0.14,
    size_px: int = 256,
    sigma_rad: float = 0.02,
    gain_range: tuple[float, float] = (0.8, 1.25),
    stations: list[Station] | None = None,
    oesophagus: bool = False,
) -> Iterator[Sample]:
    """Frames along insertion through ``airway`` (seeded: anatomy, pose jitter, exposure,
    sensor noise), in insertion order; with ``oesophagus`` (and no ``stations``), down the
    oesophagus instead (:func:`oesophagus_stations`)."""
    spec = airway_for_seed(airway, seed, variation)
    rng = np.random.default_rng(10_000 + seed)
    with SimWorld(spec, seed=seed) as world:
        g = world.geometry
        chosen = stations or (
            oesophagus_stations(world, step_m)
            if oesophagus
            else insertion_stations(world, step_m, start_above_carina_m)
        )
        gain = float(rng.uniform(*gain_range))
        for index, station in enumerate(chosen):
            world.place_along_airway(station.s_m, station.path)
            if sigma_rad > 0.0:
                perturb_tip(world, rng, sigma_rad, joints=6)
            rgb, depth = world.render("tip", size_px, size_px)
            # exposure drifts slowly, as an auto-exposure would
            gain = float(np.clip(gain * math.exp(rng.normal(0.0, 0.03)), *gain_range))
            image = endoscope_image(rgb, rng, EndoscopeOptics(gain=gain))
            data, decoded = jpeg_round_trip(image)
            truth = world.truth()
            yield Sample(
                airway=airway,
                variant=spec.variant,
                seed=seed,
                index=index,
                jpeg=data,
                rgb=decoded,
                depth_m=np.minimum(np.nan_to_num(depth, nan=DEPTH_CLIP_M), DEPTH_CLIP_M),
                carina_distance_m=float(truth.tip_carina_distance_m),
                zone=truth.zone,
                insertion_m=world.insertion_m,
                trachea_start_carina_m=float(g.carina_s_m - g.trachea_start_s_m),
                supraglottic=station.path == "main" and station.s_m < g.glottis_s_m,
                in_oesophagus=station.path == "oesophagus",
            )
