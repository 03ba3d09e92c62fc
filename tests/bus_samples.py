"""One valid example of every message type, and ways to spoil a sample on the wire.

Shared by the schema, codec and bus contract tests (and the service-level shell test).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import msgpack
import numpy as np

from bris.schemas import messages as m
from bris.schemas.base import Header, Message
from bris.shared import codec

M = TypeVar("M", bound=Message)

JPEG_BYTES = m.JPEG_MAGIC + b"\xff\xe0\x00\x10JFIF\x00" + bytes(range(256)) + b"\xff\xd9"
PNG_BYTES = m.PNG_MAGIC + b"\x00\x00\x00\rIHDR" + bytes(32)


def header(seq: int = 0, source: str = "test") -> Header:
    return Header(source=source, seq=seq, stamp_ns=1_700_000_000_000_000_000 + seq, mono_ns=seq)


def backbone_points(offset: float = 0.0) -> np.ndarray:
    return np.linspace(0.0, 0.1, m.BACKBONE_POINTS * 3).reshape(m.BACKBONE_POINTS, 3) + offset


def backbone(seq: int = 0, offset: float = 0.0) -> m.Backbone:
    return m.Backbone(header=header(seq), points_m=backbone_points(offset))


def _axis(position_m: float) -> m.AxisState:
    return m.AxisState(
        position_m=position_m, velocity_m_s=0.0, homed=True, moving=False, at_limit=False
    )


def _builders() -> dict[type[Message], Callable[[Header], Message]]:
    four = np.array([0.1, 0.2, 0.3, 0.4])
    return {
        m.JoystickState: lambda h: m.JoystickState(
            header=h, axes=(0.5, -1.0, 1.0), throttle=0.25, hat=(1, -1), buttons=(True, False)
        ),
        m.ArmState: lambda h: m.ArmState(
            header=h,
            position_m=np.array([0.4, 0.0, 0.3]),
            orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
            linear_velocity_m_s=np.zeros(3),
            mode=m.ArmMode.WAYPOINT,
            waypoint="face",
        ),
        m.ArmVelocityCommand: lambda h: m.ArmVelocityCommand(
            header=h,
            linear_velocity_m_s=np.array([0.01, 0.0, -0.02]),
            angular_velocity_rad_s=np.zeros(3),
        ),
        m.ArmWaypointGoal: lambda h: m.ArmWaypointGoal(
            header=h, waypoint="face", max_speed_m_s=0.05
        ),
        m.TendonState: lambda h: m.TendonState(
            header=h,
            position_rad=four,
            velocity_rad_s=-four,
            current_a=four / 10,
            torque_nm=four / 100,
            hardware_error=(0, 0, 4, 0),
            torque_enabled=True,
            connected=True,
            comm_retries=2,
        ),
        m.TendonCommand: lambda h: m.TendonCommand(header=h, torque_nm=four),
        m.LinearAxesState: lambda h: m.LinearAxesState(
            header=h, fob_insertion=_axis(0.12), et_advance=_axis(0.0), connected=True
        ),
        m.LinearAxisCommand: lambda h: m.LinearAxisCommand(
            header=h,
            axis=m.AxisId.FOB_INSERTION,
            mode=m.AxisMode.POSITION,
            position_m=0.2,
            velocity_m_s=0.005,
        ),
        m.Backbone: lambda h: m.Backbone(header=h, points_m=backbone_points()),
        m.TipState: lambda h: m.TipState(
            header=h, position_m=np.array([0.0, 0.01, 0.2]), velocity_m_s=np.array([0, 0, 0.003])
        ),
        m.ImageFrame: lambda h: m.ImageFrame(
            header=h,
            camera=m.CameraId.FOB,
            encoding=m.ImageEncoding.JPEG,
            width_px=640,
            height_px=480,
            data=JPEG_BYTES,
        ),
        m.AirwayAssessment: lambda h: m.AirwayAssessment(
            header=h,
            frame_seq=7,
            frame_stamp_ns=123,
            carina_distance_m=0.021,
            zone=m.Zone.II,
            cue=m.Cue.MAINTAIN,
            lumen_center_px=np.array([320.0, 250.0]),
            misalignment_px=np.array([0.0, 10.0]),
            confidence=0.8,
            carina_detected=True,
            backend="depth-anything-small",
        ),
        m.TipReference: lambda h: m.TipReference(
            header=h, mode="velocity", velocity_m_s=np.array([0.0, 0.0, 0.002])
        ),
        m.MpcDiagnostics: lambda h: m.MpcDiagnostics(
            header=h,
            solve_time_s=0.0012,
            cost=3.5,
            status=m.MpcStatus.OK,
            iterations=1,
            deadline_misses=0,
            horizon=10,
        ),
        m.ProcedurePhase: lambda h: m.ProcedurePhase(
            header=h,
            phase=m.Phase.NAVIGATION,
            entered_ns=5,
            allowed_next=(m.Phase.TARGET_REACHED, m.Phase.ABORTED),
            reason="operator confirmed",
        ),
        m.PhaseRequest: lambda h: m.PhaseRequest(
            header=h, target=m.Phase.FOB_HOLD, operator="operator-a"
        ),
        m.SafetyState: lambda h: m.SafetyState(
            header=h,
            level=m.SafetyLevel.DISARMED,
            estop_latched=False,
            missing_services=("mpc",),
            stale_streams=("bris/rig1/sense/backbone",),
            reasons=("mpc not alive",),
        ),
        m.EStop: lambda h: m.EStop(header=h, engaged=True, reason="test", operator="operator-b"),
        m.Fault: lambda h: m.Fault(
            header=h,
            code="tendon_overload",
            severity=m.Severity.ERROR,
            component="tendon-driver",
            message="servo 2 overload",
            active=True,
        ),
        m.CommandDecision: lambda h: m.CommandDecision(
            header=h,
            request_key="bris/rig1/cmd/tendon/request",
            request_source="mpc",
            request_seq=41,
            verdict=m.Verdict.CLAMPED,
            reason="torque above limit",
        ),
        m.DeviceAction: lambda h: m.DeviceAction(
            header=h, action=m.DeviceActionKind.REBOOT, targets=(2,), reason="overload cleared"
        ),
        m.ServiceHealth: lambda h: m.ServiceHealth(
            header=h,
            service="recorder",
            state=m.HealthState.RUNNING,
            uptime_s=12.5,
            loop_rate_hz=49.9,
            deadline_misses=1,
            streams=(
                m.StreamHealth(
                    key="bris/rig1/sense/backbone", direction="in", count=600, rate_hz=50.0
                ),
                m.StreamHealth(
                    key="bris/rig1/health/recorder",
                    direction="out",
                    count=12,
                    rate_hz=1.0,
                    dropped=1,
                    rejected=2,
                ),
            ),
        ),
        m.SimTruth: lambda h: m.SimTruth(
            header=h,
            tip_position_m=np.array([0.0, 0.0, 0.25]),
            tip_carina_distance_m=-0.004,
            zone=m.Zone.III,
            et_tip_position_m=np.array([0.0, 0.0, 0.15]),
            et_tip_carina_distance_m=0.09,
            contact_count=2,
            contact_force_max_n=0.3,
            contact_force_total_n=0.5,
            in_bronchus="right",
        ),
        m.SimContacts: lambda h: m.SimContacts(
            header=h,
            fob_count=3,
            fob_force_max_n=0.4,
            fob_force_total_n=0.9,
            et_count=2,
            et_force_max_n=1.5,
            et_force_total_n=2.5,
            fob_mouthpiece_count=1,
            et_mouthpiece_count=0,
        ),
    }


_BUILDERS = _builders()


def example(model: type[M], seq: int = 0) -> M:
    """A valid instance of ``model`` (every message type has one)."""
    return cast(M, _BUILDERS[model](header(seq)))


def example_types() -> list[type[Message]]:
    return list(_BUILDERS)


# --- spoiling samples on the wire -----------------------------------------------------------


def fields_of(message: Message) -> dict[str, Any]:
    """The msgpack map a message travels as (to edit and re-pack)."""
    fields: dict[str, Any] = msgpack.unpackb(codec.encode(message), raw=False)
    return fields


def pack(fields: dict[str, Any]) -> bytes:
    packed: bytes = msgpack.packb(fields, use_bin_type=True)
    return packed


def backbone_with_nan() -> bytes:
    fields = fields_of(backbone())
    points = np.zeros((m.BACKBONE_POINTS, 3), dtype="<f8")
    points[5, 1] = math.nan
    fields["points_m"]["data"] = points.tobytes()
    return pack(fields)


def backbone_wrong_shape() -> bytes:
    """A self-consistent 47×3 array: the shape, not the byte count, is wrong."""
    fields = fields_of(backbone())
    fields["points_m"] = {
        "dtype": "<f8",
        "shape": [47, 3],
        "data": np.zeros((47, 3), dtype="<f8").tobytes(),
    }
    return pack(fields)


def backbone_truncated() -> bytes:
    payload = codec.encode(backbone())
    return payload[: len(payload) // 2]


def oversized() -> bytes:
    return bytes(codec.MAX_PAYLOAD_BYTES + 1)


#: (label, payload, Zenoh encoding, expected reason) for a subscriber of Topics.BACKBONE.
def bad_backbone_samples() -> list[tuple[str, bytes, str, codec.RejectReason]]:
    good_encoding = codec.encoding_for(m.Backbone)
    tip = example(m.TipState)
    return [
        (
            "wrong schema id",
            codec.encode(tip),
            codec.encoding_for(m.TipState),
            codec.RejectReason.UNKNOWN_SCHEMA,
        ),
        (
            "foreign encoding",
            codec.encode(backbone()),
            "application/json",
            codec.RejectReason.UNKNOWN_SCHEMA,
        ),
        (
            "truncated msgpack",
            backbone_truncated(),
            good_encoding,
            codec.RejectReason.MSGPACK,
        ),
        ("NaN in array", backbone_with_nan(), good_encoding, codec.RejectReason.INVALID),
        ("wrong shape", backbone_wrong_shape(), good_encoding, codec.RejectReason.INVALID),
        ("oversized", oversized(), good_encoding, codec.RejectReason.OVERSIZE),
    ]
