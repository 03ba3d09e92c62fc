"""``bris mpc track``'s bookkeeping (no simulator): reference scaling, what a motionless tip
scores, the lumen-limited amplitude, the baseline's best rate and the MPC's wins."""

from __future__ import annotations

import numpy as np
import pytest

from bris.services.mpc.problem import Lumen
from bris.services.mpc.track import (
    DT_S,
    Plane,
    RunResult,
    free_turn_rad,
    lumen_amplitude_m,
    main,
    mean_sd,
    offset_at,
    pattern_shift,
    reference_at,
    still_rmse_mm,
    summarise,
)


@pytest.mark.parametrize("kind", ["step", "circle", "figure8"])
def test_references_scale_with_the_amplitude(kind: str) -> None:
    for t in (0.0, 0.3, 0.7, 1.9, 3.1):
        p3, v3 = reference_at(kind, t, 0.003)
        p8, v8 = reference_at(kind, t, 0.008)
        np.testing.assert_allclose(p8, p3 * 8 / 3, atol=1e-15)
        np.testing.assert_allclose(v8, v3 * 8 / 3, atol=1e-15)
    # the rate is the derivative of the position
    t, h = 1.3, 1e-6
    p_plus, _ = reference_at(kind, t + h, 0.008)
    p_minus, _ = reference_at(kind, t - h, 0.008)
    np.testing.assert_allclose((p_plus - p_minus) / (2 * h), reference_at(kind, t, 0.008)[1])
    with pytest.raises(ValueError, match="unknown trajectory"):
        reference_at("spiral", 0.0)


def test_a_motionless_tip_scores_the_reference_offsets() -> None:
    # the step: off 0 for 0.5 s, then at (a, 2a/3) for 3.5 s of 4
    a = 0.006
    expected = np.sqrt(3.5 / 4.0) * np.hypot(a, 2 * a / 3) * 1e3
    assert still_rmse_mm("step", a, 4.0) == pytest.approx(expected, rel=DT_S)
    # a circle through the start of radius a: mean |offset|² = 2a² over a turn
    assert still_rmse_mm("circle", a, 4.0) == pytest.approx(np.sqrt(2) * a * 1e3, rel=1e-3)


def _straight_lumen(radius_m: float) -> Lumen:
    z = np.linspace(-0.1, 0.1, 201)
    centre = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    return Lumen.from_centreline(centre, np.full(len(z), radius_m))


def test_the_trachea_amplitude_is_what_the_lumen_allows() -> None:
    lumen = _straight_lumen(0.008)
    # the tip 5 mm off the axis, e1 toward the axis, e2 across; the plane ⟂ the axis
    plane = Plane(np.array([0.005, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), np.array([0, 1.0, 0]))
    kw = {"margin_m": 0.002, "duration_s": 4.0}
    roomy = lumen_amplitude_m(plane, lumen, "step", asked_m=0.004, **kw)
    assert roomy == pytest.approx(0.004)
    circle = lumen_amplitude_m(plane, lumen, "circle", asked_m=0.006, **kw)
    assert 0.001 <= circle < 0.006
    # every point of the shrunk circle keeps the margin (or is no nearer the wall than the start)
    for t in np.arange(0.0, 4.0, DT_S):
        p = plane.point(reference_at("circle", t, circle)[0])
        assert np.hypot(p[0], p[1]) <= max(0.006, 0.005) + 1e-9
    # never nearer the wall than the start: from 5 mm off the axis of a 5.1 mm lumen, a circle
    # toward the axis of radius up to 5 mm stays within 5 mm of it
    tight = lumen_amplitude_m(plane, _straight_lumen(0.0051), "circle", asked_m=0.006, **kw)
    assert 0.0045 < tight <= 0.005
    # a lumen with no room at all: the tip on the axis, 0.5 mm to spare
    centred = Plane(np.zeros(3), plane.e1, plane.e2)
    assert lumen_amplitude_m(centred, _straight_lumen(0.0025), "step", asked_m=0.006, **kw) == 0.0


def _r(lateral: float) -> RunResult:
    return RunResult(rmse_mm=lateral + 1, lateral_rmse_mm=lateral, max_contact_n=0.0)


def test_the_baseline_is_reported_at_its_best_rate_and_wins_are_counted() -> None:
    mpc = [_r(2.0), _r(3.0), _r(5.0)]
    baseline = {0.1: [_r(4.0), _r(4.0), _r(4.0)], 0.2: [_r(3.5), _r(2.5), _r(4.5)]}
    row = summarise(mpc, baseline)
    assert row["baseline"]["rate_nm_s"] == 0.2  # type: ignore[index]
    assert row["baseline"]["lateral_rmse_mm"] == mean_sd([3.5, 2.5, 4.5])  # type: ignore[index]
    assert row["mpc_wins"] == "1/3"
    assert mean_sd([1.0, 2.0, 3.0]) == {"mean": 2.0, "sd": 1.0}
    assert mean_sd([4.0]) == {"mean": 4.0, "sd": 0.0}


def test_seed_zero_keeps_the_pattern_and_others_turn_it() -> None:
    assert free_turn_rad(0) == 0.0
    assert free_turn_rad(1) != free_turn_rad(2)
    assert free_turn_rad(1) == free_turn_rad(1)


def test_bad_arguments_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    args = {"as_json": True, "artifact": None, "trajectories": None, "scenes": None}
    assert main(**args, duration_s=0.0, seeds=None, out=None) == 2
    assert main(**args, duration_s=1.0, seeds=None, out=None, baseline_rates=[-1.0]) == 2
    assert "must be > 0" in capsys.readouterr().err
    bad = '{"weights": {"position_m": -1}}'
    assert main(**args, duration_s=1.0, seeds=None, out=None, mpc_config=bad) == 2
    assert main(**args, duration_s=1.0, seeds=None, out=None, mpc_config="{oops") == 2
    assert capsys.readouterr().err.count("--mpc-config") == 2


def test_the_trachea_figure_eight_is_moved_toward_the_axis() -> None:
    assert pattern_shift("trachea", "figure8") == 0.5
    assert pattern_shift("free", "figure8") == pattern_shift("trachea", "circle") == 0.0
    a = 0.004
    offset, rate = offset_at("figure8", 0.0, a, 0.5)
    np.testing.assert_allclose(offset, [0.5 * a, 0.0])  # its first point, a/2 off the tip
    np.testing.assert_allclose(rate, reference_at("figure8", 0.0, a)[1])
    assert still_rmse_mm("figure8", a, 4.0, 0.5) > still_rmse_mm("figure8", a, 4.0)
