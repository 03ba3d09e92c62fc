"""The supervisor's pure core: the procedure state machine and the gate of every request.

No bus, no clock, no threads: every input carries its receive times (``Now``: monotonic for
deadlines, wall clock for stamps and ``entered_ns``), every output is returned. The shell
(:mod:`bris.services.supervisor.service`) hands messages over and publishes the results.

The procedure (:data:`TRANSITIONS`)
    idle → approach (waypoints) → fine_alignment (joystick into the mouthpiece) →
    navigation (depth guidance) → target_reached (FOB tip ≈ 2 cm above the carina, Zone
    II) → fob_hold → railroading (ET tube over the FOB until its tip shows in the FOB
    view) → fob_withdrawal → arm_retraction → complete; aborted from any phase but the two
    terminal ones; a few steps back (e.g. fob_hold → navigation). A move happens on an
    operator's :class:`PhaseRequest` when its guard holds (:meth:`SupervisorCore.guard`;
    approach → fine_alignment and arm_retraction → complete need a fresh arm state at the
    approach and the home waypoint, ``approach_waypoint`` / ``home_waypoint``), or on a
    condition: navigation → target_reached when a fresh Zone II assessment puts the
    tip within tolerance of the target distance; target_reached / fob_hold / railroading →
    navigation on a fresh Zone III (the paper: any transient Zone III triggered a
    controlled withdrawal before tube advancement).

The gate (:data:`PERMITS`, checks in this order; the first that fails decides)
    1. source: ``header.source`` must be allowed for the request key (config);
    2. sequence and stamp: a request not newer (seq) than the last from that source, or
       stamped longer ago than ``request_max_age_s``, is refused;
    3. e-stop latched → refused; DISARMED or FAULT → only stops (zero arm velocity, axis
       STOP, torque off);
    4. range: values beyond the plausible range (``refuse_above_*``) are refused, not clamped;
    5. phase: :data:`PERMITS` says what each phase allows;
    6. freshness and interlocks: stale backbone → tendons held, insertion stopped; stale or
       missing assessment, Zone III or cue Withdraw → no advancement; a fresh assessment
       that is unsure (low confidence) or not cue Advance → the FOB only creeps
       (``axes.unsure_speed_scale`` of its limit: through the pharynx no carina is in view
       and an operator must still get round the bend); the ET tube advances only on a
       confident assessment, in railroading, Zone II, with the FOB held (insertion axis
       fresh and still); the MPC unavailable → the fallback (below);
    7. limits: clamped to the phase's limits (config), verdict ``clamped``.

Fallback without the MPC (dead, diagnostics stale, or status failed/fallback)
    Its requests are refused; the teleop's baseline tendon requests (hat → tendon torques)
    are approved at ``tendon.fallback_max_torque_nm`` and FOB insertion at
    ``axes.fallback_speed_scale`` of its limit. Teleop still in mpc mode sends no tendon
    requests: nothing is approved and the tendon driver's own deadline leaves the tendons
    slack (the safe state), until the operator switches teleop to baseline.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from bris.schemas import messages as m
from bris.schemas.base import Header, Message
from bris.schemas.topics import Topics
from bris.shared.safety import (
    ESTOP_RESET_SOURCES,
    TENDON_MAX_TORQUE_NM,
    Arrival,
    EStopLatch,
    InsertionJam,
    Presence,
    StreamTracker,
    reset_refused,
)

P = m.Phase
NS = 1_000_000_000


def _ns(seconds: float) -> int:
    return round(seconds * NS)


# --- the procedure ------------------------------------------------------------------------

#: Every allowed transition (abort is added for all but the terminal phases).
TRANSITIONS: dict[m.Phase, tuple[m.Phase, ...]] = {
    P.IDLE: (P.APPROACH,),
    P.APPROACH: (P.FINE_ALIGNMENT,),
    P.FINE_ALIGNMENT: (P.NAVIGATION, P.APPROACH),
    P.NAVIGATION: (P.TARGET_REACHED, P.FINE_ALIGNMENT),
    P.TARGET_REACHED: (P.FOB_HOLD, P.NAVIGATION),
    P.FOB_HOLD: (P.RAILROADING, P.NAVIGATION),
    P.RAILROADING: (P.FOB_WITHDRAWAL, P.FOB_HOLD, P.NAVIGATION),
    P.FOB_WITHDRAWAL: (P.ARM_RETRACTION,),
    P.ARM_RETRACTION: (P.COMPLETE,),
    P.COMPLETE: (P.IDLE,),
    P.ABORTED: (P.IDLE,),
}
TERMINAL = frozenset({P.COMPLETE, P.ABORTED})
#: Phases left for navigation on a fresh Zone III (a controlled withdrawal).
ZONE_III_RETREAT = frozenset({P.TARGET_REACHED, P.FOB_HOLD, P.RAILROADING})


def allowed_next(phase: m.Phase) -> tuple[m.Phase, ...]:
    nxt = TRANSITIONS[phase]
    return nxt if phase in TERMINAL else (*nxt, P.ABORTED)


# --- what each phase permits --------------------------------------------------------------


class ArmSpeed(StrEnum):
    COARSE = "coarse"  # free space: approach, retraction
    FINE = "fine"  # into the mouthpiece
    NAVIGATION = "navigation"  # the FOB is in the airway: the finest limit
    ZERO = "zero"  # the FOB or the tube must not be dragged: only a stop


class Tendons(StrEnum):
    STEER = "steer"  # approved within the limits
    HOLD = "hold"  # clamped to the last approved torques: the shape is kept
    NONE = "none"  # refused: the driver's deadline leaves the tendons slack (straight tip)


@dataclass(frozen=True)
class Permit:
    arm: ArmSpeed
    waypoints: bool
    tendons: Tendons
    fob_advance: bool
    fob_withdraw: bool
    et_advance: bool
    et_retract: bool
    home_axes: bool = False


C, F, N, Z = ArmSpeed.COARSE, ArmSpeed.FINE, ArmSpeed.NAVIGATION, ArmSpeed.ZERO
S, H, X = Tendons.STEER, Tendons.HOLD, Tendons.NONE
#: The gate table (docs/safety.md prints it): phase → what it permits. Stops (zero arm
#: velocity, axis STOP) are always permitted while armed.
PERMITS: dict[m.Phase, Permit] = {
    #                       arm  waypts tendons fob+   fob-   et+    et-    home
    P.IDLE: Permit(C, True, S, False, False, False, True, True),
    P.APPROACH: Permit(C, True, H, False, False, False, True),
    P.FINE_ALIGNMENT: Permit(F, False, S, False, True, False, True),
    P.NAVIGATION: Permit(N, False, S, True, True, False, True),
    P.TARGET_REACHED: Permit(N, False, S, True, True, False, True),
    P.FOB_HOLD: Permit(Z, False, H, False, False, False, True),
    P.RAILROADING: Permit(Z, False, H, False, False, True, True),
    P.FOB_WITHDRAWAL: Permit(Z, False, X, False, True, False, False),
    P.ARM_RETRACTION: Permit(C, True, X, False, False, False, False),
    P.COMPLETE: Permit(C, True, X, False, False, False, False, True),
    P.ABORTED: Permit(F, False, X, False, True, False, True),
}


# --- configuration ------------------------------------------------------------------------


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class TendonLimits(_Section):
    #: the tendon driver's own cap (30 N on a 6 mm pulley): at 0.15 the tip could not bend
    #: round a constrained airway's laryngeal inlet (docs/safety.md, *Limits*)
    max_torque_nm: float = Field(
        default=TENDON_MAX_TORQUE_NM, gt=0.0, le=1.0, description="clamp, per tendon"
    )
    fallback_max_torque_nm: float = Field(
        default=0.08, gt=0.0, le=1.0, description="clamp for baseline requests without MPC"
    )
    refuse_above_nm: float = Field(default=0.5, gt=0.0, le=10.0, description="implausible")

    @model_validator(mode="after")
    def _ordered(self) -> TendonLimits:
        if not self.fallback_max_torque_nm <= self.max_torque_nm < self.refuse_above_nm:
            raise ValueError("need fallback_max_torque_nm <= max_torque_nm < refuse_above_nm")
        return self


class ArmLimits(_Section):
    coarse_speed_m_s: float = Field(default=0.05, gt=0.0, le=0.25)
    fine_speed_m_s: float = Field(default=0.01, gt=0.0, le=0.25)
    navigation_speed_m_s: float = Field(default=0.005, gt=0.0, le=0.25)
    coarse_angular_rad_s: float = Field(default=0.2, gt=0.0, le=2.0)
    fine_angular_rad_s: float = Field(default=0.05, gt=0.0, le=2.0)
    refuse_above_m_s: float = Field(default=0.5, gt=0.0, le=5.0)
    refuse_above_rad_s: float = Field(default=2.0, gt=0.0, le=10.0)

    @model_validator(mode="after")
    def _ordered(self) -> ArmLimits:
        speeds = (self.navigation_speed_m_s, self.fine_speed_m_s, self.coarse_speed_m_s)
        if list(speeds) != sorted(speeds) or self.coarse_speed_m_s >= self.refuse_above_m_s:
            raise ValueError("need navigation <= fine <= coarse speed < refuse_above_m_s")
        if not self.fine_angular_rad_s <= self.coarse_angular_rad_s < self.refuse_above_rad_s:
            raise ValueError("need fine <= coarse angular speed < refuse_above_rad_s")
        return self

    def speed(self, arm: ArmSpeed) -> tuple[float, float]:
        """Linear (m/s) and angular (rad/s) limits of a speed class."""
        return {
            ArmSpeed.COARSE: (self.coarse_speed_m_s, self.coarse_angular_rad_s),
            ArmSpeed.FINE: (self.fine_speed_m_s, self.fine_angular_rad_s),
            ArmSpeed.NAVIGATION: (self.navigation_speed_m_s, self.fine_angular_rad_s),
            ArmSpeed.ZERO: (0.0, 0.0),
        }[arm]


class AxisLimits(_Section):
    fob_speed_m_s: float = Field(default=0.01, gt=0.0, le=0.1)
    fob_withdrawal_speed_m_s: float = Field(
        default=0.02,
        gt=0.0,
        le=0.1,
        description="FOB out in FOB withdrawal: the placed tube guides it, nothing to steer",
    )
    et_speed_m_s: float = Field(
        default=0.02, gt=0.0, le=0.1, description="railroading over the FOB as its guide"
    )
    fallback_speed_scale: float = Field(default=0.5, gt=0.0, le=1.0, description="without MPC")
    unsure_speed_scale: float = Field(
        default=0.3,
        ge=0.0,
        le=1.0,
        description="FOB advance on a fresh assessment that is unsure or not Advance (0: none)",
    )
    refuse_above_m_s: float = Field(default=0.1, gt=0.0, le=1.0)
    fob_range_m: tuple[float, float] = (0.0, m.FOB_AXIS_MAX_M)
    et_range_m: tuple[float, float] = (0.0, m.ET_AXIS_MAX_M)
    held_speed_m_s: float = Field(
        default=1e-4, gt=0.0, le=0.01, description="FOB insertion slower than this: held"
    )
    jam_window_m: float = Field(
        default=0.01, gt=0.0, le=0.1, description="insertion over which the tip must follow"
    )
    jam_min_ratio: float = Field(
        default=0.4, ge=0.0, le=1.0, description="tip displacement / insertion below: jammed"
    )
    jam_release_m: float = Field(
        default=0.005, gt=0.0, le=0.05, description="withdrawn this far: the jam is cleared"
    )

    @model_validator(mode="after")
    def _ordered(self) -> AxisLimits:
        speeds = (self.fob_speed_m_s, self.fob_withdrawal_speed_m_s, self.et_speed_m_s)
        if max(speeds) >= self.refuse_above_m_s:
            raise ValueError("axis speed limits must lie below refuse_above_m_s")
        for lo, hi in (self.fob_range_m, self.et_range_m):
            if not 0.0 <= lo < hi:
                raise ValueError("an axis range is (low, high) with 0 <= low < high")
        return self


class StreamDeadlines(_Section):
    """Per-stream deadlines (receive time) and the largest stamp age accepted as fresh."""

    backbone_s: float = Field(default=0.1, gt=0.0, le=5.0, description="5 periods at 50 Hz")
    assessment_s: float = Field(default=0.2, gt=0.0, le=5.0, description="6 frames at 30 Hz")
    mpc_diagnostics_s: float = Field(default=0.1, gt=0.0, le=5.0)
    linear_state_s: float = Field(default=0.1, gt=0.0, le=5.0)
    tendon_state_s: float = Field(default=0.1, gt=0.0, le=5.0)
    arm_state_s: float = Field(default=0.1, gt=0.0, le=5.0, description="5 periods at 50 Hz")
    max_stamp_age_s: float = Field(
        default=0.5, gt=0.0, le=10.0, description="sender's stamp vs our wall clock (skew too)"
    )
    request_max_age_s: float = Field(default=0.25, gt=0.0, le=10.0)


def _default_sources() -> dict[str, tuple[str, ...]]:
    return {
        Topics.TENDON_REQUEST.path: ("mpc", "teleop"),
        Topics.LINEAR_REQUEST.path: ("mpc", "teleop", "console"),
        Topics.ARM_VELOCITY_REQUEST.path: ("teleop",),
        Topics.ARM_WAYPOINT_REQUEST.path: ("teleop", "console"),
        Topics.TENDON_ACTION_REQUEST.path: ("console", "teleop"),
        Topics.PHASE_REQUEST.path: ("console", "teleop", "operator"),
    }


class SupervisorSettings(_Section):
    expected_services: tuple[str, ...] = Field(
        default=("tendon-driver", "linear-driver", "arm-driver", "teleop", "perception", "mpc"),
        description="armed only once all are alive together",
    )
    mpc_service: str = "mpc"
    perception_service: str = "perception"
    steering: Literal["mpc", "baseline"] = Field(
        default="mpc", description="who steers the tendons: the MPC, or teleop's baseline"
    )
    allowed_sources: dict[str, tuple[str, ...]] = Field(
        default_factory=_default_sources, description="request topic path → header.source"
    )
    estop_reset_sources: tuple[str, ...] = Field(
        default=ESTOP_RESET_SOURCES, description="anyone engages; these reset"
    )
    tendon: TendonLimits = TendonLimits()
    arm: ArmLimits = ArmLimits()
    axes: AxisLimits = AxisLimits()
    deadlines: StreamDeadlines = StreamDeadlines()
    approach_waypoint: m.Name = Field(
        default=m.APPROACH_WAYPOINT,
        description="approach → fine_alignment needs the arm at this waypoint (arm driver's)",
    )
    home_waypoint: m.Name = Field(
        default=m.HOME_WAYPOINT,
        description="arm_retraction → complete needs the arm at this waypoint (arm driver's)",
    )
    target_carina_distance_m: float = Field(default=0.02, gt=0.0, le=0.1)
    target_tolerance_m: float = Field(default=0.005, gt=0.0, le=0.05)
    auto_target_reached: bool = Field(default=True, description="navigation → target_reached")
    #: The assessments at the target (Zone II within the tolerance, confident) this long
    #: without a break before target reached, asked for or automatic: one frame is not a
    #: placement (a single false "carina" at the laryngeal inlet once took a trial there).
    target_dwell_s: float = Field(default=0.5, ge=0.0, le=10.0)
    min_confidence: float = Field(default=0.5, ge=0.0, le=1.0, description="assessment usable")
    fault_repeat_s: float = Field(default=1.0, gt=0.0, le=60.0, description="active re-sent")
    event_fault_s: float = Field(default=1.0, gt=0.0, le=60.0, description="pulse faults last")

    @field_validator("allowed_sources", mode="before")
    @classmethod
    def _over_defaults(cls, value: object) -> object:
        """A key not given keeps its default sources (one key can be changed alone)."""
        return {**_default_sources(), **value} if isinstance(value, dict) else value

    @model_validator(mode="after")
    def _known_keys(self) -> SupervisorSettings:
        unknown = set(self.allowed_sources) - set(_default_sources())
        if unknown:
            raise ValueError(f"allowed_sources: not request keys {sorted(unknown)}")
        return self


# --- inputs and outputs -------------------------------------------------------------------


@dataclass(frozen=True)
class Now:
    mono_ns: int
    wall_ns: int


#: The arm guards: leaving the first phase for the second needs a fresh arm state saying the
#: arm is at this waypoint of the settings'; the first phase needs the arm state fresh.
ARM_GUARDS: dict[tuple[m.Phase, m.Phase], Callable[[SupervisorSettings], str]] = {
    (P.APPROACH, P.FINE_ALIGNMENT): lambda s: s.approach_waypoint,
    (P.ARM_RETRACTION, P.COMPLETE): lambda s: s.home_waypoint,
}


class Stream(StrEnum):
    BACKBONE = "backbone"
    ASSESSMENT = "assessment"
    MPC_DIAGNOSTICS = "mpc_diagnostics"
    LINEAR_STATE = "linear_state"
    TENDON_STATE = "tendon_state"
    ARM_STATE = "arm_state"


class Request(StrEnum):
    """Every gated request key, by its topic."""

    TENDON = Topics.TENDON_REQUEST.path
    TENDON_ACTION = Topics.TENDON_ACTION_REQUEST.path
    LINEAR = Topics.LINEAR_REQUEST.path
    ARM_VELOCITY = Topics.ARM_VELOCITY_REQUEST.path
    ARM_WAYPOINT = Topics.ARM_WAYPOINT_REQUEST.path


RequestMessage = (
    m.TendonCommand
    | m.DeviceAction
    | m.LinearAxisCommand
    | m.ArmVelocityCommand
    | m.ArmWaypointGoal
)
REQUEST_MODEL: dict[Request, type[Message]] = {
    Request.TENDON: m.TendonCommand,
    Request.TENDON_ACTION: m.DeviceAction,
    Request.LINEAR: m.LinearAxisCommand,
    Request.ARM_VELOCITY: m.ArmVelocityCommand,
    Request.ARM_WAYPOINT: m.ArmWaypointGoal,
}


@dataclass(frozen=True)
class Decision:
    """One request's verdict; ``fields`` are the approved message's (None when refused)."""

    request: Request
    source: str
    seq: int
    verdict: m.Verdict
    reason: str
    fields: dict[str, Any] | None = None


@dataclass(frozen=True)
class FaultEvent:
    code: str
    severity: m.Severity
    component: str
    message: str
    active: bool


@dataclass(frozen=True)
class PhaseChange:
    phase: m.Phase
    entered_ns: int
    allowed_next: tuple[m.Phase, ...]
    reason: str


@dataclass(frozen=True)
class PhaseVerdict:
    accepted: bool
    reason: str


# --- the core -----------------------------------------------------------------------------


@dataclass
class _FaultBook:
    """Active faults by (code, component); diffed into events, active ones repeated."""

    repeat_ns: int
    active: dict[tuple[str, str], tuple[m.Severity, str, int]] = field(default_factory=dict)
    pulses: dict[tuple[str, str], tuple[m.Severity, str, int]] = field(default_factory=dict)

    def pulse(self, code: str, component: str, severity: m.Severity, msg: str, until: int) -> None:
        self.pulses[(code, component)] = (severity, msg, until)

    def update(
        self, now_ns: int, wanted: dict[tuple[str, str], tuple[m.Severity, str]]
    ) -> list[FaultEvent]:
        for key, (sev, msg, until) in list(self.pulses.items()):
            if until <= now_ns:
                del self.pulses[key]
            else:
                wanted.setdefault(key, (sev, msg))
        out: list[FaultEvent] = []
        for key, (sev, msg) in wanted.items():
            known = self.active.get(key)
            if known is None or known[1] != msg or now_ns - known[2] >= self.repeat_ns:
                self.active[key] = (sev, msg, now_ns)
                out.append(FaultEvent(key[0], sev, key[1], msg, True))
        for key in [k for k in self.active if k not in wanted]:
            sev, msg, _ = self.active.pop(key)
            out.append(FaultEvent(key[0], sev, key[1], msg, False))
        return out


COMPONENT = "supervisor"
Refuse = Callable[[str], Decision]


class SupervisorCore:
    def __init__(self, settings: SupervisorSettings, now: Now) -> None:
        self.settings = settings
        dl = settings.deadlines
        age = _ns(dl.max_stamp_age_s)
        self.streams: dict[Stream, StreamTracker] = {
            Stream.BACKBONE: StreamTracker("backbone", _ns(dl.backbone_s), age),
            Stream.ASSESSMENT: StreamTracker("assessment", _ns(dl.assessment_s), age),
            Stream.MPC_DIAGNOSTICS: StreamTracker(
                "mpc_diagnostics", _ns(dl.mpc_diagnostics_s), age
            ),
            Stream.LINEAR_STATE: StreamTracker("linear_state", _ns(dl.linear_state_s), age),
            Stream.TENDON_STATE: StreamTracker("tendon_state", _ns(dl.tendon_state_s), age),
            Stream.ARM_STATE: StreamTracker("arm_state", _ns(dl.arm_state_s), age),
        }
        self.presence = Presence(frozenset(settings.expected_services))
        self.estop = EStopLatch()
        self.phase = P.IDLE
        self.phase_entered_ns = now.wall_ns
        self.phase_reason = "start"
        self.assessment: m.AirwayAssessment | None = None
        self.mpc: m.MpcDiagnostics | None = None
        self.linear: m.LinearAxesState | None = None
        self.tendon_state: m.TendonState | None = None
        self.arm_state: m.ArmState | None = None
        self.stale_frames = 0  # assessments of a repeated or old camera frame, ignored
        self.held_torque_nm: np.ndarray = np.zeros(m.TENDON_COUNT)
        ax = settings.axes
        self.jam = InsertionJam(ax.jam_window_m, ax.jam_min_ratio, ax.jam_release_m)
        self._requests: dict[tuple[Request, str], StreamTracker] = {}
        self._faults = _FaultBook(_ns(settings.fault_repeat_s))
        self._changes: list[PhaseChange] = []
        self.decisions: dict[m.Verdict, int] = dict.fromkeys(m.Verdict, 0)
        #: since when every fresh assessment has been at the target (None: the last was not)
        self._at_target_since_ns: int | None = None

    # ------------------------------------------------------------------ state queries
    def level(self) -> m.SafetyLevel:
        if self.estop.latched:
            return m.SafetyLevel.ESTOP
        if not self.presence.armed_once:
            return m.SafetyLevel.DISARMED
        if self.lost_services():
            return m.SafetyLevel.FAULT
        return m.SafetyLevel.ARMED

    def lost_services(self) -> tuple[str, ...]:
        """Missing services whose loss is a fault (perception and the MPC degrade instead)."""
        degrade = {self.settings.mpc_service, self.settings.perception_service}
        return tuple(s for s in self.presence.missing() if s not in degrade)

    def fresh(self, stream: Stream, now: Now) -> bool:
        return self.streams[stream].fresh(now.mono_ns)

    def fresh_assessment(self, now: Now) -> m.AirwayAssessment | None:
        """The assessment if it is fresh and its publisher alive, confident or not."""
        a = self.assessment
        if (
            a is None
            or not self.fresh(Stream.ASSESSMENT, now)
            or self.settings.perception_service in self.presence.missing()
        ):
            return None
        return a

    def _unsure(self, now: Now) -> str | None:
        """Why a FOB advance may only creep (None: full speed): perception is fresh but not
        confident, or its cue is not Advance (the pharynx, where no carina is in view)."""
        g = self.guidance(now)
        if g is None:
            return "perception unsure"
        if g.cue is not m.Cue.ADVANCE:
            return f"cue {g.cue.value}"
        return None

    def guidance(self, now: Now) -> m.AirwayAssessment | None:
        """The assessment if it is fresh, confident and its publisher alive; else None."""
        a = self.assessment
        if (
            a is None
            or not self.fresh(Stream.ASSESSMENT, now)
            or a.confidence < self.settings.min_confidence
            or self.settings.perception_service in self.presence.missing()
        ):
            return None
        return a

    def mpc_available(self, now: Now) -> bool:
        return (
            self.settings.mpc_service not in self.presence.missing()
            and self.fresh(Stream.MPC_DIAGNOSTICS, now)
            and self.mpc is not None
            and self.mpc.status not in (m.MpcStatus.FAILED, m.MpcStatus.FALLBACK)
        )

    def fob_held(self, now: Now) -> bool:
        s = self.linear
        return (
            s is not None
            and self.fresh(Stream.LINEAR_STATE, now)
            and s.connected
            and not s.fob_insertion.moving
            and abs(s.fob_insertion.velocity_m_s) < self.settings.axes.held_speed_m_s
        )

    def steering_lost(self) -> str | None:
        """Why the tendons cannot steer, from the driver's newest state (None: they can)."""
        t = self.tendon_state
        if t is None:
            return None
        if not t.connected:
            return "tendon bus disconnected"
        if any(t.hardware_error):
            return f"tendon hardware error {list(t.hardware_error)}"
        return None

    def stale_streams(self, now: Now) -> tuple[str, ...]:
        """Streams this phase needs that are stale or missing (named ``name:state``)."""
        needed = [Stream.LINEAR_STATE]
        if self.phase not in (P.IDLE, P.APPROACH, P.COMPLETE):
            needed += [Stream.BACKBONE, Stream.ASSESSMENT]
        if self.settings.steering == "mpc":
            needed.append(Stream.MPC_DIAGNOSTICS)
        if any(source is self.phase for source, _ in ARM_GUARDS):
            needed.append(Stream.ARM_STATE)  # its way out is an arm guard
        out = []
        for s in needed:
            state = self.streams[s].state(now.mono_ns)
            if state != "fresh":
                out.append(f"{s.value}:{state}")
        return tuple(out)

    def reasons(self, now: Now) -> tuple[str, ...]:
        out: list[str] = []
        if self.estop.latched:
            out.append(f"e-stop latched by {self.estop.operator}: {self.estop.reason}")
        missing = self.presence.missing()
        if missing:
            what = "waiting for" if not self.presence.armed_once else "lost"
            out.append(f"{what} {', '.join(missing)}")
        if not self.fresh(Stream.BACKBONE, now):
            out.append("backbone stale: tendons held, insertion stopped")
        lost = self.steering_lost()
        if lost is not None:
            out.append(f"{lost}: steering lost")
        if self.jam.jammed:
            out.append("the FOB tip does not follow the insertion: withdraw before advancing")
        if self.guidance(now) is None:
            out.append("no fresh confident assessment: no advancement")
        elif self.assessment is not None and self.assessment.zone is m.Zone.III:
            out.append("zone III: withdraw, no advancement")
        if self.settings.steering == "mpc" and not self.mpc_available(now):
            out.append("mpc unavailable: baseline tendon requests at reduced limits")
        return tuple(out)

    # ------------------------------------------------------------------ inputs
    def on_alive(self, service: str, alive: bool) -> None:
        self.presence.update(service, alive)

    def on_estop(self, msg: m.EStop, now: Now) -> bool:
        """Latch or reset; True when the latch changed. A reset from a source not allowed
        to reset is ignored (and reported)."""
        if reset_refused(msg.engaged, msg.header.source, self.settings.estop_reset_sources):
            self._faults.pulse(
                "estop_reset_refused",
                COMPONENT,
                m.Severity.ERROR,
                f"reset from {msg.header.source!r} ignored: not an e-stop reset source",
                now.mono_ns + _ns(self.settings.event_fault_s),
            )
            return False
        changed = self.estop.apply(msg.engaged, msg.reason, msg.operator)
        if changed and msg.engaged:
            self.held_torque_nm = np.zeros(m.TENDON_COUNT)  # the driver drops the torque
        return changed

    def on_stream(self, stream: Stream, header: Header, now: Now) -> bool:
        """A sample's header; True when it counts as fresh."""
        kind = self.streams[stream].observe(
            header.seq, header.stamp_ns, now.mono_ns, now.wall_ns, header.source
        )
        return kind in (Arrival.ACCEPTED, Arrival.RESTART)

    def on_backbone(self, msg: m.Backbone, now: Now) -> None:
        if not self.on_stream(Stream.BACKBONE, msg.header, now):
            return
        linear = self.linear
        # Only a real position: a driver without its board reports an unhomed axis at 0.
        if (
            linear is not None
            and self.fresh(Stream.LINEAR_STATE, now)
            and linear.connected
            and linear.fob_insertion.homed
        ):
            self.jam.update(linear.fob_insertion.position_m, msg.points_m[-1])

    def on_assessment(self, msg: m.AirwayAssessment, now: Now) -> None:
        """Counted only for a new camera frame, itself recent: a perception loop that keeps
        re-assessing a stalled camera's last frame must not keep guidance fresh."""
        last = self.assessment
        if (
            last is not None
            and msg.header.source == last.header.source
            and msg.header.seq > last.header.seq  # (a restarted perception starts afresh)
            and 0 < msg.frame_seq <= last.frame_seq
        ):
            self.stale_frames += 1
            return
        if now.wall_ns - msg.frame_stamp_ns > _ns(self.settings.deadlines.max_stamp_age_s):
            self.stale_frames += 1
            return
        if self.on_stream(Stream.ASSESSMENT, msg.header, now):
            self.assessment = msg
            at = msg.confidence >= self.settings.min_confidence and self._at_target(msg)
            if not at:
                self._at_target_since_ns = None
            elif self._at_target_since_ns is None:
                self._at_target_since_ns = now.mono_ns

    def on_mpc_diagnostics(self, msg: m.MpcDiagnostics, now: Now) -> None:
        if self.on_stream(Stream.MPC_DIAGNOSTICS, msg.header, now):
            self.mpc = msg

    def on_linear_state(self, msg: m.LinearAxesState, now: Now) -> None:
        if self.on_stream(Stream.LINEAR_STATE, msg.header, now):
            self.linear = msg

    def on_tendon_state(self, msg: m.TendonState, now: Now) -> None:
        if self.on_stream(Stream.TENDON_STATE, msg.header, now):
            self.tendon_state = msg

    def on_arm_state(self, msg: m.ArmState, now: Now) -> None:
        if self.on_stream(Stream.ARM_STATE, msg.header, now):
            self.arm_state = msg

    # ------------------------------------------------------------------ the procedure
    def guard(self, target: m.Phase, now: Now) -> str | None:
        """Why ``target`` may not be entered now (None: it may)."""
        if target not in allowed_next(self.phase):
            nxt = ", ".join(p.value for p in allowed_next(self.phase))
            return f"{self.phase.value} → {target.value} is not a transition (next: {nxt})"
        if target is P.ABORTED:
            return None
        level = self.level()
        if level is not m.SafetyLevel.ARMED:
            return f"safety level {level.value}: only abort"
        g = self.guidance(now)
        backbone = self.fresh(Stream.BACKBONE, now)
        if target is P.NAVIGATION and self.phase is P.FINE_ALIGNMENT and not backbone:
            return "navigation needs a fresh backbone"
        if target is P.TARGET_REACHED and not (self._at_target(g) and self._target_held(now)):
            return (
                "target_reached needs fresh Zone II assessments within tolerance for "
                f"{self.settings.target_dwell_s:g} s"
            )
        if target in (P.FOB_HOLD, P.RAILROADING) and (g is None or g.zone is not m.Zone.II):
            return f"{target.value} needs a fresh confident Zone II assessment"
        if target is P.RAILROADING and not self.fob_held(now):
            return "railroading needs the FOB held (insertion axis fresh and still)"
        waypoint = self._waypoint_before(target)
        if waypoint is not None:
            where = self._arm_not_at(waypoint, now)
            if where is not None:
                return f"{target.value} needs the arm at waypoint {waypoint!r} ({where})"
        return None

    def _waypoint_before(self, target: m.Phase) -> str | None:
        """The waypoint the arm must be at before ``target`` from this phase (None: any)."""
        waypoint = ARM_GUARDS.get((self.phase, target))
        return None if waypoint is None else waypoint(self.settings)

    def _arm_not_at(self, waypoint: str, now: Now) -> str | None:
        """Why the arm is not known to be at ``waypoint`` now (None: it is, fresh)."""
        arm = self.arm_state
        if arm is None:
            return "no arm state"
        if not self.fresh(Stream.ARM_STATE, now):
            return "arm state stale"
        if arm.at_waypoint == waypoint:
            return None
        at = "none" if arm.at_waypoint is None else repr(arm.at_waypoint)
        if arm.waypoint is not None:
            doing = f", moving to {arm.waypoint!r}"
        else:
            doing = "" if arm.mode is m.ArmMode.IDLE else f", mode {arm.mode.value}"
        if arm.fault is not None:
            doing += f", fault: {arm.fault}"
        return f"it is at {at}{doing}"

    def _target_held(self, now: Now) -> bool:
        since = self._at_target_since_ns
        return since is not None and now.mono_ns - since >= _ns(self.settings.target_dwell_s)

    def _at_target(self, g: m.AirwayAssessment | None) -> bool:
        s = self.settings
        return (
            g is not None
            and g.zone is m.Zone.II
            and g.carina_distance_m is not None
            and abs(g.carina_distance_m - s.target_carina_distance_m) <= s.target_tolerance_m
        )

    def on_phase_request(self, msg: m.PhaseRequest, now: Now) -> PhaseVerdict:
        allowed = self.settings.allowed_sources.get(Topics.PHASE_REQUEST.path, ())
        if msg.header.source not in allowed:
            self._forged(Topics.PHASE_REQUEST.path, msg.header.source, now)
            return PhaseVerdict(False, f"source {msg.header.source!r} may not request phases")
        if msg.target is self.phase:
            return PhaseVerdict(True, f"already in {self.phase.value}")
        why = self.guard(msg.target, now)
        if why is not None:
            return PhaseVerdict(False, why)
        self._enter(msg.target, f"requested by {msg.operator}", now)
        return PhaseVerdict(True, f"{msg.target.value} requested by {msg.operator}")

    def _enter(self, phase: m.Phase, reason: str, now: Now) -> None:
        self.phase, self.phase_entered_ns, self.phase_reason = phase, now.wall_ns, reason
        if PERMITS[phase].tendons is Tendons.NONE:
            self.held_torque_nm = np.zeros(m.TENDON_COUNT)
        self._changes.append(PhaseChange(phase, now.wall_ns, allowed_next(phase), reason))

    def phase_message(self) -> PhaseChange:
        return PhaseChange(
            self.phase, self.phase_entered_ns, allowed_next(self.phase), self.phase_reason
        )

    def step(self, now: Now) -> tuple[list[PhaseChange], list[FaultEvent]]:
        """Condition transitions, then the faults that changed. Call at the loop rate."""
        g = self.guidance(now)
        if self.level() is m.SafetyLevel.ARMED and g is not None:
            if g.zone is m.Zone.III and self.phase in ZONE_III_RETREAT:
                self._enter(P.NAVIGATION, "zone III: controlled withdrawal", now)
            elif (
                self.phase is P.NAVIGATION
                and self.settings.auto_target_reached
                and self._at_target(g)
                and self._target_held(now)
            ):
                d = g.carina_distance_m or 0.0
                self._enter(P.TARGET_REACHED, f"zone II, {d * 1e3:.1f} mm to the carina", now)
        changes, self._changes = self._changes, []
        return changes, self._faults.update(now.mono_ns, self._wanted_faults(now))

    def _wanted_faults(self, now: Now) -> dict[tuple[str, str], tuple[m.Severity, str]]:
        s = self.settings
        out: dict[tuple[str, str], tuple[m.Severity, str]] = {}
        if self.estop.latched:
            out[("estop_latched", COMPONENT)] = (
                m.Severity.CRITICAL,
                f"by {self.estop.operator}: {self.estop.reason}",
            )
        if self.presence.armed_once:
            for service in self.presence.missing():
                degrade = service in (s.mpc_service, s.perception_service)
                out[("service_lost", service)] = (
                    m.Severity.WARNING if degrade else m.Severity.ERROR,
                    f"{service} is gone (liveliness)",
                )
            for item in self.stale_streams(now):
                name, _, state = item.partition(":")
                sev = m.Severity.ERROR if name == Stream.BACKBONE.value else m.Severity.WARNING
                out[("stream_" + state, name)] = (sev, f"{name} {state}")
            if s.steering == "mpc" and not self.mpc_available(now):
                out[("mpc_unavailable", s.mpc_service)] = (
                    m.Severity.WARNING,
                    "fallback: baseline tendon requests at reduced limits",
                )
        lost = self.steering_lost()
        if lost is not None:
            out[("steering_lost", "tendon-driver")] = (
                m.Severity.ERROR,
                f"{lost}: no tendon approvals, no advancement",
            )
        if self.jam.jammed:
            out[("insertion_jam", m.AxisId.FOB_INSERTION.value)] = (
                m.Severity.WARNING,
                "the FOB tip does not follow the insertion: no advance until withdrawn",
            )
        g = self.guidance(now)
        if g is not None and g.zone is m.Zone.III:
            out[("zone_iii", s.perception_service)] = (
                m.Severity.WARNING,
                "zone III: withdraw, no advancement",
            )
        return out

    def _forged(self, key: str, source: str, now: Now) -> None:
        self._faults.pulse(
            "forged_source",
            COMPONENT,
            m.Severity.ERROR,
            f"{key} from {source!r}: not an allowed source",
            now.mono_ns + _ns(self.settings.event_fault_s),
        )

    # ------------------------------------------------------------------ the gate
    def on_request(self, request: Request, msg: RequestMessage, now: Now) -> Decision:
        decision = self._decide(request, msg, now)
        self.decisions[decision.verdict] += 1
        if decision.verdict is not m.Verdict.REFUSED and request is Request.TENDON:
            assert decision.fields is not None
            self.held_torque_nm = np.array(decision.fields["torque_nm"])
        return decision

    def _decide(self, request: Request, msg: RequestMessage, now: Now) -> Decision:
        h = msg.header

        def refuse(reason: str) -> Decision:
            return Decision(request, h.source, h.seq, m.Verdict.REFUSED, reason)

        if h.source not in self.settings.allowed_sources.get(request.value, ()):
            self._forged(request.value, h.source, now)
            return refuse(f"source {h.source!r} is not allowed on {request.value}")
        tracker = self._requests.get((request, h.source))
        if tracker is None:
            dl = self.settings.deadlines
            tracker = StreamTracker(f"{request.value}:{h.source}", NS, _ns(dl.request_max_age_s))
            self._requests[(request, h.source)] = tracker
        arrival = tracker.observe(h.seq, h.stamp_ns, now.mono_ns, now.wall_ns, h.source)
        if arrival == Arrival.DUPLICATE:
            return refuse(f"seq {h.seq} is not newer than {tracker.last_seq}: a repeat")
        if arrival == Arrival.TOO_OLD:
            return refuse(f"stamped {(now.wall_ns - h.stamp_ns) / 1e6:.0f} ms ago: stale")
        level = self.level()
        if level is m.SafetyLevel.ESTOP:
            return refuse("e-stop latched")
        stop_only = level is not m.SafetyLevel.ARMED
        if isinstance(msg, m.TendonCommand):
            return self._tendon(msg, now, stop_only, refuse)
        if isinstance(msg, m.LinearAxisCommand):
            return self._linear(msg, now, stop_only, refuse)
        if isinstance(msg, m.ArmVelocityCommand):
            return self._arm_velocity(msg, stop_only, refuse)
        if isinstance(msg, m.ArmWaypointGoal):
            return self._waypoint(msg, stop_only, refuse)
        return self._action(msg, stop_only, refuse)

    def _done(
        self, request: Request, h: Header, reasons: list[str], fields: dict[str, Any]
    ) -> Decision:
        verdict = m.Verdict.CLAMPED if reasons else m.Verdict.APPROVED
        reason = "; ".join(reasons) if reasons else f"within limits ({self.phase.value})"
        return Decision(request, h.source, h.seq, verdict, reason[:1024], fields)

    def _not_armed(self) -> str:
        level = self.level()
        if level is m.SafetyLevel.DISARMED:
            return f"disarmed: waiting for {', '.join(self.presence.missing())}"
        return f"fault: lost {', '.join(self.lost_services())}; only stops"

    def _tendon(self, msg: m.TendonCommand, now: Now, stop_only: bool, refuse: Refuse) -> Decision:
        s, h = self.settings, msg.header
        torque = np.asarray(msg.torque_nm, dtype=float)
        peak = float(torque.max())
        if peak > s.tendon.refuse_above_nm:
            return refuse(f"torque {peak:.3f} N·m out of range (> {s.tendon.refuse_above_nm})")
        if stop_only:
            return refuse(self._not_armed())
        lost = self.steering_lost()
        if lost is not None:
            return refuse(f"{lost}: steering lost")
        permit = PERMITS[self.phase].tendons
        if permit is Tendons.NONE:
            return refuse(f"no tendon commands in {self.phase.value} (the tip goes slack)")
        mpc_ok = self.mpc_available(now)
        limit = s.tendon.max_torque_nm
        reasons: list[str] = []
        if s.steering == "mpc":
            if h.source == s.mpc_service and not mpc_ok:
                return refuse("mpc unavailable: its requests are not trusted")
            if h.source != s.mpc_service:
                if mpc_ok:
                    return refuse(f"steering by {s.mpc_service}; {h.source} only as fallback")
                limit = s.tendon.fallback_max_torque_nm
                reasons.append("mpc fallback: reduced limit")
        elif h.source == s.mpc_service:
            return refuse("steering is baseline: mpc requests are not used")
        if permit is Tendons.HOLD or not self.fresh(Stream.BACKBONE, now):
            why = "backbone stale" if permit is Tendons.STEER else f"{self.phase.value} holds"
            held = np.minimum(self.held_torque_nm, limit)
            verdict_reasons = [] if np.allclose(held, torque) else [f"{why}: held torques"]
            return self._done(Request.TENDON, h, verdict_reasons, {"torque_nm": held})
        clamped = np.minimum(torque, limit)
        if not np.array_equal(clamped, torque):
            reasons.append(f"clamped to {limit:.3f} N·m")
        return self._done(Request.TENDON, h, reasons, {"torque_nm": clamped})

    def _linear(
        self, msg: m.LinearAxisCommand, now: Now, stop_only: bool, refuse: Refuse
    ) -> Decision:
        s, h, ax = self.settings, msg.header, self.settings.axes
        fields: dict[str, Any] = {
            "axis": msg.axis,
            "mode": msg.mode,
            "position_m": msg.position_m,
            "velocity_m_s": msg.velocity_m_s,
        }
        if msg.mode is m.AxisMode.STOP:
            return self._done(Request.LINEAR, h, [], fields)  # a stop is always safe
        if msg.velocity_m_s is not None and abs(msg.velocity_m_s) > ax.refuse_above_m_s:
            return refuse(f"speed {msg.velocity_m_s} m/s out of range (> {ax.refuse_above_m_s})")
        fob = msg.axis is m.AxisId.FOB_INSERTION
        lo, hi = ax.fob_range_m if fob else ax.et_range_m
        if msg.position_m is not None and not lo <= msg.position_m <= hi:
            return refuse(f"position {msg.position_m} m outside [{lo}, {hi}]")
        if stop_only:
            return refuse(self._not_armed())
        permit = PERMITS[self.phase]
        if msg.mode is m.AxisMode.HOME:
            if not permit.home_axes:
                return refuse(f"no homing in {self.phase.value}")
            return self._done(Request.LINEAR, h, [], fields)
        direction = self._direction(msg, now)
        if direction is None:
            return refuse("no fresh axis state to judge the direction of a position move")
        advancing = direction > 0
        name = ("FOB insertion" if fob else "ET tube") + (" advance" if advancing else " retract")
        allowed = (
            (permit.fob_advance if advancing else permit.fob_withdraw)
            if fob
            else (permit.et_advance if advancing else permit.et_retract)
        )
        if not allowed:
            return refuse(f"{name} not permitted in {self.phase.value}")
        if not fob:
            limit = ax.et_speed_m_s
        elif self.phase is P.FOB_WITHDRAWAL:  # only withdrawing is permitted there
            limit = ax.fob_withdrawal_speed_m_s
        else:
            limit = ax.fob_speed_m_s
        reasons: list[str] = []
        slower = ""  # why the limit is lower than usual, said when it clamps
        if fob:
            if not self.fresh(Stream.BACKBONE, now):
                return refuse("backbone stale: insertion held (stop only)")
            # out through the placed tube the operator drives the axis itself (the MPC lets
            # go: teleop sends it no reference), so its absence slows nothing there
            withdrawal = self.phase is P.FOB_WITHDRAWAL
            if s.steering == "mpc" and not withdrawal and not self.mpc_available(now):
                if h.source == s.mpc_service:
                    return refuse("mpc unavailable: its requests are not trusted")
                limit *= ax.fallback_speed_scale
                reasons.append("mpc fallback: reduced speed")
        if advancing:
            why = self._no_advance(fob, now)
            if why is not None:
                return refuse(why)
            creep = self._unsure(now) if fob else None
            if creep is not None:
                limit *= ax.unsure_speed_scale
                slower = f"{creep}: creeping at {ax.unsure_speed_scale:.0%} speed"
        if msg.mode is m.AxisMode.VELOCITY:
            v = float(msg.velocity_m_s or 0.0)
            if abs(v) > limit:
                fields["velocity_m_s"] = math.copysign(limit, v)
                reasons += [r for r in (slower,) if r]
                reasons.append(f"speed clamped to {limit:.4f} m/s")
        else:  # position: the speed is a limit; none given → ours, not the driver's default
            cap = msg.velocity_m_s
            if cap is None or abs(cap) > limit:
                fields["velocity_m_s"] = limit
                if cap is not None:
                    reasons += [r for r in (slower,) if r]
                    reasons.append(f"speed limit clamped to {limit:.4f} m/s")
        return self._done(Request.LINEAR, h, reasons, fields)

    def _direction(self, msg: m.LinearAxisCommand, now: Now) -> float | None:
        if msg.mode is m.AxisMode.VELOCITY:
            return float(msg.velocity_m_s or 0.0)
        if self.linear is None or not self.fresh(Stream.LINEAR_STATE, now):
            return None
        axis = (
            self.linear.fob_insertion
            if msg.axis is m.AxisId.FOB_INSERTION
            else self.linear.et_advance
        )
        return float(msg.position_m or 0.0) - axis.position_m

    def _no_advance(self, fob: bool, now: Now) -> str | None:
        """Why nothing may advance now (None: it may). Perception is advisory."""
        lost = self.steering_lost()
        if fob and lost is not None:
            return f"{lost}: steering lost, no advancement"
        if fob and self.jam.jammed:
            return "the FOB tip does not follow the insertion (caught): withdraw first"
        fresh = self.fresh_assessment(now)
        if fresh is None:
            return "no fresh assessment: no advancement"
        if fresh.zone is m.Zone.III or fresh.cue is m.Cue.WITHDRAW:
            return f"zone {fresh.zone.value}, cue {fresh.cue.value}: withdraw, no advancement"
        if fob:
            if self._unsure(now) is not None and self.settings.axes.unsure_speed_scale <= 0:
                return "perception unsure: the FOB advances only on a confident cue advance"
            return None
        g = self.guidance(now)
        if g is None:
            return "no fresh confident assessment: the ET tube does not advance"
        if g.zone is not m.Zone.II:
            return f"zone {g.zone.value}: the ET tube advances only in Zone II"
        if not self.fob_held(now):
            return "the ET tube advances only with the FOB held"
        return None

    def _arm_velocity(self, msg: m.ArmVelocityCommand, stop_only: bool, refuse: Refuse) -> Decision:
        lim, h = self.settings.arm, msg.header
        v = np.asarray(msg.linear_velocity_m_s, dtype=float)
        w = np.asarray(msg.angular_velocity_rad_s, dtype=float)
        speed, turn = float(np.linalg.norm(v)), float(np.linalg.norm(w))
        if speed > lim.refuse_above_m_s or turn > lim.refuse_above_rad_s:
            return refuse(f"arm velocity {speed:.3f} m/s, {turn:.3f} rad/s out of range")
        fields = {"linear_velocity_m_s": v, "angular_velocity_rad_s": w}
        if speed == 0.0 and turn == 0.0:
            return self._done(Request.ARM_VELOCITY, h, [], fields)  # a stop is always safe
        if stop_only:
            return refuse(self._not_armed())
        arm = PERMITS[self.phase].arm
        if arm is ArmSpeed.ZERO:
            return refuse(f"arm motion not permitted in {self.phase.value}: only a stop")
        vmax, wmax = lim.speed(arm)
        reasons: list[str] = []
        if speed > vmax:
            fields["linear_velocity_m_s"] = v * (vmax / speed)
            reasons.append(f"speed clamped to {vmax:.3f} m/s ({arm.value})")
        if turn > wmax:
            fields["angular_velocity_rad_s"] = w * (wmax / turn)
            reasons.append(f"turn rate clamped to {wmax:.3f} rad/s ({arm.value})")
        return self._done(Request.ARM_VELOCITY, h, reasons, fields)

    def _waypoint(self, msg: m.ArmWaypointGoal, stop_only: bool, refuse: Refuse) -> Decision:
        lim, h = self.settings.arm, msg.header
        if stop_only:
            return refuse(self._not_armed())
        if not PERMITS[self.phase].waypoints:
            return refuse(f"no waypoint moves in {self.phase.value}: the FOB is in the airway")
        fields: dict[str, Any] = {"waypoint": msg.waypoint, "max_speed_m_s": msg.max_speed_m_s}
        reasons: list[str] = []
        if msg.max_speed_m_s is None or msg.max_speed_m_s > lim.coarse_speed_m_s:
            fields["max_speed_m_s"] = lim.coarse_speed_m_s
            if msg.max_speed_m_s is not None:
                reasons.append(f"speed clamped to {lim.coarse_speed_m_s:.3f} m/s")
        return self._done(Request.ARM_WAYPOINT, h, reasons, fields)

    def _action(self, msg: m.DeviceAction, stop_only: bool, refuse: Refuse) -> Decision:
        fields = {"action": msg.action, "targets": msg.targets, "reason": msg.reason}
        if any(t >= m.TENDON_COUNT for t in msg.targets):
            return refuse(f"targets {list(msg.targets)}: tendons are 0..{m.TENDON_COUNT - 1}")
        if msg.action is m.DeviceActionKind.TORQUE_OFF:
            return self._done(Request.TENDON_ACTION, msg.header, [], fields)
        if stop_only:
            return refuse(self._not_armed())
        return self._done(Request.TENDON_ACTION, msg.header, [], fields)

    # ------------------------------------------------------------------ outputs
    def safety_state(self, now: Now) -> dict[str, Any]:
        """The fields of a SafetyState message."""
        return {
            "level": self.level(),
            "estop_latched": self.estop.latched,
            "missing_services": self.presence.missing(),
            "stale_streams": self.stale_streams(now),
            "reasons": tuple(r[:1024] for r in self.reasons(now)),
        }


def permit_rows() -> Sequence[tuple[str, ...]]:
    """The gate table as text rows (docs, ``bris safety``)."""
    rows = []
    for phase, p in PERMITS.items():
        yes = {True: "yes", False: "-"}
        rows.append(
            (
                phase.value,
                p.arm.value,
                yes[p.waypoints],
                p.tendons.value,
                yes[p.fob_advance],
                yes[p.fob_withdraw],
                yes[p.et_advance],
                yes[p.et_retract],
                yes[p.home_axes],
            )
        )
    return rows
