"""Perception's pure core: a depth map (and the insertion odometry) in, an assessment out.

No bus, no clock, no threads. The steps, each a function or a small class tested on its own:

1. :func:`check_frame` - decode the JPEG and judge it: corrupt, a size that does not match
   its header or is too small, black, saturated or flat frames are *bad* (quality 0): the
   assessment says zone unknown, cue none, confidence 0.
2. a depth backend (:mod:`~bris.services.perception.backends`) gives a depth map: relative
   (arbitrary scale, which may change from frame to frame) or, for the oracle, metric.
3. :func:`lumen_centre` - the lumen centre ``C_lumen``: the weighted centroid of the deepest
   few percent of the *smoothed* depth inside the field stop (never one noisy pixel), and the
   misalignment ``v = C_lumen - C_cam`` in image pixels, **x to the right, y down**, with
   ``C_cam`` the principal point (the image centre unless calibrated): v = (+20, 0) means the
   lumen is 20 px right of centre, steer right; (0, -20) means steer up.
4. :func:`find_carina` - the carina: two deep openings (the main bronchi) with a nearer ridge
   between them; the ridge depth, and a confidence from the openings' depth contrast over
   the ridge and their size; openings that reach barely beyond a near ridge are a capped
   tube's end read as a ring, not the bronchi (:func:`shallow_openings`).
5. scale: the carina's depth is divided by the depth of a ring of tracheal wall at a fixed
   field angle in the same frame (:func:`ring_depth`), which cancels any per-frame scale of
   a relative backend; ``u = carina depth / ring depth`` is dimensionless. In a tube of
   radius R the ring's depth is ``kappa = R / tan(angle)``, one constant per patient, so
   ``D = kappa * u``. :class:`CarinaTracker` recovers ``kappa`` from the insertion axis'
   odometry over the advance: the carina does not move, so its position in insertion
   coordinates ``S = s + kappa * u`` is the same for every frame; a weighted least-squares fit
   of (kappa, S) over the frames (a prior on kappa from the nominal tracheal diameter until
   the FOB has travelled ``min_travel_m``) gives the distance ``D = S - s`` by dead reckoning,
   also where the carina is out of view (inside a bronchus). A relative backend's carina
   reading ``u`` first goes through that backend's calibration (:func:`calibrate`, knots
   fitted on development frames): a network's depth is not exactly proportional to the true
   one, and fitting the odometry over a reading that bends with the distance bends the dead
   reckoning (it read 1.5 mm short 6-18 mm from the carina). The far end, used without the
   carina, is not calibrated (its own ratio): the zone there is as before.
6. :class:`ZoneClassifier` - zone from the distance with the configured thresholds and
   hysteresis: a move toward the carina (I → II → III) happens at the threshold (never
   late), a move back needs ``hysteresis_m`` beyond it, and Zone III is left only when the
   carina is seen (or dead-reckoned) beyond it again - so the zone does not flicker and
   a bronchus, where the carina is behind the tip, stays Zone III - or when it rested on no
   confirmed fix, or the odometry has withdrawn the tip past the threshold since. In the
   closed loop a wall against an off-axis tip looks like a near carina in one frame: only a
   fit the odometry confirms (the carina comes nearer as the axis advances) is dead-reckoned
   on, and a near carina without one is Zone II, never III (docs/perception.md). A Zone II
   or III stands at a confidence the supervisor acts on only with the carina seen and
   corroborated (the fit confirmed, or seen in ``corroborate_frames`` frames running).
7. :func:`cue_for` - the cue table (Zone I Advance, II Maintain Position, III Withdraw,
   unknown none); confidence below ``min_advance_confidence`` never yields Advance.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.schemas.messages import (
    ZONE_II_BELOW_M,
    ZONE_III_BELOW_M,
    Cue,
    ImageEncoding,
    ImageFrame,
    Zone,
)
from bris.services.perception.backends import DepthMap, field_stop_mask

#: Depth maps are analysed at this size (square): the ridge stays a few pixels wide at 5 cm.
WORK_PX = 128
#: The shipped ``tiny`` weights' calibration of the carina's ring-normalised reading ``u``:
#: knots (as measured, as it should read = true distance / true ring depth), fitted by least
#: squares on 525 carina detections 3-45 mm from the carina in the 31 development sequences
#: (docs/perception.md). **Re-fit it with new weights** (as ``far_end_ratio``).
TINY_DISTANCE_CALIBRATION: tuple[tuple[float, float], ...] = (
    (0.5, 0.498),
    (1.0, 1.062),
    (1.5, 1.631),
    (2.0, 2.182),
    (2.5, 2.639),
    (3.0, 3.033),
    (3.5, 3.546),
    (4.0, 3.988),
    (5.0, 4.856),
)


class _Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class FrameCheck(_Params):
    """What makes a frame unusable."""

    min_size_px: int = Field(default=64, ge=8, le=4096)
    black_below: float = Field(default=12.0, ge=0.0, le=255.0, description="mean luma, 0-255")
    saturated_above: float = Field(
        default=0.4, gt=0.0, le=1.0, description="fraction of pixels at 250+"
    )
    flat_below: float = Field(default=2.0, ge=0.0, le=255.0, description="luma std, 0-255")
    #: Glare: a fold or the epiglottis against the tip, lit white. Above this fraction of the
    #: field stop at luma >= ``glare_luma`` the frame shows no carina (its "openings" are the
    #: depth network's reading of the glare): in 1372 frames (every third) of seven recorded
    #: trials with the tip in the trachea none had any such pixel; in the pharynx and larynx
    #: up to 26 %, and one such view (21-28 %) read as a carina 8 mm ahead, 128 mm from the
    #: true one, locked on the odometry and took a trial to a tube in the larynx
    #: (docs/perception.md).
    glare_luma: float = Field(default=220.0, gt=0.0, le=255.0)
    glare_above: float = Field(default=0.05, gt=0.0, le=1.0, description="of the field stop")


class ZoneParams(_Params):
    """Zone thresholds (tip-to-carina distance) and the hysteresis that stops flicker."""

    zone3_below_m: float = Field(default=ZONE_III_BELOW_M, gt=0.0, le=0.05)
    zone2_below_m: float = Field(default=ZONE_II_BELOW_M, gt=0.0, le=0.2)
    #: Zone III may be entered this much early: a safety bias against calling a true Zone III
    #: frame Zone II, for a backend whose distance near the carina can read long. 0 here (the
    #: oracle's); a backend named in ``PerceptionParams.zone3_margin_by_backend`` runs with
    #: its own instead (``tiny``: 0.8 mm; docs/perception.md).
    zone3_margin_m: float = Field(default=0.0, ge=0.0, le=0.01)
    hysteresis_m: float = Field(default=0.002, ge=0.0, le=0.02)

    @model_validator(mode="after")
    def _ordered(self) -> ZoneParams:
        if self.zone3_below_m + self.zone3_margin_m >= self.zone2_below_m:
            raise ValueError("zone3_below_m + zone3_margin_m must be below zone2_below_m")
        return self


class CarinaParams(_Params):
    """Carina detection on the smoothed depth map."""

    deep_fraction: float = Field(default=0.6, gt=0.0, lt=1.0, description="of the 99th pct")
    min_area: float = Field(default=0.002, gt=0.0, lt=0.5, description="fraction of the stop")
    min_contrast: float = Field(default=0.12, gt=0.0, lt=1.0)
    full_contrast: float = Field(default=0.45, gt=0.0, le=1.0)
    #: An anatomical prior: in adults the carina lies 23–27 cm past the incisors (the FOB
    #: axis' zero), so a fork seen much nearer is the laryngopharynx — the larynx and the
    #: oesophagus entrance side by side look like two openings with a ridge — not the carina.
    min_incisors_to_carina_m: float = Field(default=0.18, ge=0.0, le=0.4)
    #: The same prior's reach for a frame that shows no lumen at all (its far end nearer than
    #: ``PerceptionParams.far_end_min_m``: a wall, the inlet's folds): unknown there (cue none)
    #: becomes Zone I at the anatomy's confidence, cue none too - the operator and the
    #: supervisor see the same. A frame whose far end says Zone II keeps the 18 cm bound: the
    #: loop's path through the laryngeal inlet turns on that cue (docs/perception.md).
    no_lumen_incisors_to_carina_m: float = Field(default=0.20, ge=0.0, le=0.4)
    #: The openings of a carina are the main bronchi, centimetres long: seen from a ridge
    #: nearer than ``opening_check_below_m``, both read at least ``min_opening_depth_m`` deeper
    #: than it (at the scale prior; the development airways: 14 mm and more with ``tiny``). A
    #: tube's capped end does not: in the oesophagus ``tiny`` read the near-lit cap as near and
    #: the rim around it as deep, a ring the detector split into two "openings" 1.5-4.9 mm
    #: deeper than a "ridge" 5-16 mm away (docs/perception.md, "The oesophagus"): no carina.
    min_opening_depth_m: float = Field(default=0.008, ge=0.0, le=0.1)
    opening_check_below_m: float = Field(default=0.020, ge=0.0, le=0.2)


class ScaleParams(_Params):
    """Metric scale from the wall ring and the insertion odometry."""

    ring_inner: float = Field(default=0.60, gt=0.0, lt=1.0, description="of the half-diagonal")
    ring_outer: float = Field(default=0.76, gt=0.0, le=1.0)
    #: The ring's depth in a nominal trachea (18 mm diameter) on axis: the prior on kappa.
    ring_depth_prior_m: float = Field(default=0.0080, gt=0.0, le=0.1)
    #: Relative spread of kappa across patients (tracheal diameter 13-22 mm).
    ring_depth_prior_sd: float = Field(default=0.15, gt=0.0, le=1.0)
    min_travel_m: float = Field(default=0.010, ge=0.0, le=0.1)
    #: Frames farther back than this along the insertion count less (exponential).
    memory_m: float = Field(default=0.06, gt=0.0, le=1.0)
    #: Only frames whose carina estimate is nearer than this feed the fit (far ones are noisy).
    fit_below_m: float = Field(default=0.07, gt=0.0, le=0.5)
    max_samples: int = Field(default=400, ge=10, le=10_000)
    #: One sample per this much insertion (bins on a fixed grid): a frame in the bin of an
    #: earlier sample replaces it. Held still (the FOB held while the ET tube is railroaded
    #: into the view), a stream of frames at one insertion would otherwise outweigh the whole
    #: approach and drag the fit with whatever the view shows (a trial read 23 → 8 mm, truth
    #: 27 mm, and withdrew: docs/perception.md); the approach's frames, spread over the
    #: travel, are what fix the carina.
    sample_spacing_m: float = Field(default=0.0005, ge=0.0, le=0.01)
    #: One frame's carina-position error, m: weighs the prior against the frames.
    measurement_sd_m: float = Field(default=0.0015, gt=0.0, le=0.1)
    #: ... plus this fraction of the distance (a relative depth's error grows with it).
    relative_sd: float = Field(default=0.08, ge=0.0, le=1.0)
    #: A carina whose position (``s + kappa * u``) is this far from a confirmed fit's is an
    #: outlier (the wall against the tip, a fold): not added; against an unconfirmed fit the
    #: old samples are dropped instead (a lone frame must not anchor the fit).
    outlier_m: float = Field(default=0.010, gt=0.0, le=0.2)
    #: The fit is confirmed (dead reckoning allowed) only with this many samples ...
    lock_min_samples: int = Field(default=4, ge=1, le=1000)
    #: ... over ``min_travel_m`` within ``lock_window_m`` of the tip (older ones: stale) ...
    lock_window_m: float = Field(default=0.03, gt=0.0, le=1.0)
    #: ... whose carina positions scatter (weighted RMS) less than this about the fit. A fixed
    #: carina moves in the frame as the axis moves; a wall pressed against the tip does not,
    #: so its "carina positions" follow the odometry and scatter beyond this: no carina (its
    #: detections are rejected, the samples kept so it stays rejected while it stays put).
    max_residual_m: float = Field(default=0.004, gt=0.0, le=0.1)
    #: ... and whose distance (at the prior kappa) shrinks at least this much per metre the
    #: axis advances (a fixed carina: 1 / (kappa / prior), about 0.7-1.8; a wall: about 0).
    min_approach_ratio: float = Field(default=0.5, gt=0.0, le=1.0)
    #: A carina seen nearer than this without a confirmed fit (first seen that near: the
    #: wall against an off-axis tip looks the same in one frame) gives no distance and at
    #: most Zone II; an on-axis approach confirms the fit well before (at 30-40 mm).
    unconfirmed_below_m: float = Field(default=0.020, ge=0.0, le=0.2)

    @model_validator(mode="after")
    def _ring(self) -> ScaleParams:
        if self.ring_inner >= self.ring_outer:
            raise ValueError("ring_inner must be below ring_outer")
        return self


class PerceptionParams(_Params):
    frame: FrameCheck = Field(default_factory=FrameCheck)
    zones: ZoneParams = Field(default_factory=ZoneParams)
    carina: CarinaParams = Field(default_factory=CarinaParams)
    scale: ScaleParams = Field(default_factory=ScaleParams)
    field_stop: float = Field(default=0.80, gt=0.1, le=1.5, description="of the half-diagonal")
    #: Principal point offset from the image centre (x right, y down), px; camera calibration.
    principal_offset_px: tuple[float, float] = (0.0, 0.0)
    lumen_top_fraction: float = Field(default=0.03, gt=0.0, lt=0.5)
    lumen_blur: float = Field(default=0.04, gt=0.0, lt=0.5, description="sigma, of the width")
    min_advance_confidence: float = Field(default=0.5, ge=0.0, le=1.0)
    #: No carina yet, the lumen's far end beyond the placement window: Zone I at this
    #: confidence (enough to advance: the way ahead is open and the window not reached).
    far_lumen_confidence: float = Field(default=0.6, ge=0.0, le=1.0)
    #: No carina yet and the odometry alone puts the tip short of the placement window (the
    #: carina lies at least ``carina.min_incisors_to_carina_m`` past the axis' zero): Zone I,
    #: at this confidence - below ``min_advance_confidence`` by default, since anatomy says
    #: where the carina is not, not that the way ahead is open (the pharynx's bend, a wall).
    anatomy_confidence: float = Field(default=0.4, ge=0.0, le=1.0)
    #: The far end of the lumen without the carina resolved: per backend, how much farther
    #: than the carina it reads when the carina is ``zones.zone2_below_m`` away (the
    #: bronchi beyond it, and a network's compressed far field), calibrated on development
    #: airways (docs/perception.md). The far end over this ratio stands in for the carina's
    #: distance in the zone logic (hysteresis included): Zone I beyond the window, Zone II
    #: inside it - never Zone III, and no distance is reported. Backends not named: 1.
    far_end_ratio: dict[str, float] = Field(default_factory=lambda: {"tiny": 1.10})
    #: Per backend, the carina's ring-normalised reading ``u`` as measured → as it should read:
    #: knots ``(measured, true)``, both strictly increasing and positive, interpolated
    #: linearly inside and proportionally (through 0) beyond the ends (:func:`calibrate`). The
    #: ``tiny`` network reads the carina 6-9 % short 5-20 mm from it and 1-3 % long at
    #: 30-40 mm. Applied to a detected carina only; backends not named: the identity.
    distance_calibration: dict[str, tuple[tuple[float, float], ...]] = Field(
        default_factory=lambda: {"tiny": TINY_DISTANCE_CALIBRATION}
    )
    #: Per backend, the Zone III margin (``zones.zone3_margin_m``) it runs with instead of the
    #: zones' own: a safety bias sized to the backend's near-carina error. ``tiny``: 0.8 mm,
    #: the least that left no development Zone III frame called II off the threshold itself
    #: with the calibration above (two at 0, reading 0.4 and 0.8 mm long; docs/perception.md).
    zone3_margin_by_backend: dict[str, float] = Field(default_factory=lambda: {"tiny": 0.0008})
    #: A far end nearer than this (after the ratio) is no lumen (a wall, a bend): unknown.
    far_end_min_m: float = Field(default=0.025, ge=0.0, le=0.2)
    far_end_confidence: float = Field(default=0.4, ge=0.0, le=1.0)
    #: While the insertion axis stays within this of where the surest recent carina distance
    #: was measured, that distance (dead-reckoned on the odometry) and its confidence stand
    #: when a frame shows the carina less surely or not at all: railroading turns the held
    #: FOB's view (55° in 10 s, standard seed 6) and the ET tube, which advances only on a
    #: confident Zone II, was refused for the rest of the trial (without a confirmed fit,
    #: which the tracker would dead-reckon on anyway).
    hold_fix_within_m: float = Field(default=0.001, ge=0.0, le=0.01)
    #: A carina is *corroborated* once the odometry confirms its fit or it has been seen in
    #: this many consecutive frames. Until then its Zone II or III stands at most at
    #: ``uncorroborated_confidence`` and it gives no fix to hold: in a constrained trial one
    #: frame at the laryngeal inlet (137 mm from the carina) read a "carina" at 24.6 mm, the
    #: supervisor took the confident Zone II as the target, and the held fix carried it
    #: through FOB hold into railroading (docs/perception.md, *One frame is not a carina*).
    corroborate_frames: int = Field(default=3, ge=1, le=100)
    #: Below the supervisor's ``min_confidence``: the cue stands, nothing is approved on it.
    uncorroborated_confidence: float = Field(default=0.4, ge=0.0, le=1.0)
    cue_table: dict[Zone, Cue] = Field(
        default_factory=lambda: {
            Zone.I: Cue.ADVANCE,
            Zone.II: Cue.MAINTAIN,
            Zone.III: Cue.WITHDRAW,
            Zone.UNKNOWN: Cue.NONE,
        }
    )

    @model_validator(mode="after")
    def _table(self) -> PerceptionParams:
        missing = set(Zone) - set(self.cue_table)
        if missing:
            raise ValueError(f"cue_table lacks {sorted(z.value for z in missing)}")
        if self.cue_table[Zone.UNKNOWN] is Cue.ADVANCE:
            raise ValueError("cue_table: an unknown zone can never mean Advance")
        for name, margin in self.zone3_margin_by_backend.items():
            try:
                ZoneParams.model_validate({**self.zones.model_dump(), "zone3_margin_m": margin})
            except ValueError as exc:
                raise ValueError(f"zone3_margin_by_backend[{name!r}]: {exc}") from None
        for name, knots in self.distance_calibration.items():
            measured = [k[0] for k in knots]
            true = [k[1] for k in knots]
            if not knots or min(measured + true) <= 0.0:
                raise ValueError(f"distance_calibration[{name!r}]: knots must be positive")
            if any(b <= a for a, b in itertools.pairwise(measured)) or any(
                b <= a for a, b in itertools.pairwise(true)
            ):
                raise ValueError(
                    f"distance_calibration[{name!r}]: knots must increase in both coordinates"
                )
        return self


def calibrate(u: float, knots: tuple[tuple[float, float], ...]) -> float:
    """``u`` through the calibration ``knots`` (``PerceptionParams.distance_calibration``):
    piecewise linear inside, proportional beyond the ends (0 stays 0, and it stays
    monotonic); the identity with no knots."""
    if not knots or not math.isfinite(u):
        return u
    (x0, y0), (x1, y1) = knots[0], knots[-1]
    if u <= x0:
        return u * y0 / x0
    if u >= x1:
        return u * y1 / x1
    return float(np.interp(u, [k[0] for k in knots], [k[1] for k in knots]))


# --- 1. frames ------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameVerdict:
    rgb: np.ndarray | None  # uint8 H x W x 3 when usable
    problem: str | None  # None, or what is wrong with it
    glare_fraction: float = 0.0  # of the field stop at luma >= FrameCheck.glare_luma


def check_frame(frame: ImageFrame, params: FrameCheck, field_stop: float = 0.80) -> FrameVerdict:
    """Decode ``frame`` and say whether it can be used (and why not)."""
    flag = cv2.IMREAD_COLOR
    decoded = cv2.imdecode(np.frombuffer(frame.data, np.uint8), flag)
    if decoded is None or decoded.ndim != 3:
        return FrameVerdict(None, f"corrupt {frame.encoding.value}")
    height, width = decoded.shape[:2]
    if (width, height) != (frame.width_px, frame.height_px):
        return FrameVerdict(
            None,
            f"size {width}x{height} differs from the header's {frame.width_px}x{frame.height_px}",
        )
    if min(width, height) < params.min_size_px:
        return FrameVerdict(None, f"size {width}x{height} below {params.min_size_px} px")
    rgb = np.ascontiguousarray(decoded[..., ::-1])
    problem, glare = _image_stats(rgb, params, field_stop)
    return FrameVerdict(rgb if problem is None else None, problem, glare)


def _image_stats(
    rgb: np.ndarray, params: FrameCheck, field_stop: float
) -> tuple[str | None, float]:
    """(black, saturated or flat - what makes the image unusable - or None; its glare
    fraction)."""
    if max(rgb.shape[:2]) > WORK_PX:  # the statistics need no more pixels than this
        rgb = cv2.resize(rgb, (WORK_PX, WORK_PX), interpolation=cv2.INTER_AREA)
    mask = field_stop_mask(rgb.shape[0], rgb.shape[1], field_stop)
    luma = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[mask].astype(np.float32)
    if luma.size == 0:
        return "empty field stop", 0.0
    glare = float(np.mean(luma >= params.glare_luma))
    if float(luma.mean()) < params.black_below:
        return "black", glare
    if float(np.mean(rgb[mask].max(axis=1) >= 250)) > params.saturated_above:
        return "saturated", glare
    if float(luma.std()) < params.flat_below:
        return "flat", glare
    return None, glare


def frame_fields(
    encoding: ImageEncoding, data: bytes, width: int, height: int
) -> dict[str, object]:
    return {
        "encoding": encoding,
        "data": data,
        "width_px": width,
        "height_px": height,
    }


# --- 2-4. depth analysis --------------------------------------------------------------------


def work_depth(depth: np.ndarray) -> np.ndarray:
    """The depth map at :data:`WORK_PX` square (area-averaged), float32, finite."""
    d: np.ndarray = np.nan_to_num(
        np.asarray(depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0
    )
    if d.shape != (WORK_PX, WORK_PX):
        d = np.asarray(cv2.resize(d, (WORK_PX, WORK_PX), interpolation=cv2.INTER_AREA))
    out: np.ndarray = np.maximum(d, 0.0)
    return out


def smooth(depth: np.ndarray, sigma_fraction: float) -> np.ndarray:
    """A 3x3 median (isolated outliers, hot pixels, go) then a Gaussian of ``sigma_fraction``
    of the width."""
    sigma = max(0.5, sigma_fraction * depth.shape[1])
    despeckled = cv2.medianBlur(np.ascontiguousarray(depth, dtype=np.float32), 3)
    out: np.ndarray = cv2.GaussianBlur(despeckled, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    return out


@dataclass(frozen=True)
class Lumen:
    centre_px: tuple[float, float]  # in the frame's pixels, x right, y down
    misalignment_px: tuple[float, float]  # v = C_lumen - C_cam
    spread_px: float  # RMS radius of the deep region: how sharply defined the lumen is


def lumen_centre(
    depth: np.ndarray,
    frame_size: tuple[int, int],
    *,
    top_fraction: float = 0.03,
    blur: float = 0.04,
    field_stop: float = 0.80,
    principal_offset_px: tuple[float, float] = (0.0, 0.0),
) -> Lumen:
    """``C_lumen`` (robust maximum-depth point) and ``v = C_lumen - C_cam`` in frame pixels.

    ``depth`` is any size; ``frame_size`` is (width, height) of the frame it belongs to."""
    d = smooth(work_depth(depth), blur)
    mask = field_stop_mask(WORK_PX, WORK_PX, field_stop)
    values = d[mask]
    threshold = float(np.quantile(values, 1.0 - top_fraction))
    weight = np.where(mask & (d >= threshold), d - threshold + 1e-6, 0.0)
    total = float(weight.sum())
    ys, xs = _pixel_grid()
    if total <= 0.0:
        cx_w = cy_w = 0.5 * (WORK_PX - 1)
        spread = 0.0
    else:
        cx_w = float((weight * xs).sum() / total)
        cy_w = float((weight * ys).sum() / total)
        spread = math.sqrt(float((weight * ((xs - cx_w) ** 2 + (ys - cy_w) ** 2)).sum() / total))
    width, height = frame_size
    sx, sy = width / WORK_PX, height / WORK_PX
    cx = (cx_w + 0.5) * sx - 0.5
    cy = (cy_w + 0.5) * sy - 0.5
    cam_x = 0.5 * (width - 1) + principal_offset_px[0]
    cam_y = 0.5 * (height - 1) + principal_offset_px[1]
    return Lumen((cx, cy), (cx - cam_x, cy - cam_y), spread * 0.5 * (sx + sy))


@dataclass(frozen=True)
class CarinaFinding:
    detected: bool
    confidence: float  # 0..1
    ridge_depth: float  # depth units of the map: the carina ridge, or the lumen's end if none
    ridge_px: tuple[float, float] | None  # in WORK_PX coordinates
    openings_px: tuple[tuple[float, float], ...]  # the bronchial openings' centroids
    contrast: float
    opening_depth: float = 0.0  # depth units of the map: the shallower opening's deepest


def find_carina(depth: np.ndarray, params: CarinaParams, field_stop: float = 0.80) -> CarinaFinding:
    """The two bronchial openings (deep regions) and the ridge between them. Thresholds from
    ``deep_fraction`` of the deepest up: far away the openings merge at a low threshold and
    separate at a higher one."""
    raw = work_depth(depth)
    despeckled = cv2.medianBlur(raw, 3)
    d = smooth(raw, 0.008)
    mask = field_stop_mask(WORK_PX, WORK_PX, field_stop)
    top = float(np.percentile(d[mask], 99.0))
    if not math.isfinite(top) or top <= 0.0:
        return CarinaFinding(False, 0.0, 0.0, None, (), 0.0)
    best: CarinaFinding | None = None
    for fraction in np.linspace(params.deep_fraction, 0.97, 8):
        found = _openings(
            d, despeckled=despeckled, mask=mask, top=top, fraction=float(fraction), params=params
        )
        if found is not None and (best is None or found.confidence > best.confidence):
            best = found
        if best is not None and best.confidence >= 1.0:
            break
    return best or CarinaFinding(False, 0.0, top, None, (), 0.0)


def _openings(
    d: np.ndarray,
    *,
    despeckled: np.ndarray,
    mask: np.ndarray,
    top: float,
    fraction: float,
    params: CarinaParams,
) -> CarinaFinding | None:
    deep = ((d > fraction * top) & mask).astype(np.uint8)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(deep, connectivity=8)
    min_pixels = params.min_area * float(mask.sum())
    regions = [k for k in range(1, count) if stats[k, cv2.CC_STAT_AREA] >= min_pixels]
    regions.sort(key=lambda k: -int(stats[k, cv2.CC_STAT_AREA]))
    if len(regions) < 2:
        return None
    a, b = regions[:2]
    pa = (float(centroids[a][0]), float(centroids[a][1]))
    pb = (float(centroids[b][0]), float(centroids[b][1]))
    t = np.linspace(0.0, 1.0, 65)
    xs = np.clip(np.rint(pa[0] + t * (pb[0] - pa[0])).astype(int), 0, WORK_PX - 1)
    ys = np.clip(np.rint(pa[1] + t * (pb[1] - pa[1])).astype(int), 0, WORK_PX - 1)
    profile = d[ys, xs]
    inner = slice(8, 57)  # the ridge lies between the openings, not at their centroids
    k = int(np.argmin(profile[inner])) + 8
    # its depth from the despeckled map (the Gaussian would blend in the openings)
    ridge = min(float(despeckled[ys[k], xs[k]]), float(profile[k]))
    peak_a = float(d[labels == a].max())
    peak_b = float(d[labels == b].max())
    contrast = 1.0 - ridge / max(1e-9, min(peak_a, peak_b))
    if contrast < params.min_contrast:
        return None
    area_a = float(stats[a, cv2.CC_STAT_AREA])
    area_b = float(stats[b, cv2.CC_STAT_AREA])
    balance = min(1.0, 4.0 * area_b / max(area_a, 1.0))  # a speck beside a hole is no bronchus
    span = (contrast - params.min_contrast) / max(1e-9, params.full_contrast - params.min_contrast)
    confidence = float(np.clip(span, 0.0, 1.0)) * balance
    if confidence <= 0.0:
        return None
    return CarinaFinding(
        True,
        confidence,
        ridge,
        (float(xs[k]), float(ys[k])),
        (pa, pb),
        float(contrast),
        min(peak_a, peak_b),
    )


def shallow_openings(ridge_m: float, opening_beyond_m: float, params: CarinaParams) -> bool:
    """A ridge ``ridge_m`` away whose openings reach only ``opening_beyond_m`` beyond it is no
    carina (:attr:`CarinaParams.min_opening_depth_m`): a capped tube's end, read as a ring."""
    return ridge_m < params.opening_check_below_m and opening_beyond_m < params.min_opening_depth_m


def ring_depth(depth: np.ndarray, params: ScaleParams) -> float:
    """Median depth of the wall ring (``ring_inner``..``ring_outer`` of the half-diagonal)."""
    d = work_depth(depth)
    return float(np.median(d[_ring_mask(params.ring_inner, params.ring_outer)]))


@functools.lru_cache(maxsize=8)
def _ring_mask(inner: float, outer: float) -> np.ndarray:
    y, x = np.mgrid[0:WORK_PX, 0:WORK_PX].astype(np.float64)
    c = 0.5 * (WORK_PX - 1)
    r = np.hypot(x - c, y - c) / math.hypot(c, c)
    ring: np.ndarray = (r >= inner) & (r <= outer)
    ring.setflags(write=False)
    return ring


@functools.lru_cache(maxsize=1)
def _pixel_grid() -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:WORK_PX, 0:WORK_PX].astype(np.float64)
    ys.setflags(write=False)
    xs.setflags(write=False)
    return ys, xs


# --- 5. scale recovery ----------------------------------------------------------------------


@dataclass
class CarinaTracker:
    """Fits (kappa, S) in ``S = s + kappa * u`` over the advance (see the module docstring).

    ``s``: insertion odometry (m, + inserts); ``u``: carina depth over ring depth. For a metric
    backend feed ``u`` in metres and a prior of 1 with a tiny spread."""

    params: ScaleParams
    prior_kappa: float
    prior_sd: float
    samples: list[tuple[float, float, float]] = field(default_factory=list)  # (s, u, weight)

    def add(self, s_m: float, u: float, weight: float) -> bool:
        """Add one frame's carina. False: not the carina - an outlier against a confirmed fit
        (not added), or the recent samples do not behave as a fixed carina (see
        :meth:`inconsistent`); the caller treats the frame as not showing it."""
        if weight <= 0.0 or not (math.isfinite(s_m) and math.isfinite(u)):
            return True
        distance = self.prior_kappa * u
        if distance > self.params.fit_below_m:
            return True
        fit = self.fit(s_m)
        if fit is not None and abs(s_m + fit[0] * u - fit[1]) > self.params.outlier_m:
            if self.confirmed(s_m):
                return False
            self.reset()  # an unconfirmed anchor gives way to the new evidence
        # a relative depth's error grows with the distance: far frames count less
        sd, rel = self.params.measurement_sd_m, self.params.relative_sd
        sample = (s_m, u, weight * sd**2 / (sd**2 + (rel * distance) ** 2))
        spacing = self.params.sample_spacing_m
        if spacing > 0.0:  # one per bin of insertion: the newest view of a spot replaces the old
            spot = round(s_m / spacing)
            self.samples = [x for x in self.samples if round(x[0] / spacing) != spot]
        self.samples.append(sample)
        if len(self.samples) > self.params.max_samples:
            del self.samples[0]
        # kept, so a wall held against the tip stays rejected while it stays put
        return not self.inconsistent(s_m)

    def reset(self) -> None:
        self.samples.clear()

    def _recent(self, s_now_m: float) -> list[tuple[float, float, float]]:
        return [x for x in self.samples if abs(x[0] - s_now_m) <= self.params.lock_window_m]

    def travel_m(self, s_now_m: float | None = None) -> float:
        """Span of the samples' insertion (of the recent ones, given ``s_now_m``)."""
        chosen = self.samples if s_now_m is None else self._recent(s_now_m)
        if not chosen:
            return 0.0
        s = [x[0] for x in chosen]
        return max(s) - min(s)

    def residual_m(self, s_now_m: float) -> float:
        """Weighted RMS of the recent samples' carina positions about the fit (0 with none)."""
        fit = self.fit(s_now_m)
        recent = self._recent(s_now_m)
        if fit is None or not recent:
            return 0.0
        arr = np.array(recent)
        r = arr[:, 0] + fit[0] * arr[:, 1] - fit[1]
        return float(np.sqrt(np.sum(arr[:, 2] * r * r) / max(1e-12, float(np.sum(arr[:, 2])))))

    def approach_ratio(self, s_now_m: float) -> float:
        """How much the recent samples' distance (at the prior kappa) shrinks per metre of
        advance: the weighted least-squares slope, negated (0 with too few samples)."""
        recent = self._recent(s_now_m)
        if len(recent) < 2:
            return 0.0
        arr = np.array(recent)
        s, d, w = arr[:, 0], self.prior_kappa * arr[:, 1], arr[:, 2]
        sw = max(1e-12, float(np.sum(w)))
        ds = s - float(np.sum(w * s)) / sw
        var = float(np.sum(w * ds * ds))
        if var <= 0.0:
            return 0.0
        return -float(np.sum(w * ds * d)) / var

    def inconsistent(self, s_now_m: float) -> bool:
        """The recent samples span the travel but do not behave as a fixed carina: they
        scatter, or do not come nearer as the axis advances (a wall against the tip)."""
        return self.travel_m(s_now_m) >= self.params.min_travel_m and (
            self.residual_m(s_now_m) > self.params.max_residual_m
            or self.approach_ratio(s_now_m) < self.params.min_approach_ratio
        )

    def confirmed(self, s_now_m: float) -> bool:
        """Enough recent, consistent samples over enough travel to dead-reckon on."""
        return (
            len(self._recent(s_now_m)) >= self.params.lock_min_samples
            and self.travel_m(s_now_m) >= self.params.min_travel_m
            and not self.inconsistent(s_now_m)
        )

    def fit(self, s_now_m: float) -> tuple[float, float] | None:
        """(kappa, S), or None with no samples. Samples far back along the insertion count
        less; until the FOB has travelled ``min_travel_m`` kappa is the prior."""
        if not self.samples:
            return None
        arr = np.array(self.samples)
        s, u, w = arr[:, 0], arr[:, 1], arr[:, 2]
        w = w * np.exp(-np.abs(s_now_m - s) / self.params.memory_m)
        if self.travel_m(s_now_m) < self.params.min_travel_m:
            kappa = self.prior_kappa
            target = float(np.sum(w * (s + kappa * u)) / max(1e-12, np.sum(w)))
            return kappa, target
        # minimise sum w (S - s - kappa u)^2 + lam (kappa - k0)^2
        lam = (self.params.measurement_sd_m / (self.prior_sd * self.prior_kappa)) ** 2
        sw, su, suu = np.sum(w), np.sum(w * u), np.sum(w * u * u)
        ss, ssu = np.sum(w * s), np.sum(w * s * u)
        # normal equations in (kappa, S)
        a = np.array([[suu + lam, -su], [-su, sw]])
        rhs = np.array([-ssu + lam * self.prior_kappa, ss])
        try:
            kappa, target = np.linalg.solve(a, rhs)
        except np.linalg.LinAlgError:
            return self.prior_kappa, float(np.sum(w * (s + self.prior_kappa * u)) / sw)
        if not (math.isfinite(kappa) and kappa > 0.0):
            return self.prior_kappa, float(np.sum(w * (s + self.prior_kappa * u)) / sw)
        return float(kappa), float(target)


# --- 6-7. zones and cues --------------------------------------------------------------------


class ZoneClassifier:
    """Zone from distance with hysteresis (see the module docstring, step 6)."""

    ORDER = (Zone.I, Zone.II, Zone.III)

    def __init__(self, params: ZoneParams) -> None:
        self.params = params
        self.zone = Zone.UNKNOWN

    @property
    def _b3(self) -> float:
        return self.params.zone3_below_m + self.params.zone3_margin_m

    def raw(self, distance_m: float) -> Zone:
        if distance_m < self._b3:
            return Zone.III
        if distance_m < self.params.zone2_below_m:
            return Zone.II
        return Zone.I

    def update(
        self, distance_m: float | None, carina_seen: bool = True, release_iii: bool = False
    ) -> Zone:
        """The zone for this frame. ``distance_m`` None: unknown (the state is kept, so a
        bad frame does not reset the hysteresis). ``carina_seen``: whether the distance comes
        from the carina in view or dead reckoning (not a lone guess). ``release_iii``: Zone
        III may be left on a guess too (the caller knows it rested on no confirmed fix)."""
        if distance_m is None:
            return Zone.UNKNOWN
        new = self.raw(distance_m)
        old = self.zone
        if old is Zone.UNKNOWN or self.ORDER.index(new) >= self.ORDER.index(old):
            self.zone = new  # toward the carina: at once
            return self.zone
        h = self.params.hysteresis_m
        if old is Zone.III:
            if (carina_seen or release_iii) and distance_m >= self._b3 + h:
                self.zone = (
                    self.raw(distance_m) if distance_m >= self.params.zone2_below_m + h else Zone.II
                )
        elif old is Zone.II and distance_m >= self.params.zone2_below_m + h:
            self.zone = Zone.I
        return self.zone


def cue_for(zone: Zone, confidence: float, params: PerceptionParams) -> Cue:
    """The cue table; low confidence never yields Advance."""
    cue = params.cue_table[zone]
    if cue is Cue.ADVANCE and confidence < params.min_advance_confidence:
        return Cue.NONE
    return cue


# --- the whole frame ------------------------------------------------------------------------


@dataclass(frozen=True)
class Assessment:
    """An assessment's fields (less header, frame and backend) and what led to it."""

    carina_distance_m: float | None
    zone: Zone
    cue: Cue
    lumen_center_px: tuple[float, float] | None
    misalignment_px: tuple[float, float] | None
    confidence: float
    carina_detected: bool
    problem: str | None = None  # why a frame was unusable
    kappa_m: float | None = None
    frame_distance_m: float | None = None  # from this frame alone (before fusion)


class PerceptionCore:
    """Per frame: depth map (+ odometry) → assessment. Holds the tracker and the zone state."""

    def __init__(
        self, params: PerceptionParams, metric: bool = False, backend: str | None = None
    ) -> None:
        self.params = params
        self.metric = metric
        self.far_end_ratio = params.far_end_ratio.get(backend or "", 1.0)
        self.calibration = () if metric else params.distance_calibration.get(backend or "", ())
        scale = params.scale
        self.tracker = CarinaTracker(
            scale,
            prior_kappa=1.0 if metric else scale.ring_depth_prior_m,
            prior_sd=1e-3 if metric else scale.ring_depth_prior_sd,
        )
        margin = params.zone3_margin_by_backend.get(backend or "", params.zones.zone3_margin_m)
        #: The zone thresholds this backend runs with (its own Zone III margin, if it has one).
        self.zone_params = ZoneParams.model_validate(
            {**params.zones.model_dump(), "zone3_margin_m": margin}
        )
        self.zones = ZoneClassifier(self.zone_params)
        self._last_s: float | None = None
        #: Where Zone III was entered: (insertion, distance), and whether on a confirmed fix.
        self._zone3_entry: tuple[float | None, float, bool] | None = None
        #: Consecutive frames with the carina detected (see ``corroborate_frames``).
        self._seen_run = 0
        #: The surest carina distance since the axis last moved: (insertion, distance,
        #: confidence); see ``hold_fix_within_m``.
        self._fix: tuple[float, float, float] | None = None

    def _anatomical_lower_bound(
        self, insertion_m: float | None, bound_m: float | None = None
    ) -> float | None:
        """The least tip-to-carina distance anatomy allows at this insertion (the carina at
        least ``bound_m`` past the axis' zero; default ``min_incisors_to_carina_m``), when that
        is beyond the placement window (with the hysteresis' margin), else None."""
        if insertion_m is None:
            return None
        z = self.zone_params
        if bound_m is None:
            bound_m = self.params.carina.min_incisors_to_carina_m
        least = bound_m - insertion_m
        return least if least >= z.zone2_below_m + z.hysteresis_m else None

    def _release_zone3(self, seen: bool, insertion_m: float | None) -> bool:
        """Zone III may be left without the carina in view when it rested on no confirmed
        fix (a lone detection, since gone) or the odometry has withdrawn the tip past the
        Zone III threshold (with the hysteresis) from where it was entered."""
        if seen or self._zone3_entry is None:
            return False
        entry_s, entry_d, confirmed = self._zone3_entry
        if not confirmed:
            return True
        if entry_s is None or insertion_m is None:
            return False
        z = self.zone_params
        return (
            entry_d + (entry_s - insertion_m) >= z.zone3_below_m + z.zone3_margin_m + z.hysteresis_m
        )

    def _held(
        self,
        insertion_m: float | None,
        distance: float | None,
        confidence: float,
        seen: bool,
        corroborated: bool,
    ) -> tuple[float | None, float, bool, bool]:
        """This frame's (distance, confidence, seen), or the surest confident, corroborated
        fix taken since the axis last moved (by more than ``hold_fix_within_m``),
        dead-reckoned; and whether it is that fix."""
        p = self.params
        if insertion_m is None:
            self._fix = None
            return distance, confidence, seen, False
        fix = self._fix
        if fix is not None and abs(insertion_m - fix[0]) > p.hold_fix_within_m:
            fix = self._fix = None  # the axis moved: frames speak for themselves again
        sure = (
            seen
            and corroborated
            and distance is not None
            and confidence >= p.min_advance_confidence
        )
        if sure and distance is not None and (fix is None or confidence >= fix[2]):
            self._fix = (insertion_m, distance, confidence)
            return distance, confidence, seen, False
        if fix is not None:
            s0, d0, c0 = fix
            return d0 - (insertion_m - s0), c0, True, True
        return distance, confidence, seen, False

    def bad_frame(self, problem: str) -> Assessment:
        return Assessment(None, Zone.UNKNOWN, Cue.NONE, None, None, 0.0, False, problem)

    def assess(
        self,
        depth: DepthMap,
        frame_size: tuple[int, int],
        insertion_m: float | None,
        glare_fraction: float = 0.0,
    ) -> Assessment:
        """``glare_fraction``: the frame's (:class:`FrameVerdict`); above
        ``frame.glare_above`` no carina is read in it."""
        p = self.params
        lumen = lumen_centre(
            depth.depth,
            frame_size,
            top_fraction=p.lumen_top_fraction,
            blur=p.lumen_blur,
            field_stop=p.field_stop,
            principal_offset_px=p.principal_offset_px,
        )
        carina = find_carina(depth.depth, p.carina, p.field_stop)
        if carina.detected and glare_fraction > p.frame.glare_above:
            carina = replace(carina, detected=False, confidence=0.0)  # a fold lit white
        if self.metric:
            u, u_open = carina.ridge_depth, carina.opening_depth
        else:
            ring = ring_depth(depth.depth, p.scale)
            if not (math.isfinite(ring) and ring > 0.0):
                return self.bad_frame("no wall ring in the depth map")
            u, u_open = carina.ridge_depth / ring, carina.opening_depth / ring
        # the calibration is the carina ridge's; the far end keeps its own (far_end_ratio)
        u_far = u
        if carina.detected:
            u = calibrate(u, self.calibration)
        if (
            insertion_m is not None
            and self._last_s is not None
            and insertion_m < self._last_s - 0.05  # re-homed or a new trial: start over
        ):
            self.tracker.reset()
        if insertion_m is not None:
            self._last_s = insertion_m
        kappa = self.tracker.prior_kappa
        frame_distance = kappa * u
        distance: float | None
        if (
            carina.detected
            and insertion_m is not None
            and insertion_m + frame_distance < p.carina.min_incisors_to_carina_m
        ):
            carina = replace(carina, detected=False, confidence=0.0)  # not the carina: too near
        if carina.detected and shallow_openings(frame_distance, kappa * (u_open - u_far), p.carina):
            carina = replace(carina, detected=False, confidence=0.0)  # a tube's end, not a fork
        if (
            carina.detected
            and insertion_m is not None
            and not self.tracker.add(insertion_m, u, carina.confidence)
        ):
            # against a confirmed fit, or one of a set that does not move with the
            # odometry (the wall against the tip): not the carina
            carina = replace(carina, detected=False, confidence=0.0)
        fit = self.tracker.fit(insertion_m) if insertion_m is not None else None
        locked = fit is not None and insertion_m is not None and self.tracker.confirmed(insertion_m)
        if fit is not None:
            kappa = fit[0]
            frame_distance = kappa * u
        if locked and fit is not None and insertion_m is not None:
            distance = fit[1] - insertion_m
            confidence = max(carina.confidence, 0.75)
            seen = True
        elif carina.detected and (
            insertion_m is None or frame_distance >= p.scale.unconfirmed_below_m
        ):  # without odometry nothing can be confirmed: the frame's own distance
            distance = frame_distance
            confidence = carina.confidence
            seen = True
        elif carina.detected:
            # near and unconfirmed: inside the window, Zone II (Maintain), no distance
            z = self.zone_params
            distance = max(frame_distance, z.zone3_below_m + z.zone3_margin_m + z.hysteresis_m)
            confidence = p.far_end_confidence
            seen = False
        else:
            # No carina in view and no fix yet: the lumen's far end says only "beyond the
            # placement window" (Zone I) when it is deep enough; no distance is reported,
            # a saturated far field is not a measurement. Short of any adult carina by the
            # odometry (the pharynx, the upper trachea), anatomy says Zone I too.
            reach = self._anatomical_lower_bound(insertion_m)
            far = kappa * u_far / self.far_end_ratio
            z = self.zone_params
            no_lumen = self._anatomical_lower_bound(
                insertion_m, p.carina.no_lumen_incisors_to_carina_m
            )
            if far >= z.zone2_below_m:
                distance, confidence = far, p.far_lumen_confidence
            elif reach is not None:
                distance, confidence = reach, p.anatomy_confidence
            elif far >= p.far_end_min_m:
                # inside the window by the far end: Zone II (never III without the carina)
                distance = max(far, z.zone3_below_m + z.zone3_margin_m + z.hysteresis_m)
                confidence = p.far_end_confidence
            elif no_lumen is not None:
                distance, confidence = no_lumen, p.anatomy_confidence
            else:
                distance, confidence = None, 0.0
            seen = False
        self._seen_run = self._seen_run + 1 if carina.detected else 0
        corroborated = locked or self._seen_run >= p.corroborate_frames
        distance, confidence, seen, held = self._held(
            insertion_m, distance, confidence, seen, corroborated
        )
        before = self.zones.zone
        zone = self.zones.update(
            distance, carina_seen=seen, release_iii=self._release_zone3(seen, insertion_m)
        )
        if zone in (Zone.II, Zone.III):
            # a Zone II or III the supervisor acts on needs a carina, corroborated: not the
            # far end's "beyond the window" kept inside it by the hysteresis, not one frame
            if not seen:
                confidence = min(confidence, p.far_end_confidence)
            elif not (corroborated or held):
                confidence = min(confidence, p.uncorroborated_confidence)
        if zone is Zone.III and before is not Zone.III and distance is not None:
            self._zone3_entry = (insertion_m, distance, locked)
        elif zone is not Zone.III and zone is not Zone.UNKNOWN:
            self._zone3_entry = None
        if zone is Zone.UNKNOWN:
            confidence = 0.0
        if not seen:
            distance = None
        reported = None if distance is None else max(0.0, distance)
        return Assessment(
            carina_distance_m=reported,
            zone=zone,
            cue=cue_for(zone, confidence, p),
            lumen_center_px=lumen.centre_px,
            misalignment_px=lumen.misalignment_px,
            confidence=float(np.clip(confidence, 0.0, 1.0)),
            carina_detected=carina.detected,
            kappa_m=None if self.metric else kappa,
            frame_distance_m=frame_distance,
        )
