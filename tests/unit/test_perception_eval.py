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


def test_frames_at_a_zone_threshold_are_counted_apart() -> None:
    results = [
        result(10.0, 9.8, Zone.II, Zone.III),  # at the Zone III threshold: rounding decides
        result(50.0, None, Zone.I, Zone.II),  # at the Zone II threshold
        result(10.6, 10.9, Zone.II, Zone.II),  # 0.6 mm off it: an ordinary frame
        result(9.0, 10.2, Zone.III, Zone.II),  # a real miss
    ]
    s = summarise(results)
    assert s["boundary_frames"] == 2
    assert s["zone_accuracy"] == pytest.approx(1 / 4)
    assert s["zone_accuracy_off_boundary"] == pytest.approx(1 / 2)
    assert s["zone3_missed"] == 1  # boundary or not, every frame counts here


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


def test_supraglottic_frames_are_scored_as_zone_i_without_a_carina() -> None:
    from dataclasses import replace

    above = [
        replace(result(150.0, None, Zone.I, Zone.I), supraglottic=True),
        replace(result(145.0, None, Zone.I, Zone.UNKNOWN), supraglottic=True),
        replace(result(140.0, 30.0, Zone.I, Zone.II), supraglottic=True, carina_detected=True),
    ]
    s = summarise([*above, result(30.0, 31.0, Zone.II, Zone.II)])
    assert s["supraglottic_frames"] == 3
    assert s["supraglottic_zone_i"] == pytest.approx(1 / 3, abs=1e-4)
    assert s["false_carina"] == 1
    assert s["zone_accuracy"] == pytest.approx(0.5)
    assert summarise([result(30.0, 31.0, Zone.II, Zone.II)])["supraglottic_zone_i"] is None


def test_insertions_start_in_the_pharynx() -> None:
    from types import SimpleNamespace
    from typing import Any

    from bris.services.perception.dataset import (
        PHARYNX_HIGH_M,
        PHARYNX_LOW_M,
        insertion_stations,
    )

    geometry = SimpleNamespace(glottis_s_m=0.14, carina_s_m=0.26)
    world: Any = SimpleNamespace(geometry=geometry)
    stations = insertion_stations(world, 0.002, 0.14)
    main = [st.s_m for st in stations if st.path == "main"]
    above = [s for s in main if s < geometry.glottis_s_m - 0.006]
    assert min(main) == pytest.approx(geometry.glottis_s_m - PHARYNX_HIGH_M)
    assert max(above) == pytest.approx(geometry.glottis_s_m - PHARYNX_LOW_M)
    assert len(above) >= 5
    assert main == sorted(main)  # insertion order
    assert stations[-1].path == "right_bronchus"
    without = insertion_stations(world, 0.002, 0.14, pharynx=False)
    assert min(st.s_m for st in without if st.path == "main") == pytest.approx(
        geometry.glottis_s_m - 0.005
    )


def test_oesophagus_frames_count_apart_and_any_carina_or_zone_ii_iii_is_false() -> None:
    from dataclasses import replace

    from bris.services.perception.evaluate import false_carina

    def oes(called: Zone, estimate_mm: float | None = None, **kw: object) -> FrameResult:
        r = replace(result(60.0, estimate_mm, Zone.UNKNOWN, called), in_oesophagus=True)
        return replace(r, **kw)  # type: ignore[arg-type]

    frames = [
        oes(Zone.I, confidence=0.6),  # a lumen ahead: fine
        oes(Zone.UNKNOWN),
        oes(Zone.II, confidence=0.4),  # Zone II, not confident
        oes(Zone.II, carina_detected=True, confidence=0.75),  # a confident false carina
        oes(Zone.III, 5.0, carina_detected=True, confidence=0.81),
        oes(Zone.I, 70.0, confidence=0.1),  # a distance is a carina reported
    ]
    assert [false_carina(r) for r in frames] == [False, False, True, True, True, True]
    trachea = [result(30.0, 31.0, Zone.II, Zone.II), result(80.0, 82.0, Zone.I, Zone.I)]
    s = summarise(trachea + frames)
    assert s["oesophagus_frames"] == 6
    assert s["oesophagus_false_carina"] == pytest.approx(4 / 6, abs=1e-4)
    assert s["oesophagus_carina"] == 3
    assert (s["oesophagus_zone_ii"], s["oesophagus_zone_iii"]) == (2, 1)
    assert s["oesophagus_confident"] == 2  # at the default min_advance_confidence, 0.5
    assert summarise(trachea + frames, confident_at=0.3)["oesophagus_confident"] == 3
    # the other figures are the trachea's alone, as without the oesophagus frames
    alone = summarise(trachea)
    for key in ("frames", "zone_accuracy", "mae_mm", "zone_confusion", "lumen_error_px"):
        assert s[key] == alone[key]
    assert alone["oesophagus_frames"] == 0 and alone["oesophagus_false_carina"] is None


def test_the_oesophagus_run_is_scored_only_in_the_oesophagus(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dataclasses import replace
    from typing import Any

    from bris.services.perception import evaluate as ev

    pharynx = replace(result(150.0, None, Zone.I, Zone.I), supraglottic=True)
    runs = {
        "main": [pharynx, result(30.0, 31.0, Zone.II, Zone.II)],
        # the misplaced run starts with the same pharynx stations: scored once, in "main"
        "oes": [pharynx, replace(result(60.0, None, Zone.UNKNOWN, Zone.II), in_oesophagus=True)],
    }

    def sequence(airway: str, seed: int, cache: Any, oesophagus: bool = False) -> list[str]:
        return ["oes" if oesophagus else "main"]

    monkeypatch.setattr(ev, "_sequence", sequence)
    monkeypatch.setattr(ev, "run_sequence", lambda samples, backend, params: runs[samples[0]])
    monkeypatch.setattr(ev, "make_backend", lambda name: None)
    report = ev.evaluate(["standard"], "oracle", [0, 1])
    assert report["frames"] == 4 and report["supraglottic_frames"] == 2
    assert report["oesophagus_frames"] == 2 and report["oesophagus_false_carina"] == 1.0
    per_airway = report["per_airway"]
    assert isinstance(per_airway, dict)
    assert per_airway["standard"]["oesophagus_frames"] == 2


def test_oesophagus_runs_from_the_pharynx_to_its_cap() -> None:
    from types import SimpleNamespace
    from typing import Any

    from bris.services.perception.dataset import (
        OESOPHAGUS_CAP_CLEARANCE_M,
        PHARYNX_HIGH_M,
        oesophagus_stations,
    )

    branch = SimpleNamespace(length_m=0.08)
    geometry = SimpleNamespace(glottis_s_m=0.14, carina_s_m=0.26, branch=lambda name: branch)
    world: Any = SimpleNamespace(geometry=geometry)
    stations = oesophagus_stations(world, 0.002)
    above = [st for st in stations if st.path == "main"]
    down = [st.s_m for st in stations if st.path == "oesophagus"]
    assert [st.path for st in stations] == ["main"] * len(above) + ["oesophagus"] * len(down)
    assert min(st.s_m for st in above) == pytest.approx(geometry.glottis_s_m - PHARYNX_HIGH_M)
    assert max(st.s_m for st in above) < geometry.glottis_s_m
    assert down[0] == 0.0 and down == sorted(down)
    assert down[-1] == pytest.approx(branch.length_m - OESOPHAGUS_CAP_CLEARANCE_M)
    assert len(down) == round((branch.length_m - OESOPHAGUS_CAP_CLEARANCE_M) / 0.002) + 1
    assert not [st for st in oesophagus_stations(world, 0.002, pharynx=False) if st.path == "main"]


def test_eval_default_seeds_are_the_held_out_ones() -> None:
    from bris.services.perception.evaluate import HELD_OUT_SEEDS, LOOKED_AT_SEEDS
    from bris.services.perception.train import TRAIN_SEED_BASE, TRAIN_SEED_MAX

    assert not set(HELD_OUT_SEEDS) & set(range(TRAIN_SEED_BASE, TRAIN_SEED_MAX + 1))
    assert not set(HELD_OUT_SEEDS) & {0, 1, 2}  # looked at in development
    assert not set(HELD_OUT_SEEDS) & set(range(2000, 3000))
    assert not set(HELD_OUT_SEEDS) & set(LOOKED_AT_SEEDS)  # earlier held-out sets


def test_the_shipped_evaluation_airways_load() -> None:
    """Every spec file kept for the evaluation (development and held out) is a valid airway,
    named as its file; the held-out ones are not the development ones."""
    from bris.services.sim.airway import load_spec

    folder = Path(__file__).resolve().parents[2] / "services" / "perception" / "airways"
    files = sorted(folder.glob("*.json"))
    assert {f.stem for f in files} >= {"eval-narrow", "holdout3-mid-female"}
    for path in files:
        spec = load_spec(path)
        assert spec.name == path.stem

    def geometry(path: Path) -> str:
        return load_spec(path).model_dump_json(exclude={"name"})

    held_out = {geometry(f) for f in files if "holdout" in f.stem}
    development = {geometry(f) for f in files if "eval" in f.stem}
    assert not held_out & development
