"""A trial's first seconds in lockstep: every deployed node built from its real config, the
simulated operator starting the procedure, the harness's log filling, the score computed."""

from __future__ import annotations

import pytest

from bris.services.trials.trial import TrialSpec, run_trial


@pytest.mark.system
def test_a_lockstep_trial_starts_the_procedure_and_is_scored() -> None:
    spec = TrialSpec(airway="standard", seed=3, max_sim_s=8.0, fob_camera_hz=5.0)
    result = run_trial(spec)
    phases = [phase for _, phase in result.phase_timeline]
    assert phases[:4] == ["idle", "approach", "fine_alignment", "navigation"]
    assert not result.completed and not result.success
    assert result.sim_time_s == pytest.approx(8.0, abs=0.05)
    assert result.final_et_carina_mm is not None and result.final_et_carina_mm > 100.0
    assert result.condition == "guided" and result.faults == []
