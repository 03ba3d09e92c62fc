"""Perception's pure core: zones, hysteresis, cues, the lumen vector, carina detection, scale
recovery and bad frames, table-driven on synthetic depth maps of a tube with a carina."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from bris.schemas.base import Header
from bris.schemas.messages import CameraId, Cue, ImageEncoding, ImageFrame, Zone
from bris.services.perception.backends import DepthMap
from bris.services.perception.core import (
    TINY_DISTANCE_CALIBRATION,
    CarinaParams,
    FrameCheck,
    PerceptionCore,
    PerceptionParams,
    ScaleParams,
    ZoneClassifier,
    ZoneParams,
    calibrate,
    check_frame,
    cue_for,
    find_carina,
    lumen_centre,
    ring_depth,
    shallow_openings,
)

SIZE = 128
FOVY_DEG = 100.0


def airway_depth(distance_m: float, radius_m: float, size: int = SIZE) -> np.ndarray:
    """Depth along the view axis of a camera on the axis of a tube of ``radius_m`` whose
    carina (a wall across the tube with two bronchial openings, left and right) is
    ``distance_m`` ahead: the wall where it is nearer, the carina plane, or 3 cm more
    through an opening."""
    f = 0.5 * size / math.tan(math.radians(0.5 * FOVY_DEG))
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    c = 0.5 * (size - 1)
    dx, dy = (x - c) / f, (y - c) / f  # ray direction per unit depth
    tan_phi = np.hypot(dx, dy)
    wall = radius_m / np.maximum(tan_phi, 1e-9)
    # where the ray meets the carina plane
    px, py = dx * distance_m, dy * distance_m
    opening = np.hypot(np.abs(px) - 0.55 * radius_m, py) < 0.35 * radius_m
    beyond = np.where(opening, distance_m + 0.03, distance_m)
    depth = np.where(wall < distance_m, wall, beyond)
    return depth.astype(np.float32)


def frame(data: bytes, width: int = SIZE, height: int = SIZE) -> ImageFrame:
    return ImageFrame(
        header=Header(source="test", seq=1, stamp_ns=1),
        camera=CameraId.FOB,
        encoding=ImageEncoding.JPEG,
        width_px=width,
        height_px=height,
        data=data,
    )


def jpeg(rgb: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".jpg", rgb[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return bytes(buffer.tobytes())


def airway_picture(size: int = SIZE) -> np.ndarray:
    """An image that looks like a lit tube: bright wall, dark lumen, textured."""
    depth = airway_depth(0.03, 0.009, size)
    light = np.clip(0.006 / depth, 0.0, 1.0) ** 0.8
    rng = np.random.default_rng(0)
    grey = np.clip(light * 220.0 + rng.normal(0, 4, light.shape), 0, 255)
    return np.stack([grey, grey * 0.6, grey * 0.55], axis=-1).astype(np.uint8)


# --- zones, hysteresis, cues ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("distance_mm", "zone"),
    [
        (0.0, Zone.III),
        (9.9, Zone.III),
        (10.1, Zone.II),  # no safety margin by default (docs/perception.md)
        (20.0, Zone.II),
        (49.9, Zone.II),
        (50.0, Zone.I),
        (120.0, Zone.I),
    ],
)
def test_zone_thresholds(distance_mm: float, zone: Zone) -> None:
    assert ZoneClassifier(ZoneParams()).raw(distance_mm / 1000) is zone


def test_a_configured_zone_iii_margin_enters_zone_iii_early() -> None:
    zones = ZoneClassifier(ZoneParams(zone3_margin_m=0.0015))
    assert zones.raw(0.0114) is Zone.III
    assert zones.raw(0.0116) is Zone.II


def test_thresholds_come_from_config() -> None:
    zones = ZoneClassifier(ZoneParams(zone3_below_m=0.02, zone2_below_m=0.06, zone3_margin_m=0.0))
    assert zones.raw(0.019) is Zone.III
    assert zones.raw(0.021) is Zone.II
    assert zones.raw(0.059) is Zone.II
    assert zones.raw(0.061) is Zone.I


def test_zone_params_reject_overlapping_thresholds() -> None:
    with pytest.raises(ValueError, match="zone2_below_m"):
        ZoneParams(zone3_below_m=0.03, zone2_below_m=0.03)


def test_hysteresis_stops_flicker_at_the_zone_ii_boundary() -> None:
    zones = ZoneClassifier(ZoneParams(hysteresis_m=0.002))
    noisy = [0.051, 0.0495, 0.0505, 0.0498, 0.0512, 0.0501, 0.0499]
    seen = [zones.update(d) for d in noisy]
    # I until the first reading below 5 cm, then II however the noise goes (< 5.2 cm)
    assert seen == [Zone.I] + [Zone.II] * 6
    assert zones.update(0.0521) is Zone.I  # back out only past the hysteresis


def test_toward_the_carina_is_never_late_and_zone_iii_needs_the_carina_to_leave() -> None:
    zones = ZoneClassifier(ZoneParams(hysteresis_m=0.002))
    assert zones.update(0.03) is Zone.II
    assert zones.update(0.0099) is Zone.III  # at once
    assert zones.update(0.0115) is Zone.III  # within the hysteresis
    assert zones.update(0.03, carina_seen=False) is Zone.III  # a lone guess, e.g. in a bronchus
    assert zones.update(0.03, carina_seen=True) is Zone.II


def test_unknown_distance_is_unknown_and_keeps_the_state() -> None:
    zones = ZoneClassifier(ZoneParams())
    zones.update(0.005)
    assert zones.update(None) is Zone.UNKNOWN
    assert zones.update(0.0115) is Zone.III  # still III: the hysteresis survived the gap


@pytest.mark.parametrize(
    ("zone", "confidence", "cue"),
    [
        (Zone.I, 0.9, Cue.ADVANCE),
        (Zone.I, 0.49, Cue.NONE),  # low confidence never yields Advance
        (Zone.I, 0.0, Cue.NONE),
        (Zone.II, 0.9, Cue.MAINTAIN),
        (Zone.II, 0.1, Cue.MAINTAIN),
        (Zone.III, 0.9, Cue.WITHDRAW),
        (Zone.III, 0.1, Cue.WITHDRAW),
        (Zone.UNKNOWN, 1.0, Cue.NONE),
    ],
)
def test_cue_table(zone: Zone, confidence: float, cue: Cue) -> None:
    assert cue_for(zone, confidence, PerceptionParams()) is cue


def test_low_confidence_never_advances_for_any_zone_or_table() -> None:
    params = PerceptionParams(
        cue_table={
            Zone.I: Cue.ADVANCE,
            Zone.II: Cue.ADVANCE,
            Zone.III: Cue.WITHDRAW,
            Zone.UNKNOWN: Cue.NONE,
        }
    )
    for zone in Zone:
        for confidence in np.linspace(0.0, 1.0, 21):
            if cue_for(zone, float(confidence), params) is Cue.ADVANCE:
                assert confidence >= params.min_advance_confidence


def test_cue_table_cannot_advance_on_unknown() -> None:
    table = {
        Zone.I: Cue.ADVANCE,
        Zone.II: Cue.MAINTAIN,
        Zone.III: Cue.WITHDRAW,
        Zone.UNKNOWN: Cue.ADVANCE,
    }
    with pytest.raises(ValueError, match="unknown"):
        PerceptionParams(cue_table=table)


# --- lumen vector -----------------------------------------------------------------------------


def bump(cx: float, cy: float, size: int = SIZE) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    return (0.01 + 0.05 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 8.0**2))).astype(
        np.float32
    )


@pytest.mark.parametrize(
    ("offset", "sign"),
    [
        ((25.0, 0.0), (1, 0)),  # lumen right of centre: v_x > 0
        ((-25.0, 0.0), (-1, 0)),
        ((0.0, -25.0), (0, -1)),  # lumen above centre: v_y < 0 (y down)
        ((0.0, 25.0), (0, 1)),
        ((18.0, 18.0), (1, 1)),
    ],
)
def test_lumen_vector_sign_convention(offset: tuple[float, float], sign: tuple[int, int]) -> None:
    c = 0.5 * (SIZE - 1)
    lumen = lumen_centre(bump(c + offset[0], c + offset[1]), (SIZE, SIZE))
    vx, vy = lumen.misalignment_px
    assert lumen.centre_px == pytest.approx((c + offset[0], c + offset[1]), abs=2.0)
    for value, expected in zip((vx, vy), sign, strict=True):
        if expected == 0:
            assert abs(value) < 2.0
        else:
            assert math.copysign(1, value) == expected and abs(value) > 15.0


def test_lumen_is_in_frame_pixels_whatever_the_depth_map_size() -> None:
    c = 0.5 * (SIZE - 1)
    lumen = lumen_centre(bump(c + 20, c), (512, 512))
    assert lumen.misalignment_px[0] == pytest.approx(80.0, abs=8.0)  # 20 px of 128 → 80 of 512


def test_lumen_centre_ignores_a_single_noisy_pixel() -> None:
    c = 0.5 * (SIZE - 1)
    depth = bump(c + 20, c)
    depth[30, 30] = 10.0  # a hot pixel far deeper than anything
    lumen = lumen_centre(depth, (SIZE, SIZE))
    assert lumen.centre_px == pytest.approx((c + 20, c), abs=3.0)


def test_principal_point_offset_moves_c_cam() -> None:
    c = 0.5 * (SIZE - 1)
    lumen = lumen_centre(bump(c, c), (SIZE, SIZE), principal_offset_px=(5.0, -3.0))
    assert lumen.misalignment_px == pytest.approx((-5.0, 3.0), abs=1.5)


# --- carina ------------------------------------------------------------------------------------


@pytest.mark.parametrize("distance_mm", [6.0, 12.0, 20.0, 35.0])
def test_carina_is_found_with_its_ridge_depth(distance_mm: float) -> None:
    found = find_carina(airway_depth(distance_mm / 1000, 0.009), CarinaParams())
    assert found.detected and found.confidence > 0.5
    assert found.ridge_depth * 1000 == pytest.approx(distance_mm, rel=0.15)
    assert len(found.openings_px) == 2


def test_a_plain_tube_has_no_carina() -> None:
    depth = airway_depth(0.5, 0.009)  # the carina far beyond the view: a lone dark lumen
    found = find_carina(depth, CarinaParams())
    assert not found.detected and found.confidence == 0.0


def test_ring_depth_is_the_wall_and_scales_with_the_map() -> None:
    depth = airway_depth(0.03, 0.009)
    ring = ring_depth(depth, ScaleParams())
    assert ring == pytest.approx(0.0080, rel=0.1)  # R / tan(48 deg) for R = 9 mm
    assert ring_depth(3.7 * depth, ScaleParams()) == pytest.approx(3.7 * ring, rel=1e-5)


# --- scale recovery ---------------------------------------------------------------------------


def advance(
    core: PerceptionCore,
    distances_m: np.ndarray,
    radius_m: float,
    carina_at_m: float,
    scales: np.ndarray,
) -> list[float | None]:
    """Feed frames along an advance: insertion ``carina_at - D``, relative depth at a
    different arbitrary scale every frame."""
    out = []
    for d, k in zip(distances_m, scales, strict=True):
        depth = DepthMap(k * airway_depth(float(d), radius_m), metric=False)
        out.append(core.assess(depth, (SIZE, SIZE), carina_at_m - float(d)).carina_distance_m)
    return out


def test_scale_changes_between_frames_do_not_change_the_distance() -> None:
    depth = airway_depth(0.025, 0.009)
    got = []
    for k in (1.0, 0.2, 7.5, 1e3):
        core = PerceptionCore(PerceptionParams())
        got.append(
            core.assess(DepthMap(k * depth, metric=False), (SIZE, SIZE), None).carina_distance_m
        )
    assert got[0] is not None
    assert got == pytest.approx([got[0]] * 4, rel=1e-4)


def test_odometry_recovers_the_scale_of_a_wide_trachea() -> None:
    """A trachea 22 mm wide (the prior assumes 18): the ring is deeper than the prior says,
    so frame-by-frame distances are too short by ~20 %; over a 4 cm advance the odometry fit
    recovers kappa and the distance comes right, while each frame's scale jumps at random."""
    rng = np.random.default_rng(3)
    distances = np.linspace(0.05, 0.012, 39)  # 1 mm steps
    scales = np.exp(rng.uniform(-2.0, 2.0, distances.size))
    radius = 0.011
    prior_only = PerceptionCore(PerceptionParams())
    first = prior_only.assess(
        DepthMap(airway_depth(0.02, radius), metric=False), (SIZE, SIZE), None
    )
    assert first.carina_distance_m is not None
    assert abs(first.carina_distance_m - 0.02) > 0.002  # the prior alone is off
    core = PerceptionCore(PerceptionParams())
    got = advance(core, distances, radius, carina_at_m=0.25, scales=scales)
    errors = [abs((g or 0.0) - d) for g, d in zip(got[-5:], distances[-5:], strict=True)]
    assert max(errors) < 0.001
    assert core.tracker.fit(0.25 - 0.015) is not None


def test_dead_reckoning_keeps_zone_iii_inside_a_bronchus() -> None:
    core = PerceptionCore(PerceptionParams())
    distances = np.linspace(0.05, 0.008, 22)
    advance(core, distances, 0.009, carina_at_m=0.25, scales=np.ones(distances.size))
    # past the carina: the view is a plain tube again, the insertion says 5 mm beyond it
    tube = DepthMap(airway_depth(0.5, 0.007), metric=False)
    result = core.assess(tube, (SIZE, SIZE), 0.255)
    assert result.zone is Zone.III and result.cue is Cue.WITHDRAW
    assert result.carina_distance_m == 0.0


def test_a_fork_nearer_the_incisors_than_any_carina_is_not_the_carina() -> None:
    """At 10 cm of insertion the laryngopharynx (larynx and oesophagus side by side) looks
    like a carina 3 cm ahead; no adult carina is 13 cm past the incisors."""
    fork = DepthMap(airway_depth(0.03, 0.009), metric=True)
    near = PerceptionCore(PerceptionParams(), metric=True).assess(fork, (SIZE, SIZE), 0.10)
    assert not near.carina_detected and near.carina_distance_m is None
    assert near.zone is not Zone.II
    deep = PerceptionCore(PerceptionParams(), metric=True).assess(fork, (SIZE, SIZE), 0.21)
    assert deep.carina_detected and deep.carina_distance_m == pytest.approx(0.03, abs=0.002)


def capped_tube_as_read(cap_m: float, radius_m: float = 0.008) -> np.ndarray:
    """A tube capped ``cap_m`` ahead as ``tiny`` read it in the oesophagus: the near-lit cap
    a little nearer than it is, the rim around it a little deeper - a ring, split by two
    darker gaps into two "openings" 6 mm deeper than the "ridge" at the cap's centre."""
    f = 0.5 * SIZE / math.tan(math.radians(0.5 * FOVY_DEG))
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    c = 0.5 * (SIZE - 1)
    dx, dy = (x - c) / f, (y - c) / f
    wall = radius_m / np.maximum(np.hypot(dx, dy), 1e-9)
    r = np.hypot(dx, dy) * cap_m / radius_m  # where the ray meets the cap, of the radius
    arcs = (r > 0.55) & (r < 0.95) & (np.abs(dx) > 0.4 * np.abs(dy))  # gaps above and below
    cap = np.where(arcs, cap_m + 0.004, cap_m - 0.002)
    return np.where(wall < cap_m, wall, cap).astype(np.float32)


def test_a_capped_tube_end_read_as_a_ring_is_no_carina() -> None:
    """The oesophagus' capped end as ``tiny`` read it passes the two-openings test (it was a
    carina 6 mm away, Zone III, in a trial) but its openings are no bronchi: too shallow."""
    depth = capped_tube_as_read(0.008)
    raw = find_carina(depth, CarinaParams())
    assert raw.detected and raw.confidence > 0.5  # the detector alone is fooled
    assert (raw.opening_depth - raw.ridge_depth) * 1000 == pytest.approx(6.0, abs=1.0)
    ring = DepthMap(depth, metric=True)
    got = PerceptionCore(PerceptionParams(), metric=True).assess(ring, (SIZE, SIZE), None)
    assert not got.carina_detected and got.carina_distance_m is None
    assert got.zone is not Zone.III and got.cue is not Cue.ADVANCE
    off = PerceptionParams(carina=CarinaParams(min_opening_depth_m=0.0))
    fooled = PerceptionCore(off, metric=True).assess(ring, (SIZE, SIZE), None)
    assert fooled.carina_detected and fooled.zone is Zone.III  # what the rule prevents


@pytest.mark.parametrize("cap_mm", [6.0, 12.0, 30.0])
def test_a_true_capped_tube_end_is_one_surface_not_a_carina(cap_mm: float) -> None:
    radius = 0.008
    f = 0.5 * SIZE / math.tan(math.radians(0.5 * FOVY_DEG))
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    tan_phi = np.hypot(x - 0.5 * (SIZE - 1), y - 0.5 * (SIZE - 1)) / f
    depth = np.minimum(radius / np.maximum(tan_phi, 1e-9), cap_mm / 1000).astype(np.float32)
    assert not find_carina(depth, CarinaParams()).detected
    got = PerceptionCore(PerceptionParams(), metric=True).assess(
        DepthMap(depth, metric=True), (SIZE, SIZE), 0.21
    )
    assert not got.carina_detected and got.carina_distance_m is None


@pytest.mark.parametrize("distance_mm", [5.0, 8.0, 15.0])
def test_a_near_carina_keeps_its_deep_openings(distance_mm: float) -> None:
    depth = airway_depth(distance_mm / 1000, 0.009)  # openings 3 cm deep beyond the ridge
    core = PerceptionCore(PerceptionParams(), metric=True)
    got = core.assess(DepthMap(depth, metric=True), (SIZE, SIZE), None)
    assert got.carina_detected and got.carina_distance_m is not None
    assert got.carina_distance_m * 1000 == pytest.approx(distance_mm, rel=0.15)


def test_shallow_openings_only_near_the_ridge() -> None:
    p = CarinaParams()
    near, far = 0.5 * p.opening_check_below_m, 1.5 * p.opening_check_below_m
    assert shallow_openings(near, 0.5 * p.min_opening_depth_m, p)
    assert not shallow_openings(near, 1.5 * p.min_opening_depth_m, p)
    assert not shallow_openings(far, 0.5 * p.min_opening_depth_m, p)  # far: the rule is off


def test_metric_backend_distance_is_the_ridge_depth() -> None:
    core = PerceptionCore(PerceptionParams(), metric=True)
    result = core.assess(DepthMap(airway_depth(0.03, 0.009), metric=True), (SIZE, SIZE), None)
    assert result.carina_distance_m == pytest.approx(0.03, abs=0.002)
    assert result.zone is Zone.II and result.cue is Cue.MAINTAIN


# --- bad frames -------------------------------------------------------------------------------


def bad_frames() -> list[tuple[str, ImageFrame]]:
    good = airway_picture()
    small = cv2.resize(good, (64, 64))
    return [
        ("corrupt", frame(b"\xff\xd8\xff\xe0 this is not a JPEG at all")),
        ("truncated", frame(jpeg(good)[:300])),
        ("wrong size", frame(jpeg(small), width=SIZE, height=SIZE)),
        ("tiny", frame(jpeg(cv2.resize(good, (16, 16))), width=16, height=16)),
        ("black", frame(jpeg(np.zeros((SIZE, SIZE, 3), np.uint8)))),
        ("saturated", frame(jpeg(np.full((SIZE, SIZE, 3), 255, np.uint8)))),
        ("flat", frame(jpeg(np.full((SIZE, SIZE, 3), 128, np.uint8)))),
    ]


@pytest.mark.parametrize(("name", "bad"), bad_frames(), ids=[n for n, _ in bad_frames()])
def test_bad_frames_give_no_confidence_and_never_advance(name: str, bad: ImageFrame) -> None:
    params = PerceptionParams()
    verdict = check_frame(bad, params.frame)
    assert verdict.rgb is None and verdict.problem
    core = PerceptionCore(params)
    result = core.bad_frame(verdict.problem)
    assert result.confidence == 0.0
    assert result.cue is not Cue.ADVANCE and result.cue is Cue.NONE
    assert result.zone is Zone.UNKNOWN and result.carina_distance_m is None


def test_a_good_frame_passes_the_checks() -> None:
    verdict = check_frame(frame(jpeg(airway_picture())), FrameCheck())
    assert verdict.problem is None and verdict.rgb is not None
    assert verdict.rgb.shape == (SIZE, SIZE, 3)


def test_glare_is_measured_and_no_carina_is_read_through_it() -> None:
    """A fold against the tip lit white: the frame is usable, but its glare fraction says
    that the depth map's "openings" there are no carina."""
    checks = FrameCheck()
    clean = check_frame(frame(jpeg(airway_picture())), checks)
    assert clean.glare_fraction == 0.0
    picture = airway_picture()
    picture[:, : SIZE // 3] = (236, 232, 230)  # a third of the view white, not saturated
    glared = check_frame(frame(jpeg(picture)), checks)
    assert glared.problem is None and glared.rgb is not None
    assert glared.glare_fraction > checks.glare_above
    carina = DepthMap(airway_depth(0.025, 0.009), metric=False)
    seen = PerceptionCore(PerceptionParams()).assess(carina, (SIZE, SIZE), 0.2, 0.0)
    assert seen.carina_detected
    blind = PerceptionCore(PerceptionParams()).assess(
        carina, (SIZE, SIZE), 0.2, glared.glare_fraction
    )
    assert not blind.carina_detected and blind.carina_distance_m is None
    assert blind.zone is not Zone.III and blind.confidence < 0.5


def test_a_wall_filling_the_view_is_unknown_not_advance() -> None:
    """No carina and no deep lumen (the tip against the wall): no distance, no Advance."""
    core = PerceptionCore(PerceptionParams())
    flat = DepthMap(np.full((SIZE, SIZE), 0.004, np.float32) + bump(64, 64) * 0.01, metric=False)
    result = core.assess(flat, (SIZE, SIZE), None)
    assert result.cue is not Cue.ADVANCE


def test_short_of_any_carina_by_the_odometry_is_zone_i_without_advance() -> None:
    """The pharynx: no carina, the far end near (the bend, a wall), 9 cm of insertion - no
    adult carina is within 5 cm, so Zone I, but anatomy does not say the way is open: no
    Advance. At 20 cm the same view is unknown (the carina may be near)."""
    params = PerceptionParams()
    flat = DepthMap(np.full((SIZE, SIZE), 0.004, np.float32) + bump(64, 64) * 0.01, metric=False)
    high = PerceptionCore(params).assess(flat, (SIZE, SIZE), 0.09)
    assert high.zone is Zone.I and high.carina_distance_m is None
    assert high.confidence == pytest.approx(params.anatomy_confidence)
    assert high.cue is Cue.NONE
    low = PerceptionCore(params).assess(flat, (SIZE, SIZE), 0.20)
    assert low.zone is Zone.UNKNOWN and low.cue is Cue.NONE
    # the bound keeps the hysteresis' margin: just short of it is not enough (a view with no
    # lumen has its own, farther bound: below)
    edge = params.carina.no_lumen_incisors_to_carina_m - params.zones.zone2_below_m - 0.001
    assert PerceptionCore(params).assess(flat, (SIZE, SIZE), edge).zone is Zone.UNKNOWN


def test_no_lumen_short_of_the_farther_bound_is_zone_i_with_the_cue_unknown_gets() -> None:
    """No lumen in view (the inlet's folds, a wall) at 14 cm of insertion: the 18 cm bound
    does not reach (4 cm is inside the window), the no-lumen bound (20 cm: 6 cm) does - Zone
    I at the anatomy's confidence, cue none: what unknown shows, so the operator and the
    supervisor (both below ``min_advance_confidence``) see the same. A far end inside the
    window at the same insertion keeps Zone II (Maintain): the loop's path through the inlet
    turns on that cue (docs/perception.md)."""
    params = PerceptionParams()
    flat = DepthMap(np.full((SIZE, SIZE), 0.004, np.float32) + bump(64, 64) * 0.01, metric=False)
    result = PerceptionCore(params).assess(flat, (SIZE, SIZE), 0.14)
    assert result.zone is Zone.I and result.cue is Cue.NONE
    assert result.confidence == pytest.approx(params.anatomy_confidence)
    assert result.confidence < params.min_advance_confidence
    assert result.carina_distance_m is None
    unbounded = PerceptionParams(
        carina=CarinaParams(no_lumen_incisors_to_carina_m=params.carina.min_incisors_to_carina_m)
    )
    before = PerceptionCore(unbounded).assess(flat, (SIZE, SIZE), 0.14)
    assert before.zone is Zone.UNKNOWN and before.cue is result.cue
    window = PerceptionCore(params, metric=True).assess(far_end_map(0.04), (SIZE, SIZE), 0.14)
    assert window.zone is Zone.II and window.cue is Cue.MAINTAIN


def test_a_laryngopharyngeal_fork_is_zone_i_not_a_carina() -> None:
    """The larynx and the oesophagus entrance side by side at 10 cm of insertion: not the
    carina, and Zone I (what the evaluation's supraglottic frames are scored as)."""
    fork = DepthMap(airway_depth(0.03, 0.009), metric=False)
    result = PerceptionCore(PerceptionParams()).assess(fork, (SIZE, SIZE), 0.10)
    assert not result.carina_detected and result.zone is Zone.I


def far_end_map(far_m: float, radius_m: float = 0.009) -> DepthMap:
    """A plain tube (no carina) whose far end reads ``far_m``: relative depth."""
    return DepthMap(np.minimum(airway_depth(0.5, radius_m), far_m), metric=True)


@pytest.mark.parametrize(
    ("far_mm", "ratio", "zone"),
    [
        (70.0, 1.0, Zone.I),
        (45.0, 1.0, Zone.II),  # the far end inside the window: Zone II, never III
        (52.0, 1.0, Zone.I),
        (52.0, 1.10, Zone.II),  # the calibrated ratio: the far end overshoots the carina
        (12.0, 1.0, Zone.UNKNOWN),  # no lumen: a wall, a bend
    ],
)
def test_the_far_end_stands_in_for_the_carina_until_it_is_resolved(
    far_mm: float, ratio: float, zone: Zone
) -> None:
    params = PerceptionParams(far_end_ratio={"test": ratio})
    core = PerceptionCore(params, metric=True, backend="test")
    result = core.assess(far_end_map(far_mm / 1000), (SIZE, SIZE), 0.22)
    assert not result.carina_detected and result.carina_distance_m is None
    assert result.zone is zone
    assert result.cue is not Cue.ADVANCE or result.confidence >= params.min_advance_confidence
    if zone is Zone.II:
        assert result.confidence == pytest.approx(params.far_end_confidence)
        assert result.cue is Cue.MAINTAIN


def test_far_end_zone_ii_keeps_the_hysteresis_and_unnamed_backends_get_ratio_one() -> None:
    params = PerceptionParams(far_end_ratio={"test": 1.10})
    core = PerceptionCore(params, metric=True, backend="other")
    assert core.far_end_ratio == 1.0
    core = PerceptionCore(params, metric=True, backend="test")
    seen = [core.assess(far_end_map(f), (SIZE, SIZE), 0.22).zone for f in (0.06, 0.054, 0.056)]
    # 54 mm / 1.1 < 5 cm: Zone II; 56 / 1.1 = 50.9 mm is within the 2 mm hysteresis: stays II
    assert seen == [Zone.I, Zone.II, Zone.II]


def test_a_zone_ii_kept_by_the_hysteresis_is_not_the_far_ends_confident_zone_i() -> None:
    """The far end just beyond the window says Zone I at ``far_lumen_confidence`` (enough to
    advance); the hysteresis keeps the label Zone II - and that Zone II must not carry the
    Zone I claim's confidence to the supervisor (a trial's target was taken on one)."""
    params = PerceptionParams(far_end_ratio={"test": 1.10})
    core = PerceptionCore(params, metric=True, backend="test")
    core.assess(far_end_map(0.054), (SIZE, SIZE), 0.22)  # Zone II, the far end inside
    kept = core.assess(far_end_map(0.056), (SIZE, SIZE), 0.22)
    assert kept.zone is Zone.II and kept.cue is Cue.MAINTAIN
    assert params.far_lumen_confidence >= params.min_advance_confidence
    assert kept.confidence == pytest.approx(params.far_end_confidence)
    assert kept.confidence < params.min_advance_confidence


def test_one_frame_is_not_a_carina_to_act_on_nor_to_hold() -> None:
    """A "carina" in one frame (a fork at the laryngeal inlet read as one) gives its Zone II
    below the supervisor's confidence and no fix: the next frame without it is not held at
    it. Seen ``corroborate_frames`` frames running, the same carina is acted on."""
    params = PerceptionParams()
    plain = DepthMap(airway_depth(0.5, 0.009), metric=False)  # a tube, far end deep
    carina = DepthMap(airway_depth(0.025, 0.009), metric=False)
    core = PerceptionCore(params)
    first = core.assess(carina, (SIZE, SIZE), 0.20)
    assert first.carina_detected and first.zone is Zone.II
    assert first.carina_distance_m is not None
    assert first.confidence <= params.uncorroborated_confidence < params.min_advance_confidence
    after = core.assess(plain, (SIZE, SIZE), 0.20)  # the axis still: a fix would be held
    assert after.carina_distance_m is None and after.zone is Zone.I  # the far end's, not held
    core = PerceptionCore(params)
    runs = [core.assess(carina, (SIZE, SIZE), 0.20) for _ in range(params.corroborate_frames)]
    assert all(r.confidence < params.min_advance_confidence for r in runs[:-1])
    assert runs[-1].zone is Zone.II and runs[-1].confidence >= params.min_advance_confidence
    held = core.assess(plain, (SIZE, SIZE), 0.20)  # now the corroborated fix is held
    assert held.carina_distance_m == pytest.approx(runs[-1].carina_distance_m)
    assert held.confidence >= params.min_advance_confidence


# --- the per-backend calibration of the carina reading ---------------------------------------


def test_calibration_interpolates_and_is_proportional_beyond_its_knots() -> None:
    knots = ((1.0, 1.2), (2.0, 2.0), (4.0, 3.6))
    assert calibrate(1.5, knots) == pytest.approx(1.6)
    assert calibrate(0.5, knots) == pytest.approx(0.6)  # through 0 below the first knot
    assert calibrate(8.0, knots) == pytest.approx(7.2)  # and above the last
    assert calibrate(0.0, knots) == 0.0
    grid = np.linspace(0.01, 10.0, 400)
    assert np.all(np.diff([calibrate(float(u), knots) for u in grid]) > 0)  # order is kept
    assert calibrate(2.7, ()) == 2.7  # no knots: the identity


@pytest.mark.parametrize(
    "knots",
    [((1.0, 1.0), (1.0, 2.0)), ((1.0, 2.0), (2.0, 1.5)), ((0.0, 0.1), (1.0, 1.0)), ()],
)
def test_calibration_knots_must_increase_and_be_positive(
    knots: tuple[tuple[float, float], ...],
) -> None:
    with pytest.raises(ValueError, match="distance_calibration"):
        PerceptionParams(distance_calibration={"tiny": knots})


def test_the_shipped_tiny_calibration_is_valid_and_only_for_tiny() -> None:
    params = PerceptionParams()
    assert params.distance_calibration["tiny"] == TINY_DISTANCE_CALIBRATION
    assert PerceptionCore(params, backend="tiny").calibration == TINY_DISTANCE_CALIBRATION
    assert PerceptionCore(params, backend="depth-anything-small").calibration == ()
    assert PerceptionCore(params, metric=True, backend="tiny").calibration == ()  # never metric


def test_calibration_scales_the_carina_reading_but_not_the_far_end() -> None:
    """A calibration that doubles ``u`` doubles a seen carina's distance; a frame without a
    carina (the far end stands in) is assessed exactly as without it."""
    double = ((1.0, 2.0), (2.0, 4.0))
    plain = PerceptionParams(distance_calibration={})
    doubled = PerceptionParams(distance_calibration={"test": double})
    carina = DepthMap(airway_depth(0.015, 0.009), metric=False)
    one = PerceptionCore(plain, backend="test").assess(carina, (SIZE, SIZE), None)
    two = PerceptionCore(doubled, backend="test").assess(carina, (SIZE, SIZE), None)
    assert one.carina_detected and two.carina_detected
    assert one.carina_distance_m is not None and two.carina_distance_m is not None
    assert two.carina_distance_m == pytest.approx(2.0 * one.carina_distance_m, rel=1e-6)
    tube = DepthMap(airway_depth(0.5, 0.009), metric=False)
    for insertion in (None, 0.22):
        a = PerceptionCore(plain, backend="test").assess(tube, (SIZE, SIZE), insertion)
        b = PerceptionCore(doubled, backend="test").assess(tube, (SIZE, SIZE), insertion)
        assert not a.carina_detected
        assert (a.zone, a.cue, a.confidence, a.frame_distance_m) == (
            b.zone,
            b.cue,
            b.confidence,
            b.frame_distance_m,
        )


def test_a_backend_runs_with_its_own_zone_iii_margin() -> None:
    params = PerceptionParams(zone3_margin_by_backend={"test": 0.001})
    assert PerceptionParams().zone3_margin_by_backend == {"tiny": pytest.approx(0.0008)}
    assert PerceptionCore(params, metric=True, backend="test").zone_params.zone3_margin_m == 0.001
    other = PerceptionCore(params, metric=True, backend="other")
    assert other.zone_params.zone3_margin_m == params.zones.zone3_margin_m == 0.0
    near = DepthMap(airway_depth(0.0105, 0.009), metric=True)  # 10.5 mm: Zone II by the book
    early = PerceptionCore(params, metric=True, backend="test").assess(near, (SIZE, SIZE), None)
    book = PerceptionCore(params, metric=True, backend="other").assess(near, (SIZE, SIZE), None)
    assert early.zone is Zone.III and early.cue is Cue.WITHDRAW
    assert book.zone is Zone.II


def test_a_zone_iii_margin_that_reaches_zone_ii_is_refused() -> None:
    with pytest.raises(ValueError, match="zone3_margin_by_backend"):
        PerceptionParams(
            zones=ZoneParams(zone2_below_m=0.015), zone3_margin_by_backend={"tiny": 0.006}
        )
    with pytest.raises(ValueError, match="zone3_margin_by_backend"):
        PerceptionParams(zone3_margin_by_backend={"tiny": -0.001})


def test_frames_held_at_one_insertion_do_not_pile_up_in_the_fit() -> None:
    """The FOB held 25 mm above the carina while the view changes (the ET tube railroaded
    into it) and reads 19 mm in frame after frame: one sample per insertion bin, the newest,
    keeps the approach's fix (the nearest sample weighs most on the extrapolation to the
    carina, so it still moves some); without the bins 300 held frames outweigh the approach
    and the dead reckoning runs past even the held reading."""
    got = {}
    for spacing_m in (0.0005, 0.0):
        params = PerceptionParams(scale=ScaleParams(sample_spacing_m=spacing_m))
        core = PerceptionCore(params)
        distances = np.linspace(0.05, 0.025, 26)  # 1 mm steps
        advance(core, distances, 0.009, carina_at_m=0.25, scales=np.ones(distances.size))
        approach = len(core.tracker.samples)
        held = DepthMap(airway_depth(0.019, 0.009), metric=False)
        for _ in range(300):
            got[spacing_m] = core.assess(held, (SIZE, SIZE), 0.225).carina_distance_m
        assert len(core.tracker.samples) == (approach if spacing_m else approach + 300)
    binned, piled = got[0.0005], got[0.0]
    assert binned is not None and piled is not None
    assert abs(binned - 0.025) < 0.005
    assert abs(piled - 0.025) > 0.010
