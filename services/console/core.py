"""The console's pure core: the newest message of each stream in, a view model out.

No bus, no threads, no clock: every input carries its receive time (monotonic ns) and
:meth:`ConsoleCore.view` takes ``now``. The same core runs live (the shell feeds it from
latest-only slots) and in replay (the timeline feeds it recorded messages, with the log
time as the receive time and the playhead as ``now``), so a stream that was stale in a
recording shows as stale when the recording is scrubbed.

Rules the view keeps, whatever the inputs:

- a stream older than its limit (:class:`ConsoleLimits`) is ``stale`` (greyed, its age
  shown) and one never received is ``missing``; neither is ever drawn as if live;
- guidance (zone, cue, distance, the lumen arrow) is shown as live only while the
  assessment is live; a stale assessment shows its last values greyed and no arrow;
- the e-stop is *confirmed* only by a SafetyState received after the press that says it
  is latched (the supervisor's word); without one within ``estop_confirm_s`` the page says
  "not confirmed" (the drivers subscribe to the e-stop directly, so it still stops them);
- samples that failed to decode or validate (counted by the bus) are shown on the stream
  as bad data while the count keeps rising.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Generic, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bris.schemas.base import Message
from bris.schemas.messages import (
    AirwayAssessment,
    Backbone,
    Cue,
    EStop,
    Fault,
    ImageEncoding,
    ImageFrame,
    Phase,
    ProcedurePhase,
    SafetyLevel,
    SafetyState,
    ServiceHealth,
    Severity,
    Zone,
)

M = TypeVar("M", bound=Message)

NS_PER_S = 1_000_000_000
#: At most this many faults are listed (most severe, then newest, first).
MAX_FAULTS_LISTED = 50


class ConsoleLimits(BaseModel):
    """When a stream counts as stale, and how long the page waits for confirmations."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    # 30 Hz cameras: 0.5 s is 15 missed frames, long enough to ride out a hiccup on a loaded
    # host, short enough that an operator never steers on a frozen picture for long.
    image_stale_s: float = Field(default=0.5, gt=0.0, le=10.0)
    assessment_stale_s: float = Field(default=0.5, gt=0.0, le=10.0)
    # Phase and safety state come at 10 Hz.
    state_stale_s: float = Field(default=1.0, gt=0.0, le=10.0)
    backbone_stale_s: float = Field(default=0.5, gt=0.0, le=10.0)
    # Health comes at 1 Hz.
    health_stale_s: float = Field(default=3.0, gt=0.0, le=60.0)
    estop_confirm_s: float = Field(default=1.0, gt=0.0, le=10.0)
    reset_confirm_s: float = Field(default=2.0, gt=0.0, le=30.0)
    #: A cleared fault stays listed (greyed) this long, so a flicker is seen.
    fault_cleared_keep_s: float = Field(default=10.0, ge=0.0, le=600.0)
    #: Rejected samples within this window mark the stream as carrying bad data.
    bad_data_window_s: float = Field(default=5.0, gt=0.0, le=600.0)


class Stream(StrEnum):
    """The streams the console shows (one latest-only slot each)."""

    FOB = "fob"
    OVERLAY = "overlay"
    MOUTHPIECE = "mouthpiece"
    ASSESSMENT = "assessment"
    PHASE = "phase"
    SAFETY = "safety"
    BACKBONE = "backbone"


STREAM_MODEL: dict[Stream, type[Message]] = {
    Stream.FOB: ImageFrame,
    Stream.OVERLAY: ImageFrame,
    Stream.MOUTHPIECE: ImageFrame,
    Stream.ASSESSMENT: AirwayAssessment,
    Stream.PHASE: ProcedurePhase,
    Stream.SAFETY: SafetyState,
    Stream.BACKBONE: Backbone,
}


class Status(StrEnum):
    LIVE = "live"
    STALE = "stale"
    MISSING = "missing"


class EStopState(StrEnum):
    IDLE = "idle"  # no e-stop known to be latched
    SENT = "sent"  # pressed here, waiting for the supervisor's SafetyState
    LATCHED = "latched"  # the supervisor says it is latched
    UNCONFIRMED = "unconfirmed"  # pressed, but no SafetyState confirmed it in time
    RESET_SENT = "reset_sent"  # reset asked for, waiting for the supervisor
    UNKNOWN = "unknown"  # no live SafetyState: nobody says whether it is latched


class ActionRefusedError(ValueError):
    """An operator action the console will not send; the message says why."""


# --- formatting ---------------------------------------------------------------------------

ZONE_LABEL: dict[Zone, str] = {
    Zone.I: "Zone I · supraglottic / proximal trachea",
    Zone.II: "Zone II · mid-trachea, placement window",
    Zone.III: "Zone III · < 1 cm to carina or in a bronchus",
    Zone.UNKNOWN: "Zone unknown",
}
CUE_LABEL: dict[Cue, str] = {
    Cue.ADVANCE: "ADVANCE",
    Cue.MAINTAIN: "MAINTAIN POSITION",
    Cue.WITHDRAW: "WITHDRAW",
    Cue.NONE: "NO GUIDANCE",
}
PHASE_LABEL: dict[Phase, str] = {
    Phase.IDLE: "Idle",
    Phase.APPROACH: "Approach (waypoints)",
    Phase.FINE_ALIGNMENT: "Fine alignment into the mouthpiece",
    Phase.NAVIGATION: "Navigation under depth guidance",
    Phase.TARGET_REACHED: "Target reached (Zone II)",
    Phase.FOB_HOLD: "FOB hold",
    Phase.RAILROADING: "Railroading the ET tube",
    Phase.FOB_WITHDRAWAL: "FOB withdrawal",
    Phase.ARM_RETRACTION: "Arm retraction",
    Phase.COMPLETE: "Complete",
    Phase.ABORTED: "Aborted",
}
SEVERITY_RANK: dict[Severity, int] = {
    Severity.CRITICAL: 3,
    Severity.ERROR: 2,
    Severity.WARNING: 1,
    Severity.INFO: 0,
}


def format_distance(distance_m: float | None) -> str:
    """Tip-to-carina distance for large type: centimetres, one decimal; unknown as a dash."""
    if distance_m is None:
        return "—"
    return f"{distance_m * 100.0:.1f} cm"


def format_clock(t_s: float) -> str:
    """Seconds as m:ss.s (a replay's playhead)."""
    minutes, seconds = divmod(max(0.0, t_s), 60.0)
    return f"{int(minutes)}:{seconds:04.1f}"


def format_age(age_s: float | None) -> str:
    if age_s is None:
        return "never received"
    if age_s < 10.0:
        return f"{age_s:.1f} s"
    if age_s < 120.0:
        return f"{age_s:.0f} s"
    if age_s < 7200.0:
        return f"{age_s / 60.0:.0f} min"
    return f"{age_s / 3600.0:.0f} h"


def mime_of(encoding: ImageEncoding) -> str:
    return "image/jpeg" if encoding is ImageEncoding.JPEG else "image/png"


# --- the view model (what the page gets, as JSON) -----------------------------------------


class View(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class StreamView(View):
    status: Status
    age_s: float | None
    age_text: str
    bad_data: bool = Field(description="samples rejected within the bad-data window")
    rejected: int


class ImageRef(View):
    """Which picture a camera panel shows; the bytes go to the page separately."""

    token: int = Field(description="changes with every new frame")
    mime: str
    width_px: int
    height_px: int


class Arrow(View):
    """The lumen-alignment arrow in the assessed frame's pixels: camera centre → lumen."""

    from_px: tuple[float, float]
    to_px: tuple[float, float]
    length_px: float


class CameraView(View):
    stream: StreamView
    source: Literal["overlay", "raw", "none"]
    image: ImageRef | None
    #: Drawn by the page over the picture, in its pixels: only on a live raw FOB frame with a
    #: live assessment (perception's overlay has its own arrow drawn in).
    arrow: Arrow | None = None


class GuidanceView(View):
    stream: StreamView
    zone: Zone
    zone_label: str
    cue: Cue
    cue_label: str
    distance_m: float | None
    distance_text: str
    confidence: float | None
    carina_detected: bool
    backend: str
    arrow: Arrow | None


class PhaseChoice(View):
    phase: Phase
    label: str


class PhaseView(View):
    stream: StreamView
    phase: Phase | None
    label: str
    allowed_next: tuple[PhaseChoice, ...]
    reason: str


class SafetyView(View):
    stream: StreamView
    level: SafetyLevel | None
    estop_latched: bool | None
    missing_services: tuple[str, ...]
    stale_streams: tuple[str, ...]
    reasons: tuple[str, ...]


class EStopView(View):
    state: EStopState
    text: str
    last_seen: str | None = Field(description="the newest e-stop message on the bus, any sender")


class BackboneView(View):
    stream: StreamView
    #: Two orthogonal projections of the 48 points, millimetres: (z, x) and (z, y).
    side_mm: tuple[tuple[float, float], ...]
    top_mm: tuple[tuple[float, float], ...]
    tip_mm: tuple[float, float, float] | None


class FaultView(View):
    component: str
    code: str
    severity: Severity
    message: str
    active: bool
    age_s: float
    age_text: str


class ServiceView(View):
    name: str
    alive: bool | None = Field(description="liveliness token present; None: never seen")
    state: str | None
    status: Status
    age_text: str
    loop_rate_hz: float | None
    deadline_misses: int
    dropped: int
    rejected: int


class TimelineView(View):
    """Replay only: the recording's span and the playhead, seconds from its start."""

    duration_s: float
    t_s: float
    t_text: str
    playing: bool
    rate: float
    file: str


class ConsoleView(View):
    mode: Literal["live", "replay"]
    actions_enabled: bool
    fob: CameraView
    mouthpiece: CameraView
    guidance: GuidanceView
    phase: PhaseView
    safety: SafetyView
    estop: EStopView
    backbone: BackboneView
    faults: tuple[FaultView, ...]
    services: tuple[ServiceView, ...]
    timeline: TimelineView | None = None


@dataclass(frozen=True)
class Picture:
    """A frame's bytes for the page, named by the token its :class:`ImageRef` carries."""

    token: int
    mime: str
    data: bytes


@dataclass(frozen=True)
class Rendered:
    view: ConsoleView
    #: "fob" and "mouthpiece" → the picture the panel shows (absent: none).
    pictures: dict[str, Picture]


# --- inputs -------------------------------------------------------------------------------


class Slot(Generic[M]):
    """The newest message of one stream and when it arrived."""

    def __init__(self) -> None:
        self.message: M | None = None
        self.recv_mono_ns: int | None = None
        self.token = 0

    def put(self, message: M, recv_mono_ns: int) -> None:
        self.message, self.recv_mono_ns = message, recv_mono_ns
        self.token += 1

    def age_s(self, now_mono_ns: int) -> float | None:
        if self.recv_mono_ns is None:
            return None
        return max(0.0, (now_mono_ns - self.recv_mono_ns) / NS_PER_S)

    def status(self, now_mono_ns: int, limit_s: float) -> Status:
        age = self.age_s(now_mono_ns)
        if age is None:
            return Status.MISSING
        return Status.LIVE if age <= limit_s else Status.STALE


@dataclass
class _RejectTrack:
    count: int = 0
    last_rise_ns: int | None = None


@dataclass
class _FaultEntry:
    fault: Fault
    #: When it was first raised (its age on the page); repeats of an active fault keep it.
    recv_mono_ns: int
    cleared_ns: int | None = None


@dataclass
class _ServiceEntry:
    health: ServiceHealth | None = None
    recv_mono_ns: int | None = None
    alive: bool | None = None


class ConsoleCore:
    """Holds the newest of everything; :meth:`view` turns it into what the page shows."""

    def __init__(self, limits: ConsoleLimits, *, mode: Literal["live", "replay"] = "live") -> None:
        self.limits = limits
        self.mode: Literal["live", "replay"] = mode
        self.actions_enabled = mode == "live"
        self.slots: dict[Stream, Slot[Any]] = {stream: Slot() for stream in Stream}
        self._rejects: dict[Stream, _RejectTrack] = {stream: _RejectTrack() for stream in Stream}
        self._faults: dict[tuple[str, str], _FaultEntry] = {}
        self._services: dict[str, _ServiceEntry] = {}
        self._estop_sent_ns: int | None = None
        self._reset_sent_ns: int | None = None
        self._last_estop: tuple[EStop, int] | None = None

    # -- inputs --------------------------------------------------------------------------

    def put(self, stream: Stream, message: Message, recv_mono_ns: int) -> None:
        expected = STREAM_MODEL[stream]
        if type(message) is not expected:
            raise TypeError(f"stream {stream.value} carries {expected.__name__}, not {message!r}")
        self.slots[stream].put(message, recv_mono_ns)

    def put_fault(self, fault: Fault, recv_mono_ns: int) -> None:
        key = (fault.component, fault.code)
        entry = self._faults.get(key)
        if fault.active:
            if entry is None or entry.cleared_ns is not None:
                self._faults[key] = _FaultEntry(fault, recv_mono_ns)
            else:
                entry.fault = fault  # a repeat (or a new message): the age runs on
        elif entry is not None and entry.cleared_ns is None:
            entry.fault, entry.cleared_ns = fault, recv_mono_ns

    def put_health(self, health: ServiceHealth, recv_mono_ns: int) -> None:
        entry = self._services.setdefault(health.service, _ServiceEntry())
        entry.health, entry.recv_mono_ns = health, recv_mono_ns

    def put_alive(self, service: str, alive: bool) -> None:
        self._services.setdefault(service, _ServiceEntry()).alive = alive

    def put_estop(self, estop: EStop, recv_mono_ns: int) -> None:
        """An e-stop message seen on the bus (from this console or any other sender)."""
        self._last_estop = (estop, recv_mono_ns)

    def set_rejected(self, stream: Stream, count: int, now_mono_ns: int) -> None:
        """The bus' running count of rejected samples on a stream."""
        track = self._rejects[stream]
        if count > track.count:
            track.last_rise_ns = now_mono_ns
        track.count = count

    # -- operator actions ------------------------------------------------------------------

    def press_estop(self, operator: str, now_mono_ns: int) -> dict[str, object]:
        """The EStop fields to publish for a press. Always allowed while live."""
        if not self.actions_enabled:
            raise ActionRefusedError("replay: there are no actuators to stop")
        self._estop_sent_ns = now_mono_ns
        self._reset_sent_ns = None
        return {"engaged": True, "reason": "console e-stop button", "operator": operator}

    def request_reset(self, operator: str, now_mono_ns: int) -> dict[str, object]:
        if not self.actions_enabled:
            raise ActionRefusedError("replay: nothing to reset")
        safety: SafetyState | None = self.slots[Stream.SAFETY].message
        if safety is None or not safety.estop_latched:
            raise ActionRefusedError("no latched e-stop is reported by the supervisor")
        self._reset_sent_ns = now_mono_ns
        self._estop_sent_ns = None
        return {"engaged": False, "reason": "console e-stop reset", "operator": operator}

    def request_phase(self, target: Phase, operator: str, now_mono_ns: int) -> dict[str, object]:
        if not self.actions_enabled:
            raise ActionRefusedError("replay: the procedure cannot be changed")
        slot: Slot[ProcedurePhase] = self.slots[Stream.PHASE]
        if slot.message is None:
            raise ActionRefusedError("no procedure phase from the supervisor yet")
        if slot.status(now_mono_ns, self.limits.state_stale_s) is not Status.LIVE:
            raise ActionRefusedError("the procedure phase is stale: supervisor not reporting")
        if target not in slot.message.allowed_next:
            allowed = ", ".join(p.value for p in slot.message.allowed_next) or "none"
            raise ActionRefusedError(
                f"{target.value} is not an allowed next step from "
                f"{slot.message.phase.value} (allowed: {allowed})"
            )
        return {"target": target, "operator": operator}

    # -- output --------------------------------------------------------------------------

    def render(self, now_mono_ns: int, timeline: TimelineView | None = None) -> Rendered:
        pictures: dict[str, Picture] = {}
        fob = self._fob_view(now_mono_ns, pictures)
        mouthpiece = self._camera_view(
            "mouthpiece", Stream.MOUTHPIECE, "raw", now_mono_ns, pictures
        )
        guidance = self._guidance_view(now_mono_ns)
        if fob.source == "raw" and fob.stream.status is Status.LIVE and guidance.arrow:
            fob = fob.model_copy(update={"arrow": guidance.arrow})
        view = ConsoleView(
            mode=self.mode,
            actions_enabled=self.actions_enabled,
            fob=fob,
            mouthpiece=mouthpiece,
            guidance=guidance,
            phase=self._phase_view(now_mono_ns),
            safety=self._safety_view(now_mono_ns),
            estop=self._estop_view(now_mono_ns),
            backbone=self._backbone_view(now_mono_ns),
            faults=self._fault_views(now_mono_ns),
            services=self._service_views(now_mono_ns),
            timeline=timeline,
        )
        return Rendered(view, pictures)

    def view(self, now_mono_ns: int) -> ConsoleView:
        return self.render(now_mono_ns).view

    def _stream_view(self, stream: Stream, limit_s: float, now: int) -> StreamView:
        slot = self.slots[stream]
        age = slot.age_s(now)
        track = self._rejects[stream]
        window_ns = round(self.limits.bad_data_window_s * NS_PER_S)
        bad = track.last_rise_ns is not None and now - track.last_rise_ns <= window_ns
        return StreamView(
            status=slot.status(now, limit_s),
            age_s=None if age is None else round(age, 3),
            age_text=format_age(age),
            bad_data=bad,
            rejected=track.count,
        )

    def _camera_view(
        self,
        name: str,
        stream: Stream,
        source: Literal["overlay", "raw"],
        now: int,
        pictures: dict[str, Picture],
    ) -> CameraView:
        slot: Slot[ImageFrame] = self.slots[stream]
        sview = self._stream_view(stream, self.limits.image_stale_s, now)
        frame = slot.message
        if frame is None:
            return CameraView(stream=sview, source="none", image=None)
        # Tokens of the two FOB sources must differ: the page reloads when the token changes.
        token = slot.token * 2 + (1 if stream is Stream.OVERLAY else 0)
        mime = mime_of(frame.encoding)
        pictures[name] = Picture(token, mime, frame.data)
        ref = ImageRef(token=token, mime=mime, width_px=frame.width_px, height_px=frame.height_px)
        return CameraView(stream=sview, source=source, image=ref)

    def _fob_view(self, now: int, pictures: dict[str, Picture]) -> CameraView:
        """The overlay while it is live; else the raw frame (live or not); else a stale
        overlay; else nothing."""
        limit = self.limits.image_stale_s
        overlay, raw = self.slots[Stream.OVERLAY], self.slots[Stream.FOB]
        if overlay.status(now, limit) is Status.LIVE:
            chosen = self._camera_view("fob", Stream.OVERLAY, "overlay", now, pictures)
        elif raw.message is not None or overlay.message is None:
            chosen = self._camera_view("fob", Stream.FOB, "raw", now, pictures)
        else:
            chosen = self._camera_view("fob", Stream.OVERLAY, "overlay", now, pictures)
        # Bad data on either FOB stream is bad data on the FOB panel.
        other = Stream.FOB if chosen.source == "overlay" else Stream.OVERLAY
        other_view = self._stream_view(other, limit, now)
        if other_view.bad_data and not chosen.stream.bad_data:
            stream = chosen.stream.model_copy(
                update={"bad_data": True, "rejected": chosen.stream.rejected + other_view.rejected}
            )
            chosen = chosen.model_copy(update={"stream": stream})
        return chosen

    def _guidance_view(self, now: int) -> GuidanceView:
        sview = self._stream_view(Stream.ASSESSMENT, self.limits.assessment_stale_s, now)
        a: AirwayAssessment | None = self.slots[Stream.ASSESSMENT].message
        if a is None:
            return GuidanceView(
                stream=sview,
                zone=Zone.UNKNOWN,
                zone_label=ZONE_LABEL[Zone.UNKNOWN],
                cue=Cue.NONE,
                cue_label=CUE_LABEL[Cue.NONE],
                distance_m=None,
                distance_text=format_distance(None),
                confidence=None,
                carina_detected=False,
                backend="",
                arrow=None,
            )
        arrow = None
        if sview.status is Status.LIVE and a.lumen_center_px is not None:
            tip = (float(a.lumen_center_px[0]), float(a.lumen_center_px[1]))
            v = (0.0, 0.0) if a.misalignment_px is None else tuple(map(float, a.misalignment_px))
            arrow = Arrow(
                from_px=(round(tip[0] - v[0], 1), round(tip[1] - v[1], 1)),
                to_px=(round(tip[0], 1), round(tip[1], 1)),
                length_px=round(float(np.hypot(v[0], v[1])), 1),
            )
        return GuidanceView(
            stream=sview,
            zone=a.zone,
            zone_label=ZONE_LABEL[a.zone],
            cue=a.cue,
            cue_label=CUE_LABEL[a.cue],
            distance_m=a.carina_distance_m,
            distance_text=format_distance(a.carina_distance_m),
            confidence=round(a.confidence, 3),
            carina_detected=a.carina_detected,
            backend=a.backend,
            arrow=arrow,
        )

    def _phase_view(self, now: int) -> PhaseView:
        sview = self._stream_view(Stream.PHASE, self.limits.state_stale_s, now)
        p: ProcedurePhase | None = self.slots[Stream.PHASE].message
        if p is None:
            return PhaseView(
                stream=sview, phase=None, label="No procedure phase", allowed_next=(), reason=""
            )
        choices = tuple(PhaseChoice(phase=n, label=PHASE_LABEL[n]) for n in p.allowed_next)
        return PhaseView(
            stream=sview,
            phase=p.phase,
            label=PHASE_LABEL[p.phase],
            allowed_next=choices,
            reason=p.reason,
        )

    def _safety_view(self, now: int) -> SafetyView:
        sview = self._stream_view(Stream.SAFETY, self.limits.state_stale_s, now)
        s: SafetyState | None = self.slots[Stream.SAFETY].message
        if s is None:
            return SafetyView(
                stream=sview,
                level=None,
                estop_latched=None,
                missing_services=(),
                stale_streams=(),
                reasons=(),
            )
        return SafetyView(
            stream=sview,
            level=s.level,
            estop_latched=s.estop_latched,
            missing_services=s.missing_services,
            stale_streams=s.stale_streams,
            reasons=s.reasons,
        )

    def estop_state(self, now: int) -> tuple[EStopState, str]:
        slot: Slot[SafetyState] = self.slots[Stream.SAFETY]
        live = slot.status(now, self.limits.state_stale_s) is Status.LIVE
        safety = slot.message
        recv = slot.recv_mono_ns
        if self._reset_sent_ns is not None:
            heard = live and recv is not None and recv >= self._reset_sent_ns
            if heard and safety is not None and not safety.estop_latched:
                self._reset_sent_ns = None  # confirmed; follow the supervisor from here
            elif (now - self._reset_sent_ns) / NS_PER_S <= self.limits.reset_confirm_s:
                return EStopState.RESET_SENT, "Reset requested: waiting for the supervisor"
            else:
                self._reset_sent_ns = None
                if live and safety is not None and safety.estop_latched:
                    return EStopState.LATCHED, "E-STOP LATCHED · reset was not accepted"
        if self._estop_sent_ns is not None:
            heard = live and recv is not None and recv >= self._estop_sent_ns
            if heard and safety is not None and safety.estop_latched:
                self._estop_sent_ns = None
                return EStopState.LATCHED, "E-STOP LATCHED · confirmed by the supervisor"
            if (now - self._estop_sent_ns) / NS_PER_S <= self.limits.estop_confirm_s:
                return EStopState.SENT, "E-stop sent: waiting for confirmation"
            why = "the supervisor reports no latch" if live else "no safety state from supervisor"
            return (
                EStopState.UNCONFIRMED,
                f"E-STOP SENT · NOT CONFIRMED ({why}); use the physical e-stop",
            )
        if not live or safety is None:
            return EStopState.UNKNOWN, "Safety state unknown: supervisor not reporting"
        if safety.estop_latched:
            return EStopState.LATCHED, "E-STOP LATCHED · confirmed by the supervisor"
        return EStopState.IDLE, "Not stopped"

    def _estop_view(self, now: int) -> EStopView:
        state, text = self.estop_state(now)
        last = None
        if self._last_estop is not None:
            estop, recv = self._last_estop
            what = "engaged" if estop.engaged else "reset"
            age = format_age(max(0.0, (now - recv) / NS_PER_S))
            last = f"{what} by {estop.operator} ({estop.reason}), {age} ago"
        return EStopView(state=state, text=text, last_seen=last)

    def _backbone_view(self, now: int) -> BackboneView:
        sview = self._stream_view(Stream.BACKBONE, self.limits.backbone_stale_s, now)
        b: Backbone | None = self.slots[Stream.BACKBONE].message
        if b is None:
            return BackboneView(stream=sview, side_mm=(), top_mm=(), tip_mm=None)
        mm = np.round(b.points_m * 1000.0, 1)
        side = tuple((float(z), float(x)) for x, _, z in mm)
        top = tuple((float(z), float(y)) for _, y, z in mm)
        tip = mm[-1]
        return BackboneView(
            stream=sview,
            side_mm=side,
            top_mm=top,
            tip_mm=(float(tip[0]), float(tip[1]), float(tip[2])),
        )

    def _fault_views(self, now: int) -> tuple[FaultView, ...]:
        keep_ns = round(self.limits.fault_cleared_keep_s * NS_PER_S)
        for key in [
            k
            for k, e in self._faults.items()
            if e.cleared_ns is not None and now - e.cleared_ns > keep_ns
        ]:
            del self._faults[key]
        entries = sorted(
            self._faults.values(),
            key=lambda e: (
                e.cleared_ns is None,
                SEVERITY_RANK[e.fault.severity],
                e.recv_mono_ns,
            ),
            reverse=True,
        )
        views = []
        for e in entries[:MAX_FAULTS_LISTED]:
            # Active: how long it has been active; cleared: how long ago it cleared.
            since = e.recv_mono_ns if e.cleared_ns is None else e.cleared_ns
            age = max(0.0, (now - since) / NS_PER_S)
            views.append(
                FaultView(
                    component=e.fault.component,
                    code=e.fault.code,
                    severity=e.fault.severity,
                    message=e.fault.message,
                    active=e.cleared_ns is None,
                    age_s=round(age, 3),
                    age_text=format_age(age),
                )
            )
        return tuple(views)

    def _service_views(self, now: int) -> tuple[ServiceView, ...]:
        views = []
        limit_ns = round(self.limits.health_stale_s * NS_PER_S)
        for name in sorted(self._services):
            e = self._services[name]
            h = e.health
            if e.recv_mono_ns is None:
                status, age_text = Status.MISSING, "no health received"
            else:
                age = max(0.0, (now - e.recv_mono_ns) / NS_PER_S)
                status = Status.LIVE if now - e.recv_mono_ns <= limit_ns else Status.STALE
                age_text = format_age(age)
            views.append(
                ServiceView(
                    name=name,
                    alive=e.alive,
                    state=None if h is None else h.state.value,
                    status=status,
                    age_text=age_text,
                    loop_rate_hz=None if h is None else round(h.loop_rate_hz, 1),
                    deadline_misses=0 if h is None else h.deadline_misses,
                    dropped=0 if h is None else sum(s.dropped for s in h.streams),
                    rejected=0 if h is None else sum(s.rejected for s in h.streams),
                )
            )
        return tuple(views)


def faults_in(views: Iterable[FaultView], *, active: bool = True) -> list[str]:
    """``component/code`` of the listed faults (tests and logs)."""
    return [f"{v.component}/{v.code}" for v in views if v.active is active]
