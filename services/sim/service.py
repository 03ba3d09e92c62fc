"""The ``sim`` service: the simulated rig in real time, a service among services over Zenoh.

It owns one :class:`SimWorld` and exposes the rig at the wire, as the hardware does: the
Dynamixel bus (four XM430, IDs 1-4) and the stepper board each on a pseudo-terminal behind a
stable symlink, so the real ``tendon-driver`` and ``linear-driver`` open them like serial
ports. Each step the servos' commands and the board's carriage positions go into the world,
the physics advances in 2 ms substeps to the loop clock's time plus one period, and the
servos' present values and the carriages' measured positions come back
(:mod:`bris.services.sim.rig`); the devices are held (their pty threads wait) only while
their registers are copied, never during the physics. Then it publishes what the rig's sensors
would: the shape sensor's backbone and the tip state (with the sensor's noise and drift) at
``shape_hz``, the FOB and mouthpiece camera frames (JPEG; the FOB's through the endoscope's
image formation) at their rates, and the ground truth on ``sim/truth/**`` at ``truth_hz``
(the tip's state, and the FOB's and the ET tube's wall contacts).

Cameras are rendered off the loop (:mod:`render_thread`): the loop hands a snapshot of the
rig's pose to a render thread with its own GL context and goes on; the thread renders,
forms the endoscope image, encodes and publishes, each frame stamped with the instant it
shows. A slow renderer drops frames (counted, logged), it never holds the physics. A step
that still overruns its period is caught up by extra substeps in the next steps, up to
``CATCH_UP_FACTOR`` periods per step, so sim time keeps to wall time while the CPU can (the
loop rate, the real-time factor and the render rate are logged every ``stats_period_s``;
:attr:`SimNode.realtime_factor`).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from bris.schemas.messages import CameraId, ImageEncoding, ImageFrame
from bris.schemas.topics import Topics
from bris.services.sim.airway import load_spec
from bris.services.sim.render_thread import RenderWorker
from bris.services.sim.rig import AxisFrame, RigCoupling
from bris.services.sim.sensors import (
    ShapeSensor,
    ShapeSensorParams,
    contact_fields,
    endoscope_image,
)
from bris.services.sim.wire.dynamixel_bus import DynamixelBus, xm430_bus
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.serve_stepper import board_config
from bris.services.sim.wire.stepper_board import StepperBoard
from bris.services.sim.world import Camera, RenderState, SimWorld
from bris.shared.bus import Publisher
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition

log = logging.getLogger("bris.sim")
#: At most this many periods of physics in one step while catching up after an overrun.
CATCH_UP_FACTOR = 4

NAME = "sim"


class SimConfig(LoopConfig):
    loop_hz: float = Field(
        default=50.0, gt=0.0, le=500.0, description="steps per second, each 1/loop_hz of sim"
    )
    airway: str = Field(default="standard", min_length=1, description="built-in name or spec file")
    seed: int = Field(default=0, ge=0, description="the rig's spread and the sensors' noise")
    dynamixel_link: Path = Field(
        default=Path("/run/bris/dxl"), description="symlink to the emulated Dynamixel bus pty"
    )
    stepper_link: Path = Field(
        default=Path("/run/bris/stepper"), description="symlink to the emulated stepper pty"
    )
    dynamixel_ids: tuple[int, int, int, int] = Field(
        default=(1, 2, 3, 4), description="servo IDs of tendons 0 (up), 1 (right), 2, 3"
    )
    pull_sign: tuple[int, int, int, int] = Field(
        default=(1, 1, 1, 1), description="sign of motor current that winds each tendon in"
    )
    carriage_start_um: float = Field(
        default=2000.0,
        ge=1.0,
        description="both carriages at power-on (machine frame, µm); the world's axis zero",
    )
    camera_width_px: int = Field(default=256, ge=16, le=1920)
    camera_height_px: int = Field(default=256, ge=16, le=1080)
    fob_camera_hz: float = Field(default=15.0, ge=0.0, le=60.0, description="0: off")
    mouthpiece_camera_hz: float = Field(default=5.0, ge=0.0, le=60.0, description="0: off")
    jpeg_quality: int = Field(default=85, ge=10, le=100)
    shape_hz: float = Field(default=50.0, gt=0.0, le=500.0, description="backbone and tip")
    truth_hz: float = Field(default=50.0, ge=0.0, le=500.0, description="0: off")
    stats_period_s: float = Field(default=5.0, gt=0.0, description="log loop rate and RTF")


_VIEW: dict[CameraId, Camera] = {CameraId.FOB: "tip", CameraId.MOUTHPIECE: "mouthpiece"}


class _Schedule:
    """Samples due on a fixed grid of sim time (skips, never bursts)."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self._next = 0

    def due(self, t_s: float) -> bool:
        if self.rate_hz <= 0.0:
            return False
        k = math.floor(t_s * self.rate_hz + 1e-6)
        if k < self._next:
            return False
        self._next = k + 1
        return True


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buffer.tobytes())


class SimNode:
    def __init__(self, config: SimConfig, runtime: Runtime) -> None:
        self.config = config
        self._clock = runtime.clock
        self.world = SimWorld(load_spec(config.airway), seed=config.seed)
        self.substeps = max(1, round(1.0 / config.loop_hz / self.world.timestep_s))
        self._loop_start_ns: int | None = None
        self._loop_start_sim_s = 0.0
        rng = np.random.default_rng(config.seed + 1)
        self._image_rng = np.random.default_rng(config.seed + 2)
        self.shape = ShapeSensor(rng, ShapeSensorParams(rate_hz=config.shape_hz))
        frame = AxisFrame(config.carriage_start_um)
        self.coupling = RigCoupling(
            self.world, pull_sign=tuple(config.pull_sign), fob_frame=frame, et_frame=frame
        )
        bus = runtime.bus
        self._backbone = bus.publisher(Topics.BACKBONE)
        self._tip = bus.publisher(Topics.TIP_STATE)
        self._truth = bus.publisher(Topics.SIM_TRUTH)
        self._contacts = bus.publisher(Topics.SIM_CONTACTS)
        self._cameras = {
            CameraId.FOB: bus.publisher(Topics.CAMERA_FOB),
            CameraId.MOUTHPIECE: bus.publisher(Topics.CAMERA_MOUTHPIECE),
        }
        self._camera_due = {
            CameraId.FOB: _Schedule(config.fob_camera_hz),
            CameraId.MOUTHPIECE: _Schedule(config.mouthpiece_camera_hz),
        }
        self._truth_due = _Schedule(config.truth_hz)
        self.frames: RenderWorker | None = None
        if config.fob_camera_hz or config.mouthpiece_camera_hz:
            self.frames = RenderWorker(
                self.world,
                self._send_frame,
                width_px=config.camera_width_px,
                height_px=config.camera_height_px,
                with_depth=False,  # the frames carry no depth
            )
        try:
            for link in (config.dynamixel_link, config.stepper_link):
                link.parent.mkdir(parents=True, exist_ok=True)
            self.dxl: PtyDevice[DynamixelBus] = PtyDevice(
                xm430_bus(config.dynamixel_ids, now_s=time.monotonic(), ideal_response=False),
                link=config.dynamixel_link,
                name="sim-dxl",
            )
        except BaseException:
            if self.frames is not None:
                self.frames.close()
            raise
        try:
            start = [config.carriage_start_um] * 2
            self.stepper: PtyDevice[StepperBoard] = PtyDevice(
                StepperBoard(board_config(start)), link=config.stepper_link, name="sim-stepper"
            )
        except BaseException:
            self.dxl.close()
            if self.frames is not None:
                self.frames.close()
            raise
        self._servos = [self.dxl.device.servo(i) for i in config.dynamixel_ids]
        self.steps = 0
        self.step_time_s = 0.0
        self._wall_start: float | None = None
        self._sim_start = 0.0
        self._stats_next = 0.0
        self._stats_steps = 0
        self._stats_sim = 0.0
        self._stats_wall = 0.0
        self._stats_frames = 0
        log.info(
            "sim up: airway %s, seed %d, bus %s, stepper %s, %d substeps of %.1f ms",
            config.airway,
            config.seed,
            config.dynamixel_link,
            config.stepper_link,
            self.substeps,
            self.world.timestep_s * 1e3,
        )

    # ---------------------------------------------------------------- figures
    @property
    def realtime_factor(self) -> float:
        """Sim time over wall time since the first step."""
        if self._wall_start is None:
            return 0.0
        wall = time.monotonic() - self._wall_start
        return (self.world.time_s - self._sim_start) / wall if wall > 0 else 0.0

    # ---------------------------------------------------------------- loop
    def step(self, now_mono_ns: int) -> None:
        began = time.monotonic()
        if self._wall_start is None:
            self._wall_start = began
            self._sim_start = self.world.time_s
            self._stats_next = began + self.config.stats_period_s
            self._stats_wall = began
        substeps = self._substeps_due(now_mono_ns)
        # The devices' locks only while registers are copied, not during the physics: the
        # pty threads keep answering the drivers (from the last step's present values, as a
        # servo's control table does while its motor turns), so a long step never delays
        # a reply past the driver's packet timeout.
        coupling = self.coupling
        with self.dxl.lock, self.stepper.lock:
            coupling.servos_in(self._servos)
            coupling.axes_in(self.stepper.device)
        self.world.step(substeps)
        with self.dxl.lock, self.stepper.lock:
            coupling.servos_out(self._servos)
            coupling.axes_out(self.stepper.device)
        self.steps += 1
        self._publish()
        done = time.monotonic()
        self.step_time_s += done - began
        if done >= self._stats_next:
            self._log_stats(done)

    def _substeps_due(self, now_mono_ns: int) -> int:
        """Substeps that keep sim time on the loop's clock.

        A step that overran (a camera render takes longer than a period) leaves the physics
        behind; the next steps run extra substeps — physics is cheap, rendering is not — so
        the rig does not fall behind the drivers' wall-clock deadlines. Capped, so a long
        stall is not replayed in one burst.
        """
        if self._loop_start_ns is None:
            self._loop_start_ns, self._loop_start_sim_s = now_mono_ns, self.world.time_s
        target_s = (
            self._loop_start_sim_s
            + (now_mono_ns - self._loop_start_ns) / 1e9
            + 1.0 / self.config.loop_hz
        )
        due = round((target_s - self.world.time_s) / self.world.timestep_s)
        return min(max(due, 0), CATCH_UP_FACTOR * self.substeps)

    def _send(self, publisher: Publisher[Any], **fields: Any) -> None:
        """Publish stamped from the node's clock (a manual clock in lockstep), as the frames
        are: not from whatever clock the bus was built with."""
        header = publisher.header().model_copy(
            update={"stamp_ns": self._clock.now_ns(), "mono_ns": self._clock.monotonic_ns()}
        )
        publisher.publish(publisher.topic.model(header=header, **fields))

    def _publish(self) -> None:
        world, t = self.world, self.world.time_s
        if self.shape.due(t):
            points = self.shape.sample(world.backbone_m(), t)
            tip = world.tip_state()
            self._send(self._backbone, points_m=points)
            self._send(self._tip, position_m=points[-1].copy(), velocity_m_s=tip.velocity_m_s)
        if self._truth_due.due(t):
            truth = world.truth(include_et=True)
            self._send(self._truth, **truth.message_fields())
            et = truth.et_contacts
            if et is not None:
                self._send(
                    self._contacts,
                    **contact_fields(
                        truth.contacts,
                        et,
                        world.contacts("mouthpiece"),
                        world.et_contacts("mouthpiece"),
                    ),
                )
        if self.frames is None:
            return
        state: RenderState | None = None
        for camera, schedule in self._camera_due.items():
            if schedule.due(t):
                state = state or world.render_state()
                stamp = (self._clock.now_ns(), self._clock.monotonic_ns())
                self.frames.submit(_VIEW[camera], state, stamp)

    def _send_frame(
        self,
        view: Camera,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        state: RenderState,
        stamp: tuple[int, int] | None,
    ) -> None:
        """On the render thread: the endoscope's image, JPEG, published stamped with the
        instant it shows (the clocks when the loop took the snapshot)."""
        c = self.config
        camera = CameraId.FOB if view == "tip" else CameraId.MOUTHPIECE
        if camera is CameraId.FOB:
            rgb = endoscope_image(rgb, self._image_rng)
        publisher = self._cameras[camera]
        header = publisher.header()
        if stamp is not None:
            header = header.model_copy(update={"stamp_ns": stamp[0], "mono_ns": stamp[1]})
        fields: dict[str, Any] = {
            "camera": camera,
            "encoding": ImageEncoding.JPEG,
            "width_px": c.camera_width_px,
            "height_px": c.camera_height_px,
            "data": encode_jpeg(rgb, c.jpeg_quality),
        }
        publisher.publish(ImageFrame(header=header, **fields))

    def _log_stats(self, now: float) -> None:
        wall = now - self._stats_wall
        steps = self.steps - self._stats_steps
        sim = self.world.time_s - self._stats_sim
        frames = self.frames.stats if self.frames is not None else None
        rendered = frames.frames - self._stats_frames if frames is not None else 0
        log.info(
            "loop %.1f Hz, real-time factor %.2f (%.2f overall), mean step %.1f ms; "
            "render %.1f fps, %.1f ms a frame, %d dropped",
            steps / wall,
            sim / wall,
            self.realtime_factor,
            1e3 * self.step_time_s / max(1, self.steps),
            rendered / wall,
            1e3 * frames.mean_frame_s if frames is not None else 0.0,
            frames.dropped if frames is not None else 0,
        )
        self._stats_frames = frames.frames if frames is not None else 0
        self._stats_wall, self._stats_steps, self._stats_sim = now, self.steps, self.world.time_s
        self._stats_next = now + self.config.stats_period_s

    def close(self) -> None:
        log.info(
            "sim stopping after %d steps: real-time factor %.2f", self.steps, self.realtime_factor
        )
        try:
            if self.frames is not None:
                self.frames.close()
            self.stepper.close()
            self.dxl.close()
        finally:
            for link in (self.config.dynamixel_link, self.config.stepper_link):
                if link.is_symlink():
                    link.unlink(missing_ok=True)
            self.world.close()


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="the simulated rig in real time: devices on ptys, sensors and truth on the bus",
    config_type=SimConfig,
    build=SimNode,
)
