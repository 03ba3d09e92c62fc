"""Camera rendering off the physics loop: a thread with its own GL context.

MuJoCo's offscreen rendering needs its GL context current on the thread that created it, and
a 256 x 256 frame with the endoscope's image formation and JPEG encoding costs more than a
50 Hz period on a loaded CPU. So the sim service's loop only takes a snapshot of the rig's
pose (:meth:`SimWorld.render_state`, a few copies) and hands it to :class:`RenderWorker`,
which renders on its own thread (:class:`OffscreenView`: its own model copy, data and
context) and gives each frame to a sink (which encodes and publishes it). The loop never
waits: a snapshot waiting for the worker is replaced by a newer one of the same camera (a
dropped frame, counted), so a slow renderer lowers the frame rate, not the loop rate.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bris.services.sim.world import Camera, OffscreenView, RenderState, SimWorld

log = logging.getLogger("bris.sim.render")

#: Clock readings (wall ns, monotonic ns) of the instant a snapshot shows, or None.
Stamp = tuple[int, int] | None
#: A frame is delivered as (camera, RGB, depth or None, the state it shows, its stamp).
FrameSink = Callable[[Camera, np.ndarray, np.ndarray | None, RenderState, Stamp], None]


@dataclass
class RenderStats:
    frames: int = 0
    dropped: int = 0  # snapshots replaced before the worker took them
    busy_s: float = 0.0  # rendering and the sink

    @property
    def mean_frame_s(self) -> float:
        return self.busy_s / self.frames if self.frames else 0.0


@dataclass(frozen=True)
class _Request:
    camera: Camera
    state: RenderState
    stamp: Stamp


class RenderWorker:
    """Renders submitted snapshots on its own thread, oldest camera request first."""

    def __init__(
        self,
        world: SimWorld,
        sink: FrameSink,
        *,
        width_px: int,
        height_px: int,
        name: str = "sim-render",
        startup_timeout_s: float = 60.0,
        with_depth: bool = True,
    ) -> None:
        self._model = world.model
        self._sink = sink
        #: False: RGB only (the sink gets None for depth): the depth read-back costs as
        #: much again on a CPU renderer.
        self.with_depth = with_depth
        self.width_px, self.height_px = width_px, height_px
        self.stats = RenderStats()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: dict[Camera, _Request] = {}  # insertion order = request order
        self._stop = False
        self._ready = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        # The context and the first frame (shader compile, texture upload) before the loop
        # starts, so the first frames come at their rate.
        if not self._ready.wait(startup_timeout_s):
            raise RuntimeError(f"the render thread did not start within {startup_timeout_s} s")
        if self.error is not None:
            raise RuntimeError(f"the render thread failed to start: {self.error}")

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def submit(self, camera: Camera, state: RenderState, stamp: Stamp = None) -> None:
        """Queue a snapshot for ``camera``; never blocks. One still waiting is replaced by
        it (keeping its place: the camera that has waited longest goes first)."""
        with self._lock:
            if camera in self._pending:
                self.stats.dropped += 1
            self._pending[camera] = _Request(camera, state, stamp)
            self._wake.notify()

    def _next(self) -> _Request | None:
        with self._lock:
            while not self._pending and not self._stop:
                self._wake.wait()
            if self._stop:
                return None
            camera = next(iter(self._pending))
            return self._pending.pop(camera)

    def _run(self) -> None:
        view: OffscreenView | None = None
        try:
            view = OffscreenView(self._model)
            view.render(_state_of(view), "tip", self.width_px, self.height_px)  # warm up
        except BaseException as exc:  # reported to the constructor
            self.error = exc
            self._ready.set()
            if view is not None:
                view.close()
            return
        self._ready.set()
        try:
            while (request := self._next()) is not None:
                began = time.monotonic()
                depth: np.ndarray | None = None
                if self.with_depth:
                    rgb, depth = view.render(
                        request.state, request.camera, self.width_px, self.height_px
                    )
                else:
                    rgb = view.render_rgb(
                        request.state, request.camera, self.width_px, self.height_px
                    )
                self._sink(request.camera, rgb, depth, request.state, request.stamp)
                with self._lock:
                    self.stats.frames += 1
                    self.stats.busy_s += time.monotonic() - began
        except BaseException as exc:
            self.error = exc
            log.exception("the render thread stopped")
        finally:
            view.close()

    def close(self, timeout_s: float = 5.0) -> None:
        with self._lock:
            self._stop = True
            self._wake.notify()
        self._thread.join(timeout_s)


def _state_of(view: OffscreenView) -> RenderState:
    d = view.data
    return RenderState(0.0, d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())
