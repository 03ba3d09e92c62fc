"""``bris experiment``: many trials, the paper's figures, and the report.

A protocol (:class:`Protocol`) names the airways and how many trials of each condition per
airway: ``guided`` trials are the main series (success, depth error, placement), each
``baseline`` trial repeats a guided one (same airway and seed) without shape-aware control
(the joystick-variance comparison), each ``unguided`` trial repeats a guided one without
visual guidance (the ablation). ``paper`` is the paper's: 24 standard + 24 constrained
guided trials, and 8 + 8 of each comparison (the paper's 16-trial ablation).

Trials run in worker processes (``--jobs``, default: the machine's cores), each in lockstep
and so reproducible whatever the load. With ``--out`` each result is appended to
``trials.jsonl`` the moment it is in, so an interrupted run loses nothing and ``--resume``
runs only the trials not yet there. A trial that raises is reported and the rest go on.
:func:`summarise` turns the results into the JSON the issue names;
:mod:`~bris.services.trials.report` writes the Markdown report.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bris.services.trials.metrics import TrialResult
from bris.services.trials.trial import CONDITIONS, Condition, TrialSpec

#: The paper's figures (Sec. "Results"), set beside ours in the report.
PAPER = {
    "success_rate": 1.0,
    "depth_mae_mm": 2.4,
    "depth_sd_mm": 1.1,
    # every one of the paper's trials succeeded: its figure is over the successful ones too
    "depth_mae_mm_successful": 2.4,
    "depth_sd_mm_successful": 1.1,
    "within_20mm": 0.98,
    "variance_reduction": 0.46,
    "ablation_wall_contacts_increase": 0.52,
    "ablation_withdrawals_increase": 0.35,
    "endobronchial": 0,
    "oesophageal": 0,
}


@dataclass(frozen=True)
class Protocol:
    airways: tuple[str, ...]
    guided: int
    baseline: int
    unguided: int
    seed: int = 0
    perception_backend: str | None = None

    def specs(self) -> list[TrialSpec]:
        """Every trial, interleaved across airways and conditions (a guided trial first,
        then its repeats): a run stopped part-way still holds a bit of every comparison."""
        groups: list[list[TrialSpec]] = []
        for a, airway in enumerate(self.airways):
            seeds = [self.seed + 1000 * a + i for i in range(self.guided)]
            runs: list[tuple[Condition, list[int]]] = [
                ("guided", seeds),
                ("baseline", seeds[: self.baseline]),
                ("unguided", seeds[: self.unguided]),
            ]
            for condition, chosen in runs:
                groups.append(
                    [
                        TrialSpec(
                            airway=airway,
                            seed=s,
                            condition=condition,
                            perception_backend=self.perception_backend,
                        )
                        for s in chosen
                    ]
                )
        longest = max((len(g) for g in groups), default=0)
        return [g[i] for i in range(longest) for g in groups if i < len(g)]


def paper_protocol(seed: int = 0, perception_backend: str | None = None) -> Protocol:
    return Protocol(("standard", "constrained"), 24, 8, 8, seed, perception_backend)


def _run_one(spec: TrialSpec) -> TrialResult:
    from bris.services.trials.trial import run_trial

    return run_trial(spec)


#: Each finished trial, one JSON object a line, in the ``--out`` folder.
RESULTS_FILE = "trials.jsonl"


def spec_key(spec: TrialSpec) -> tuple[str, int, str]:
    return (spec.airway, spec.seed, spec.condition)


def load_results(path: Path) -> dict[tuple[str, int, str], TrialResult]:
    """The trials already in a results file (a cut-off last line is ignored)."""
    out: dict[tuple[str, int, str], TrialResult] = {}
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            result = TrialResult.from_json(json.loads(line))
        except (ValueError, TypeError, KeyError):
            continue  # the line a killed run was writing
        out[result.key] = result
    return out


def run_trials(
    specs: Sequence[TrialSpec],
    jobs: int,
    results_path: Path | None = None,
    run: Callable[[TrialSpec], TrialResult] = _run_one,
) -> tuple[list[TrialResult], list[str]]:
    """Every trial not already in ``results_path``, in worker processes (``run``: a
    module-level function), each result appended there as it comes; progress on stderr.
    Returns the results in spec order and the trials that raised (described)."""
    known = load_results(results_path) if results_path is not None else {}
    todo = [s for s in specs if spec_key(s) not in known]
    if known:
        print(f"bris experiment: {len(specs) - len(todo)} trials already done", file=sys.stderr)
    errors: list[str] = []
    began = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = {pool.submit(run, spec): spec for spec in todo}
        for done, future in enumerate(as_completed(futures), start=1):
            spec = futures[future]
            where = f"{spec.airway} seed {spec.seed} {spec.condition}"
            stamp = f"[{done}/{len(todo)} {time.monotonic() - began:6.0f} s]"
            try:
                r = future.result()
            except Exception as exc:  # one broken trial must not cost the others
                errors.append(f"{where}: {type(exc).__name__}: {exc}")
                print(f"{stamp} {where}: ERROR {type(exc).__name__}: {exc}", file=sys.stderr)
                continue
            known[r.key] = r
            if results_path is not None:
                with results_path.open("a", encoding="utf-8") as f:
                    f.write(json.dumps(r.to_json()) + "\n")
            verdict = "ok" if r.success else f"FAILED ({r.final_phase})"
            print(f"{stamp} {where}: {verdict}", file=sys.stderr)
    return [known[spec_key(s)] for s in specs if spec_key(s) in known], errors


def _mean(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.fmean(kept) if kept else None


def _increase(treated: float | None, control: float | None) -> float | None:
    """Relative increase of ``treated`` over ``control`` (None when control is 0/None)."""
    if treated is None or control is None or control <= 0:
        return None
    return treated / control - 1.0


def _paired(
    results: Sequence[TrialResult], condition: Condition
) -> list[tuple[TrialResult, TrialResult]]:
    guided = {(r.airway, r.seed): r for r in results if r.condition == "guided"}
    return [
        (guided[(r.airway, r.seed)], r)
        for r in results
        if r.condition == condition and (r.airway, r.seed) in guided
    ]


def summarise(results: Sequence[TrialResult]) -> dict[str, Any]:
    """The figures the issue names (definitions in :mod:`~bris.services.trials.metrics`)."""
    guided = [r for r in results if r.condition == "guided"]
    depth = [abs(r.depth_error_mm) for r in guided if r.depth_error_mm is not None]
    depth_successful = [
        abs(r.depth_error_mm) for r in guided if r.success and r.depth_error_mm is not None
    ]
    placed = [r.placement_error_mm for r in guided if r.placement_error_mm is not None]
    base_pairs = _paired(results, "baseline")
    ablation_pairs = _paired(results, "unguided")
    variance_guided = _mean(g.stick_variance for g, _ in base_pairs)
    variance_baseline = _mean(b.stick_variance for _, b in base_pairs)
    by_airway: dict[str, dict[str, Any]] = {}
    for airway in sorted({r.airway for r in guided}):
        mine = [r for r in guided if r.airway == airway]
        d = [abs(r.depth_error_mm) for r in mine if r.depth_error_mm is not None]
        by_airway[airway] = {
            "trials": len(mine),
            "success_rate": sum(r.success for r in mine) / len(mine),
            "depth_mae_mm": statistics.fmean(d) if d else None,
            "time_to_intubate_s": _mean(r.time_to_intubate_s for r in mine),
        }
    return {
        "trials": len(guided),
        "success_rate": sum(r.success for r in guided) / len(guided) if guided else None,
        "depth_mae_mm": statistics.fmean(depth) if depth else None,
        "depth_sd_mm": statistics.stdev(depth) if len(depth) >= 2 else None,
        # a tube placed in the wrong place is in the figures above, not in these
        "depth_mae_mm_successful": statistics.fmean(depth_successful) if depth_successful else None,
        "depth_sd_mm_successful": statistics.stdev(depth_successful)
        if len(depth_successful) >= 2
        else None,
        "within_20mm": (sum(abs(p) <= 20.0 for p in placed) / len(placed)) if placed else None,
        "placement_error_mean_mm": _mean(placed),
        # 1 − var(guided)/var(baseline), over the paired trials
        "variance_reduction": None
        if variance_guided is None or not variance_baseline
        else 1.0 - variance_guided / variance_baseline,
        "ablation_wall_contacts_increase": _increase(
            _mean(u.wall_contacts for _, u in ablation_pairs),
            _mean(g.wall_contacts for g, _ in ablation_pairs),
        ),
        "ablation_withdrawals_increase": _increase(
            _mean(u.corrective_withdrawals for _, u in ablation_pairs),
            _mean(g.corrective_withdrawals for g, _ in ablation_pairs),
        ),
        "endobronchial": sum(r.endobronchial for r in guided),
        "oesophageal": sum(r.oesophageal for r in guided),
        "time_to_intubate_s": _mean(r.time_to_intubate_s for r in guided),
        "zone3_entries": sum(r.zone3_entries for r in guided),
        "by_airway": by_airway,
        # every condition's own outcome (the paper's figures are the guided trials')
        "success_by_condition": {
            c: sum(r.success for r in mine) / len(mine)
            for c in CONDITIONS
            if (mine := [r for r in results if r.condition == c])
        },
        "baseline_trials": len(base_pairs),
        "ablation_trials": len(ablation_pairs),
    }


def main(
    *,
    airways: Sequence[str],
    trials: int,
    seed: int,
    baseline: int | None,
    unguided: int | None,
    jobs: int | None,
    out_dir: Path | None,
    as_json: bool,
    perception_backend: str | None,
    paper: bool = False,
    resume: bool = False,
    report_only: bool = False,
) -> int:
    from bris.services.sim.airway import AirwaySpecError, load_spec
    from bris.services.trials.report import write_report

    if paper:
        protocol = paper_protocol(seed, perception_backend)
    else:
        if trials < 1:
            print("bris experiment: --trials must be at least 1", file=sys.stderr)
            return 2
        third = max(1, math.ceil(trials / 3))
        protocol = Protocol(
            tuple(airways) or ("standard",),
            trials,
            third if baseline is None else baseline,
            third if unguided is None else unguided,
            seed,
            perception_backend,
        )
    for airway in protocol.airways:
        try:
            load_spec(airway)
        except AirwaySpecError as exc:
            print(f"bris experiment: {exc}", file=sys.stderr)
            return 2
    specs = protocol.specs()
    results_path = None if out_dir is None else out_dir / RESULTS_FILE
    if results_path is not None:
        results_path.parent.mkdir(parents=True, exist_ok=True)
        if results_path.exists() and not (resume or report_only):
            print(
                f"bris experiment: {results_path} exists: --resume to go on with it, or "
                "another --out",
                file=sys.stderr,
            )
            return 2
    print(
        f"bris experiment: {len(specs)} trials ({protocol.guided} guided, {protocol.baseline} "
        f"baseline, {protocol.unguided} unguided per airway) on {', '.join(protocol.airways)}",
        file=sys.stderr,
    )
    if report_only:
        if results_path is None:
            print("bris experiment: --report needs --out (the run's folder)", file=sys.stderr)
            return 2
        known = load_results(results_path)
        results = [known[spec_key(s)] for s in specs if spec_key(s) in known]
        errors: list[str] = []
    else:
        results, errors = run_trials(specs, jobs or os.cpu_count() or 1, results_path)
    summary = summarise(results)
    summary["planned_trials"] = len(specs)
    summary["errors"] = errors
    if out_dir is not None:
        (out_dir / "trials.json").write_text(
            json.dumps([r.to_json() for r in results], indent=1), encoding="utf-8"
        )
        report = write_report(out_dir, summary, results, PAPER)
        summary["report"] = str(report)
        print(f"bris experiment: report {report}", file=sys.stderr)
    for error in errors:
        print(f"bris experiment: trial raised: {error}", file=sys.stderr)
    if as_json:
        print(json.dumps(summary))
    else:
        for key, theirs in PAPER.items():
            print(f"  {key:34s} {summary.get(key)!s:>10}   paper {theirs}")
    return 0
