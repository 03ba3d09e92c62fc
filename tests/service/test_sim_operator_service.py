"""The simulated operator and teleop as real processes: phase and cue in → requests out."""

from __future__ import annotations

import time

import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until

pytestmark = pytest.mark.service


def test_operator_confirms_phases_and_advances_on_the_cue(launcher: Launcher) -> None:
    bus = launcher.bus
    phase = bus.publisher(Topics.PHASE)
    assessment = bus.publisher(Topics.ASSESSMENT)
    requests = bus.queue(Topics.PHASE_REQUEST, maxlen=100)
    tips = bus.latest(Topics.TIP_REFERENCE)
    sticks = bus.latest(Topics.JOYSTICK)
    launcher.start("sim-operator", ["operator.reaction_time_s=0.05", "seed=1"])
    launcher.start("teleop", [])
    launcher.wait_alive(["sim-operator", "teleop"])

    def in_phase(p: m.Phase, *allowed: m.Phase) -> None:
        phase.send(phase=p, entered_ns=time.time_ns(), allowed_next=list(allowed))

    def asked(target: m.Phase) -> bool:
        in_phase(m.Phase.IDLE, m.Phase.APPROACH)
        return any(r.target is target for r in requests.drain())

    wait_until(lambda: asked(m.Phase.APPROACH), "the operator asks to start the approach")

    def advancing() -> bool:
        in_phase(m.Phase.NAVIGATION, m.Phase.TARGET_REACHED)
        assessment.send(
            frame_seq=1,
            frame_stamp_ns=time.time_ns(),
            carina_distance_m=0.08,
            zone=m.Zone.I,
            cue=m.Cue.ADVANCE,
            lumen_center_px=[128.0, 128.0],
            misalignment_px=[0.0, 0.0],
            confidence=0.9,
            carina_detected=True,
            backend="test",
        )
        tip = tips.get()
        return tip is not None and tip.velocity_m_s is not None and tip.velocity_m_s[2] > 0.002

    wait_until(advancing, "teleop's tip reference moving forward on the operator's stick")

    def pushing() -> bool:
        state = sticks.get()
        return advancing() and state is not None and state.axes[1] > 0.3

    wait_until(pushing, "the operator's stick pushed forward")
    state = sticks.get()
    assert state is not None and state.device == "sim-operator"

    # The assessment goes stale (perception gone): the operator stops advancing.
    def stopped() -> bool:
        in_phase(m.Phase.NAVIGATION, m.Phase.TARGET_REACHED)
        tip = tips.get()
        return tip is not None and tip.velocity_m_s is not None and tip.velocity_m_s[2] < 0.002

    wait_until(stopped, "no advance once the assessment is stale", timeout_s=5.0)


def test_without_guidance_it_goes_by_eye_and_pulls_out_of_the_oesophagus(
    launcher: Launcher,
) -> None:
    bus = launcher.bus
    phase = bus.publisher(Topics.PHASE)
    truth = bus.publisher(Topics.SIM_TRUTH)
    sticks = bus.latest(Topics.JOYSTICK)
    launcher.start("sim-operator", ["operator.reaction_time_s=0.05", "seed=2", "guidance=false"])
    launcher.wait_alive(["sim-operator"])

    def seen(in_oesophagus: bool) -> float | None:
        phase.send(
            phase=m.Phase.NAVIGATION,
            entered_ns=time.time_ns(),
            allowed_next=[m.Phase.TARGET_REACHED],
        )
        truth.send(
            tip_position_m=[0.0, 0.0, 0.1],
            tip_carina_distance_m=0.08,
            zone=m.Zone.I,
            et_tip_position_m=[0.0, 0.0, 0.08],
            et_tip_carina_distance_m=0.1,
            contact_count=0,
            contact_force_max_n=0.0,
            contact_force_total_n=0.0,
            in_oesophagus=in_oesophagus,
            lumen_direction_cam=[0.0, 0.0, 1.0],
        )
        state = sticks.get()
        return None if state is None else state.axes[1]

    def pushing() -> bool:
        y = seen(False)
        return y is not None and y > 0.5

    wait_until(pushing, "by eye, 8 cm from the carina and the lumen ahead: pushing on")

    def pulling_back() -> bool:
        y = seen(True)
        return y is not None and y < -0.2

    wait_until(pulling_back, "the view shows the oesophagus: pulling back out of it")
