"""What a trial is scored on, pure: the observed streams in → one :class:`TrialResult`.

The definitions (the paper's, made exact):

- **success**: the procedure completed, the ET tip ends in Zone II (by the simulator's
  truth), no endobronchial (ET tip past the carina, or the FOB in a main bronchus when the
  tube was railroaded) and no oesophageal placement;
- **depth error**: what the system told the clinician about the tube-to-carina distance
  against the truth — the last fresh assessment's distance during railroading, once the ET
  tip shows at the FOB tip, minus the true ET-tip-to-carina distance then;
- **placement error**: the final true ET-tip-to-carina distance minus the target (the FOB
  tip's target, 2 cm above the carina, where the ET tip ends when it shows at the FOB tip);
  **within 20 mm** is ``|placement error| <= 20 mm``;
- **stick variance** during fine positioning: while navigating with the FOB tip within
  ``fine_positioning_m`` of the carina (truth), the variance of the operator's steering and
  advance inputs (hat x, hat y, advance axis), summed;
- **wall contacts**: onsets of FOB–airway contact (a step with contact after one without)
  during navigation; **corrective withdrawals**: counted by the operator; **Zone III
  entries**: onsets of a true Zone III during navigation;
- **time to intubate**: from entering the approach to completing the arm's retraction;
- **FOB closest**: the FOB tip's nearest approach to the carina along the airway during
  navigation (truth; the oesophagus, which does not lead there, left out): how far a failed
  trial got.
"""

from __future__ import annotations

import bisect
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bris.schemas.messages import AirwayAssessment, Phase, SimTruth, Zone
from bris.services.sim.airway import ZoneThresholds

NAVIGATING = frozenset({Phase.NAVIGATION, Phase.TARGET_REACHED})


@dataclass
class TrialLog:
    """What the harness saw, each entry stamped with sim time in seconds."""

    phases: list[tuple[float, Phase]] = field(default_factory=list)
    truth: list[tuple[float, SimTruth]] = field(default_factory=list)
    assessments: list[tuple[float, AirwayAssessment]] = field(default_factory=list)
    #: (t, hat x, hat y, advance axis)
    stick: list[tuple[float, float, float, float]] = field(default_factory=list)
    corrective_withdrawals: int = 0
    faults: list[str] = field(default_factory=list)

    def phase_at(self, t_s: float) -> Phase | None:
        current = None
        for start, phase in self.phases:
            if start > t_s:
                break
            current = phase
        return current


@dataclass(frozen=True)
class TrialResult:
    airway: str
    seed: int
    condition: str
    completed: bool
    success: bool
    final_phase: str | None
    final_et_carina_mm: float | None
    placement_error_mm: float | None
    depth_error_mm: float | None
    endobronchial: bool
    oesophageal: bool
    wall_contacts: int
    corrective_withdrawals: int
    zone3_entries: int
    stick_variance: float | None
    time_to_intubate_s: float | None
    sim_time_s: float
    phase_timeline: list[tuple[float, str]]
    faults: list[str]
    fob_closest_carina_mm: float | None = None  # None: not navigated (or an older result)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrialResult:
        """The inverse of :meth:`to_json` (JSON turns the timeline's tuples into lists)."""
        fields = dict(data)
        fields["phase_timeline"] = [(float(t), str(p)) for t, p in fields["phase_timeline"]]
        return cls(**fields)

    @property
    def key(self) -> tuple[str, int, str]:
        """Which trial this is: (airway, seed, condition)."""
        return (self.airway, self.seed, self.condition)


def _onsets(flags: list[bool]) -> int:
    return sum(1 for before, now in zip([False, *flags], flags, strict=False) if now and not before)


def _mm(value_m: float | None) -> float | None:
    return None if value_m is None else 1e3 * value_m


def score(
    log: TrialLog,
    *,
    airway: str,
    seed: int,
    condition: str,
    target_m: float,
    fine_positioning_m: float = 0.05,
    sim_time_s: float = 0.0,
) -> TrialResult:
    phases = [p for _, p in log.phases]
    completed = Phase.COMPLETE in phases
    final_phase = phases[-1] if phases else None
    final_truth = log.truth[-1][1] if log.truth else None

    nav_truth = [(t, s) for t, s in log.truth if log.phase_at(t) in NAVIGATING]
    wall_contacts = _onsets([s.contact_count > 0 for _, s in nav_truth])
    airway_truth = [s.tip_carina_distance_m for _, s in nav_truth if not s.in_oesophagus]
    fob_closest_mm = _mm(min(airway_truth)) if airway_truth else None
    zone3 = _onsets([s.zone is Zone.III for _, s in nav_truth])

    # The railroading's end: what the system last said, against the truth then.
    rail = [(t, a) for t, a in log.assessments if log.phase_at(t) is Phase.RAILROADING]
    rail = [(t, a) for t, a in rail if a.carina_distance_m is not None]
    depth_error_mm = None
    railroaded_truth = None
    if rail:
        t_last, last = rail[-1]
        before = [s for t, s in log.truth if t <= t_last]
        if before and last.carina_distance_m is not None:
            railroaded_truth = before[-1]
            depth_error_mm = _mm(last.carina_distance_m - railroaded_truth.et_tip_carina_distance_m)

    final_et = final_truth.et_tip_carina_distance_m if final_truth else None
    placement_error_mm = _mm(None if final_et is None else final_et - target_m)
    endobronchial = bool(
        (final_et is not None and final_et < 0.0)
        or (railroaded_truth is not None and railroaded_truth.in_bronchus is not None)
    )
    oesophageal = bool(final_truth is not None and final_truth.in_oesophagus) or bool(
        railroaded_truth is not None and railroaded_truth.in_oesophagus
    )
    et_zone_ii = final_truth is not None and _et_zone(final_truth) is Zone.II
    success = completed and et_zone_ii and not endobronchial and not oesophageal

    times = [t for t, _ in log.truth]
    fine = [
        (hx, hy, adv)
        for t, hx, hy, adv in log.stick
        if log.phase_at(t) in NAVIGATING
        and (s := _truth_at(times, log, t)) is not None
        and s.tip_carina_distance_m <= fine_positioning_m
    ]
    stick_variance = float(np.var(np.array(fine), axis=0).sum()) if len(fine) >= 2 else None

    starts = {p: t for t, p in reversed(log.phases)}
    time_to_intubate = (
        starts[Phase.COMPLETE] - starts[Phase.APPROACH]
        if Phase.COMPLETE in starts and Phase.APPROACH in starts
        else None
    )
    return TrialResult(
        airway=airway,
        seed=seed,
        condition=condition,
        completed=completed,
        success=success,
        final_phase=final_phase.value if final_phase else None,
        final_et_carina_mm=_mm(final_et),
        placement_error_mm=placement_error_mm,
        depth_error_mm=depth_error_mm,
        endobronchial=endobronchial,
        oesophageal=oesophageal,
        wall_contacts=wall_contacts,
        corrective_withdrawals=log.corrective_withdrawals,
        zone3_entries=zone3,
        stick_variance=stick_variance,
        time_to_intubate_s=time_to_intubate,
        sim_time_s=sim_time_s,
        phase_timeline=[(round(t, 3), p.value) for t, p in log.phases],
        faults=list(log.faults),
        fob_closest_carina_mm=fob_closest_mm,
    )


def _truth_at(times: list[float], log: TrialLog, t_s: float) -> SimTruth | None:
    i = bisect.bisect_right(times, t_s) - 1
    return log.truth[i][1] if i >= 0 else None


def _et_zone(truth: SimTruth) -> Zone:
    """The ET tip's zone from its distance along the airway (the FOB tip's thresholds)."""
    zones = ZoneThresholds()
    d = truth.et_tip_carina_distance_m
    if d < zones.zone3_below_m:
        return Zone.III
    if d < zones.zone2_below_m:
        return Zone.II
    return Zone.I
