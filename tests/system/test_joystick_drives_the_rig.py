"""A joystick script drives the rig through the real drivers, with the simulator running.

Every process is real and on loopback Zenoh: the simulator with the rig at the wire (the
Dynamixel bus and the stepper board on pseudo-terminals), the tendon, linear and arm
drivers, teleop (baseline steering: hat → tendon torques), the supervisor approving each
request, the recorder, and the joystick service playing a script. Perception is a stand-in
that reports Zone II (``bris.services.supervisor.standin``), so the procedure can reach
railroading whatever the tip sees; Operator B's console identity homes the axes and asks for
each phase at the script's times. Then, in the recording: the arm moved (the approach
waypoint, then the stick in fine alignment), the tip was steered (approved tendon torques
felt as servo current), the FOB advanced in navigation and the ET tube while railroading.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.recorder.tools import verify_report
from bris.services.supervisor import standin
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.demo import home_axes
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until
from tests.recorded import recorded

RIG = "rig1"
P = m.Phase
#: Deadlines for a loaded 2-core machine (the defaults are tighter).
DEADLINES = {
    "backbone_s": 0.25,
    "assessment_s": 0.3,
    "linear_state_s": 0.25,
    "tendon_state_s": 0.25,
}
EXPECTED = ["tendon-driver", "linear-driver", "arm-driver", "teleop", "perception"]
#: What perception's stand-in says: Zone II, 35 mm, advance — the supervisor's target here.
PERCEPTION = ["zone=II", "cue=advance", "carina_distance_m=0.035", "confidence=0.9"]

FORWARD, NEUTRAL = (0.0, 1.0, 0.0), (0.0, 0.0, 0.0)
#: The joystick script (seconds from the joystick's start) and the phase asked for at each
#: time: the stick drives what the phase gives it (teleop's STICK_TARGET).
SCRIPT = {
    "name": "done-when",
    "timeline": [
        {"t": 0.0, "axes": NEUTRAL, "throttle": 1.0, "hat": (0, 0), "pressed": []},
        {"t": 2.0, "pressed": [2]},  # the approach waypoint (teleop button 2)
        {"t": 2.3, "pressed": []},
        # hands off while the arm moves (axes are interpolated between keyframes, and a stick
        # off centre would take over from the move): fine alignment needs it arrived
        {"t": 12.5, "axes": NEUTRAL},
        {"t": 13.0, "axes": (0.0, 0.6, 0.0)},  # fine alignment: the arm, slowly forward
        {"t": 15.0, "axes": NEUTRAL},
        {"t": 17.0, "axes": FORWARD, "hat": (1, 0)},  # navigation: FOB in, tip steered right
        {"t": 20.0, "hat": (0, 0)},
        {"t": 26.0, "axes": NEUTRAL},
        {"t": 31.0, "axes": FORWARD},  # railroading: the ET tube over the FOB
        {"t": 36.0, "axes": NEUTRAL},
        {"t": 38.0, "axes": NEUTRAL},
    ],
}
PHASES_AT = [
    (1.0, P.APPROACH),
    (12.0, P.FINE_ALIGNMENT),
    (16.0, P.NAVIGATION),
    (28.0, P.TARGET_REACHED),
    (29.0, P.FOB_HOLD),
    (30.0, P.RAILROADING),
]
WATCHED = (
    Topics.ARM_STATE,
    Topics.LINEAR_STATE,
    Topics.TENDON_STATE,
    Topics.TENDON_APPROVED,
    Topics.ARM_VELOCITY_APPROVED,
    Topics.JOYSTICK,
    Topics.PHASE,
    Topics.DECISION,
)


@pytest.mark.system
def test_a_joystick_script_moves_the_arm_steers_the_tip_and_advances_both_axes(
    tmp_path: Path,
) -> None:
    dev, record_dir = tmp_path / "dev", tmp_path / "mcap"
    dev.mkdir()
    script = tmp_path / "script.json"
    script.write_text(json.dumps(SCRIPT), encoding="utf-8")
    dxl, stepper = dev / "dynamixel-bus", dev / "stepper-board"
    with Launcher(log_dir=tmp_path / "logs") as launcher:
        started_s: list[float] = []
        lock = threading.Lock()

        def first_stick(_: m.JoystickState) -> None:
            with lock:
                if not started_s:
                    started_s.append(time.monotonic())

        launcher.bus.subscribe(Topics.JOYSTICK, first_stick)
        phases = launcher.bus.latest(Topics.PHASE)
        launcher.start("recorder", [f"output_dir={json.dumps(str(record_dir))}"])
        launcher.wait_alive(["recorder"], timeout_s=60.0)
        links = [
            f"dynamixel_link={json.dumps(str(dxl))}",
            f"stepper_link={json.dumps(str(stepper))}",
        ]
        launcher.start("sim", [*links, "fob_camera_hz=5", "mouthpiece_camera_hz=2"])
        launcher.wait_alive(["sim"], timeout_s=120.0)
        launcher.start("tendon-driver", [f"port={json.dumps(str(dxl))}"])
        launcher.start("linear-driver", [f"port={json.dumps(str(stepper))}"])
        launcher.start("arm-driver", [])
        launcher.start("teleop", ["mapping.steering=baseline"])
        policy = [
            f"policy.expected_services={json.dumps(EXPECTED)}",
            "policy.steering=baseline",
            "policy.auto_target_reached=false",
            "policy.target_carina_distance_m=0.035",
            *(f"policy.deadlines.{k}={v}" for k, v in DEADLINES.items()),
        ]
        launcher.start("supervisor", policy)
        log = (tmp_path / "logs" / "perception.log").open("ab")
        launcher.processes["perception"] = subprocess.Popen(
            standin.command("perception", [*launcher.child_zenoh, *PERCEPTION]),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        launcher.wait_alive([*EXPECTED, "supervisor"], timeout_s=120.0)
        home_axes(launcher)
        console = Bus(
            ZenohTransport(ZenohSettings(connect=(launcher.endpoint,))), rig=RIG, source="console"
        )
        requests = console.publisher(Topics.PHASE_REQUEST)
        try:
            launcher.start("joystick", ["source=scripted", f"script={json.dumps(str(script))}"])
            wait_until(lambda: bool(started_s), "the first scripted joystick state", 60.0)

            def in_phase(target: m.Phase) -> bool:
                latest = phases.get()
                return latest is not None and latest.phase is target

            for at_s, target in PHASES_AT:
                time.sleep(max(0.0, started_s[0] + at_s - time.monotonic()))
                requests.send(target=target, operator="operator-b")
                wait_until(lambda t=target: in_phase(t), f"phase {target.value}", 10.0)
            time.sleep(max(0.0, started_s[0] + SCRIPT["timeline"][-1]["t"] - time.monotonic()))
            time.sleep(1.0)  # the last states reach the recorder
        finally:
            console.close()
            for name in ("joystick", "perception", "supervisor", "teleop", "arm-driver"):
                launcher.stop(name)
            for name in ("linear-driver", "tendon-driver", "sim", "recorder"):
                launcher.stop(name)

    files = sorted(record_dir.glob("*.mcap"))
    assert files
    seen = recorded(files, WATCHED, RIG)
    recorded_phases = [p.phase for p in seen[Topics.PHASE.path]]
    assert all(target in recorded_phases for _, target in PHASES_AT)
    # the arm moved: the approach waypoint, and the stick's velocity in fine alignment
    arm = np.array([s.position_m for s in seen[Topics.ARM_STATE.path]])
    assert np.ptp(arm, axis=0).max() > 0.05
    assert any(
        np.abs(c.linear_velocity_m_s).max() > 1e-3 for c in seen[Topics.ARM_VELOCITY_APPROVED.path]
    )
    # the tip was steered: approved tendon torques from the hat, felt by the servos
    assert any(max(c.torque_nm) > 0.01 for c in seen[Topics.TENDON_APPROVED.path])
    assert any(max(s.current_a) > 0.005 for s in seen[Topics.TENDON_STATE.path])
    # both lead screws advanced through the linear driver and the emulated board
    axes = seen[Topics.LINEAR_STATE.path]
    refused = Counter(
        d.reason for d in seen[Topics.DECISION.path] if d.verdict is m.Verdict.REFUSED
    )
    # (the script's seconds are wall-clock; on a loaded machine the simulator runs slower)
    assert max(s.fob_insertion.position_m for s in axes) > 0.01, refused.most_common(5)
    assert max(s.et_advance.position_m for s in axes) > 0.01, refused.most_common(5)
    # and every one of those commands has the supervisor's decision beside it
    approved = {
        d.request_key
        for d in seen[Topics.DECISION.path]
        if d.verdict in (m.Verdict.APPROVED, m.Verdict.CLAMPED)
    }
    for topic in (Topics.LINEAR_REQUEST, Topics.TENDON_REQUEST, Topics.ARM_VELOCITY_REQUEST):
        assert topic.key(RIG) in approved
    assert len(seen[Topics.JOYSTICK.path]) > 100
    reports = [verify_report(f) for f in files]
    assert all(r.ok for r in reports), [r.to_json()["gaps"] for r in reports]
