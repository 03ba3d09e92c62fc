"""The README's main command, end to end: one simulated intubation, every service a process.

The simulated operator's stick moves the arm, steers the tip and advances the FOB through
the real drivers against the simulator's emulated wire, the supervisor approving each
request, and every step is in the recording. (Whether the procedure completes in real time
on this machine is reported, not asserted: see the issue notes.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import TypeVar, cast

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Message
from bris.schemas.topics import Topic, Topics
from bris.services.recorder.tools import verify_report
from bris.shared.demo import RECORDER, publishers_of
from tests.recorded import recorded

M = TypeVar("M", bound=Message)
RIG = "rig1"
PROCEDURE = [
    m.Phase.APPROACH,
    m.Phase.FINE_ALIGNMENT,
    m.Phase.NAVIGATION,
    m.Phase.TARGET_REACHED,
    m.Phase.FOB_HOLD,
    m.Phase.RAILROADING,
    m.Phase.FOB_WITHDRAWAL,
    m.Phase.ARM_RETRACTION,
    m.Phase.COMPLETE,
]


WATCHED = (
    Topics.ARM_STATE,
    Topics.LINEAR_STATE,
    Topics.TENDON_STATE,
    Topics.TENDON_APPROVED,
    Topics.JOYSTICK,
    Topics.ASSESSMENT,
    Topics.DECISION,
)


@pytest.mark.system
def test_demo_runs_one_full_procedure_recorded_and_verified(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            *(sys.executable, "-m", "bris.shared.cli", "demo", "--out", str(tmp_path)),
            *("--duration", "90", "--json"),
        ],
        capture_output=True,
        timeout=600,
        check=False,
    )
    summary = json.loads(result.stdout)  # exactly one JSON object on stdout
    assert result.returncode == 0 and summary["ok"], (summary, result.stderr.decode()[-3000:])
    phases = [row["phase"] for row in summary["phases"]]
    reached = [p.value for p in PROCEDURE if p.value in phases]
    assert reached[:3] == ["approach", "fine_alignment", "navigation"]  # in that order
    assert phases.index("approach") < phases.index("fine_alignment") < phases.index("navigation")
    assert summary["completed"] == ("complete" in phases)
    services = set(publishers_of(tmp_path)) | {RECORDER}
    assert summary["exit_codes"] == dict.fromkeys(services, 0)
    files = [Path(p) for p in summary["mcap_files"]]
    assert files and all(verify_report(f).ok for f in files)

    seen = recorded(files, WATCHED, RIG)

    def of(topic: Topic[M]) -> list[M]:
        return cast(list[M], seen[topic.path])

    # The arm moved (approach and retraction), through the arm driver.
    arm = np.array([s.position_m for s in of(Topics.ARM_STATE)])
    assert np.ptp(arm, axis=0).max() > 0.05
    # The FOB advanced, through the linear driver and the emulated stepper board.
    axes = of(Topics.LINEAR_STATE)
    assert max(s.fob_insertion.position_m for s in axes) > 0.03
    # The tip was steered: approved tendon torques, felt by the servos over the wire.
    assert any(max(c.torque_nm) > 0.01 for c in of(Topics.TENDON_APPROVED))
    assert any(max(s.current_a) > 0.005 for s in of(Topics.TENDON_STATE))
    assert of(Topics.JOYSTICK) and of(Topics.ASSESSMENT) and of(Topics.DECISION)
