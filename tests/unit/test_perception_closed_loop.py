"""Perception in the closed loop: a wall pressed against an off-axis tip looks like a near
carina in one frame; the odometry tells them apart (a fixed carina comes nearer as the axis
advances, the wall does not), a lone near detection anchors no dead reckoning, and Zone III
entered on no confirmed fix is released once the carina is gone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bris.schemas.messages import Cue, Zone
from bris.services.perception.backends import DepthMap
from bris.services.perception.core import (
    CarinaTracker,
    PerceptionCore,
    PerceptionParams,
    ScaleParams,
    ZoneClassifier,
    ZoneParams,
)

SIZE = 128
FOVY_DEG = 100.0
KAPPA_M = 0.008
CARINA_AT_M = 0.25


def airway_depth(distance_m: float, radius_m: float = 0.009) -> np.ndarray:
    """A tube of ``radius_m`` with a carina (two openings, left and right) ``distance_m``
    ahead, seen from its axis (as in test_perception_core)."""
    f = 0.5 * SIZE / math.tan(math.radians(0.5 * FOVY_DEG))
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    c = 0.5 * (SIZE - 1)
    dx, dy = (x - c) / f, (y - c) / f
    wall = radius_m / np.maximum(np.hypot(dx, dy), 1e-9)
    opening = np.hypot(np.abs(dx * distance_m) - 0.55 * radius_m, dy * distance_m) < 0.35 * radius_m
    beyond = np.where(opening, distance_m + 0.03, distance_m)
    return np.where(wall < distance_m, wall, beyond).astype(np.float32)


def tracker() -> CarinaTracker:
    return CarinaTracker(ScaleParams(), prior_kappa=KAPPA_M, prior_sd=0.15)


def test_a_carina_that_comes_nearer_with_the_advance_confirms_the_fit() -> None:
    t = tracker()
    for s in np.arange(0.20, 0.225, 0.001):
        assert t.add(float(s), (CARINA_AT_M - float(s)) / KAPPA_M, 1.0)
    s_now = 0.224
    assert t.approach_ratio(s_now) == pytest.approx(1.0, abs=0.01)
    assert t.confirmed(s_now)
    fit = t.fit(s_now)
    assert fit is not None and fit[1] == pytest.approx(CARINA_AT_M, abs=1e-4)


def test_a_wall_that_stays_put_while_the_axis_moves_is_no_carina() -> None:
    """The same "4 mm ahead" while the axis withdraws 12 mm (t2 recording, 57-63 s)."""
    t = tracker()
    accepted = [t.add(float(s), 0.004 / KAPPA_M, 1.0) for s in np.arange(0.239, 0.227, -0.0005)]
    assert accepted[0]  # no travel yet: no evidence against it
    assert not accepted[-1]  # the travel shows it does not move like a fixed carina
    assert t.approach_ratio(0.227) == pytest.approx(0.0, abs=0.05)
    assert t.inconsistent(0.227)
    assert not t.confirmed(0.227)


def test_a_confirmed_fit_rejects_an_outlier_and_keeps_its_carina() -> None:
    t = tracker()
    for s in np.arange(0.20, 0.22, 0.001):
        t.add(float(s), (CARINA_AT_M - float(s)) / KAPPA_M, 1.0)
    before = t.fit(0.22)
    params = ScaleParams()
    wrong = (0.02 - params.outlier_m) / KAPPA_M  # 20 - outlier mm nearer than the carina
    assert not t.add(0.22, wrong, 1.0)
    assert t.fit(0.22) == before


def test_a_lone_stale_sample_gives_way_to_new_evidence() -> None:
    """t2, 45.1 s: one frame put a "carina" at 182 mm; 11 s later, at 239 mm of insertion,
    the old sample must not make a two-sample fit look like 60 mm of travel."""
    t = tracker()
    t.add(0.1774, 0.0049 / KAPPA_M, 1.0)
    t.add(0.2393, 0.005 / KAPPA_M, 1.0)
    assert len(t.samples) == 1
    assert t.travel_m(0.2393) == 0.0
    assert not t.confirmed(0.2393)


def test_stale_samples_do_not_count_as_travel() -> None:
    t = tracker()
    window = ScaleParams().lock_window_m
    t.samples += [(0.15, 0.06 / KAPPA_M, 1.0), (0.15 + 2 * window, 0.01 / KAPPA_M, 1.0)]
    assert t.travel_m() == pytest.approx(2 * window)
    assert t.travel_m(0.15 + 2 * window) == 0.0


def test_a_first_near_detection_with_odometry_is_zone_ii_without_a_distance() -> None:
    near = DepthMap(airway_depth(0.005), metric=False)
    core = PerceptionCore(PerceptionParams())
    result = core.assess(near, (SIZE, SIZE), 0.239)
    assert result.carina_detected
    assert result.carina_distance_m is None
    assert result.zone is Zone.II and result.cue is Cue.MAINTAIN
    # without odometry nothing can be confirmed: the frame's own distance, Zone III
    alone = PerceptionCore(PerceptionParams()).assess(near, (SIZE, SIZE), None)
    assert alone.zone is Zone.III
    assert alone.carina_distance_m is not None
    assert alone.carina_distance_m < ZoneParams().zone3_below_m


def test_a_wall_against_the_tip_gives_no_target_and_no_dead_reckoning() -> None:
    """Frames that look like a carina 5 mm ahead while the axis withdraws 12 mm, then a
    plain tube: never a distance under 20 mm, never Zone III, nothing dead-reckoned."""
    core = PerceptionCore(PerceptionParams())
    wall = DepthMap(airway_depth(0.005), metric=False)
    results = [core.assess(wall, (SIZE, SIZE), float(s)) for s in np.arange(0.239, 0.227, -0.0005)]
    tube = DepthMap(airway_depth(0.5, 0.007), metric=False)
    results += [core.assess(tube, (SIZE, SIZE), 0.2177) for _ in range(5)]
    assert all(r.zone is not Zone.III for r in results)
    assert all(r.carina_distance_m is None for r in results)
    assert not results[-1].carina_detected


def test_an_approach_still_reaches_zone_iii_and_dead_reckons_into_a_bronchus() -> None:
    core = PerceptionCore(PerceptionParams())
    zones = []
    for d in np.linspace(0.05, 0.006, 23):
        r = core.assess(
            DepthMap(airway_depth(float(d)), metric=False), (SIZE, SIZE), CARINA_AT_M - d
        )
        zones.append(r.zone)
    assert zones[-1] is Zone.III
    assert core.tracker.confirmed(CARINA_AT_M - 0.006)
    tube = DepthMap(airway_depth(0.5, 0.007), metric=False)
    inside = core.assess(tube, (SIZE, SIZE), CARINA_AT_M + 0.005)
    assert inside.zone is Zone.III and inside.carina_distance_m == 0.0


def test_zone_iii_is_released_only_when_asked() -> None:
    zones = ZoneClassifier(ZoneParams())
    assert zones.update(0.005) is Zone.III
    assert zones.update(0.08, carina_seen=False) is Zone.III  # the latch (a bronchus)
    assert zones.update(0.08, carina_seen=False, release_iii=True) is Zone.I


def test_zone_iii_on_a_lone_detection_is_released_when_it_is_gone() -> None:
    """t2, 45.1 s: one frame's "carina" at 5 mm latched Zone III (Withdraw) for 11 s while
    the lumen's far end read 60-90 mm. Without odometry (nothing confirmable) the lone
    frame gives Zone III; the next frames without it fall back to the far end."""
    core = PerceptionCore(PerceptionParams())
    first = core.assess(DepthMap(airway_depth(0.005), metric=False), (SIZE, SIZE), None)
    assert first.zone is Zone.III
    far = DepthMap(airway_depth(0.5, 0.009), metric=False)
    after = core.assess(far, (SIZE, SIZE), None)
    assert after.zone is not Zone.III


def test_a_still_axis_keeps_the_surest_fix_when_the_view_loses_the_carina() -> None:
    """Railroading: the FOB held still while the ET tube turns its view away from the
    carina. The last sure distance stands, dead-reckoned, until the axis moves."""
    core = PerceptionCore(PerceptionParams(), metric=True)
    s_held = CARINA_AT_M - 0.022
    out = None
    for s in np.arange(CARINA_AT_M - 0.028, s_held + 1e-9, 0.001):  # 6 mm: no lock yet
        out = core.assess(
            DepthMap(airway_depth(CARINA_AT_M - float(s)), True), (SIZE, SIZE), float(s)
        )
    assert out is not None and out.carina_distance_m is not None
    assert out.confidence >= PerceptionParams().min_advance_confidence
    sure = out.carina_distance_m
    wall = np.full((SIZE, SIZE), 0.004, dtype=np.float32)  # no carina, no lumen: a wall
    for _ in range(50):
        held = core.assess(DepthMap(wall, True), (SIZE, SIZE), s_held + 0.0002)
    assert held.zone is Zone.II and held.cue is not Cue.ADVANCE
    assert held.carina_distance_m == pytest.approx(sure - 0.0002, abs=1e-9)
    assert held.confidence >= PerceptionParams().min_advance_confidence
    moved = core.assess(DepthMap(wall, True), (SIZE, SIZE), s_held + 0.003)
    assert moved.carina_distance_m is None  # the axis moved: the frame speaks for itself
