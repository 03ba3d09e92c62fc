"""The arm driver's pure core: what to tell the backend, what to tell the bus.

No bus, no threads, no clock: time comes in as ``now_ns`` (monotonic), the arm as
:class:`~.backend.ArmReading`, commands as messages. What the backend should do comes out
as :data:`Action` values (:class:`SetVelocity`, :class:`MoveTo`, :class:`Stop`), which the
shell applies in order.

The contract, decided here:

- **Drivers trust nobody.** A velocity is clamped to ``max_speed_m_s`` and
  ``max_angular_speed_rad_s`` (scaled, keeping its direction); a component that would take
  the end effector out of the workspace box within ``lookahead_s`` is zeroed, so the arm
  stops on the box's faces and can always move back in. A waypoint outside the box or not
  named in the config is refused. These limits hold whatever the supervisor approved.
- **Command deadline.** An approved velocity holds for ``command_deadline_s`` from its
  receipt; no fresh one → zero velocity (the safe state), reported as a
  ``command_deadline`` warning until the next velocity command.
- **Waypoints** run to their end without a deadline (they carry their own end point); a
  velocity command pre-empts one. Arrival is within ``arrive_tolerance_m`` and the arm at
  rest.
- **At a waypoint** (``ArmState.at_waypoint``, what the supervisor's arm guards read): the
  configured waypoint whose position the arm is within ``arrive_tolerance_m`` of (the
  nearest), while the arm reads stopped and nothing would move it: no waypoint move under
  way, no non-zero velocity sent, no fault, connected. Position only: the orientation is
  not compared. Recomputed from every reading, so it clears as soon as the arm moves off.
- **E-stop** stops the arm and latches: every motion command is refused until
  ``EStop(engaged=False)``. The reset moves nothing by itself.
- **Controller errors** (the arm stopped itself) put the driver in ``fault`` mode and
  commands are refused while it lasts; **link loss** likewise, until the shell reconnects.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bris.schemas.messages import (
    APPROACH_WAYPOINT,
    HOME_WAYPOINT,
    ArmMode,
    ArmVelocityCommand,
    ArmWaypointGoal,
    Severity,
)
from bris.services.arm_driver.backend import IDENTITY_XYZW, ArmReading, Pose
from bris.shared.safety import CommandDeadline, EStopLatch

COMPONENT = "arm-driver"
Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)
#: At a waypoint: this close to its position (m), stopped (the config's default).
ARRIVE_TOLERANCE_M = 1e-3


class FaultCode(StrEnum):
    DISCONNECTED = "disconnected"  # the backend cannot reach the arm
    CONTROLLER_ERROR = "controller_error"  # the arm's controller reports an error
    ESTOP_LATCHED = "estop_latched"
    COMMAND_DEADLINE = "command_deadline"  # a velocity went stale: the arm was stopped
    COMMAND_REFUSED = "command_refused"  # the last command was refused (says why)
    WORKSPACE_LIMIT = "workspace_limit"  # a velocity was limited at the workspace box


# --- configuration ------------------------------------------------------------------------


class _Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Waypoint(_Settings):
    """A named pose in the arm base frame: metres and a unit quaternion [x, y, z, w]."""

    position_m: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float] = IDENTITY_XYZW

    @model_validator(mode="after")
    def _unit(self) -> Waypoint:
        norm = math.sqrt(sum(c * c for c in self.orientation_xyzw))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"orientation_xyzw must be a unit quaternion (norm {norm:.4f})")
        return self

    def pose(self) -> Pose:
        return Pose.of(self.position_m, self.orientation_xyzw)


class ArmLimits(_Settings):
    """The driver's own hard limits, whatever was approved upstream."""

    max_speed_m_s: float = Field(default=0.05, gt=0.0, le=1.0)
    max_angular_speed_rad_s: float = Field(default=0.3, gt=0.0, le=3.0)
    workspace_min_m: tuple[float, float, float] = (0.2, -0.3, 0.05)
    workspace_max_m: tuple[float, float, float] = (0.7, 0.3, 0.6)
    lookahead_s: float = Field(
        default=0.05, ge=0.0, le=1.0, description="a velocity may not leave the box this soon"
    )

    @model_validator(mode="after")
    def _ordered(self) -> ArmLimits:
        pairs = zip(self.workspace_min_m, self.workspace_max_m, strict=True)
        if not all(lo < hi for lo, hi in pairs):
            raise ValueError("workspace_min_m must lie below workspace_max_m on every axis")
        return self

    def inside(self, position: np.ndarray, margin_m: float = 0.0) -> bool:
        lo = np.array(self.workspace_min_m) - margin_m
        hi = np.array(self.workspace_max_m) + margin_m
        return bool(np.all(position >= lo) and np.all(position <= hi))


DEFAULT_WAYPOINTS: dict[str, Waypoint] = {
    HOME_WAYPOINT: Waypoint(position_m=(0.45, 0.0, 0.40)),
    APPROACH_WAYPOINT: Waypoint(position_m=(0.50, 0.0, 0.25)),
}


# --- outputs ------------------------------------------------------------------------------


@dataclass(frozen=True)
class SetVelocity:
    v_m_s: Vec3
    w_rad_s: Vec3


@dataclass(frozen=True)
class MoveTo:
    pose: Pose
    max_speed_m_s: float


@dataclass(frozen=True)
class Stop:
    pass


Action = SetVelocity | MoveTo | Stop


@dataclass(frozen=True)
class FaultCondition:
    code: FaultCode
    severity: Severity
    message: str
    component: str = COMPONENT


@dataclass(frozen=True)
class FaultChange:
    condition: FaultCondition
    active: bool


def diff_faults(
    before: Mapping[FaultCode, FaultCondition], after: Mapping[FaultCode, FaultCondition]
) -> list[FaultChange]:
    """What to publish: raised or changed conditions (active), cleared ones (inactive)."""
    changes = [FaultChange(c, True) for k, c in after.items() if before.get(k) != c]
    changes += [FaultChange(c, False) for k, c in before.items() if k not in after]
    return changes


@dataclass(frozen=True)
class Decision:
    accepted: bool
    reason: str
    actions: tuple[Action, ...] = ()


# --- the core -----------------------------------------------------------------------------


def _vec(values: np.ndarray) -> Vec3:
    return (float(values[0]), float(values[1]), float(values[2]))


def clamp_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector * (limit / norm) if norm > limit else vector


class ArmCore:
    def __init__(
        self,
        limits: ArmLimits,
        waypoints: Mapping[str, Waypoint],
        *,
        command_deadline_s: float,
        arrive_tolerance_m: float = ARRIVE_TOLERANCE_M,
    ) -> None:
        for name, waypoint in waypoints.items():
            if not limits.inside(np.array(waypoint.position_m)):
                raise ValueError(f"waypoint {name!r} lies outside the workspace box")
        self.limits = limits
        self.waypoints = dict(waypoints)
        #: The velocity command's freshness (a waypoint carries its own end: no deadline).
        self.deadline = CommandDeadline(round(command_deadline_s * 1e9))
        self._tolerance_m = arrive_tolerance_m
        self.mode = ArmMode.IDLE
        self.connected = False
        #: A repeated engage names its own reason in the fault (as the linear driver's does).
        self.latch = EStopLatch(restate_reason=True)
        self.reading: ArmReading | None = None
        self.target: str | None = None  # the waypoint being moved to
        self._requested: tuple[np.ndarray, np.ndarray] | None = None  # clamped for speed only
        self._sent: SetVelocity | None = None
        self._workspace_limited = False
        self._refused: str | None = None

    @property
    def estop_latched(self) -> bool:
        return self.latch.latched

    # ---------------------------------------------------------------- link

    def link_up(self) -> None:
        self.connected = True
        self.mode = ArmMode.IDLE
        self._drop_motion()

    def link_down(self) -> None:
        self.connected = False
        self.reading = None
        self._drop_motion()

    def _drop_motion(self) -> None:
        self._requested, self._sent, self.target = None, None, None
        self._workspace_limited = False

    # ---------------------------------------------------------------- inputs

    def estop(self, engaged: bool, reason: str, operator: str = "") -> list[Action]:
        """An EStop message. The reset takes effect at once and moves nothing by itself (the
        arm's controller holds no e-stop latch of ours to confirm)."""
        if engaged:
            self.latch.engage(reason, operator)
            self._drop_motion()
            if self.mode is not ArmMode.FAULT:
                self.mode = ArmMode.IDLE
            return [Stop()] if self.connected else []
        self.latch.reset(operator)
        self._refused = None  # even when nothing was latched: the refusal is old news
        return []

    def _refusal(self) -> str | None:
        if self.latch.latched:
            return "e-stop latched"
        if not self.connected or self.reading is None:
            return "arm not connected"
        if self.reading.error is not None:
            return f"controller error: {self.reading.error.message}"
        return None

    def _refuse(self, reason: str) -> Decision:
        self._refused = reason
        return Decision(False, reason)

    def velocity(self, command: ArmVelocityCommand, now_ns: int) -> Decision:
        refusal = self._refusal()
        if refusal is not None:
            return self._refuse(refusal)
        v = clamp_norm(np.asarray(command.linear_velocity_m_s, float), self.limits.max_speed_m_s)
        w = clamp_norm(
            np.asarray(command.angular_velocity_rad_s, float), self.limits.max_angular_speed_rad_s
        )
        self._requested = (v, w)
        self.deadline.start(now_ns)
        self._refused = None
        self.target = None
        self.mode = ArmMode.VELOCITY
        action = self._velocity_action(force=True)
        return Decision(True, "ok", (action,) if action else ())

    def _velocity_action(self, *, force: bool) -> SetVelocity | None:
        """The requested twist with the workspace applied; None if unchanged since sent."""
        assert self._requested is not None and self.reading is not None
        v, w = self._requested
        position = self.reading.pose.position
        ahead = position + v * self.limits.lookahead_s
        limited = v.copy()
        lo, hi = self.limits.workspace_min_m, self.limits.workspace_max_m
        for i in range(3):
            if (ahead[i] > hi[i] and v[i] > 0.0) or (ahead[i] < lo[i] and v[i] < 0.0):
                limited[i] = 0.0
        self._workspace_limited = bool(np.any(limited != v))
        action = SetVelocity(_vec(limited), _vec(w))
        if not force and action == self._sent:
            return None
        self._sent = action
        return action

    def waypoint(self, goal: ArmWaypointGoal) -> Decision:
        refusal = self._refusal()
        if refusal is None and goal.waypoint not in self.waypoints:
            known = ", ".join(sorted(self.waypoints)) or "none"
            refusal = f"unknown waypoint {goal.waypoint!r} (known: {known})"
        if refusal is not None:
            return self._refuse(refusal)
        speed = min(goal.max_speed_m_s or self.limits.max_speed_m_s, self.limits.max_speed_m_s)
        self._requested, self._sent = None, None
        self.deadline.clear_lapse()
        self._refused = None
        self.target = goal.waypoint
        self.mode = ArmMode.WAYPOINT
        return Decision(True, "ok", (MoveTo(self.waypoints[goal.waypoint].pose(), speed),))

    def tick(self, reading: ArmReading, now_ns: int) -> list[Action]:
        """One loop step with a fresh reading: controller errors, deadline, workspace, arrival."""
        self.reading = reading
        if reading.error is not None:
            if self.mode is not ArmMode.FAULT:
                self._drop_motion()
                self.mode = ArmMode.FAULT
                return [Stop()]
            return []
        if self.mode is ArmMode.FAULT:
            self.mode = ArmMode.IDLE  # the error cleared; nothing resumes by itself
        if self.mode is ArmMode.VELOCITY:
            assert self.deadline.received_ns is not None
            if self.deadline.expire(now_ns):
                self._drop_motion()
                self.mode = ArmMode.IDLE
                return [SetVelocity(ZERO, ZERO)]
            action = self._velocity_action(force=False)
            return [action] if action else []
        if self.mode is ArmMode.WAYPOINT and self.target is not None:
            distance = self._distance_m(reading.pose.position, self.target)
            if distance <= self._tolerance_m and not reading.moving:
                self.target = None
                self.mode = ArmMode.IDLE
        return []

    # ---------------------------------------------------------------- outputs

    def state_fields(self) -> dict[str, object]:
        reading = self.reading
        if reading is None:
            pose, velocity = None, ZERO
        else:
            pose, velocity = reading.pose, reading.linear_velocity_m_s
        fault = None
        if not self.connected:
            fault = "arm not connected"
        elif reading is not None and reading.error is not None:
            fault = reading.error.message
        return {
            "position_m": np.array(pose.position_m if pose else (0.0, 0.0, 0.0)),
            "orientation_xyzw": np.array(pose.orientation_xyzw if pose else IDENTITY_XYZW),
            "linear_velocity_m_s": np.array(velocity),
            "mode": ArmMode.FAULT if fault else self.mode,
            "waypoint": self.target,
            "fault": fault,
            "at_waypoint": None if fault else self.at_waypoint(),
        }

    def at_waypoint(self) -> str | None:
        """The configured waypoint the arm is at (the nearest within ``arrive_tolerance_m``),
        stopped and with nothing under way to move it; None when at none."""
        reading = self.reading
        if (
            reading is None
            or not self.connected
            or reading.error is not None
            or reading.moving
            or self.mode in (ArmMode.WAYPOINT, ArmMode.FAULT)
            or (self._sent is not None and self._sent != SetVelocity(ZERO, ZERO))
        ):
            return None
        near = [
            (distance, name)
            for name in self.waypoints
            if (distance := self._distance_m(reading.pose.position, name)) <= self._tolerance_m
        ]
        return min(near)[1] if near else None

    def _distance_m(self, position: np.ndarray, waypoint: str) -> float:
        """How far ``position`` is from a configured waypoint's position."""
        return float(np.linalg.norm(position - np.array(self.waypoints[waypoint].position_m)))

    def faults(self) -> dict[FaultCode, FaultCondition]:
        found: dict[FaultCode, FaultCondition] = {}

        def add(code: FaultCode, severity: Severity, message: str) -> None:
            found[code] = FaultCondition(code, severity, message)

        if not self.connected:
            add(FaultCode.DISCONNECTED, Severity.ERROR, "the arm is not connected")
        elif self.reading is not None and self.reading.error is not None:
            add(FaultCode.CONTROLLER_ERROR, Severity.ERROR, self.reading.error.message)
        if self.latch.latched:
            add(FaultCode.ESTOP_LATCHED, Severity.CRITICAL, f"e-stop: {self.latch.reason}")
        if self.deadline.lapsed:
            add(
                FaultCode.COMMAND_DEADLINE,
                Severity.WARNING,
                "no fresh approved velocity within the deadline: arm stopped",
            )
        if self._workspace_limited:
            add(FaultCode.WORKSPACE_LIMIT, Severity.WARNING, "velocity limited at the workspace")
        if self._refused is not None:
            add(FaultCode.COMMAND_REFUSED, Severity.WARNING, self._refused)
        return found
