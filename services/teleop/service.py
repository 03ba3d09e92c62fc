"""The ``teleop`` service: ``sense/joystick`` in → command *requests* out (never approvals).

Each step (``loop_hz``, 50 Hz, the request topics' nominal rate) the newest JoystickState
goes through :class:`~bris.services.teleop.core.TeleopCore` and the result is published:

- ``cmd/arm/velocity/request`` (ArmVelocityCommand, angular 0) every step, except while a
  waypoint move it asked for runs (see the core);
- ``cmd/tip/reference`` (TipReference, mode=velocity, frame ``fob_camera``) every step in
  ``mpc`` steering mode; ``cmd/tendon/request`` (TendonCommand) every step in ``baseline``;
- ``cmd/linear/request`` (ET_ADVANCE or FOB_INSERTION velocity) every step while an axis
  should move (retraction held, or the stick advancing it in the phase that gives it the
  stick; the driver's velocity lease needs it), one STOP when it stops;
- ``cmd/arm/waypoint/request`` (ArmWaypointGoal) once per button press.

The supervisor approves, clamps or refuses each. No state within ``mapping.stale_after_s``
→ zero velocity requests (see the core). Entering baseline mode starts the tendon goals
from the newest ``state/tendon`` torques when there is one. The newest ``safety/phase``
(fresh within ``phase_stale_after_s``) decides what the stick drives (see the core).
"""

from __future__ import annotations

import logging

from pydantic import Field

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.teleop.core import Input, Mapping, Output, TeleopCore, Tendons
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition

log = logging.getLogger(__name__)

NAME = "teleop"


class TeleopConfig(LoopConfig):
    loop_hz: float = Field(default=50.0, ge=10.0, le=500.0, description="requests per second")
    mapping: Mapping = Field(default_factory=Mapping)
    phase_stale_after_s: float = Field(
        default=1.0, gt=0.0, le=10.0, description="older phase → unknown (the stick drives the arm)"
    )


class TeleopNode:
    def __init__(self, config: TeleopConfig, runtime: Runtime) -> None:
        bus = runtime.bus
        self._core = TeleopCore(config.mapping)
        self._phase_stale_ns = round(config.phase_stale_after_s * 1e9)
        self._phase = bus.latest(Topics.PHASE)
        self._joystick = bus.latest(Topics.JOYSTICK)
        self._tendon_state = bus.latest(Topics.TENDON_STATE)
        self._arm = bus.publisher(Topics.ARM_VELOCITY_REQUEST)
        self._tip = bus.publisher(Topics.TIP_REFERENCE)
        self._tendon = bus.publisher(Topics.TENDON_REQUEST)
        self._linear = bus.publisher(Topics.LINEAR_REQUEST)
        self._waypoint = bus.publisher(Topics.ARM_WAYPOINT_REQUEST)
        self._was_stale = True

    def step(self, now_mono_ns: int) -> None:
        state = self._joystick.take()
        if state is not None:
            age = self._joystick.age_ns(now_mono_ns) or 0
            self._core.on_joystick(
                Input(state.axes, state.throttle, state.hat, state.buttons), now_mono_ns - age
            )
        phase = self._phase.get()
        phase_age = self._phase.age_ns(now_mono_ns)
        fresh = phase is not None and phase_age is not None and phase_age <= self._phase_stale_ns
        self._core.on_phase(phase.phase if fresh and phase is not None else None)
        out = self._core.step(now_mono_ns, self._tendon_seed())
        self._publish(out)
        if out.stale != self._was_stale:
            (log.warning if out.stale else log.info)(
                "joystick input %s", "stale: zero velocity" if out.stale else "fresh"
            )
            self._was_stale = out.stale

    def _tendon_seed(self) -> Tendons | None:
        latest = self._tendon_state.get()
        if latest is None:
            return None
        t = [max(0.0, float(x)) for x in latest.torque_nm]
        return (t[0], t[1], t[2], t[3])

    def _publish(self, out: Output) -> None:
        if out.arm_velocity_m_s is not None:
            self._arm.send(
                linear_velocity_m_s=list(out.arm_velocity_m_s),
                angular_velocity_rad_s=[0.0, 0.0, 0.0],
            )
        if out.tip_velocity_m_s is not None:
            self._tip.send(
                mode="velocity",
                velocity_m_s=list(out.tip_velocity_m_s),
                frame_id=self._core.mapping.tip_frame,
            )
        if out.tendon_torque_nm is not None:
            self._tendon.send(torque_nm=list(out.tendon_torque_nm))
        for axis, request in (
            (m.AxisId.ET_ADVANCE, out.et_axis),
            (m.AxisId.FOB_INSERTION, out.fob_axis),
        ):
            if request is None:
                continue
            if request.velocity_m_s is None:
                self._linear.send(axis=axis, mode=m.AxisMode.STOP)
            else:
                self._linear.send(
                    axis=axis, mode=m.AxisMode.VELOCITY, velocity_m_s=request.velocity_m_s
                )
        for name in out.waypoints:
            log.info("waypoint %s requested", name)
            self._waypoint.send(waypoint=name)

    def close(self) -> None:
        pass


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="joystick state → arm velocity, FOB steering and advance, ET axis, waypoint requests",
    config_type=TeleopConfig,
    build=TeleopNode,
)
