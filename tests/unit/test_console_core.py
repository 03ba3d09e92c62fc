"""The console's pure core: staleness, formatting, the FOB source, guidance, the e-stop flow,
faults and health, phase confirmations."""

from __future__ import annotations

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.services.console.core import (
    NS_PER_S,
    ActionRefusedError,
    ConsoleCore,
    ConsoleLimits,
    EStopState,
    Status,
    Stream,
    faults_in,
    format_age,
    format_clock,
    format_distance,
)
from bris.services.synthetic.core import camera_loop

T0 = 1_000 * NS_PER_S
JPEG = camera_loop(m.CameraId.FOB, frames=1)[0]


def s(seconds: float) -> int:
    return T0 + round(seconds * NS_PER_S)


def header(seq: int = 0) -> Header:
    return Header(source="test", seq=seq, stamp_ns=0)


def frame(camera: m.CameraId = m.CameraId.FOB, seq: int = 0) -> m.ImageFrame:
    return m.ImageFrame(
        header=header(seq),
        camera=camera,
        encoding=m.ImageEncoding.JPEG,
        width_px=640,
        height_px=480,
        data=JPEG,
    )


def assessment(
    distance_m: float | None = 0.02, zone: m.Zone = m.Zone.II, cue: m.Cue = m.Cue.MAINTAIN
) -> m.AirwayAssessment:
    return m.AirwayAssessment(
        header=header(),
        frame_seq=0,
        frame_stamp_ns=0,
        carina_distance_m=distance_m,
        zone=zone,
        cue=cue,
        lumen_center_px=np.array([400.0, 300.0]),
        misalignment_px=np.array([80.0, 60.0]),
        confidence=0.9,
        carina_detected=True,
        backend="test",
    )


def safety(latched: bool, level: m.SafetyLevel = m.SafetyLevel.ARMED) -> m.SafetyState:
    return m.SafetyState(header=header(), level=level, estop_latched=latched)


def phase(current: m.Phase, *allowed: m.Phase) -> m.ProcedurePhase:
    return m.ProcedurePhase(header=header(), phase=current, entered_ns=0, allowed_next=allowed)


def fault(code: str, active: bool, severity: m.Severity = m.Severity.ERROR) -> m.Fault:
    return m.Fault(
        header=header(),
        code=code,
        severity=severity,
        component="arm-driver",
        message=f"{code} happened",
        active=active,
    )


@pytest.fixture
def core() -> ConsoleCore:
    return ConsoleCore(ConsoleLimits())


def test_formatting() -> None:
    assert format_distance(None) == "—"
    assert format_distance(0.0234) == "2.3 cm"
    assert format_distance(0.0) == "0.0 cm"
    assert format_age(None) == "never received"
    assert format_age(0.34) == "0.3 s"
    assert format_age(42.0) == "42 s"
    assert format_age(600.0) == "10 min"
    assert format_age(7200.0) == "2 h"
    assert format_clock(75.3) == "1:15.3"
    assert format_clock(-1.0) == "0:00.0"


def test_streams_are_missing_then_live_then_stale(core: ConsoleCore) -> None:
    view = core.view(s(0))
    assert view.fob.stream.status is Status.MISSING
    assert view.fob.source == "none" and view.fob.image is None
    assert view.guidance.stream.status is Status.MISSING
    assert view.estop.state is EStopState.UNKNOWN

    core.put(Stream.FOB, frame(), s(0))
    live = core.view(s(0.4))
    assert live.fob.stream.status is Status.LIVE and live.fob.source == "raw"
    stale = core.view(s(0.6))
    assert stale.fob.stream.status is Status.STALE
    assert stale.fob.stream.age_text == "0.6 s"
    # The stale picture is still offered (greyed on the page), never dropped silently.
    assert stale.fob.image is not None


def test_wrong_message_type_for_a_stream_is_refused(core: ConsoleCore) -> None:
    with pytest.raises(TypeError, match="ImageFrame"):
        core.put(Stream.FOB, assessment(), s(0))


def test_fob_shows_the_overlay_only_while_it_is_live(core: ConsoleCore) -> None:
    core.put(Stream.FOB, frame(seq=1), s(0))
    core.put(Stream.OVERLAY, frame(seq=1), s(0))
    core.put(Stream.ASSESSMENT, assessment(), s(0))
    rendered = core.render(s(0.1))
    assert rendered.view.fob.source == "overlay"
    assert rendered.view.fob.arrow is None  # perception drew its own into the overlay
    token = rendered.pictures["fob"].token
    assert rendered.view.fob.image is not None and rendered.view.fob.image.token == token
    # The overlay stops (perception died); the raw frame keeps coming.
    core.put(Stream.FOB, frame(seq=2), s(1.0))
    core.put(Stream.ASSESSMENT, assessment(), s(1.0))
    later = core.render(s(1.1))
    assert later.view.fob.source == "raw"
    assert later.view.fob.arrow == later.view.guidance.arrow is not None
    assert later.view.fob.stream.status is Status.LIVE
    assert later.pictures["fob"].token != token


def test_stale_overlay_still_beats_nothing(core: ConsoleCore) -> None:
    core.put(Stream.OVERLAY, frame(), s(0))
    view = core.view(s(2.0))
    assert view.fob.source == "overlay" and view.fob.stream.status is Status.STALE


def test_guidance_live_has_arrow_stale_has_none(core: ConsoleCore) -> None:
    core.put(Stream.ASSESSMENT, assessment(0.021, m.Zone.II, m.Cue.MAINTAIN), s(0))
    live = core.view(s(0.1)).guidance
    assert live.stream.status is Status.LIVE
    assert live.zone is m.Zone.II and "Zone II" in live.zone_label
    assert live.cue_label == "MAINTAIN POSITION"
    assert live.distance_text == "2.1 cm"
    assert live.arrow is not None
    # v = C_lumen − C_cam: the arrow runs from the camera centre to the lumen.
    assert live.arrow.from_px == (320.0, 240.0)
    assert live.arrow.to_px == (400.0, 300.0)
    assert live.arrow.length_px == 100.0

    core.put(Stream.FOB, frame(), s(0.6))
    stale_view = core.view(s(0.6))
    stale = stale_view.guidance
    assert stale.stream.status is Status.STALE
    assert stale.arrow is None and stale_view.fob.arrow is None
    assert stale.zone is m.Zone.II  # the last values, shown greyed by the page


def test_unknown_distance_and_no_lumen(core: ConsoleCore) -> None:
    a = assessment(None, m.Zone.UNKNOWN, m.Cue.NONE).model_copy(
        update={"lumen_center_px": None, "misalignment_px": None}
    )
    core.put(Stream.ASSESSMENT, a, s(0))
    g = core.view(s(0)).guidance
    assert g.distance_text == "—" and g.cue_label == "NO GUIDANCE" and g.arrow is None


def test_zone_follows_the_assessment(core: ConsoleCore) -> None:
    zones = []
    for i, (d, zone, cue) in enumerate(
        [
            (0.06, m.Zone.I, m.Cue.ADVANCE),
            (0.02, m.Zone.II, m.Cue.MAINTAIN),
            (0.005, m.Zone.III, m.Cue.WITHDRAW),
        ]
    ):
        core.put(Stream.ASSESSMENT, assessment(d, zone, cue), s(i))
        zones.append(core.view(s(i)).guidance.zone)
    assert zones == [m.Zone.I, m.Zone.II, m.Zone.III]


def test_bad_data_shows_while_rejections_rise(core: ConsoleCore) -> None:
    core.set_rejected(Stream.MOUTHPIECE, 0, s(0))
    assert not core.view(s(0)).mouthpiece.stream.bad_data
    core.set_rejected(Stream.MOUTHPIECE, 3, s(1))
    view = core.view(s(2))
    assert view.mouthpiece.stream.bad_data and view.mouthpiece.stream.rejected == 3
    core.set_rejected(Stream.MOUTHPIECE, 3, s(3))  # no new rejections
    assert not core.view(s(7)).mouthpiece.stream.bad_data
    # Bad data on the overlay stream marks the FOB panel, even while it shows raw frames.
    core.put(Stream.FOB, frame(), s(7))
    core.set_rejected(Stream.OVERLAY, 1, s(7))
    fob = core.view(s(7)).fob
    assert fob.source == "raw" and fob.stream.bad_data


def test_estop_confirmed_only_by_a_safety_state_after_the_press(core: ConsoleCore) -> None:
    core.put(Stream.SAFETY, safety(False), s(0))
    assert core.view(s(0)).estop.state is EStopState.IDLE
    fields = core.press_estop("viewer", s(1))
    assert fields == {"engaged": True, "reason": "console e-stop button", "operator": "viewer"}
    assert core.view(s(1)).estop.state is EStopState.SENT
    # An old SafetyState saying "latched" (from before the press) does not confirm it.
    core.put(Stream.SAFETY, safety(True), s(0.99))
    assert core.view(s(1.1)).estop.state is EStopState.SENT
    core.put(Stream.SAFETY, safety(True, m.SafetyLevel.ESTOP), s(1.2))
    view = core.view(s(1.2))
    assert view.estop.state is EStopState.LATCHED
    assert "confirmed" in view.estop.text


def test_estop_unconfirmed_when_the_supervisor_is_silent(core: ConsoleCore) -> None:
    core.press_estop("viewer", s(0))
    assert core.view(s(0.5)).estop.state is EStopState.SENT
    view = core.view(s(1.5))
    assert view.estop.state is EStopState.UNCONFIRMED
    assert "NOT CONFIRMED" in view.estop.text and "physical" in view.estop.text


def test_estop_unconfirmed_when_the_supervisor_says_not_latched(core: ConsoleCore) -> None:
    core.press_estop("viewer", s(0))
    for t in (0.3, 0.6, 0.9, 1.2):
        core.put(Stream.SAFETY, safety(False), s(t))
    view = core.view(s(1.2))
    assert view.estop.state is EStopState.UNCONFIRMED
    assert "reports no latch" in view.estop.text


def test_estop_reset_flow(core: ConsoleCore) -> None:
    with pytest.raises(ActionRefusedError, match="no latched"):
        core.request_reset("alice", s(0))
    core.press_estop("viewer", s(0))
    core.put(Stream.SAFETY, safety(True, m.SafetyLevel.ESTOP), s(0.1))
    assert core.view(s(0.1)).estop.state is EStopState.LATCHED
    fields = core.request_reset("alice", s(1))
    assert fields["engaged"] is False and fields["operator"] == "alice"
    assert core.view(s(1)).estop.state is EStopState.RESET_SENT
    core.put(Stream.SAFETY, safety(True, m.SafetyLevel.ESTOP), s(1.1))  # not yet
    assert core.view(s(1.1)).estop.state is EStopState.RESET_SENT
    core.put(Stream.SAFETY, safety(False), s(1.2))
    assert core.view(s(1.2)).estop.state is EStopState.IDLE


def test_estop_reset_not_accepted(core: ConsoleCore) -> None:
    core.put(Stream.SAFETY, safety(True, m.SafetyLevel.ESTOP), s(0))
    core.request_reset("alice", s(0))
    for t in (0.5, 1.0, 1.5, 2.0, 2.5):
        core.put(Stream.SAFETY, safety(True, m.SafetyLevel.ESTOP), s(t))
    view = core.view(s(2.5))
    assert view.estop.state is EStopState.LATCHED and "not accepted" in view.estop.text


def test_estops_from_others_are_listed(core: ConsoleCore) -> None:
    estop = m.EStop(header=header(), engaged=True, reason="pedal", operator="operator-b")
    core.put_estop(estop, s(0))
    last = core.view(s(2)).estop.last_seen
    assert last is not None and "operator-b" in last and "pedal" in last


def test_replay_refuses_actions() -> None:
    core = ConsoleCore(ConsoleLimits(), mode="replay")
    assert not core.view(s(0)).actions_enabled
    with pytest.raises(ActionRefusedError, match="replay"):
        core.press_estop("viewer", s(0))
    with pytest.raises(ActionRefusedError, match="replay"):
        core.request_phase(m.Phase.NAVIGATION, "alice", s(0))


def test_phase_view_and_confirmations(core: ConsoleCore) -> None:
    with pytest.raises(ActionRefusedError, match="no procedure phase"):
        core.request_phase(m.Phase.NAVIGATION, "alice", s(0))
    core.put(Stream.PHASE, phase(m.Phase.FINE_ALIGNMENT, m.Phase.NAVIGATION, m.Phase.ABORTED), s(0))
    view = core.view(s(0)).phase
    assert view.phase is m.Phase.FINE_ALIGNMENT and view.label.startswith("Fine alignment")
    assert [c.phase for c in view.allowed_next] == [m.Phase.NAVIGATION, m.Phase.ABORTED]
    assert core.request_phase(m.Phase.NAVIGATION, "alice", s(0.5)) == {
        "target": m.Phase.NAVIGATION,
        "operator": "alice",
    }
    with pytest.raises(ActionRefusedError, match="not an allowed next step"):
        core.request_phase(m.Phase.RAILROADING, "alice", s(0.5))
    with pytest.raises(ActionRefusedError, match="stale"):
        core.request_phase(m.Phase.NAVIGATION, "alice", s(2.0))


def test_faults_active_cleared_and_forgotten(core: ConsoleCore) -> None:
    core.put_fault(fault("estop_latched", True, m.Severity.CRITICAL), s(0))
    core.put_fault(fault("command_deadline", True, m.Severity.WARNING), s(0.5))
    view = core.view(s(1))
    assert faults_in(view.faults) == ["arm-driver/estop_latched", "arm-driver/command_deadline"]
    core.put_fault(fault("estop_latched", True, m.Severity.CRITICAL), s(1.5))  # a repeat
    assert core.view(s(1.9)).faults[0].age_text == "1.9 s"  # since it was raised
    core.put_fault(fault("estop_latched", False), s(2))
    view = core.view(s(3))
    assert faults_in(view.faults) == ["arm-driver/command_deadline"]
    assert faults_in(view.faults, active=False) == ["arm-driver/estop_latched"]
    assert view.faults[-1].age_text == "1.0 s"  # since it cleared
    # A clear for a fault never seen active lists nothing.
    core.put_fault(fault("never_seen", False), s(3))
    assert len(core.view(s(3)).faults) == 2
    # Cleared faults go after fault_cleared_keep_s.
    assert faults_in(core.view(s(13)).faults, active=False) == []


def test_services_from_health_and_liveliness(core: ConsoleCore) -> None:
    health = m.ServiceHealth(
        header=header(),
        service="camera",
        state=m.HealthState.RUNNING,
        uptime_s=1.0,
        loop_rate_hz=199.6,
        deadline_misses=2,
        streams=(
            m.StreamHealth(key="k", direction="out", count=5, rate_hz=30.0, dropped=4, rejected=1),
        ),
    )
    core.put_health(health, s(0))
    core.put_alive("camera", True)
    core.put_alive("sim", True)
    rows = {v.name: v for v in core.view(s(1)).services}
    assert rows["camera"].status is Status.LIVE and rows["camera"].alive is True
    assert rows["camera"].loop_rate_hz == 199.6 and rows["camera"].dropped == 4
    assert rows["sim"].status is Status.MISSING and rows["sim"].state is None
    core.put_alive("camera", False)
    rows = {v.name: v for v in core.view(s(4)).services}
    assert rows["camera"].alive is False and rows["camera"].status is Status.STALE


def test_backbone_two_views_in_millimetres(core: ConsoleCore) -> None:
    points = np.zeros((m.BACKBONE_POINTS, 3))
    points[:, 2] = np.linspace(0.0, 0.12, m.BACKBONE_POINTS)
    points[:, 0] = np.linspace(0.0, 0.01, m.BACKBONE_POINTS)
    points[:, 1] = -np.linspace(0.0, 0.02, m.BACKBONE_POINTS)
    core.put(Stream.BACKBONE, m.Backbone(header=header(), points_m=points), s(0))
    b = core.view(s(0)).backbone
    assert b.stream.status is Status.LIVE
    assert len(b.side_mm) == len(b.top_mm) == m.BACKBONE_POINTS
    assert b.side_mm[-1] == (120.0, 10.0)
    assert b.top_mm[-1] == (120.0, -20.0)
    assert b.tip_mm == (10.0, -20.0, 120.0)


def test_view_serialises_to_json(core: ConsoleCore) -> None:
    core.put(Stream.FOB, frame(), s(0))
    core.put(Stream.ASSESSMENT, assessment(), s(0))
    text = core.view(s(0)).model_dump_json()
    assert '"zone":"II"' in text and '"status":"live"' in text


def test_no_arrow_on_a_stale_frame_even_with_live_guidance(core: ConsoleCore) -> None:
    core.put(Stream.FOB, frame(), s(0))
    core.put(Stream.ASSESSMENT, assessment(), s(0.9))
    view = core.view(s(1.0))
    assert view.guidance.arrow is not None  # the guidance itself is live
    assert view.fob.stream.status is Status.STALE
    assert view.fob.arrow is None  # but it is not drawn onto a frozen picture
