"""The ``perception`` service: ``camera/fob`` (and ``state/linear``) in, ``perception/assessment``
and ``perception/overlay`` out.

Latest-only: the FOB frames land in a slot of one; a frame overwritten before the loop took
it is a drop (the stream's ``dropped`` counter). A frame older than ``max_frame_age_s`` by its
header stamp when the loop takes it (the camera's wall clock against this host's: both hosts
are time-synchronised in deployment) is stale: dropped, counted on the same counter and in
``stale_frames``, never assessed. Each fresh frame is checked (corrupt, wrong size, black,
saturated → zone unknown, cue none, confidence 0), run through the depth backend and the core
(with the FOB insertion axis position from ``state/linear`` as odometry while it is fresher
than ``odometry_max_age_s``), and one AirwayAssessment and (if ``overlay``) one overlay JPEG
are published for it.

The simulator-depth oracle is for evaluation only: the service refuses it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
from pydantic import Field, field_validator

from bris.schemas.messages import CameraId, ImageEncoding, ImageFrame
from bris.schemas.topics import Topics
from bris.services.perception.backends import BACKENDS, DEFAULT_BACKEND, DepthBackend, make_backend
from bris.services.perception.core import Assessment, PerceptionCore, PerceptionParams, check_frame
from bris.services.perception.overlay import draw_overlay
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition

log = logging.getLogger("bris.perception")

NAME = "perception"


class PerceptionConfig(LoopConfig):
    loop_hz: float = Field(default=100.0, gt=0.0, le=1000.0, description="frame polling rate")
    backend: str = DEFAULT_BACKEND
    weights: Path | None = Field(default=None, description="tiny: weights file; DA: weights dir")
    depth_anything_input_px: int = Field(default=518, ge=14, le=1036)
    device: str | None = Field(default=None, description="torch device; default cuda if present")
    params: PerceptionParams = Field(default_factory=PerceptionParams)
    max_frame_age_s: float = Field(default=0.5, gt=0.0, le=10.0)
    odometry_max_age_s: float = Field(default=0.5, gt=0.0, le=10.0)
    overlay: bool = True
    overlay_size_px: int = Field(default=512, ge=64, le=2048)
    overlay_jpeg_quality: int = Field(default=80, ge=10, le=100)

    @field_validator("backend")
    @classmethod
    def _known(cls, value: str) -> str:
        if value == "oracle":
            raise ValueError("the oracle backend is for evaluation only")
        if value not in BACKENDS:
            raise ValueError(f"unknown backend {value!r}; choose one of {', '.join(BACKENDS)}")
        return value


def backend_for(config: PerceptionConfig) -> DepthBackend:
    if config.backend == "tiny":
        return make_backend("tiny", weights=config.weights)
    return make_backend(
        config.backend,
        weights_dir=config.weights,
        input_px=config.depth_anything_input_px,
        device=config.device,
    )


class PerceptionNode:
    def __init__(self, config: PerceptionConfig, runtime: Runtime) -> None:
        self._config = config
        self._clock = runtime.clock
        bus = runtime.bus
        self._backend = backend_for(config)
        self._core = PerceptionCore(
            config.params, metric=self._backend.metric, backend=self._backend.name
        )
        self._frames = bus.latest(Topics.CAMERA_FOB)
        self._frames_in = bus.counters(Topics.CAMERA_FOB.key_pattern(bus.rig), "in")
        self._linear = bus.latest(Topics.LINEAR_STATE)
        self._assessment = bus.publisher(Topics.ASSESSMENT)
        self._overlay = bus.publisher(Topics.OVERLAY)
        self.stale_frames = 0
        self.bad_frames = 0
        log.info("depth backend %s", self._backend.name)

    def step(self, now_mono_ns: int) -> None:
        frame = self._frames.take()
        if frame is None:
            return
        if frame.camera is not CameraId.FOB:
            return
        age_s = (self._clock.now_ns() - frame.header.stamp_ns) * 1e-9
        if age_s > self._config.max_frame_age_s:
            self.stale_frames += 1
            self._frames_in.dropped += 1
            if self.stale_frames in (1, 10, 100) or self.stale_frames % 1000 == 0:
                log.warning("stale FOB frame (%.2f s old): %d dropped", age_s, self.stale_frames)
            return
        self._assess(frame, now_mono_ns)

    def _insertion_m(self, now_mono_ns: int) -> float | None:
        state = self._linear.get()
        age = self._linear.age_ns(now_mono_ns)
        if state is None or age is None or age * 1e-9 > self._config.odometry_max_age_s:
            return None
        axis = state.fob_insertion
        return None if axis.fault else float(axis.position_m)

    def _assess(self, frame: ImageFrame, now_mono_ns: int) -> None:
        p = self._config.params
        verdict = check_frame(frame, p.frame, p.field_stop)
        result: Assessment
        if verdict.rgb is None:
            self.bad_frames += 1
            result = self._core.bad_frame(verdict.problem or "bad frame")
        else:
            depth = self._backend.estimate(verdict.rgb)
            result = self._core.assess(
                depth,
                (frame.width_px, frame.height_px),
                self._insertion_m(now_mono_ns),
                verdict.glare_fraction,
            )
        self._assessment.send(
            frame_seq=frame.header.seq,
            frame_stamp_ns=frame.header.stamp_ns,
            carina_distance_m=result.carina_distance_m,
            zone=result.zone,
            cue=result.cue,
            lumen_center_px=None
            if result.lumen_center_px is None
            else list(result.lumen_center_px),
            misalignment_px=None
            if result.misalignment_px is None
            else list(result.misalignment_px),
            confidence=result.confidence,
            carina_detected=result.carina_detected,
            backend=self._backend.name,
        )
        if self._config.overlay:
            picture = draw_overlay(verdict.rgb, result, self._config.overlay_size_px)
            ok, buffer = cv2.imencode(
                ".jpg",
                cv2.cvtColor(picture, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, self._config.overlay_jpeg_quality],
            )
            if ok:
                size = self._config.overlay_size_px
                self._overlay.send(
                    camera=CameraId.FOB,
                    encoding=ImageEncoding.JPEG,
                    width_px=size,
                    height_px=size,
                    data=bytes(buffer.tobytes()),
                )

    def close(self) -> None:
        log.info(
            "perception stopping: %d stale and %d bad frames", self.stale_frames, self.bad_frames
        )


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="FOB video → depth → tip-to-carina distance, zone, cue, lumen overlay",
    config_type=PerceptionConfig,
    build=PerceptionNode,
)
