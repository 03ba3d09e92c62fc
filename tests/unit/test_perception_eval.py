"""The evaluation's figures from known per-frame results, and its command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bris.schemas.messages import Zone
from bris.services.perception.dataset import airway_for_seed
from bris.services.perception.evaluate import FrameResult, summarise
from bris.shared.cli import main


def result(
    truth_mm: float,
    estimate_mm: float | None,
    zone: Zone,
    called: Zone,
    variant: str = "standard",
) -> FrameResult:
    return FrameResult(
        variant=variant,
        truth_m=truth_mm / 1000,
        estimate_m=None if estimate_mm is None else estimate_mm / 1000,
        zone_truth=zone,
        zone_estimate=called,
        lumen_error_px=2.0,
        seconds=0.01,
    )


def test_summary_figures() -> None:
    results = [
        result(80.0, 82.0, Zone.I, Zone.I),
        result(30.0, 29.0, Zone.II, Zone.II, "constrained"),
        result(20.0, 44.0, Zone.II, Zone.II, "constrained"),  # 24 mm off: outside +-20 mm
        result(8.0, 9.0, Zone.III, Zone.II),  # a missed Zone III
        result(5.0, None, Zone.III, Zone.UNKNOWN),  # no estimate: coverage, not MAE
        result(-5.0, 0.0, Zone.III, Zone.III),  # in a bronchus: zone only
    ]
    s = summarise(results)
    assert s["mae_mm"] == pytest.approx((2 + 1 + 24 + 1) / 4)
    assert s["mae_mm_standard"] == pytest.approx(1.5)
    assert s["mae_mm_constrained"] == pytest.approx(12.5)
    assert s["within_20mm"] == pytest.approx(0.75)
    assert s["distance_coverage"] == pytest.approx(0.8)
    assert s["zone_accuracy"] == pytest.approx(4 / 6, abs=1e-4)
    assert s["zone3_missed"] == 1
    confusion = s["zone_confusion"]
    assert isinstance(confusion, dict)
    assert confusion["III"]["II"] == 1 and confusion["III"]["unknown"] == 1
    assert s["frames"] == 6 and s["lumen_error_px"] == pytest.approx(2.0)
    for key in ("sd_mm", "fps"):
        assert key in s


def test_spec_files_are_used_as_written(tmp_path: Path) -> None:
    path = tmp_path / "narrow.json"
    path.write_text(json.dumps({"name": "narrow", "trachea_diameter_m": 0.014}))
    for seed in (0, 1, 2):
        assert airway_for_seed(str(path), seed, 0.5).trachea_diameter_m == 0.014
    # built-ins get the seeded variation
    diameters = {airway_for_seed("standard", seed, 0.5).trachea_diameter_m for seed in (0, 1, 2)}
    assert len(diameters) == 3


def test_eval_command_names_a_bad_airway(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["perception", "eval", "--airway", "no-such-airway", "--backend", "oracle", "--json"]
    )
    assert code == 2
    captured = capsys.readouterr()
    assert "no-such-airway" in captured.err and captured.out == ""


def test_eval_command_rejects_bad_seeds(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["perception", "eval", "--airway", "standard", "--seeds", "a,b"])
    assert "seeds" in capsys.readouterr().err
