"""``bris perception eval``: the pipeline against the simulator's ground truth.

For each airway spec (a built-in name, with seeded anatomical variation, or a spec file, used
exactly as written: airways never seen in development) and each seed, the simulator renders
frames along insertion (see :mod:`~bris.services.perception.dataset`: tip jitter, exposure,
noise, JPEG) from 14 cm above the carina (at most 5 mm above the glottis) to inside the right main
bronchus, every 2 mm. Each sequence runs through a fresh :class:`PerceptionCore` in
insertion order, with the FOB axis position as the odometry (what ``state/linear`` carries),
exactly as the service would. Figures:

- carina distance: MAE, SD of the absolute error, in mm, overall / standard / constrained, and
  the fraction within ±20 mm, over frames in the trachea above the carina (truth 0..100 mm)
  that get a distance - the core reports one only with the carina measured in view or
  dead-reckoned from such a fix (``distance_coverage``, and ``..._within_50mm`` for the
  frames that matter for placement, say how many do);
- zone accuracy and the confusion matrix (truth rows, estimate columns, over every frame;
  unknown counts as wrong), and ``zone3_missed``: Zone III frames called I or II;
  ``boundary_frames`` counts the frames whose true distance lies within
  :data:`BOUNDARY_BAND_M` of a zone threshold - the stations fall every 2 mm from a whole
  number of millimetres above the carina, so most insertions have a frame *at* 10.0 and
  50.0 mm, whose truth label floating-point rounding decides - and
  ``zone_accuracy_off_boundary`` is the accuracy over the others (``zone_accuracy`` stays
  the figure over every frame);
- lumen-centre error: px between the backend's lumen centre and the same estimator run on
  the simulator's depth (the definition: the robust maximum-depth point), at the frame's size;
- frames/s of backend + core on this machine (rendering excluded);
- the oesophagus: for each airway and seed a second, misplaced insertion - the pharynx, then
  down the oesophagus from its start to its capped end, every 2 mm, through a fresh core with
  the odometry advancing - where no carina exists: ``oesophagus_frames`` and
  ``oesophagus_false_carina``, the fraction of them with a carina reported (seen, or a
  distance) or Zone II or III; ``oesophagus_confident`` counts those at a confidence the
  supervisor acts on (``min_advance_confidence``). These frames are in no other figure.

Seeds: training uses 1000-1999; development (looked at while tuning the method) 0-2 and
2000-2999; 100-102, 300-302 and 400-402 were held out and have been looked at (once each
after a method was fixed); the default, :data:`HELD_OUT_SEEDS`, is the fresh held-out set
(docs/perception.md). Each insertion starts with
a few frames above the glottis (the pharynx), scored as Zone I with no carina
(``supraglottic_zone_i``, ``false_carina``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bris.schemas.messages import Zone
from bris.services.perception.backends import BackendUnavailableError, DepthBackend, make_backend
from bris.services.perception.core import (
    PerceptionCore,
    PerceptionParams,
    ZoneParams,
    lumen_centre,
)
from bris.services.perception.dataset import Sample, render_sequence
from bris.services.sim.airway import AirwaySpecError
from bris.shared.output import print_figures

ZONES = (Zone.I, Zone.II, Zone.III, Zone.UNKNOWN)
#: Bumped when the evaluation's stations change (a cache of older renders is not reused).
CACHE_VERSION = "v2"
#: The evaluation's default seeds: the fresh held-out set, never used in training
#: (1000-1999) or in developing the method (0-2 and 2000-2999, looked at while tuning);
#: 100-102, 300-302 and 400-402, earlier held-out sets, have been looked at
#: (docs/perception.md).
HELD_OUT_SEEDS = (500, 501, 502)
#: Seeds of earlier held-out sets, looked at once each: not for tuning, not fresh either.
LOOKED_AT_SEEDS = (100, 101, 102, 300, 301, 302, 400, 401, 402)
MAE_RANGE_M = (0.0, 0.10)
#: A frame whose true distance is this near a zone threshold is a *boundary frame*: its truth
#: label is decided by rounding (and by sub-millimetre pose jitter), not by anatomy.
BOUNDARY_BAND_M = 0.0005


@dataclass(frozen=True)
class FrameResult:
    variant: str
    truth_m: float
    estimate_m: float | None
    zone_truth: Zone
    zone_estimate: Zone
    lumen_error_px: float
    seconds: float
    supraglottic: bool = False  # the tip above the glottis
    carina_detected: bool = False  # the core saw a carina in this frame
    in_oesophagus: bool = False  # the tip in the oesophagus (a misplaced insertion)
    confidence: float = 0.0  # the assessment's


def run_sequence(
    samples: list[Sample], backend: DepthBackend, params: PerceptionParams
) -> list[FrameResult]:
    """One insertion through a fresh core, in order."""
    from bris.schemas.base import Header
    from bris.schemas.messages import CameraId, ImageEncoding, ImageFrame
    from bris.services.perception.core import check_frame

    core = PerceptionCore(params, metric=backend.metric, backend=backend.name)
    out: list[FrameResult] = []
    for sample in samples:
        height, width = sample.rgb.shape[:2]
        frame = ImageFrame(
            header=Header(source="eval", seq=sample.index, stamp_ns=0),
            camera=CameraId.FOB,
            encoding=ImageEncoding.JPEG,
            width_px=width,
            height_px=height,
            data=sample.jpeg,
        )
        started = time.perf_counter()
        verdict = check_frame(frame, params.frame, params.field_stop)
        if verdict.rgb is None:
            result = core.bad_frame(verdict.problem or "bad")
        else:
            depth = backend.estimate(verdict.rgb, sample.depth_m)
            result = core.assess(depth, (width, height), sample.insertion_m, verdict.glare_fraction)
        seconds = time.perf_counter() - started
        truth_lumen = lumen_centre(
            sample.depth_m,
            (width, height),
            top_fraction=params.lumen_top_fraction,
            blur=params.lumen_blur,
            field_stop=params.field_stop,
        )
        if result.lumen_center_px is None:
            error = float(np.hypot(width, height))
        else:
            error = float(np.hypot(*np.subtract(result.lumen_center_px, truth_lumen.centre_px)))
        out.append(
            FrameResult(
                sample.variant,
                sample.carina_distance_m,
                result.carina_distance_m,
                sample.zone,
                result.zone,
                error,
                seconds,
                supraglottic=getattr(sample, "supraglottic", False),
                carina_detected=result.carina_detected,
                in_oesophagus=getattr(sample, "in_oesophagus", False),
                confidence=result.confidence,
            )
        )
    return out


def false_carina(r: FrameResult) -> bool:
    """A frame that vouches for a carina: one seen, a distance, or Zone II or III."""
    return r.carina_detected or r.estimate_m is not None or r.zone_estimate in (Zone.II, Zone.III)


def oesophagus_figures(
    results: list[FrameResult], confident_at: float | None = None
) -> dict[str, object]:
    """The oesophagus figures over ``results``' oesophagus frames (module docstring)."""
    if confident_at is None:
        confident_at = PerceptionParams().min_advance_confidence
    oes = [r for r in results if r.in_oesophagus]
    false = [r for r in oes if false_carina(r)]
    return {
        "oesophagus_frames": len(oes),
        "oesophagus_false_carina": round(len(false) / len(oes), 4) if oes else None,
        "oesophagus_carina": sum(1 for r in oes if r.carina_detected or r.estimate_m is not None),
        "oesophagus_zone_ii": sum(1 for r in oes if r.zone_estimate is Zone.II),
        "oesophagus_zone_iii": sum(1 for r in oes if r.zone_estimate is Zone.III),
        "oesophagus_confident": sum(1 for r in false if r.confidence >= confident_at),
    }


def summarise(
    results: list[FrameResult],
    zones: ZoneParams | None = None,
    confident_at: float | None = None,
) -> dict[str, object]:
    """The figures (module docstring); oesophagus frames count only in ``oesophagus_*``."""
    zones = zones or ZoneParams()
    oesophagus = oesophagus_figures(results, confident_at)
    results = [r for r in results if not r.in_oesophagus]
    thresholds = (zones.zone3_below_m, zones.zone2_below_m)
    in_range = [r for r in results if MAE_RANGE_M[0] < r.truth_m <= MAE_RANGE_M[1]]
    with_estimate = [r for r in in_range if r.estimate_m is not None]

    def errors(variant: str | None) -> np.ndarray:
        chosen = [r for r in with_estimate if variant is None or r.variant == variant]
        return np.array([abs((r.estimate_m or 0.0) - r.truth_m) for r in chosen]) * 1000.0

    def mae(e: np.ndarray) -> float | None:
        return round(float(e.mean()), 3) if e.size else None

    every = errors(None)
    confusion = {
        t.value: {
            e.value: sum(1 for r in results if r.zone_truth is t and r.zone_estimate is e)
            for e in ZONES
        }
        for t in ZONES
    }
    correct = sum(1 for r in results if r.zone_truth is r.zone_estimate)
    off_boundary = [
        r for r in results if all(abs(r.truth_m - t) > BOUNDARY_BAND_M for t in thresholds)
    ]
    seconds = sum(r.seconds for r in results)
    above = [r for r in results if r.supraglottic]
    return {
        "mae_mm": mae(every),
        "sd_mm": round(float(every.std()), 3) if every.size else None,
        "mae_mm_standard": mae(errors("standard")),
        "mae_mm_constrained": mae(errors("constrained")),
        "within_20mm": round(float(np.mean(every <= 20.0)), 4) if every.size else None,
        "distance_coverage": round(len(with_estimate) / max(1, len(in_range)), 4),
        "distance_coverage_within_50mm": round(
            sum(1 for r in with_estimate if r.truth_m <= 0.05)
            / max(1, sum(1 for r in in_range if r.truth_m <= 0.05)),
            4,
        ),
        "zone_accuracy": round(correct / max(1, len(results)), 4),
        "boundary_frames": len(results) - len(off_boundary),
        "zone_accuracy_off_boundary": round(
            sum(1 for r in off_boundary if r.zone_truth is r.zone_estimate)
            / max(1, len(off_boundary)),
            4,
        ),
        "zone3_missed": sum(
            1 for r in results if r.zone_truth is Zone.III and r.zone_estimate in (Zone.I, Zone.II)
        ),
        "zone_confusion": confusion,
        # above the glottis (the pharynx): the truth is Zone I, and no carina is in reach
        "supraglottic_frames": len(above),
        "supraglottic_zone_i": (
            round(sum(1 for r in above if r.zone_estimate is Zone.I) / len(above), 4)
            if above
            else None
        ),
        "false_carina": sum(1 for r in above if r.carina_detected),
        "lumen_error_px": round(float(np.mean([r.lumen_error_px for r in results])), 2),
        "fps": round(len(results) / seconds, 1) if seconds > 0 else None,
        "frames": len(results),
        **oesophagus,
    }


def _sequence(airway: str, seed: int, cache: Path | None, oesophagus: bool = False) -> list[Sample]:
    """Rendered frames of one insertion (from ``cache`` when given and present); down the
    oesophagus with ``oesophagus``."""
    import pickle

    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        name = "".join(c if c.isalnum() else "_" for c in airway)
        route = "_oesophagus" if oesophagus else ""
        path = cache / f"{name}_{seed}{route}_{CACHE_VERSION}.pkl"
        if path.is_file():
            with path.open("rb") as f:
                loaded: list[Sample] = pickle.load(f)
                return loaded
    samples = list(render_sequence(airway, seed, oesophagus=oesophagus))
    if cache is not None:
        with path.open("wb") as f:
            pickle.dump(samples, f)
    return samples


def evaluate(
    airways: list[str],
    backend_name: str,
    seeds: list[int],
    params: PerceptionParams | None = None,
    cache: Path | None = None,
) -> dict[str, object]:
    params = params or PerceptionParams()
    backend = make_backend(backend_name)
    results: list[FrameResult] = []
    per_airway: dict[str, object] = {}
    for airway in airways:
        airway_results: list[FrameResult] = []
        for seed in seeds:
            started = time.monotonic()
            got = run_sequence(_sequence(airway, seed, cache), backend, params)
            # the misplaced insertion, through a fresh core of its own; its pharynx frames
            # (the same stations as the insertion's) are scored once, there
            down = run_sequence(_sequence(airway, seed, cache, oesophagus=True), backend, params)
            oes = [r for r in down if r.in_oesophagus]
            airway_results.extend(got + oes)
            print(
                f"eval {backend_name}: {airway} seed {seed}: {len(got)} frames, "
                f"{len(oes)} in the oesophagus "
                f"({time.monotonic() - started:.0f} s)",
                file=sys.stderr,
            )
        results.extend(airway_results)
        summary = summarise(airway_results, params.zones, params.min_advance_confidence)
        per_airway[airway] = {
            k: summary[k]
            for k in (
                "mae_mm",
                "sd_mm",
                "zone_accuracy",
                "zone_accuracy_off_boundary",
                "zone3_missed",
                "false_carina",
                "frames",
                "oesophagus_frames",
                "oesophagus_false_carina",
            )
        }
    return {
        "backend": backend_name,
        "airways": airways,
        "seeds": seeds,
        **summarise(results, params.zones, params.min_advance_confidence),
        "per_airway": per_airway,
    }


def main(
    airways: list[str], backend: str, seeds: list[int] | None, cache: Path | None, as_json: bool
) -> int:
    seeds = list(HELD_OUT_SEEDS) if seeds is None else seeds
    try:
        report = evaluate(airways, backend, seeds, cache=cache)
    except (AirwaySpecError, BackendUnavailableError, ValueError) as exc:
        print(f"bris perception eval: {exc}", file=sys.stderr)
        return 2
    print_figures(report, as_json)
    return 0
