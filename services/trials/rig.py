"""The rig for lockstep trials: the simulator with the tendon and axis drivers' behaviour.

In real time the tendon and linear drivers talk to the simulator over pseudo-terminals, and
their threads and serial timing are not deterministic. In lockstep this node stands in for
the sim service *and* those two drivers: it takes the approved commands the drivers take
(``cmd/tendon/approved``, ``cmd/linear/approved``) and the e-stop, applies the drivers'
documented safe states — tendons slack (0 N·m, torque on) when no fresh approved command
came within ``tendon_deadline_s``, an axis stopped when its velocity lease
(``axis_lease_s``) runs out, everything torque-off and stopped on an e-stop, latched until
a reset — and publishes what they and the rig's sensors publish: tendon and axis state, the
backbone and tip, FOB frames (JPEG through the endoscope's image formation) and the ground
truth. The arm driver (sim backend) runs as its own lockstep node.
"""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.airway import load_spec
from bris.services.sim.sensors import ShapeSensor, ShapeSensorParams, endoscope_image
from bris.services.sim.world import SimWorld
from bris.services.tendon_driver.service import TendonDriverConfig
from bris.shared.safety import ESTOP_RESET_SOURCES, TENDON_MAX_TORQUE_NM, reset_refused
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition
from bris.shared.wire.stepper import KEEPALIVE_DEFAULT_MS

log = logging.getLogger(__name__)

NAME = "lockstep-rig"
N_TENDONS = 4


class LockstepRigConfig(LoopConfig):
    loop_hz: float = Field(default=50.0, gt=0.0, le=500.0)
    airway: str = Field(default="standard", min_length=1)
    seed: int = Field(default=0, ge=0)
    fob_camera_hz: float = Field(default=10.0, ge=0.0, le=60.0)
    camera_width_px: int = Field(default=256, ge=16, le=1920)
    camera_height_px: int = Field(default=256, ge=16, le=1080)
    jpeg_quality: int = Field(default=85, ge=10, le=100)
    state_hz: float = Field(default=50.0, gt=0.0, le=500.0, description="tendon and axes")
    tendon_deadline_s: float = Field(
        default=TendonDriverConfig.model_fields["command_deadline_s"].default,
        gt=0.0,
        description="the tendon driver's command deadline",
    )
    max_torque_nm: float = Field(
        default=TENDON_MAX_TORQUE_NM, gt=0.0, le=3.0, description="the tendon driver's cap"
    )
    axis_lease_s: float = Field(
        default=KEEPALIVE_DEFAULT_MS / 1e3, gt=0.0, description="the stepper board's lease"
    )
    #: the deployed rig's soft limits (the linear driver's and the supervisor's defaults)
    fob_travel_m: tuple[float, float] = Field(
        default=(0.0, m.FOB_AXIS_MAX_M), description="soft limits"
    )
    et_travel_m: tuple[float, float] = Field(
        default=(0.0, m.ET_AXIS_MAX_M), description="soft limits"
    )


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buffer.tobytes())


class _Every:
    """Due on a grid of ``1/rate`` seconds (skips, never bursts)."""

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._next = 0

    def due(self, now_ns: int) -> bool:
        if self.period_ns == 0 or now_ns < self._next:
            return False
        self._next = (now_ns // self.period_ns + 1) * self.period_ns
        return True


class _Axis:
    """One lead screw as the linear driver runs it: position or leased velocity, soft limits."""

    def __init__(self, low_m: float, high_m: float) -> None:
        self.low_m, self.high_m = low_m, high_m
        self.velocity_m_s = 0.0
        self.lease_until_ns = 0
        self.target_m: float | None = None

    def command(self, cmd: m.LinearAxisCommand, now_ns: int, lease_ns: int) -> None:
        if cmd.mode is m.AxisMode.VELOCITY and cmd.velocity_m_s is not None:
            self.velocity_m_s, self.target_m = cmd.velocity_m_s, None
            self.lease_until_ns = now_ns + lease_ns
        elif cmd.mode is m.AxisMode.POSITION and cmd.position_m is not None:
            self.velocity_m_s = 0.0
            self.target_m = min(self.high_m, max(self.low_m, cmd.position_m))
        else:  # STOP, HOME (the rig starts homed)
            self.stop()

    def stop(self) -> None:
        self.velocity_m_s, self.target_m = 0.0, None

    def velocity_now(self, position_m: float, now_ns: int) -> float:
        if self.target_m is None and now_ns > self.lease_until_ns:
            self.velocity_m_s = 0.0
        v = self.velocity_m_s
        if (v > 0 and position_m >= self.high_m) or (v < 0 and position_m <= self.low_m):
            return 0.0
        return v


class LockstepRig:
    def __init__(self, config: LockstepRigConfig, runtime: Runtime) -> None:
        self.config = config
        self.world = SimWorld(load_spec(config.airway), seed=config.seed)
        self.substeps = max(1, round(1.0 / config.loop_hz / self.world.timestep_s))
        self.shape = ShapeSensor(
            np.random.default_rng(config.seed + 1), ShapeSensorParams(rate_hz=50.0)
        )
        self._image_rng = np.random.default_rng(config.seed + 2)
        bus = runtime.bus
        self._tendon_cmd = bus.latest(Topics.TENDON_APPROVED)
        self._axis_cmds = bus.queue(Topics.LINEAR_APPROVED, maxlen=64)
        self._estops = bus.queue(Topics.ESTOP, maxlen=64)
        self._out: dict[str, Any] = {
            "backbone": bus.publisher(Topics.BACKBONE),
            "tip": bus.publisher(Topics.TIP_STATE),
            "truth": bus.publisher(Topics.SIM_TRUTH),
            "fob": bus.publisher(Topics.CAMERA_FOB),
            "tendon": bus.publisher(Topics.TENDON_STATE),
            "linear": bus.publisher(Topics.LINEAR_STATE),
        }
        self._camera = _Every(config.fob_camera_hz)
        self._state = _Every(config.state_hz)
        self.fob = _Axis(*config.fob_travel_m)
        self.et = _Axis(*config.et_travel_m)
        self.estop_latched = False
        self.torque_nm = np.zeros(N_TENDONS)
        self.frames = 0

    def step(self, now_mono_ns: int) -> None:
        c = self.config
        for stop in self._estops.drain():
            if not reset_refused(stop.engaged, stop.header.source, ESTOP_RESET_SOURCES):
                self.estop_latched = stop.engaged
        lease_ns = round(c.axis_lease_s * 1e9)
        for cmd in self._axis_cmds.drain():
            axis = self.fob if cmd.axis is m.AxisId.FOB_INSERTION else self.et
            if not self.estop_latched:
                axis.command(cmd, now_mono_ns, lease_ns)
        self._apply(now_mono_ns)
        self.world.step(self.substeps)
        self._publish(now_mono_ns)

    def _apply(self, now_ns: int) -> None:
        c, w = self.config, self.world
        command = self._tendon_cmd.get()
        age = self._tendon_cmd.age_ns(now_ns)
        fresh = command is not None and age is not None and age <= c.tendon_deadline_s * 1e9
        if self.estop_latched:
            self.torque_nm[:] = 0.0
            self.fob.stop()
            self.et.stop()
        elif fresh and command is not None:
            self.torque_nm = np.clip(np.asarray(command.torque_nm, float), 0.0, c.max_torque_nm)
        else:
            self.torque_nm[:] = 0.0  # slack: the driver's command-deadline safe state
        for i in range(N_TENDONS):
            w.set_torque_enabled(i, not self.estop_latched)
            w.set_goal_torque(i, float(self.torque_nm[i]))
        for axis, position, set_velocity, set_target in (
            (self.fob, w.insertion_m, w.set_insertion_velocity, w.set_insertion_target),
            (self.et, w.et_position_m, w.set_et_velocity, w.set_et_target),
        ):
            if axis.target_m is not None:
                set_target(axis.target_m)
            else:
                set_velocity(axis.velocity_now(position, now_ns))

    def _publish(self, now_ns: int) -> None:
        w, c = self.world, self.config
        t = w.time_s
        if self.shape.due(t):
            points = self.shape.sample(w.backbone_m(), t)
            self._out["backbone"].send(points_m=points)
            self._out["tip"].send(
                position_m=points[-1].copy(), velocity_m_s=w.tip_state().velocity_m_s
            )
            self._out["truth"].send(**w.truth().message_fields())
        if self._state.due(now_ns):
            self._send_state()
        if self._camera.due(now_ns):
            rgb = w.render_rgb("tip", c.camera_width_px, c.camera_height_px)
            self._out["fob"].send(
                camera=m.CameraId.FOB,
                encoding=m.ImageEncoding.JPEG,
                width_px=c.camera_width_px,
                height_px=c.camera_height_px,
                data=encode_jpeg(endoscope_image(rgb, self._image_rng), c.jpeg_quality),
            )
            self.frames += 1

    def _send_state(self) -> None:
        w = self.world
        servo = [w.servo_state(i) for i in range(N_TENDONS)]
        self._out["tendon"].send(
            position_rad=[s[0] for s in servo],
            velocity_rad_s=[s[1] for s in servo],
            current_a=[s[2] for s in servo],
            torque_nm=list(self.torque_nm),
            hardware_error=[0] * N_TENDONS,
            torque_enabled=not self.estop_latched,
            connected=True,
        )

        def axis_state(axis: _Axis, position: float, low: float, high: float) -> dict[str, Any]:
            return {
                "position_m": position,
                "velocity_m_s": axis.velocity_m_s,
                "homed": True,
                "moving": axis.velocity_m_s != 0.0 or axis.target_m is not None,
                "at_limit": position <= low or position >= high,
            }

        self._out["linear"].send(
            fob_insertion=axis_state(self.fob, w.insertion_m, *self.config.fob_travel_m),
            et_advance=axis_state(self.et, w.et_position_m, *self.config.et_travel_m),
            connected=True,
        )

    def close(self) -> None:
        self.world.close()


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="lockstep trials only: the simulator with the tendon and axis drivers' behaviour",
    config_type=LockstepRigConfig,
    build=LockstepRig,
)
