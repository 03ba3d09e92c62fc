"""The experiment's report: Markdown with plots, each figure beside the paper's."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bris.services.trials.metrics import TrialResult

ROWS = (
    ("success_rate", "success rate", "{:.0%}"),
    ("depth_mae_mm", "depth error, mean (mm)", "{:.1f}"),
    ("depth_sd_mm", "depth error, SD (mm)", "{:.1f}"),
    ("depth_mae_mm_successful", "depth error of the successful trials, mean (mm)", "{:.1f}"),
    ("depth_sd_mm_successful", "depth error of the successful trials, SD (mm)", "{:.1f}"),
    ("within_20mm", "within ±20 mm of the target", "{:.0%}"),
    ("variance_reduction", "joystick variance reduction vs baseline", "{:.0%}"),
    ("ablation_wall_contacts_increase", "wall contacts without guidance", "{:+.0%}"),
    ("ablation_withdrawals_increase", "corrective withdrawals without guidance", "{:+.0%}"),
    ("endobronchial", "endobronchial placements", "{}"),
    ("oesophageal", "oesophageal placements", "{}"),
)


def _fmt(value: Any, pattern: str) -> str:
    return "—" if value is None else pattern.format(value)


def table(summary: Mapping[str, Any], paper: Mapping[str, Any]) -> str:
    lines = ["| figure | this run | paper |", "|---|---|---|"]
    for key, label, pattern in ROWS:
        lines.append(
            f"| {label} | {_fmt(summary.get(key), pattern)} | {_fmt(paper[key], pattern)} |"
        )
    return "\n".join(lines)


def _plots(out_dir: Path, results: Sequence[TrialResult]) -> list[str]:
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []
    guided = [r for r in results if r.condition == "guided"]
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6))
    # Placements of the tubes that were railroaded (a tube never advanced would put its
    # resting place, 20 cm up, on the same axis and hide the spread that matters).
    placed = [r for r in guided if r.depth_error_mm is not None]
    for airway in sorted({r.airway for r in guided}):
        errors = [r.placement_error_mm for r in placed if r.airway == airway]
        axes[0].hist(
            [e for e in errors if e is not None], bins=12, range=(-30, 30), alpha=0.6, label=airway
        )
    axes[0].axvspan(-20, 20, color="green", alpha=0.08, label="±20 mm")
    axes[0].set(title="final ET placement − target, tubes placed", xlabel="mm", ylabel="trials")
    axes[0].text(
        0.02,
        0.95,
        f"{len(guided) - len(placed)} of {len(guided)} not placed",
        transform=axes[0].transAxes,
        va="top",
        fontsize=8,
    )
    axes[0].legend(fontsize=8)
    # How far the failed trials got: the FOB tip's closest approach to the carina.
    failed = [r for r in guided if not r.success]
    for airway in sorted({r.airway for r in failed}):
        reach = [r.fob_closest_carina_mm for r in failed if r.airway == airway]
        axes[3].hist(
            [d for d in reach if d is not None], bins=10, range=(0, 250), alpha=0.6, label=airway
        )
    axes[3].axvline(20, color="green", lw=1, label="target, 20 mm")
    axes[3].set(
        title=f"failed guided trials ({len(failed)}): FOB's closest approach",
        xlabel="mm above the carina",
        ylabel="trials",
    )
    axes[3].legend(fontsize=8)
    by_key = {(r.airway, r.seed, r.condition): r for r in results}
    for condition, ax, field, title in (
        ("baseline", axes[1], "stick_variance", "joystick variance, fine positioning"),
        ("unguided", axes[2], "wall_contacts", "wall contacts during navigation"),
    ):
        pairs = [
            (getattr(g, field), getattr(by_key[(g.airway, g.seed, condition)], field))
            for g in guided
            if (g.airway, g.seed, condition) in by_key
        ]
        pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
        if pairs:
            ax.boxplot([[a for a, _ in pairs], [b for _, b in pairs]])
            ax.set_xticks([1, 2], ["full system", condition])
        else:  # say why the panel is empty rather than leave bare axes
            ax.text(0.5, 0.5, f"no {condition} repeats\nin this run", ha="center", va="center")
            ax.set_xticks([])
            ax.set_yticks([])
        ax.set_title(title)
    fig.tight_layout()
    path = out_dir / "experiment.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    names.append(path.name)
    return names


def write_report(
    out_dir: Path,
    summary: Mapping[str, Any],
    results: Sequence[TrialResult],
    paper: Mapping[str, Any],
) -> Path:
    pictures = _plots(out_dir, results)
    airways = summary.get("by_airway", {})
    per_airway = ["| airway | trials | success | depth error (mm) | time to intubate (s) |"]
    per_airway.append("|---|---|---|---|---|")
    for name, row in airways.items():
        per_airway.append(
            f"| {name} | {row['trials']} | {_fmt(row['success_rate'], '{:.0%}')} | "
            f"{_fmt(row['depth_mae_mm'], '{:.1f}')} | {_fmt(row['time_to_intubate_s'], '{:.0f}')} |"
        )
    failures = [r for r in results if r.condition == "guided" and not r.success]
    by_condition = summary.get("success_by_condition", {})
    conditions = (
        [
            "Success by condition: "
            + ", ".join(f"{c} {_fmt(v, '{:.0%}')}" for c, v in by_condition.items())
            + ".",
            "",
        ]
        if by_condition
        else []
    )
    planned = summary.get("planned_trials")
    done = summary["trials"] + summary["baseline_trials"] + summary["ablation_trials"]
    missing = (
        [f"**Incomplete: {done} of the {planned} planned trials are in.**", ""]
        if planned is not None and done < planned
        else []
    )
    errors = [f"- {e}" for e in summary.get("errors", [])]
    failed = [
        f"- {r.airway} seed {r.seed}: ended in {r.final_phase}, ET "
        f"{_fmt(r.final_et_carina_mm, '{:.1f}')} mm above the carina"
        + (
            ""
            if r.fob_closest_carina_mm is None
            else f", the FOB at best {r.fob_closest_carina_mm:.0f} mm from it"
        )
        + "; faults: "
        f"{', '.join(r.faults[:3]) or 'none'}"
        for r in failures
    ]
    text = "\n".join(
        [
            "# BRIS in simulation: the paper's experiments",
            "",
            f"{summary['trials']} guided trials, {summary['baseline_trials']} baseline and "
            f"{summary['ablation_trials']} unguided repeats (same airway and seed), in lockstep.",
            "Definitions: `bris.services.trials.metrics`.",
            "",
            *missing,
            table(summary, paper),
            "",
            *per_airway,
            "",
            *conditions,
            *(f"![{p}]({p})" for p in pictures),
            "",
            "## Guided trials that failed",
            "",
            *(failed or ["none"]),
            "",
            *(["## Trials that raised", "", *errors, ""] if errors else []),
        ]
    )
    path = out_dir / "report.md"
    path.write_text(text, encoding="utf-8")
    return path
