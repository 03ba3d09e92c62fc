"""Rendering off the physics loop: an OffscreenView renders a snapshot exactly as the world
would; the RenderWorker delivers frames from its own thread and never makes the caller wait."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from bris.services.sim.airway import load_spec
from bris.services.sim.render_thread import RenderWorker
from bris.services.sim.world import Camera, OffscreenView, RenderState, SimWorld
from tests.bus_wait import wait_until


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = SimWorld(load_spec("standard"), seed=2)
    yield w
    w.close()


def test_a_snapshot_renders_as_the_world_does(world: SimWorld) -> None:
    g = world.geometry
    world.place_along_airway(g.carina_s_m - 0.04, et_behind_tip_m=0.03)
    state = world.render_state()
    expected_rgb, expected_depth = world.render("tip", 64, 48)
    view = OffscreenView(world.model)
    try:
        world.place_along_airway(g.glottis_s_m - 0.01)  # the world moves on
        rgb, depth = view.render(state, "tip", 64, 48)
    finally:
        view.close()
    assert np.array_equal(rgb, expected_rgb)
    assert np.allclose(depth, expected_depth)


def test_the_worker_renders_on_its_own_thread_and_drops_stale_snapshots(
    world: SimWorld,
) -> None:
    got: list[tuple[Camera, float, str]] = []
    release = threading.Event()

    def sink(
        camera: Camera,
        rgb: np.ndarray,
        depth: np.ndarray,
        state: RenderState,
        stamp: tuple[int, int] | None,
    ) -> None:
        assert rgb.shape == (32, 32, 3) and depth.shape == (32, 32)
        assert stamp == (1, 2)
        got.append((camera, state.time_s, threading.current_thread().name))
        release.wait(10.0)  # a slow consumer: the worker is busy meanwhile

    worker = RenderWorker(world, sink, width_px=32, height_px=32)
    try:
        world.reset()
        first = world.render_state()
        worker.submit("tip", first, (1, 2))
        wait_until(lambda: len(got) == 1, "the first frame", 20.0)
        # the worker is held in the sink: submitting never blocks, a waiting snapshot of the
        # same camera is replaced by the newer one
        began = time.monotonic()
        for k in range(5):
            world.step(5)
            worker.submit("tip", world.render_state(), (1, 2))
            if k == 0:
                worker.submit("mouthpiece", world.render_state(), (1, 2))
        assert time.monotonic() - began < 5.0
        newest = world.time_s
        release.set()
        wait_until(lambda: len(got) == 3, "the waiting frames", 20.0)
        assert worker.stats.dropped == 4
        cameras = [camera for camera, _, _ in got]
        assert cameras == ["tip", "tip", "mouthpiece"]  # in the order first asked for
        assert got[1][1] == pytest.approx(newest)  # the newest tip snapshot, not a stale one
        assert all(name == "sim-render" for _, _, name in got)
        assert worker.error is None
    finally:
        release.set()
        worker.close()
    assert not worker.alive
