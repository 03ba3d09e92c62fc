"""The supervisor's pure core, table-driven: transitions, every gate rule, faults."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.services.supervisor.core import (
    PERMITS,
    TRANSITIONS,
    Decision,
    Now,
    Request,
    RequestMessage,
    Stream,
    SupervisorCore,
    SupervisorSettings,
    Tendons,
    allowed_next,
    permit_rows,
)

P = m.Phase
V = m.Verdict
MS = 1_000_000
WALL0 = 1_700_000_000_000_000_000
SERVICES = ("tendon-driver", "linear-driver", "arm-driver", "teleop", "perception", "mpc")


def axis_state(position_m: float = 0.1, velocity_m_s: float = 0.0) -> m.AxisState:
    return m.AxisState(
        position_m=position_m,
        velocity_m_s=velocity_m_s,
        homed=True,
        moving=velocity_m_s != 0.0,
        at_limit=False,
    )


@dataclass
class Rig:
    """A core with a manual time line, message builders and feeds of every stream."""

    settings: SupervisorSettings = field(default_factory=SupervisorSettings)
    t_ns: int = 0
    seqs: dict[str, itertools.count[int]] = field(default_factory=dict)
    frames: itertools.count[int] = field(default_factory=itertools.count)

    def __post_init__(self) -> None:
        self.core = SupervisorCore(self.settings, self.now)

    @property
    def now(self) -> Now:
        return Now(self.t_ns, WALL0 + self.t_ns)

    def advance(self, ms: float) -> None:
        self.t_ns += round(ms * MS)

    def header(self, source: str, key: str = "", seq: int | None = None) -> Header:
        counter = self.seqs.setdefault(f"{source}/{key}", itertools.count())
        return Header(
            source=source, seq=next(counter) if seq is None else seq, stamp_ns=self.now.wall_ns
        )

    # -- streams -------------------------------------------------------------------------
    def arm(self, services: tuple[str, ...] = SERVICES) -> None:
        for s in services:
            self.core.on_alive(s, True)

    def feed(
        self,
        *,
        frame_seq: int | None = None,
        frame_age_ms: float = 0.0,
        zone: m.Zone = m.Zone.II,
        cue: m.Cue = m.Cue.ADVANCE,
        distance_m: float | None = 0.05,
        confidence: float = 0.9,
        mpc: m.MpcStatus | None = m.MpcStatus.OK,
        fob_velocity_m_s: float = 0.0,
        backbone: bool = True,
        assessment: bool = True,
    ) -> None:
        """One fresh sample of every stream (those asked for)."""
        now = self.now
        if backbone:
            self.core.on_backbone(
                m.Backbone(
                    header=self.header("sim", "bb"), points_m=np.zeros((m.BACKBONE_POINTS, 3))
                ),
                now,
            )
        if assessment:
            self.core.on_assessment(
                m.AirwayAssessment(
                    header=self.header("perception", "as"),
                    frame_seq=next(self.frames) if frame_seq is None else frame_seq,
                    frame_stamp_ns=now.wall_ns - round(frame_age_ms * MS),
                    carina_distance_m=distance_m,
                    zone=zone,
                    cue=cue,
                    lumen_center_px=None,
                    misalignment_px=None,
                    confidence=confidence,
                    carina_detected=distance_m is not None,
                    backend="test",
                ),
                now,
            )
        if mpc is not None:
            self.core.on_mpc_diagnostics(
                m.MpcDiagnostics(
                    header=self.header("mpc", "diag"),
                    solve_time_s=0.001,
                    cost=0.0,
                    status=mpc,
                    iterations=1,
                    deadline_misses=0,
                    horizon=10,
                ),
                now,
            )
        self.core.on_linear_state(
            m.LinearAxesState(
                header=self.header("linear-driver", "ls"),
                fob_insertion=axis_state(0.1, fob_velocity_m_s),
                et_advance=axis_state(0.05),
                connected=True,
            ),
            now,
        )

    def arm_state(
        self,
        at: str | None,
        *,
        moving_to: str | None = None,
        mode: m.ArmMode = m.ArmMode.IDLE,
        age_ms: float = 0.0,
    ) -> None:
        """One arm state: at a waypoint (or none), maybe moving to one; stamped age_ms ago."""
        h = self.header("arm-driver", "arm")
        self.core.on_arm_state(
            m.ArmState(
                header=h.model_copy(update={"stamp_ns": h.stamp_ns - round(age_ms * MS)}),
                position_m=np.array([0.5, 0.0, 0.25]),
                orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                linear_velocity_m_s=np.zeros(3),
                mode=mode,
                waypoint=moving_to,
                at_waypoint=at,
            ),
            self.now,
        )

    def ready(self, phase: m.Phase = P.NAVIGATION, **feed: Any) -> None:
        self.arm()
        self.feed(**feed)
        self.core.phase = phase

    # -- requests ------------------------------------------------------------------------
    def request(self, request: Request, msg: RequestMessage) -> Decision:
        return self.core.on_request(request, msg, self.now)

    def tendon(self, torque: tuple[float, ...], source: str = "mpc", **h: Any) -> Decision:
        msg = m.TendonCommand(header=self.header(source, "td", **h), torque_nm=np.array(torque))
        return self.request(Request.TENDON, msg)

    def linear(
        self,
        axis: m.AxisId,
        velocity_m_s: float | None,
        source: str = "teleop",
        mode: m.AxisMode = m.AxisMode.VELOCITY,
        position_m: float | None = None,
    ) -> Decision:
        msg = m.LinearAxisCommand(
            header=self.header(source, "ln"),
            axis=axis,
            mode=mode,
            velocity_m_s=velocity_m_s,
            position_m=position_m,
        )
        return self.request(Request.LINEAR, msg)

    def arm_velocity(
        self, v: tuple[float, float, float], source: str = "teleop", w: float = 0.0
    ) -> Decision:
        msg = m.ArmVelocityCommand(
            header=self.header(source, "av"),
            linear_velocity_m_s=np.array(v),
            angular_velocity_rad_s=np.array([0.0, 0.0, w]),
        )
        return self.request(Request.ARM_VELOCITY, msg)

    def waypoint(self, name: str = "face", speed: float | None = None) -> Decision:
        msg = m.ArmWaypointGoal(
            header=self.header("teleop", "wp"), waypoint=name, max_speed_m_s=speed
        )
        return self.request(Request.ARM_WAYPOINT, msg)

    def action(self, kind: m.DeviceActionKind, targets: tuple[int, ...] = (0,)) -> Decision:
        msg = m.DeviceAction(header=self.header("console", "ac"), action=kind, targets=targets)
        return self.request(Request.TENDON_ACTION, msg)

    def phase_request(self, target: m.Phase, source: str = "console") -> bool:
        msg = m.PhaseRequest(header=self.header(source, "ph"), target=target, operator="a")
        return self.core.on_phase_request(msg, self.now).accepted

    def estop(self, engaged: bool, source: str = "console") -> bool:
        msg = m.EStop(header=self.header(source, "es"), engaged=engaged, reason="t", operator="b")
        return self.core.on_estop(msg, self.now)


ET = m.AxisId.ET_ADVANCE
FOB = m.AxisId.FOB_INSERTION


# --- the state machine --------------------------------------------------------------------


def test_every_phase_has_transitions_and_abort_from_all_but_terminal() -> None:
    assert set(TRANSITIONS) == set(P) == set(PERMITS)
    for phase in P:
        nxt = allowed_next(phase)
        assert (P.ABORTED in nxt) is (phase not in (P.COMPLETE, P.ABORTED))
    assert len(permit_rows()) == len(P)


def test_the_whole_procedure_in_order() -> None:
    rig = Rig()
    rig.arm()
    rig.feed(distance_m=0.06)
    steps = [P.APPROACH, P.FINE_ALIGNMENT, P.NAVIGATION]
    assert rig.phase_request(P.APPROACH)
    rig.arm_state("approach")
    for target in steps[1:]:
        assert rig.phase_request(target), target
    changes, _ = rig.core.step(rig.now)  # the requested ones are reported too
    assert [c.phase for c in changes] == steps
    # navigation → target_reached on its own: fresh Zone II within 2 cm ± 5 mm, for the
    # dwell (one frame at the target is not a placement)
    dwell_ms = rig.core.settings.target_dwell_s * 1000
    rig.advance(20)
    rig.feed(distance_m=0.021, cue=m.Cue.MAINTAIN)
    assert rig.core.step(rig.now)[0] == []
    assert not rig.phase_request(P.TARGET_REACHED)  # asked for: not yet either
    for _ in range(round(dwell_ms / 20) - 1):
        rig.advance(20)
        rig.feed(distance_m=0.021, cue=m.Cue.MAINTAIN)
        assert rig.core.step(rig.now)[0] == []
    rig.advance(20)
    rig.feed(distance_m=0.021, cue=m.Cue.MAINTAIN)
    changes, _ = rig.core.step(rig.now)
    assert [c.phase for c in changes] == [P.TARGET_REACHED]
    assert "mm to the carina" in changes[0].reason
    for target in (P.FOB_HOLD, P.RAILROADING, P.FOB_WITHDRAWAL, P.ARM_RETRACTION):
        assert rig.phase_request(target), target
    rig.arm_state("home")
    assert rig.phase_request(P.COMPLETE)
    assert rig.core.phase is P.COMPLETE
    assert allowed_next(P.COMPLETE) == (P.IDLE,)


def test_target_reached_needs_the_target_held_without_a_break() -> None:
    rig = Rig()
    rig.arm()
    rig.feed(distance_m=0.06)
    rig.core.phase = P.NAVIGATION
    dwell = round(rig.core.settings.target_dwell_s * 1000 / 20)  # assessments at 50 Hz

    def at_target(frames: int, **feed: Any) -> list[P]:
        seen = []
        for _ in range(frames):
            rig.advance(20)
            rig.feed(distance_m=0.021, cue=m.Cue.MAINTAIN, **feed)
            seen += [c.phase for c in rig.core.step(rig.now)[0]]
        return seen

    assert at_target(dwell - 2) == []
    rig.advance(20)
    rig.feed(distance_m=0.035, cue=m.Cue.MAINTAIN)  # one frame off the target: start over
    assert at_target(dwell - 2) == []
    assert at_target(1, confidence=0.3) == []  # not confident: start over too
    assert at_target(dwell) == []  # the first of these starts the dwell, the last is 20 ms short
    why = rig.core.guard(P.TARGET_REACHED, rig.now)
    assert why is not None and "for 0.5 s" in why
    assert at_target(1) == [P.TARGET_REACHED]


@pytest.mark.parametrize(
    ("phase", "target", "feed", "why"),
    [
        (P.IDLE, P.NAVIGATION, {}, "is not a transition"),
        (P.APPROACH, P.RAILROADING, {}, "is not a transition"),
        (P.COMPLETE, P.ABORTED, {}, "is not a transition"),
        (P.FINE_ALIGNMENT, P.NAVIGATION, {"backbone": False}, "fresh backbone"),
        (P.NAVIGATION, P.TARGET_REACHED, {"distance_m": 0.05}, "within tolerance"),
        (P.NAVIGATION, P.TARGET_REACHED, {"zone": m.Zone.I, "distance_m": 0.02}, "Zone II"),
        (P.TARGET_REACHED, P.FOB_HOLD, {"assessment": False}, "Zone II"),
        (P.TARGET_REACHED, P.FOB_HOLD, {"confidence": 0.1}, "Zone II"),
        (P.FOB_HOLD, P.RAILROADING, {"fob_velocity_m_s": 0.002}, "FOB held"),
    ],
)
def test_guards_refuse_transitions(
    phase: m.Phase, target: m.Phase, feed: dict[str, Any], why: str
) -> None:
    rig = Rig()
    rig.arm()
    rig.advance(1000)  # nothing from the start is fresh any more
    rig.feed(**feed)
    rig.core.phase = phase
    reason = rig.core.guard(target, rig.now)
    assert reason is not None and why in reason
    assert not rig.phase_request(target)
    assert rig.core.phase is phase


#: (from, to, the waypoint the arm must be at): the two transitions with an arm guard.
ARM_GUARDED = [(P.APPROACH, P.FINE_ALIGNMENT, "approach"), (P.ARM_RETRACTION, P.COMPLETE, "home")]


@pytest.mark.parametrize(("phase", "target", "waypoint"), ARM_GUARDED)
@pytest.mark.parametrize(
    ("arm", "why"),
    [
        (None, "(no arm state)"),
        ({"at": None, "moving_to": "WP", "mode": m.ArmMode.WAYPOINT}, "at none, moving to 'WP'"),
        ({"at": None, "mode": m.ArmMode.VELOCITY}, "at none, mode velocity"),  # stopped near
        ({"at": "OTHER"}, "it is at 'OTHER'"),  # stopped at the other waypoint
        ({"at": "WP", "age_ms": 1000.0}, "(no arm state)"),  # stamped long ago: not taken
    ],
)
def test_arm_guard_refuses_unless_the_arm_is_at_the_waypoint(
    phase: m.Phase, target: m.Phase, waypoint: str, arm: dict[str, Any] | None, why: str
) -> None:
    other = {"approach": "home", "home": "approach"}[waypoint]
    rig = Rig()
    rig.ready(phase)
    if arm is not None:
        named = {"WP": waypoint, "OTHER": other}
        fields = {k: named.get(v, v) if isinstance(v, str) else v for k, v in arm.items()}
        rig.arm_state(**fields)
    why = why.replace("WP", waypoint).replace("OTHER", other)
    reason = rig.core.guard(target, rig.now)
    assert reason is not None
    assert reason.startswith(f"{target.value} needs the arm at waypoint {waypoint!r}")
    assert why in reason
    assert not rig.phase_request(target)
    assert rig.core.phase is phase
    rig.advance(20)
    rig.arm_state(waypoint)  # arrived: stopped there, nothing under way
    assert rig.core.guard(target, rig.now) is None
    assert rig.phase_request(target)
    assert rig.core.phase is target


@pytest.mark.parametrize(("phase", "target", "waypoint"), ARM_GUARDED)
def test_arm_guard_needs_a_fresh_arm_state(phase: m.Phase, target: m.Phase, waypoint: str) -> None:
    rig = Rig()
    rig.ready(phase)
    rig.arm_state(waypoint)
    deadline_ms = rig.core.settings.deadlines.arm_state_s * 1000
    rig.advance(deadline_ms)  # exactly at the deadline: still fresh
    assert rig.core.guard(target, rig.now) is None
    rig.advance(1)
    reason = rig.core.guard(target, rig.now)
    assert reason is not None and "(arm state stale)" in reason
    assert not rig.phase_request(target)
    rig.arm_state(waypoint)
    assert rig.phase_request(target)


@pytest.mark.parametrize(("phase", "target", "waypoint"), ARM_GUARDED)
def test_a_phase_left_by_an_arm_guard_reports_its_arm_state_stale(
    phase: m.Phase, target: m.Phase, waypoint: str
) -> None:
    rig = Rig()
    rig.ready(phase)
    assert "arm_state:missing" in rig.core.stale_streams(rig.now)
    rig.arm_state(waypoint)
    assert not any(s.startswith("arm_state") for s in rig.core.stale_streams(rig.now))
    rig.advance(rig.core.settings.deadlines.arm_state_s * 1000 + 1)
    assert "arm_state:stale" in rig.core.stale_streams(rig.now)
    rig.core.phase = target  # past the guard: the arm state is no longer needed
    assert not any(s.startswith("arm_state") for s in rig.core.stale_streams(rig.now))


def test_arm_guard_follows_the_newest_arm_state_and_the_configured_names() -> None:
    rig = Rig(SupervisorSettings(approach_waypoint="mouthpiece"))
    rig.ready(P.APPROACH)
    rig.arm_state("approach")  # the default's name: not the one configured
    reason = rig.core.guard(P.FINE_ALIGNMENT, rig.now)
    assert reason == "fine_alignment needs the arm at waypoint 'mouthpiece' (it is at 'approach')"
    rig.advance(20)
    rig.arm_state("mouthpiece")
    assert rig.core.guard(P.FINE_ALIGNMENT, rig.now) is None
    rig.advance(20)
    rig.arm_state(None, mode=m.ArmMode.VELOCITY)  # moved off again: the newest state counts
    assert not rig.phase_request(P.FINE_ALIGNMENT)


def test_arm_guard_is_only_on_its_two_transitions() -> None:
    """No arm state at all: every other move forward still goes (its own guards hold)."""
    rig = Rig()
    rig.ready(P.IDLE, distance_m=0.021)
    assert rig.phase_request(P.APPROACH)
    for phase, target in [
        (P.FINE_ALIGNMENT, P.NAVIGATION),
        (P.FINE_ALIGNMENT, P.APPROACH),
        (P.FOB_WITHDRAWAL, P.ARM_RETRACTION),
        (P.COMPLETE, P.IDLE),
        (P.APPROACH, P.ABORTED),
        (P.ARM_RETRACTION, P.ABORTED),
    ]:
        rig.core.phase = phase
        assert rig.core.guard(target, rig.now) is None, (phase, target)


def test_only_abort_while_not_armed_or_estopped() -> None:
    rig = Rig()
    rig.feed()
    assert not rig.phase_request(P.APPROACH)  # disarmed
    rig.arm()
    assert rig.estop(True)
    assert not rig.phase_request(P.APPROACH)
    assert rig.phase_request(P.ABORTED)
    assert rig.core.phase is P.ABORTED


@pytest.mark.parametrize("phase", sorted(set(P) - {P.COMPLETE, P.ABORTED}))
def test_abort_from_anywhere(phase: m.Phase) -> None:
    rig = Rig()
    rig.ready(phase)
    assert rig.phase_request(P.ABORTED)
    assert rig.core.phase is P.ABORTED


@pytest.mark.parametrize("phase", [P.TARGET_REACHED, P.FOB_HOLD, P.RAILROADING])
def test_zone_iii_sends_the_procedure_back_to_navigation(phase: m.Phase) -> None:
    rig = Rig()
    rig.ready(phase, zone=m.Zone.III, cue=m.Cue.WITHDRAW, distance_m=0.005)
    changes, faults = rig.core.step(rig.now)
    assert [c.phase for c in changes] == [P.NAVIGATION]
    assert "zone III" in changes[0].reason
    assert any(f.code == "zone_iii" and f.active for f in faults)


def test_phase_request_from_a_forged_source_is_refused_and_reported() -> None:
    rig = Rig()
    rig.ready(P.IDLE)
    assert not rig.phase_request(P.APPROACH, source="mallory")
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "forged_source" for f in faults)


# --- safety level, arming, e-stop ---------------------------------------------------------


def test_disarmed_until_every_expected_service_then_fault_on_loss() -> None:
    rig = Rig()
    assert rig.core.level() is m.SafetyLevel.DISARMED
    rig.arm(SERVICES[:-1])
    assert rig.core.level() is m.SafetyLevel.DISARMED
    assert rig.core.safety_state(rig.now)["missing_services"] == ("mpc",)
    rig.arm()
    assert rig.core.level() is m.SafetyLevel.ARMED
    rig.core.on_alive("mpc", False)  # the MPC degrades (fallback), not a fault
    assert rig.core.level() is m.SafetyLevel.ARMED
    rig.core.on_alive("tendon-driver", False)
    assert rig.core.level() is m.SafetyLevel.FAULT


@pytest.mark.parametrize("level", ["disarmed", "fault"])
def test_not_armed_approves_only_stops(level: str) -> None:
    rig = Rig()
    rig.feed()
    if level == "fault":
        rig.arm()
        rig.core.on_alive("arm-driver", False)
    rig.core.phase = P.NAVIGATION
    assert rig.arm_velocity((0.0, 0.0, 0.0)).verdict is V.APPROVED
    assert rig.linear(ET, None, mode=m.AxisMode.STOP).verdict is V.APPROVED
    assert rig.action(m.DeviceActionKind.TORQUE_OFF).verdict is V.APPROVED
    for decision in (
        rig.arm_velocity((0.001, 0.0, 0.0)),
        rig.tendon((0.01, 0.0, 0.0, 0.0)),
        rig.linear(FOB, -0.001, source="mpc"),
        rig.waypoint(),
        rig.action(m.DeviceActionKind.TORQUE_ON),
    ):
        assert decision.verdict is V.REFUSED
        assert level in decision.reason


def test_estop_latches_refuses_everything_until_reset_from_an_allowed_source() -> None:
    rig = Rig()
    rig.ready()
    assert rig.tendon((0.05, 0, 0, 0)).verdict is V.APPROVED
    assert rig.estop(True, source="anyone")  # anyone may engage
    assert rig.core.level() is m.SafetyLevel.ESTOP
    for decision in (
        rig.arm_velocity((0.0, 0.0, 0.0)),
        rig.tendon((0.05, 0, 0, 0)),
        rig.linear(ET, None, mode=m.AxisMode.STOP),
    ):
        assert decision.verdict is V.REFUSED and decision.reason == "e-stop latched"
    rig.advance(5000)  # time never releases it
    rig.feed()
    assert rig.core.level() is m.SafetyLevel.ESTOP
    assert not rig.estop(False, source="teleop")  # not a reset source
    _, faults = rig.core.step(rig.now)
    assert {f.code for f in faults} >= {"estop_latched", "estop_reset_refused"}
    assert rig.estop(False, source="console")
    assert rig.core.level() is m.SafetyLevel.ARMED
    decision = rig.tendon((0.05, 0, 0, 0))
    assert decision.verdict is V.APPROVED
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "estop_latched" and not f.active for f in faults)


# --- the gate table -----------------------------------------------------------------------

ARM_CASES = [
    # phase, requested speed, verdict, approved speed
    (P.IDLE, 0.04, V.APPROVED, 0.04),
    (P.APPROACH, 0.2, V.CLAMPED, 0.05),
    (P.FINE_ALIGNMENT, 0.02, V.CLAMPED, 0.01),
    (P.NAVIGATION, 0.02, V.CLAMPED, 0.005),
    (P.TARGET_REACHED, 0.004, V.APPROVED, 0.004),
    (P.FOB_HOLD, 0.001, V.REFUSED, None),
    (P.RAILROADING, 0.001, V.REFUSED, None),
    (P.FOB_WITHDRAWAL, 0.001, V.REFUSED, None),
    (P.ARM_RETRACTION, 0.1, V.CLAMPED, 0.05),
    (P.ABORTED, 0.1, V.CLAMPED, 0.01),
    (P.NAVIGATION, 0.6, V.REFUSED, None),  # out of range: refused, not clamped
]


@pytest.mark.parametrize(("phase", "speed", "verdict", "approved"), ARM_CASES)
def test_arm_velocity_by_phase(
    phase: m.Phase, speed: float, verdict: m.Verdict, approved: float | None
) -> None:
    rig = Rig()
    rig.ready(phase)
    d = rig.arm_velocity((0.0, speed, 0.0))
    assert d.verdict is verdict, d.reason
    if approved is None:
        assert d.fields is None
    else:
        assert d.fields is not None
        v = d.fields["linear_velocity_m_s"]
        assert np.allclose(v, [0.0, approved, 0.0])  # direction kept, norm limited
    assert rig.arm_velocity((0.0, 0.0, 0.0)).verdict is V.APPROVED  # a stop always


def test_arm_turn_rate_is_clamped() -> None:
    rig = Rig()
    rig.ready(P.APPROACH)
    d = rig.arm_velocity((0.01, 0.0, 0.0), w=1.0)
    assert d.verdict is V.CLAMPED and d.fields is not None
    assert np.isclose(np.linalg.norm(d.fields["angular_velocity_rad_s"]), 0.2)
    assert rig.arm_velocity((0.0, 0.0, 0.0), w=3.0).verdict is V.REFUSED


@pytest.mark.parametrize("phase", list(P))
def test_waypoints_only_in_free_space_phases(phase: m.Phase) -> None:
    rig = Rig()
    rig.ready(phase)
    d = rig.waypoint(speed=1.0)
    if PERMITS[phase].waypoints:
        assert d.verdict is V.CLAMPED and d.fields is not None
        assert d.fields["max_speed_m_s"] == 0.05
    else:
        assert d.verdict is V.REFUSED and "waypoint" in d.reason


@pytest.mark.parametrize("phase", list(P))
def test_tendons_by_phase(phase: m.Phase) -> None:
    rig = Rig()
    rig.ready(P.NAVIGATION)
    assert rig.tendon((0.05, 0.0, 0.0, 0.0)).verdict is V.APPROVED  # held from here
    rig.core.phase = phase
    d = rig.tendon((0.1, 0.0, 0.0, 0.0))
    permit = PERMITS[phase].tendons
    if permit is Tendons.STEER:
        assert d.verdict is V.APPROVED
    elif permit is Tendons.HOLD:
        assert d.verdict is V.CLAMPED and d.fields is not None
        assert np.allclose(d.fields["torque_nm"], [0.05, 0, 0, 0])
    else:
        assert d.verdict is V.REFUSED


@pytest.mark.parametrize(
    ("torque", "verdict", "approved"),
    [
        ((0.1, 0.0, 0.05, 0.0), V.APPROVED, (0.1, 0.0, 0.05, 0.0)),
        ((0.3, 0.0, 0.05, 0.0), V.CLAMPED, (0.18, 0.0, 0.05, 0.0)),
        ((0.6, 0.0, 0.0, 0.0), V.REFUSED, None),
    ],
)
def test_tendon_limits(
    torque: tuple[float, ...], verdict: m.Verdict, approved: tuple[float, ...] | None
) -> None:
    rig = Rig()
    rig.ready()
    d = rig.tendon(torque)
    assert d.verdict is verdict, d.reason
    if approved is not None:
        assert d.fields is not None and np.allclose(d.fields["torque_nm"], approved)


def test_stale_backbone_holds_the_tendons_and_stops_insertion() -> None:
    rig = Rig()
    rig.ready()
    assert rig.tendon((0.05, 0.02, 0, 0)).verdict is V.APPROVED
    rig.advance(150)  # backbone deadline 100 ms
    rig.feed(backbone=False)
    d = rig.tendon((0.12, 0.0, 0, 0))
    assert d.verdict is V.CLAMPED and "backbone stale" in d.reason and d.fields is not None
    assert np.allclose(d.fields["torque_nm"], [0.05, 0.02, 0, 0])
    refused = rig.linear(FOB, -0.001, source="mpc")
    assert refused.verdict is V.REFUSED and "backbone stale" in refused.reason
    assert rig.linear(FOB, None, source="mpc", mode=m.AxisMode.STOP).verdict is V.APPROVED
    assert "backbone:stale" in rig.core.safety_state(rig.now)["stale_streams"]


def test_a_stuck_backbone_publisher_is_stale_too() -> None:
    """Same seq again and again (a dead loop behind a live process) is not fresh."""
    rig = Rig()
    rig.ready()
    bb = m.Backbone(header=rig.header("sim", seq=99), points_m=np.zeros((48, 3)))
    for _ in range(10):
        rig.advance(20)
        rig.core.on_backbone(bb, rig.now)
        rig.feed(backbone=False)
    assert not rig.core.fresh(Stream.BACKBONE, rig.now)
    assert rig.core.streams[Stream.BACKBONE].duplicates == 9  # the first was new


FOB_CASES = [
    # phase, velocity, feed, verdict, reason fragment
    (P.NAVIGATION, 0.005, {}, V.APPROVED, ""),
    (P.NAVIGATION, 0.05, {}, V.CLAMPED, "clamped"),
    (P.NAVIGATION, 0.5, {}, V.REFUSED, "out of range"),
    (P.NAVIGATION, 0.005, {"assessment": False}, V.REFUSED, "no fresh"),
    (P.NAVIGATION, 0.005, {"confidence": 0.2}, V.CLAMPED, "perception unsure: creeping"),
    (P.NAVIGATION, 0.005, {"zone": m.Zone.III, "cue": m.Cue.WITHDRAW}, V.REFUSED, "withdraw"),
    (P.NAVIGATION, 0.005, {"cue": m.Cue.WITHDRAW}, V.REFUSED, "withdraw"),
    (P.NAVIGATION, 0.005, {"cue": m.Cue.NONE}, V.CLAMPED, "cue none: creeping at 30%"),
    (P.NAVIGATION, 0.002, {"cue": m.Cue.MAINTAIN}, V.APPROVED, ""),  # under the creep limit
    (P.NAVIGATION, 0.005, {"cue": m.Cue.MAINTAIN}, V.CLAMPED, "cue maintain: creeping"),
    (P.NAVIGATION, -0.005, {"zone": m.Zone.III, "cue": m.Cue.WITHDRAW}, V.APPROVED, ""),
    (P.NAVIGATION, -0.005, {"assessment": False}, V.APPROVED, ""),
    (P.FINE_ALIGNMENT, 0.005, {}, V.REFUSED, "not permitted"),
    (P.FOB_HOLD, -0.005, {}, V.REFUSED, "not permitted"),
    (P.RAILROADING, 0.005, {}, V.REFUSED, "not permitted"),
    (P.FOB_WITHDRAWAL, -0.005, {}, V.APPROVED, ""),
    (P.FOB_WITHDRAWAL, -0.018, {}, V.APPROVED, ""),  # out through the tube: the screw's top
    (P.FOB_WITHDRAWAL, -0.03, {}, V.CLAMPED, "clamped to 0.0200"),
    (P.NAVIGATION, -0.018, {}, V.CLAMPED, "clamped to 0.0100"),  # backing off: navigation's
    (P.ABORTED, -0.005, {}, V.APPROVED, ""),
    (P.ABORTED, 0.005, {}, V.REFUSED, "not permitted"),
]


@pytest.mark.parametrize(("phase", "velocity", "feed", "verdict", "why"), FOB_CASES)
def test_fob_insertion(
    phase: m.Phase, velocity: float, feed: dict[str, Any], verdict: m.Verdict, why: str
) -> None:
    rig = Rig()
    rig.arm()
    rig.advance(1000)
    rig.feed(**feed)
    rig.core.phase = phase
    d = rig.linear(FOB, velocity, source="mpc")
    assert d.verdict is verdict, d.reason
    assert why in d.reason


ET_CASES = [
    (P.RAILROADING, 0.005, {}, V.APPROVED, ""),
    (P.RAILROADING, 0.05, {}, V.CLAMPED, "clamped"),
    (P.RAILROADING, 0.005, {"cue": m.Cue.MAINTAIN}, V.APPROVED, ""),
    (P.RAILROADING, 0.005, {"zone": m.Zone.I}, V.REFUSED, "only in Zone II"),
    (P.RAILROADING, 0.005, {"zone": m.Zone.III, "cue": m.Cue.WITHDRAW}, V.REFUSED, "withdraw"),
    (P.RAILROADING, 0.005, {"fob_velocity_m_s": 0.002}, V.REFUSED, "FOB held"),
    (P.RAILROADING, 0.005, {"assessment": False}, V.REFUSED, "no fresh"),
    (P.RAILROADING, 0.005, {"confidence": 0.2}, V.REFUSED, "no fresh confident"),
    (P.FOB_HOLD, 0.005, {}, V.REFUSED, "not permitted"),
    (P.NAVIGATION, 0.005, {}, V.REFUSED, "not permitted"),
    (P.NAVIGATION, -0.005, {}, V.APPROVED, ""),
    (P.FOB_WITHDRAWAL, -0.005, {}, V.REFUSED, "not permitted"),  # would extubate
    (P.COMPLETE, -0.005, {}, V.REFUSED, "not permitted"),
]


@pytest.mark.parametrize(("phase", "velocity", "feed", "verdict", "why"), ET_CASES)
def test_et_tube(
    phase: m.Phase, velocity: float, feed: dict[str, Any], verdict: m.Verdict, why: str
) -> None:
    rig = Rig()
    rig.arm()
    rig.advance(1000)
    rig.feed(**feed)
    rig.core.phase = phase
    d = rig.linear(ET, velocity)
    assert d.verdict is verdict, d.reason
    assert why in d.reason


def test_position_moves_judge_direction_from_the_axis_state_and_get_a_speed_limit() -> None:
    rig = Rig()
    rig.ready(P.NAVIGATION)  # FOB at 0.1 m
    back = rig.linear(FOB, None, source="mpc", mode=m.AxisMode.POSITION, position_m=0.05)
    assert back.verdict is V.APPROVED and back.fields is not None
    assert back.fields["velocity_m_s"] == 0.01  # ours, not the driver's default
    rig.feed(cue=m.Cue.WITHDRAW)
    fwd = rig.linear(FOB, None, source="mpc", mode=m.AxisMode.POSITION, position_m=0.2)
    assert fwd.verdict is V.REFUSED and "withdraw" in fwd.reason
    far = rig.linear(FOB, None, source="mpc", mode=m.AxisMode.POSITION, position_m=0.5)
    assert far.verdict is V.REFUSED and "outside" in far.reason
    rig.core.streams[Stream.LINEAR_STATE].last_recv_ns = rig.t_ns - 200 * MS  # stale
    blind = rig.linear(FOB, None, source="mpc", mode=m.AxisMode.POSITION, position_m=0.05)
    assert blind.verdict is V.REFUSED and "direction" in blind.reason


def test_homing_only_in_idle_and_complete() -> None:
    rig = Rig()
    for phase in P:
        rig.ready(phase)
        d = rig.linear(FOB, None, mode=m.AxisMode.HOME)
        assert (d.verdict is V.APPROVED) is PERMITS[phase].home_axes


# --- sources, sequence numbers, stamps ----------------------------------------------------


@pytest.mark.parametrize(
    ("request_kind", "source"),
    [
        ("tendon", "console"),
        ("arm", "mpc"),
        ("arm", "supervisor"),
        ("linear", "perception"),
    ],
)
def test_forged_sources_are_refused(request_kind: str, source: str) -> None:
    rig = Rig()
    rig.ready()
    if request_kind == "tendon":
        d = rig.tendon((0.01, 0, 0, 0), source=source)
    elif request_kind == "arm":
        d = rig.arm_velocity((0.0, 0.0, 0.0), source=source)  # even a stop
    else:
        d = rig.linear(FOB, -0.001, source=source)
    assert d.verdict is V.REFUSED and "not allowed" in d.reason
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "forged_source" and f.active for f in faults)
    rig.advance(1100)  # a pulse fault clears
    rig.feed()
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "forged_source" and not f.active for f in faults)


def test_a_replayed_or_old_request_is_refused() -> None:
    rig = Rig()
    rig.ready()
    assert rig.tendon((0.01, 0, 0, 0), seq=5).verdict is V.APPROVED
    again = rig.tendon((0.01, 0, 0, 0), seq=5)
    assert again.verdict is V.REFUSED and "not newer" in again.reason
    old = m.TendonCommand(
        header=Header(source="mpc", seq=6, stamp_ns=rig.now.wall_ns - 400 * MS),
        torque_nm=np.zeros(4),
    )
    late = rig.request(Request.TENDON, old)
    assert late.verdict is V.REFUSED and "stale" in late.reason


# --- the MPC fallback ---------------------------------------------------------------------


@pytest.mark.parametrize("how", ["dead", "stale", "failed", "fallback"])
def test_without_the_mpc_baseline_requests_at_reduced_limits(how: str) -> None:
    rig = Rig()
    rig.ready()
    assert rig.tendon((0.12, 0, 0, 0), source="teleop").verdict is V.REFUSED  # mpc steers
    if how == "dead":
        rig.core.on_alive("mpc", False)
    elif how == "stale":
        rig.advance(150)
        rig.feed(mpc=None)
    else:
        rig.feed(mpc=m.MpcStatus(how))
    mpc = rig.tendon((0.05, 0, 0, 0), source="mpc")
    assert mpc.verdict is V.REFUSED and "mpc unavailable" in mpc.reason
    base = rig.tendon((0.12, 0, 0, 0), source="teleop")
    assert base.verdict is V.CLAMPED and base.fields is not None
    assert np.allclose(base.fields["torque_nm"], [0.08, 0, 0, 0])
    fob = rig.linear(FOB, 0.01, source="teleop")
    assert fob.verdict is V.CLAMPED and fob.fields is not None
    assert fob.fields["velocity_m_s"] == pytest.approx(0.005)
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "mpc_unavailable" and f.active for f in faults)
    assert rig.core.level() is m.SafetyLevel.ARMED
    # out through the placed tube the MPC has let go (teleop drives the axis): full speed
    rig.core.phase = P.FOB_WITHDRAWAL
    out = rig.linear(FOB, -0.018, source="teleop")
    assert out.verdict is V.APPROVED, out.reason


def test_baseline_steering_takes_teleop_and_refuses_the_mpc() -> None:
    rig = Rig(SupervisorSettings(steering="baseline"))
    rig.ready()
    assert rig.tendon((0.12, 0, 0, 0), source="teleop").verdict is V.APPROVED
    assert rig.tendon((0.12, 0, 0, 0), source="mpc").verdict is V.REFUSED


# --- outputs ------------------------------------------------------------------------------


def test_assessments_of_a_repeated_or_old_frame_do_not_keep_guidance_fresh() -> None:
    rig = Rig()
    rig.ready(frame_seq=7)
    assert rig.linear(FOB, 0.005, source="mpc").verdict is V.APPROVED
    for _ in range(15):  # perception alive and publishing, the camera stalled on frame 7
        rig.advance(20)
        rig.feed(frame_seq=7)
    refused = rig.linear(FOB, 0.005, source="mpc")
    assert refused.verdict is V.REFUSED and "no fresh" in refused.reason
    assert rig.core.stale_frames == 15
    rig.feed(frame_seq=8, frame_age_ms=600)  # a new frame, but taken too long ago
    assert rig.linear(FOB, 0.005, source="mpc").verdict is V.REFUSED
    rig.feed(frame_seq=9)
    assert rig.linear(FOB, 0.005, source="mpc").verdict is V.APPROVED
    # perception restarts (its seq from 0) on a camera that did not: frames count again
    restarted = m.AirwayAssessment(
        header=Header(source="perception", seq=0, stamp_ns=rig.now.wall_ns),
        frame_seq=3,
        frame_stamp_ns=rig.now.wall_ns,
        carina_distance_m=0.05,
        zone=m.Zone.II,
        cue=m.Cue.ADVANCE,
        lumen_center_px=None,
        misalignment_px=None,
        confidence=0.9,
        carina_detected=True,
        backend="test",
    )
    rig.advance(250)
    rig.core.on_assessment(restarted, rig.now)
    assert rig.core.assessment is restarted


def test_perception_lost_mid_navigation_stops_advancement_and_reports() -> None:
    rig = Rig()
    rig.ready()
    assert rig.linear(FOB, 0.005, source="mpc").verdict is V.APPROVED
    rig.core.on_alive("perception", False)
    d = rig.linear(FOB, 0.005, source="mpc")
    assert d.verdict is V.REFUSED and "no fresh" in d.reason
    assert rig.linear(FOB, -0.005, source="mpc").verdict is V.APPROVED  # withdrawal still
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "service_lost" and f.component == "perception" for f in faults)
    state = rig.core.safety_state(rig.now)
    assert state["level"] is m.SafetyLevel.ARMED and "perception" in state["missing_services"]
    m.SafetyState(header=rig.header("supervisor"), **state)  # the fields make a message


def test_active_faults_repeat_and_clear() -> None:
    rig = Rig()
    rig.ready()
    rig.estop(True)
    _, first = rig.core.step(rig.now)
    rig.advance(100)
    rig.feed()
    _, again = rig.core.step(rig.now)
    assert [f.code for f in first] == ["estop_latched"] and again == []
    rig.advance(1000)
    rig.feed()
    _, repeat = rig.core.step(rig.now)
    assert [f.code for f in repeat] == ["estop_latched"]


def test_one_source_key_changes_alone() -> None:
    s = SupervisorSettings(allowed_sources={"cmd/arm/velocity/request": ("teleop", "console")})
    assert s.allowed_sources["cmd/arm/velocity/request"] == ("teleop", "console")
    assert s.allowed_sources["cmd/tendon/request"] == ("mpc", "teleop")  # the default kept


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match="not request keys"):
        SupervisorSettings(allowed_sources={"cmd/nope": ("a",)})
    with pytest.raises(ValueError, match="fallback_max_torque_nm"):
        SupervisorSettings.model_validate({"tendon": {"fallback_max_torque_nm": 0.3}})


@pytest.mark.parametrize(
    ("connected", "errors", "why"),
    [(False, (0, 0, 0, 0), "disconnected"), (True, (0, 32, 0, 0), "hardware error")],
)
def test_lost_steering_refuses_tendons_and_insertion_advance(
    connected: bool, errors: tuple[int, ...], why: str
) -> None:
    rig = Rig()
    rig.ready()
    zeros = np.zeros(4)
    state = m.TendonState(
        header=rig.header("tendon-driver"),
        position_rad=zeros,
        velocity_rad_s=zeros,
        current_a=zeros,
        torque_nm=zeros,
        hardware_error=errors,
        torque_enabled=connected,
        connected=connected,
    )
    rig.core.on_tendon_state(state, rig.now)
    d = rig.tendon((0.05, 0, 0, 0))
    assert d.verdict is V.REFUSED and why in d.reason
    fob = rig.linear(FOB, 0.005, source="mpc")
    assert fob.verdict is V.REFUSED and "steering lost" in fob.reason
    assert rig.linear(FOB, -0.005, source="mpc").verdict is V.APPROVED  # withdrawal still
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "steering_lost" and f.active for f in faults)


def test_insertion_that_the_tip_does_not_follow_is_a_jam_until_withdrawn() -> None:
    rig = Rig()
    rig.ready(P.NAVIGATION)

    def sample(axis_m: float, tip_x_m: float) -> None:
        rig.advance(20)
        points = np.zeros((m.BACKBONE_POINTS, 3))
        points[-1, 0] = tip_x_m
        rig.feed(backbone=False)  # fresh assessment, mpc, linear state …
        rig.core.on_linear_state(
            m.LinearAxesState(
                header=rig.header("linear-driver", "ls"),
                fob_insertion=axis_state(axis_m, 0.005),
                et_advance=axis_state(0.05),
                connected=True,
            ),
            rig.now,
        )
        rig.core.on_backbone(m.Backbone(header=rig.header("sim", "bb"), points_m=points), rig.now)

    for k in range(11):  # 10 mm of insertion, the tip following
        sample(0.1 + k * 0.001, k * 0.001)
    assert rig.linear(FOB, 0.005, source="mpc").verdict is not V.REFUSED
    for k in range(11, 22):  # 11 mm more, the tip caught at 10 mm
        sample(0.1 + k * 0.001, 0.010)
    d = rig.linear(FOB, 0.005, source="mpc")
    assert d.verdict is V.REFUSED and "does not follow the insertion" in d.reason
    _, faults = rig.core.step(rig.now)
    assert any(f.code == "insertion_jam" and f.active for f in faults)
    assert rig.linear(FOB, -0.005, source="mpc").verdict is V.APPROVED  # withdrawing is fine
    sample(0.1 + 0.020 - 0.006, 0.009)  # withdrawn 6 mm: cleared
    assert rig.linear(FOB, 0.005, source="mpc").verdict is not V.REFUSED


def test_a_disconnected_axis_reading_zero_is_no_jam() -> None:
    rig = Rig()
    rig.ready(P.NAVIGATION)
    points = np.zeros((m.BACKBONE_POINTS, 3))

    def sample(axis_m: float, connected: bool = True) -> None:
        rig.advance(20)
        rig.feed(backbone=False)
        state = axis_state(axis_m, 0.005)
        if not connected:  # what the driver reports without its board
            state = state.model_copy(update={"position_m": 0.0, "homed": False})
        rig.core.on_linear_state(
            m.LinearAxesState(
                header=rig.header("linear-driver", "ls"),
                fob_insertion=state,
                et_advance=axis_state(0.05),
                connected=connected,
            ),
            rig.now,
        )
        rig.core.on_backbone(m.Backbone(header=rig.header("sim", "bb"), points_m=points), rig.now)

    sample(0.013)
    sample(0.0, connected=False)  # the tip has not moved: a real 13 mm would be a jam
    sample(0.013)
    sample(0.0131)
    assert not rig.core.jam.jammed
