"""The one place that maps every message type to its key expression.

Keys are ``bris/<rig>/<path>``. Nothing else in BRIS spells a key: publishers and
subscribers take a :class:`Topic`, and the recorder and tools look types up here.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from typing import Generic, TypeVar

from bris.schemas import messages as m
from bris.schemas.base import Message

M = TypeVar("M", bound=Message)

ROOT = "bris"
#: Placeholder in a topic path filled by a name (one key per service, say).
NAME_SLOT = "{name}"


class Kind(StrEnum):
    """What a stream is; the bus derives its QoS from this alone (one preset per kind)."""

    COMMAND = "command"
    SAFETY = "safety"
    SENSOR = "sensor"
    IMAGE = "image"
    STATE = "state"
    DIAGNOSTIC = "diagnostic"
    TRUTH = "truth"


@dataclass(frozen=True)
class Topic(Generic[M]):
    path: str
    model: type[M]
    kind: Kind
    #: Nominal publish rate; benchmarks and stream deadlines derive from it.
    nominal_hz: float | None = None

    def key(self, rig: str, name: str | None = None) -> str:
        if (NAME_SLOT in self.path) != (name is not None):
            raise ValueError(f"topic {self.path!r}: name given={name is not None} mismatches")
        path = self.path.replace(NAME_SLOT, name) if name is not None else self.path
        return f"{ROOT}/{rig}/{path}"

    def key_pattern(self, rig: str) -> str:
        """A key expression matching every key of this topic (any name)."""
        return f"{ROOT}/{rig}/{self.path.replace(NAME_SLOT, '*')}"


def _t(path: str, model: type[M], kind: Kind, hz: float | None = None) -> Topic[M]:
    return Topic(path, model, kind, hz)


class Topics:
    """Every stream of the system."""

    # sensors and device state
    BACKBONE = _t("sense/backbone", m.Backbone, Kind.SENSOR, 50.0)
    TIP_STATE = _t("sense/tip", m.TipState, Kind.SENSOR, 50.0)
    JOYSTICK = _t("sense/joystick", m.JoystickState, Kind.SENSOR, 100.0)
    TENDON_STATE = _t("state/tendon", m.TendonState, Kind.SENSOR, 100.0)
    LINEAR_STATE = _t("state/linear", m.LinearAxesState, Kind.SENSOR, 50.0)
    ARM_STATE = _t("state/arm", m.ArmState, Kind.SENSOR, 50.0)
    CAMERA_FOB = _t("camera/fob", m.ImageFrame, Kind.IMAGE, 30.0)
    CAMERA_MOUTHPIECE = _t("camera/mouthpiece", m.ImageFrame, Kind.IMAGE, 30.0)
    # command requests (teleop, mpc) and approvals (supervisor only)
    TENDON_REQUEST = _t("cmd/tendon/request", m.TendonCommand, Kind.COMMAND, 50.0)
    TENDON_APPROVED = _t("cmd/tendon/approved", m.TendonCommand, Kind.COMMAND, 50.0)
    TENDON_ACTION_REQUEST = _t("cmd/tendon/action/request", m.DeviceAction, Kind.COMMAND)
    TENDON_ACTION_APPROVED = _t("cmd/tendon/action/approved", m.DeviceAction, Kind.COMMAND)
    LINEAR_REQUEST = _t("cmd/linear/request", m.LinearAxisCommand, Kind.COMMAND)
    LINEAR_APPROVED = _t("cmd/linear/approved", m.LinearAxisCommand, Kind.COMMAND)
    ARM_VELOCITY_REQUEST = _t("cmd/arm/velocity/request", m.ArmVelocityCommand, Kind.COMMAND, 50.0)
    ARM_VELOCITY_APPROVED = _t(
        "cmd/arm/velocity/approved", m.ArmVelocityCommand, Kind.COMMAND, 50.0
    )
    ARM_WAYPOINT_REQUEST = _t("cmd/arm/waypoint/request", m.ArmWaypointGoal, Kind.COMMAND)
    ARM_WAYPOINT_APPROVED = _t("cmd/arm/waypoint/approved", m.ArmWaypointGoal, Kind.COMMAND)
    TIP_REFERENCE = _t("cmd/tip/reference", m.TipReference, Kind.COMMAND, 50.0)
    DECISION = _t("cmd/decision", m.CommandDecision, Kind.SAFETY)  # the audit trail
    # perception
    ASSESSMENT = _t("perception/assessment", m.AirwayAssessment, Kind.STATE, 30.0)
    OVERLAY = _t("perception/overlay", m.ImageFrame, Kind.IMAGE, 30.0)
    # control diagnostics
    MPC_DIAGNOSTICS = _t("mpc/diagnostics", m.MpcDiagnostics, Kind.DIAGNOSTIC, 50.0)
    # procedure and safety
    PHASE = _t("safety/phase", m.ProcedurePhase, Kind.SAFETY, 10.0)
    PHASE_REQUEST = _t("safety/phase/request", m.PhaseRequest, Kind.SAFETY)
    SAFETY_STATE = _t("safety/state", m.SafetyState, Kind.SAFETY, 10.0)
    ESTOP = _t("safety/estop", m.EStop, Kind.SAFETY)
    FAULT = _t("safety/fault", m.Fault, Kind.SAFETY)
    # per-service health, one key each
    HEALTH = _t(f"health/{NAME_SLOT}", m.ServiceHealth, Kind.DIAGNOSTIC, 1.0)
    # simulator ground truth: evaluation only
    SIM_TRUTH = _t("sim/truth/state", m.SimTruth, Kind.TRUTH, 50.0)
    SIM_CONTACTS = _t("sim/truth/contacts", m.SimContacts, Kind.TRUTH, 50.0)

    @classmethod
    def all(cls) -> Iterator[Topic[Message]]:
        for value in vars(cls).values():
            if isinstance(value, Topic):
                yield value


def liveliness_key(rig: str, service: str) -> str:
    return f"{ROOT}/{rig}/alive/{service}"


def liveliness_pattern(rig: str) -> str:
    return f"{ROOT}/{rig}/alive/*"


def service_from_liveliness_key(key: str) -> str:
    return key.rsplit("/", 1)[-1]


#: Everything BRIS publishes, every rig (the recorder's default subscription).
EVERYTHING = f"{ROOT}/**"


def bench_key(rig: str, name: str) -> str:
    """Keys for benchmark traffic that carries no message type (raw-bytes baselines)."""
    return f"{ROOT}/{rig}/bench/{name}"
