"""Trial scoring on synthetic logs: each definition in bris.services.trials.metrics."""

from __future__ import annotations

from typing import Any

import pytest

from bris.schemas import messages as m
from bris.services.trials.metrics import TrialLog, TrialResult, score
from tests.bus_samples import header

P = m.Phase


def truth(
    fob_mm: float, et_mm: float, contacts: int = 0, zone: m.Zone = m.Zone.II, **kw: Any
) -> m.SimTruth:
    return m.SimTruth(
        header=header(),
        tip_position_m=[0.0, 0.0, 0.0],
        tip_carina_distance_m=fob_mm / 1e3,
        zone=zone,
        et_tip_position_m=[0.0, 0.0, 0.0],
        et_tip_carina_distance_m=et_mm / 1e3,
        contact_count=contacts,
        contact_force_max_n=0.0,
        contact_force_total_n=0.0,
        **kw,
    )


def assessment(distance_mm: float | None) -> m.AirwayAssessment:
    return m.AirwayAssessment(
        header=header(),
        frame_seq=0,
        frame_stamp_ns=0,
        carina_distance_m=None if distance_mm is None else distance_mm / 1e3,
        zone=m.Zone.II,
        cue=m.Cue.MAINTAIN,
        lumen_center_px=None,
        misalignment_px=None,
        confidence=0.9,
        carina_detected=True,
        backend="test",
    )


def full_log(final_et_mm: float = 21.0, **truth_kw: Any) -> TrialLog:
    log = TrialLog()
    for t, phase in [
        (0.0, P.IDLE),
        (1.0, P.APPROACH),
        (5.0, P.FINE_ALIGNMENT),
        (7.0, P.NAVIGATION),
        (30.0, P.TARGET_REACHED),
        (31.0, P.FOB_HOLD),
        (32.0, P.RAILROADING),
        (50.0, P.FOB_WITHDRAWAL),
        (60.0, P.ARM_RETRACTION),
        (65.0, P.COMPLETE),
    ]:
        log.phases.append((t, phase))
    # navigation: two wall contacts, then close in on the carina with a wobbly stick
    for i, contacts in enumerate([0, 1, 1, 0, 0, 2, 0]):
        log.truth.append((8.0 + i, truth(120.0 - 10 * i, 150.0, contacts, zone=m.Zone.I)))
    for i in range(10):
        t = 20.0 + i
        log.truth.append((t, truth(40.0 - 2 * i, 80.0)))
        log.stick.append((t, float(i % 2), 0.0, 0.5 - 0.05 * i))
    log.assessments.append((45.0, assessment(24.0)))
    log.truth.append((45.0, truth(20.0, 20.5)))
    log.truth.append((64.0, truth(200.0, final_et_mm, **truth_kw)))
    log.corrective_withdrawals = 1
    return log


def scored(log: TrialLog) -> Any:
    return score(log, airway="standard", seed=1, condition="guided", target_m=0.02)


def test_a_clean_trial_succeeds_with_each_figure() -> None:
    r = scored(full_log())
    assert r.completed and r.success and r.final_phase == "complete"
    assert r.final_et_carina_mm == pytest.approx(21.0)
    assert r.placement_error_mm == pytest.approx(1.0)
    assert r.depth_error_mm == pytest.approx(24.0 - 20.5)  # told 24 mm, truly 20.5 mm
    assert r.wall_contacts == 2  # onsets, not contact steps
    assert r.corrective_withdrawals == 1
    assert r.time_to_intubate_s == pytest.approx(64.0)
    assert r.stick_variance is not None and r.stick_variance > 0.25  # hat x alternates 0/1
    assert not r.endobronchial and not r.oesophageal


@pytest.mark.parametrize(
    ("final_et_mm", "kw", "endobronchial", "oesophageal"),
    [
        (-5.0, {}, True, False),  # ET tip past the carina
        (70.0, {}, False, False),  # too high: Zone I
        (20.0, {"in_oesophagus": True}, False, True),
    ],
)
def test_misplacements_fail(
    final_et_mm: float, kw: dict[str, Any], endobronchial: bool, oesophageal: bool
) -> None:
    r = scored(full_log(final_et_mm, **kw))
    assert not r.success
    assert r.endobronchial is endobronchial and r.oesophageal is oesophageal


def test_an_unfinished_procedure_is_no_success() -> None:
    log = full_log()
    log.phases = log.phases[:-1]
    r = scored(log)
    assert not r.completed and not r.success and r.time_to_intubate_s is None


def test_no_assessment_during_railroading_has_no_depth_error() -> None:
    log = full_log()
    log.assessments = [(45.0, assessment(None)), (25.0, assessment(30.0))]
    assert scored(log).depth_error_mm is None


def test_the_fob_closest_approach_counts_navigation_in_the_airway_only() -> None:
    log = full_log()
    assert scored(log).fob_closest_carina_mm == pytest.approx(22.0)  # 40 − 2·9, navigating
    # nearer in the oesophagus (the straight-line distance there): not the airway's
    log.truth.insert(7, (15.0, truth(5.0, 150.0, in_oesophagus=True)))
    assert scored(log).fob_closest_carina_mm == pytest.approx(22.0)
    log.phases = [(0.0, P.IDLE), (1.0, P.APPROACH)]  # never navigated
    assert scored(log).fob_closest_carina_mm is None


def test_a_result_written_before_the_closest_approach_existed_still_loads() -> None:
    data = scored(full_log()).to_json()
    del data["fob_closest_carina_mm"]
    assert TrialResult.from_json(data).fob_closest_carina_mm is None
