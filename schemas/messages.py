"""Every message BRIS carries. SI units; a field whose unit is not obvious names it.

Frames: positions are in the rig frame (metres) unless a field says otherwise. Tendons are
indexed 0..3 = up, right, down, left as seen in the FOB camera image (90° apart).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from bris.schemas.base import (
    UINT64_MAX,
    ArraySpec,
    Blob,
    Frozen,
    Message,
    NonNegative,
    Quaternion,
    SignedUnit,
    UnitInterval,
    Vector2,
    Vector3,
)

BACKBONE_POINTS = 48
TENDON_COUNT = 4
#: Largest image a frame may carry; larger samples are rejected by the codec as oversized.
MAX_IMAGE_BYTES = 4 * 1024 * 1024
JPEG_MAGIC = b"\xff\xd8"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

TendonVector = Annotated[np.ndarray, ArraySpec(TENDON_COUNT)]
#: A tendon only pulls: goal torques are non-negative.
TendonPull = Annotated[np.ndarray, ArraySpec(TENDON_COUNT, ge=0.0)]
BackbonePoints = Annotated[np.ndarray, ArraySpec(BACKBONE_POINTS, 3)]

Count = Annotated[int, Field(ge=0, le=UINT64_MAX)]
Name = Annotated[str, Field(min_length=1, max_length=64)]
Text = Annotated[str, Field(max_length=1024)]


# --- enumerations -------------------------------------------------------------------------


class Zone(StrEnum):
    """Airway zone along the tracheobronchial axis (paper, Sec. "Depth estimation")."""

    I = "I"  # noqa: E741 - the paper's name: supraglottic and proximal trachea
    II = "II"  # mid-trachea, the placement window
    III = "III"  # < 1 cm to the carina, or inside a main bronchus
    UNKNOWN = "unknown"


#: The zones' boundaries by tip-to-carina distance, m (the paper's): Zone III below 1 cm (or in
#: a main bronchus), Zone II from there to 5 cm — the mid-tracheal placement window — and
#: Zone I beyond. The simulator's truth and perception's defaults both start from these.
ZONE_III_BELOW_M = 0.01
ZONE_II_BELOW_M = 0.05

#: The rig's soft limits of its two lead-screw axes, m from home (board frame): the FOB
#: insertion and the ET advance. The ET tube's tip rides 20 mm behind the FOB's with both
#: carriages home, so the ET axis reaches past the FOB's deepest insertion by that much
#: (it was 0.23 m: at a FOB held 240 mm in, the tube could never reach its tip).
FOB_AXIS_MAX_M = 0.28
ET_AXIS_MAX_M = 0.30


class Cue(StrEnum):
    ADVANCE = "advance"
    MAINTAIN = "maintain"
    WITHDRAW = "withdraw"
    NONE = "none"  # no reliable guidance: never treated as Advance


class CameraId(StrEnum):
    FOB = "fob"
    MOUTHPIECE = "mouthpiece"


class ImageEncoding(StrEnum):
    JPEG = "jpeg"
    PNG = "png"


class AxisId(StrEnum):
    FOB_INSERTION = "fob_insertion"
    ET_ADVANCE = "et_advance"


class AxisMode(StrEnum):
    POSITION = "position"
    VELOCITY = "velocity"
    STOP = "stop"
    HOME = "home"


class ArmMode(StrEnum):
    IDLE = "idle"
    VELOCITY = "velocity"
    WAYPOINT = "waypoint"
    FAULT = "fault"


class Phase(StrEnum):
    """The intubation procedure, in order (DESIGN.md, "What the system is")."""

    IDLE = "idle"
    APPROACH = "approach"
    FINE_ALIGNMENT = "fine_alignment"
    NAVIGATION = "navigation"
    TARGET_REACHED = "target_reached"
    FOB_HOLD = "fob_hold"
    RAILROADING = "railroading"
    FOB_WITHDRAWAL = "fob_withdrawal"
    ARM_RETRACTION = "arm_retraction"
    COMPLETE = "complete"
    ABORTED = "aborted"


class SafetyLevel(StrEnum):
    DISARMED = "disarmed"  # not every expected service is present yet
    ARMED = "armed"
    ESTOP = "estop"  # latched until an explicit reset
    FAULT = "fault"


class Severity(StrEnum):
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"
    CRITICAL = "critical"


class Verdict(StrEnum):
    APPROVED = "approved"
    CLAMPED = "clamped"
    REFUSED = "refused"


class MpcStatus(StrEnum):
    OK = "ok"
    MAX_ITER = "max_iter"
    FAILED = "failed"
    DEADLINE_MISS = "deadline_miss"
    FALLBACK = "fallback"


class DeviceActionKind(StrEnum):
    """Device-level actions that only an approved request may trigger."""

    REBOOT = "reboot"  # clears a latched hardware error; the device comes back torque-off
    TORQUE_ON = "torque_on"
    TORQUE_OFF = "torque_off"
    CLEAR_FAULT = "clear_fault"


class HealthState(StrEnum):
    STARTING = "starting"
    RUNNING = "running"
    DEGRADED = "degraded"
    STOPPING = "stopping"


# --- operator input -----------------------------------------------------------------------


class JoystickState(Message):
    """Raw HID state, normalised: axes in [-1, 1], throttle slider in [0, 1]."""

    axes: tuple[SignedUnit, SignedUnit, SignedUnit] = Field(description="x, y, z")
    throttle: UnitInterval = Field(description="speed gain slider")
    hat: tuple[Annotated[int, Field(ge=-1, le=1)], Annotated[int, Field(ge=-1, le=1)]] = Field(
        description="hat switch x (right +), y (up +)"
    )
    buttons: tuple[bool, ...] = Field(max_length=32, description="by device index")
    device: Name = "joystick"


# --- robot arm ----------------------------------------------------------------------------

#: The two named waypoints of the procedure (the arm driver's defaults, teleop's waypoint
#: buttons, the supervisor's arm guards): the approach pose in front of the mouthpiece, and
#: home, where the arm starts and returns to in the retraction.
APPROACH_WAYPOINT = "approach"
HOME_WAYPOINT = "home"


class ArmState(Message):
    position_m: Vector3
    orientation_xyzw: Quaternion
    linear_velocity_m_s: Vector3
    mode: ArmMode
    waypoint: Name | None = Field(default=None, description="waypoint being moved to")
    fault: Text | None = None
    at_waypoint: Name | None = Field(
        default=None,
        description="the named waypoint the arm is at: within the driver's arrival tolerance "
        "of its position, stopped, with no move under way (None: at none)",
    )

    @model_validator(mode="after")
    def _unit_quaternion(self) -> ArmState:
        norm = float(np.linalg.norm(self.orientation_xyzw))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"orientation_xyzw must be a unit quaternion, norm {norm:.4f}")
        return self


class ArmVelocityCommand(Message):
    """Cartesian end-effector velocity in the arm base frame."""

    linear_velocity_m_s: Vector3
    angular_velocity_rad_s: Vector3


class ArmWaypointGoal(Message):
    waypoint: Name = Field(description="a waypoint named in the arm driver's config")
    max_speed_m_s: float | None = Field(default=None, gt=0.0)


# --- tendons (Dynamixel) ------------------------------------------------------------------


class TendonState(Message):
    position_rad: TendonVector
    velocity_rad_s: TendonVector
    current_a: TendonVector
    torque_nm: TendonVector = Field(description="estimated from current")
    hardware_error: tuple[Annotated[int, Field(ge=0, le=255)], ...] = Field(
        min_length=TENDON_COUNT, max_length=TENDON_COUNT, description="status bits"
    )
    torque_enabled: bool
    connected: bool
    comm_retries: Count = 0


class TendonCommand(Message):
    """Goal torque per tendon; a tendon only pulls, so torques are non-negative."""

    torque_nm: TendonPull


class DeviceAction(Message):
    """An action on some actuators of a device (tendon indices 0..3, or axis indices)."""

    action: DeviceActionKind
    targets: tuple[Annotated[int, Field(ge=0, le=15)], ...] = Field(min_length=1, max_length=16)
    reason: Text = ""


# --- lead-screw axes (stepper board) ------------------------------------------------------


class AxisState(Frozen):
    position_m: float
    velocity_m_s: float
    homed: bool
    moving: bool
    at_limit: bool
    fault: Text | None = None


class LinearAxesState(Message):
    fob_insertion: AxisState
    et_advance: AxisState
    connected: bool


class LinearAxisCommand(Message):
    axis: AxisId
    mode: AxisMode
    position_m: float | None = Field(default=None, description="target, for mode=position")
    velocity_m_s: float | None = Field(
        default=None, description="signed for mode=velocity; speed limit for mode=position"
    )

    @model_validator(mode="after")
    def _fields_for_mode(self) -> LinearAxisCommand:
        if self.mode is AxisMode.POSITION and self.position_m is None:
            raise ValueError("mode=position needs position_m")
        if self.mode is AxisMode.VELOCITY and self.velocity_m_s is None:
            raise ValueError("mode=velocity needs velocity_m_s")
        return self


# --- shape sensing ------------------------------------------------------------------------


class Backbone(Message):
    """The fiber-optic shape sensor's reconstruction: 48 points, proximal to distal."""

    points_m: BackbonePoints
    frame_id: Name = "rig"


class TipState(Message):
    """FOB tip state x = [p, v]."""

    position_m: Vector3
    velocity_m_s: Vector3
    frame_id: Name = "rig"


# --- cameras and perception ---------------------------------------------------------------


class ImageFrame(Message):
    camera: CameraId
    encoding: ImageEncoding
    width_px: int = Field(ge=1, le=8192)
    height_px: int = Field(ge=1, le=8192)
    data: Blob = Field(max_length=MAX_IMAGE_BYTES)
    depth_scale_m: float | None = Field(
        default=None, gt=0.0, description="metres per unit, for a 16-bit PNG depth image"
    )

    @model_validator(mode="after")
    def _magic_matches_encoding(self) -> ImageFrame:
        magic = JPEG_MAGIC if self.encoding is ImageEncoding.JPEG else PNG_MAGIC
        if not self.data.startswith(magic):
            raise ValueError(f"data does not start like a {self.encoding.value} image")
        return self


class AirwayAssessment(Message):
    """Perception's advice for one FOB frame. Advisory: stale or missing never advances."""

    frame_seq: Count = Field(description="header.seq of the assessed frame")
    frame_stamp_ns: Count
    carina_distance_m: NonNegative | None = Field(description="tip to carina; None if unknown")
    zone: Zone
    cue: Cue
    lumen_center_px: Vector2 | None = Field(description="image point of maximum depth")
    misalignment_px: Vector2 | None = Field(
        description="v = C_lumen - C_cam, x right and y down in pixels"
    )
    confidence: UnitInterval
    carina_detected: bool
    backend: Name


# --- control ------------------------------------------------------------------------------


class TipReference(Message):
    """The operator's Cartesian tip reference for the MPC (from teleop)."""

    mode: Literal["position", "velocity"]
    position_m: Vector3 | None = None
    velocity_m_s: Vector3 | None = None
    frame_id: Name = "rig"

    @model_validator(mode="after")
    def _fields_for_mode(self) -> TipReference:
        if self.mode == "position" and self.position_m is None:
            raise ValueError("mode=position needs position_m")
        if self.mode == "velocity" and self.velocity_m_s is None:
            raise ValueError("mode=velocity needs velocity_m_s")
        return self


class MpcDiagnostics(Message):
    solve_time_s: NonNegative
    cost: NonNegative
    status: MpcStatus
    iterations: Count
    deadline_misses: Count = Field(description="since the service started")
    horizon: int = Field(ge=1)


# --- procedure and safety -----------------------------------------------------------------


class ProcedurePhase(Message):
    phase: Phase
    entered_ns: Count = Field(description="wall clock when the phase was entered")
    allowed_next: tuple[Phase, ...]
    reason: Text = ""


class PhaseRequest(Message):
    """An operator's confirmation to move the procedure to another phase."""

    target: Phase
    operator: Name


class SafetyState(Message):
    level: SafetyLevel
    estop_latched: bool
    missing_services: tuple[Name, ...] = ()
    stale_streams: tuple[str, ...] = ()
    reasons: tuple[Text, ...] = ()


class EStop(Message):
    """engaged=True stops every actuator and latches; engaged=False asks for a reset."""

    engaged: bool
    reason: Text
    operator: Name


class Fault(Message):
    code: Name
    severity: Severity
    component: Name
    message: Text
    active: bool = Field(description="False when the fault has cleared")


class CommandDecision(Message):
    """What the supervisor did with a command request, and why."""

    request_key: str
    request_source: Name
    request_seq: Count
    verdict: Verdict
    reason: Text


class StreamHealth(Frozen):
    key: str
    direction: Literal["in", "out"]
    count: Count
    rate_hz: NonNegative
    dropped: Count = 0
    rejected: Count = 0
    deadline_misses: Count = 0


class ServiceHealth(Message):
    service: Name
    state: HealthState
    uptime_s: NonNegative
    loop_rate_hz: NonNegative
    deadline_misses: Count = Field(description="loop iterations that overran their period")
    streams: tuple[StreamHealth, ...] = ()


# --- simulator ground truth (read by evaluation only) -------------------------------------


class SimTruth(Message):
    tip_position_m: Vector3
    tip_carina_distance_m: float = Field(description="along the airway; negative past it")
    zone: Zone
    et_tip_position_m: Vector3
    et_tip_carina_distance_m: float
    contact_count: Count
    contact_force_max_n: NonNegative
    contact_force_total_n: NonNegative
    in_bronchus: Literal["left", "right"] | None = None
    in_oesophagus: bool = False
    lumen_direction_cam: Vector3 | None = Field(
        default=None,
        description="unit vector to the centreline 15 mm ahead, tip camera frame "
        "(x right, y down, z forward)",
    )


class SimContacts(Message):
    """Wall contacts of the FOB and of the ET tube at one instant (simulator ground truth).

    The FOB's are MuJoCo's contacts and forces; the ET tube is kinematic in the simulator,
    so its forces are the soft wall's push-back at the measured overlap."""

    fob_count: Count = Field(description="FOB-airway contacts (walls, cords, epiglottis)")
    fob_force_max_n: NonNegative
    fob_force_total_n: NonNegative
    et_count: Count = Field(description="ET tube-airway contacts")
    et_force_max_n: NonNegative
    et_force_total_n: NonNegative
    fob_mouthpiece_count: Count = 0
    et_mouthpiece_count: Count = 0
