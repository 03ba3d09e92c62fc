"""The experiment's protocol, its summary figures and the report, on synthetic results."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from bris.services.trials.experiment import (
    PAPER,
    RESULTS_FILE,
    Protocol,
    load_results,
    main,
    paper_protocol,
    run_trials,
    summarise,
)
from bris.services.trials.metrics import TrialResult
from bris.services.trials.report import write_report
from bris.services.trials.trial import TrialSpec


def result(condition: str, seed: int, airway: str = "standard", **kw: Any) -> TrialResult:
    fields: dict[str, Any] = {
        "airway": airway,
        "seed": seed,
        "condition": condition,
        "completed": True,
        "success": True,
        "final_phase": "complete",
        "final_et_carina_mm": 21.0,
        "placement_error_mm": 1.0,
        "depth_error_mm": 2.0,
        "endobronchial": False,
        "oesophageal": False,
        "wall_contacts": 2,
        "corrective_withdrawals": 1,
        "zone3_entries": 0,
        "stick_variance": 0.1,
        "time_to_intubate_s": 60.0,
        "sim_time_s": 70.0,
        "phase_timeline": [(0.0, "idle")],
        "faults": [],
    }
    return TrialResult(**(fields | kw))


def test_the_paper_protocol_is_48_guided_and_16_of_each_comparison() -> None:
    specs = paper_protocol().specs()
    by = {c: [s for s in specs if s.condition == c] for c in ("guided", "baseline", "unguided")}
    assert len(by["guided"]) == 48 and len(by["baseline"]) == 16 and len(by["unguided"]) == 16
    assert {s.airway for s in by["guided"]} == {"standard", "constrained"}
    guided = {(s.airway, s.seed) for s in by["guided"]}
    assert {(s.airway, s.seed) for s in by["unguided"]} <= guided  # repeats of guided trials
    assert len(guided) == 48  # distinct seeds


def test_a_protocol_honours_its_airways() -> None:
    specs = Protocol(("my-airway.json",), 2, 1, 1).specs()
    assert {s.airway for s in specs} == {"my-airway.json"} and len(specs) == 4


def test_summary_figures() -> None:
    results = [
        result("guided", 1, depth_error_mm=-1.0, stick_variance=0.1),
        result("guided", 2, depth_error_mm=3.0, placement_error_mm=25.0, stick_variance=0.2),
        result("guided", 3, success=False, endobronchial=True, depth_error_mm=None),
        result("guided", 4, success=False, depth_error_mm=-40.0, placement_error_mm=-60.0),
        result("baseline", 1, stick_variance=0.2),
        result("baseline", 2, stick_variance=0.4),
        result("unguided", 1, wall_contacts=3, corrective_withdrawals=2),
    ]
    s = summarise(results)
    assert s["trials"] == 4
    assert s["success_rate"] == pytest.approx(2 / 4)
    assert s["depth_mae_mm"] == pytest.approx(44 / 3)  # |−1|, |3| and the failure's |−40|
    assert s["depth_mae_mm_successful"] == pytest.approx(2.0)  # |−1| and |3|
    assert s["depth_sd_mm_successful"] == pytest.approx(2**0.5)
    assert s["depth_sd_mm"] > 20.0
    assert s["within_20mm"] == pytest.approx(2 / 4)
    assert s["variance_reduction"] == pytest.approx(1 - 0.15 / 0.3)  # paired on seeds 1, 2
    assert s["ablation_wall_contacts_increase"] == pytest.approx(0.5)  # 3 vs 2 on seed 1
    assert s["ablation_withdrawals_increase"] == pytest.approx(1.0)
    assert s["endobronchial"] == 1 and s["oesophageal"] == 0
    assert set(PAPER) <= set(s)


def test_no_comparison_trials_leave_those_figures_empty() -> None:
    s = summarise([result("guided", 1)])
    assert s["variance_reduction"] is None and s["ablation_wall_contacts_increase"] is None


def test_report_sets_each_figure_beside_the_papers(tmp_path: Path) -> None:
    results = [result("guided", 1), result("baseline", 1, stick_variance=0.3)]
    results.append(result("unguided", 1, wall_contacts=4))
    results.append(
        result(
            "guided",
            2,
            airway="constrained",
            success=False,
            final_phase="navigation",
            fob_closest_carina_mm=131.4,
        )
    )
    path = write_report(tmp_path, summarise(results), results, PAPER)
    text = path.read_text()
    assert "| success rate | 50% | 100% |" in text
    assert "| wall contacts without guidance | +100% | +52% |" in text
    assert "constrained seed 2: ended in navigation" in text
    assert "the FOB at best 131 mm from it" in text
    assert (tmp_path / "experiment.png").stat().st_size > 10_000


def flaky_run(spec: TrialSpec) -> TrialResult:
    """A stand-in trial (a worker process runs it): seed 2 breaks."""
    if spec.seed == 2:
        raise RuntimeError("the simulator fell over")
    return result(spec.condition, spec.seed, spec.airway)


def steady_run(spec: TrialSpec) -> TrialResult:
    return result(spec.condition, spec.seed, spec.airway)


def test_results_are_kept_as_they_come_and_a_resume_runs_only_the_rest(tmp_path: Path) -> None:
    specs = [TrialSpec("standard", seed) for seed in range(4)]
    path = tmp_path / RESULTS_FILE
    results, errors = run_trials(specs, 2, path, run=flaky_run)
    assert [r.seed for r in results] == [0, 1, 3]
    assert len(errors) == 1 and "seed 2" in errors[0] and "fell over" in errors[0]
    assert len(path.read_text().splitlines()) == 3  # on disk before the run ended
    results, errors = run_trials(specs, 2, path, run=steady_run)
    assert [r.seed for r in results] == [0, 1, 2, 3] and errors == []
    assert len(path.read_text().splitlines()) == 4  # only seed 2 ran again
    assert load_results(path)[("standard", 1, "guided")] == result("guided", 1)


def test_a_cut_off_last_line_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / RESULTS_FILE
    path.write_text(json.dumps(result("guided", 1).to_json()) + "\n" + '{"airway": "sta')
    assert list(load_results(path)) == [("standard", 1, "guided")]


def run_main(out_dir: Path, trials: int, report_only: bool = False) -> int:
    """``bris experiment --airway standard --trials N --baseline 1 --unguided 1 --out D``."""
    return main(
        airways=["standard"],
        trials=trials,
        seed=0,
        baseline=1,
        unguided=1,
        jobs=1,
        out_dir=out_dir,
        as_json=True,
        perception_backend=None,
        report_only=report_only,
    )


def test_an_existing_results_file_needs_resume(tmp_path: Path) -> None:
    (tmp_path / RESULTS_FILE).write_text("")
    assert run_main(tmp_path, trials=1) == 2


def test_the_report_says_when_trials_are_missing_or_raised(tmp_path: Path) -> None:
    results = [result("guided", 1), result("guided", 2)]
    summary = summarise(results) | {"planned_trials": 5, "errors": ["standard seed 3: boom"]}
    text = write_report(tmp_path, summary, results, PAPER).read_text()
    assert "Incomplete: 2 of the 5 planned trials" in text
    assert summary["success_by_condition"] == {"guided": 1.0}
    assert "## Trials that raised" in text and "seed 3: boom" in text


def test_the_protocol_interleaves_so_a_partial_run_covers_every_comparison() -> None:
    first = paper_protocol().specs()[:6]
    assert {(s.airway, s.condition) for s in first} == {
        (a, c) for a in ("standard", "constrained") for c in ("guided", "baseline", "unguided")
    }
    assert first[0].condition == "guided" and first[1].seed == first[0].seed  # its repeat


def test_report_only_summarises_what_is_on_disk_and_runs_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    done = [result("guided", 0), result("baseline", 0)]
    (tmp_path / RESULTS_FILE).write_text("".join(json.dumps(r.to_json()) + "\n" for r in done))
    code = run_main(tmp_path, trials=3, report_only=True)
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["trials"] == 1 and summary["planned_trials"] == 5
    assert "Incomplete: 2 of the 5 planned" in (tmp_path / "report.md").read_text()
