"""``bris bench sim``: how fast the simulated rig runs on the CPU.

Physics: the standard airway, the FOB steered from the mouthpiece into the trachea by the
centreline autopilot (ground truth stands in for the operator), then measured there - the
tip in the trachea, the shaft round the mouthpiece and along the airway walls, in contact -
while it moves in and out by 5 mm and weaves left and right. Figures: the real-time factor
(simulated seconds per wall-clock second, goal >= 5) and the physics step rate.

Rendering: the tip camera, RGB and metric depth in one pass at 256 x 256 with EGL on the
CPU (Mesa), frames per second (goal >= 30).

The service's loop: as fast as it goes, a step as the sim service takes it (10 substeps, the
shape sample, the truth with both contact sets) with the FOB camera due at 15 Hz of sim
time, its frames rendered inline (as the service did before) or handed to the render thread
(:mod:`bris.services.sim.render_thread`, as it does now): the highest loop rate each allows
(the service needs 50 Hz) and the frames rendered per second of wall time.

``--json`` prints exactly one JSON object (keys ``realtime_factor`` and ``render_fps`` among
them); progress goes to stderr. The CPU-time figures say what the machine could do if it
were not shared.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

from bris.services.sim.airway import load_spec
from bris.services.sim.render_thread import RenderWorker
from bris.services.sim.sensors import ShapeSensor, endoscope_image
from bris.services.sim.world import Camera, CentrelineAutopilot, RenderState, SimWorld
from bris.shared.output import print_figures

DEFAULT_SECONDS = 8.0
RENDER_SIZE_PX = 256
TIP: tuple[Camera, int, int] = ("tip", RENDER_SIZE_PX, RENDER_SIZE_PX)


def _render_rate(render: Callable[[], object], seconds: float) -> tuple[int, float, float]:
    """Frames rendered in about ``seconds``, with the wall and CPU seconds they took."""
    frames = 0
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    while time.perf_counter() - start_wall < seconds:
        render()
        frames += 1
    return frames, time.perf_counter() - start_wall, time.process_time() - start_cpu


APPROACH_LIMIT_S = 30.0  # simulated
INSERT_M_S = 0.03
HOLD_STROKE_M = 0.005  # in and out by this much while measuring, at 0.25 Hz
CONTROL_STEPS = 10  # the autopilot and the contact readout run at 50 Hz on the 2 ms physics
SERVICE_CAMERA_HZ = 15.0  # the sim service's default FOB camera rate


def _service_loop(world: SimWorld, seconds: float, threaded: bool) -> tuple[float, float]:
    """(loop steps per wall second, frames per wall second) of the service's step."""
    import numpy as np

    rng = np.random.default_rng(0)
    shape = ShapeSensor(np.random.default_rng(1))
    frames = [0]

    def sink(
        camera: str, rgb: np.ndarray, depth: np.ndarray | None, state: RenderState, stamp: object
    ) -> None:
        endoscope_image(rgb, rng)
        frames[0] += 1

    worker = (
        RenderWorker(
            world, sink, width_px=RENDER_SIZE_PX, height_px=RENDER_SIZE_PX, with_depth=False
        )
        if threaded
        else None
    )
    if worker is None:
        world.render("tip", RENDER_SIZE_PX, RENDER_SIZE_PX)  # the context, as the service did
    steps, next_frame_s = 0, world.time_s
    start = time.perf_counter()
    try:
        while time.perf_counter() - start < seconds:
            world.step(CONTROL_STEPS)
            shape.sample(world.backbone_m(), world.time_s)
            world.truth(include_et=True)
            world.contacts("mouthpiece")
            if world.time_s >= next_frame_s:
                next_frame_s += 1.0 / SERVICE_CAMERA_HZ
                if worker is not None:
                    worker.submit("tip", world.render_state())
                else:
                    rgb = world.render_rgb(*TIP)
                    endoscope_image(rgb, rng)
                    frames[0] += 1
            steps += 1
        wall = time.perf_counter() - start
    finally:
        if worker is not None:
            worker.close()
    return steps / wall, frames[0] / wall


def _progress(text: str) -> None:
    print(f"bris bench sim: {text}", file=sys.stderr, flush=True)


def run(seconds: float) -> dict[str, float | int | str]:
    world = SimWorld(load_spec("standard"), seed=0)
    pilot = CentrelineAutopilot(world)
    dt = CONTROL_STEPS * world.timestep_s
    _progress("steering the FOB into the trachea (zone II)")
    world.set_insertion_velocity(INSERT_M_S)
    wall = time.perf_counter()
    while world.truth().tip_carina_distance_m > 0.05 and world.time_s < APPROACH_LIMIT_S:
        pilot.update(dt)
        world.step(CONTROL_STEPS)
    approach_wall = time.perf_counter() - wall
    approach_sim = world.time_s
    truth = world.truth()
    _progress(
        f"tip {truth.tip_carina_distance_m * 100:.1f} cm above the carina, zone "
        f"{truth.zone.value}, after {approach_sim:.1f} s simulated in {approach_wall:.1f} s"
    )

    _progress(f"measuring physics for {seconds:.0f} s")
    base = world.insertion_m
    contacts: list[int] = []
    largest = 0.0
    start_sim, start_wall, start_cpu = world.time_s, time.perf_counter(), time.process_time()
    steps = 0
    while time.perf_counter() - start_wall < seconds:
        pilot.update(dt)
        phase = 2.0 * math.pi * world.time_s
        world.set_insertion_target(base + HOLD_STROKE_M * math.sin(0.25 * phase))
        weave = 0.03 * math.sin(0.5 * phase)
        world.set_goal_current(1 if weave > 0 else 3, pilot.pretension_a + abs(weave))
        world.step(CONTROL_STEPS)
        steps += CONTROL_STEPS
        summary = world.contacts()
        contacts.append(summary.count + world.contacts("mouthpiece").count)
        largest = max(largest, summary.max_normal_n)
    wall_s = time.perf_counter() - start_wall
    cpu_s = time.process_time() - start_cpu
    sim_s = world.time_s - start_sim
    final = world.truth()

    _progress(f"rendering the tip camera at {RENDER_SIZE_PX}x{RENDER_SIZE_PX}")
    world.render("tip", RENDER_SIZE_PX, RENDER_SIZE_PX)  # context and first frame
    render_s = min(3.0, max(1.0, 0.4 * seconds))
    # the camera's frames (RGB only), then with the metric depth beside (snapshots, eval)
    frames, render_wall, render_cpu = _render_rate(lambda: world.render_rgb(*TIP), render_s)
    frames_d, wall_d, _ = _render_rate(lambda: world.render(*TIP), render_s)

    loop_s = min(3.0, max(1.0, 0.4 * seconds))
    _progress(f"the service's step, camera inline then on the render thread, {loop_s:.0f} s each")
    inline_hz, inline_fps = _service_loop(world, loop_s, threaded=False)
    threaded_hz, threaded_fps = _service_loop(world, loop_s, threaded=True)
    world.close()
    return {
        "realtime_factor": round(sim_s / wall_s, 3),
        "step_rate_hz": round(steps / wall_s, 1),
        "render_fps": round(frames / render_wall, 1),
        "realtime_factor_cpu": round(sim_s / cpu_s, 3),
        "render_fps_cpu": round(frames / render_cpu, 1),
        "render_fps_with_depth": round(frames_d / wall_d, 1),
        "timestep_s": world.timestep_s,
        "sim_s": round(sim_s, 3),
        "wall_s": round(wall_s, 3),
        "contacts_mean": round(sum(contacts) / max(1, len(contacts)), 1),
        "contacts_min": min(contacts, default=0),
        "contacts_max": max(contacts, default=0),
        "airway_contact_force_max_n": round(largest, 3),
        "approach_sim_s": round(approach_sim, 3),
        "approach_realtime_factor": round(approach_sim / approach_wall, 3),
        "tip_carina_distance_m": round(final.tip_carina_distance_m, 4),
        "zone": final.zone.value,
        "render_size_px": RENDER_SIZE_PX,
        "frames": frames,
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
        "service_loop_hz_inline_render": round(inline_hz, 1),
        "service_fps_inline_render": round(inline_fps, 1),
        "service_loop_hz_render_thread": round(threaded_hz, 1),
        "service_fps_render_thread": round(threaded_fps, 1),
        "cpu_count": os.cpu_count() or 0,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def main(as_json: bool, seconds: float | None) -> int:
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if seconds <= 0:
        print("bris bench sim: --seconds must be > 0", file=sys.stderr)
        return 2
    figures = run(seconds)
    print_figures(figures, as_json)
    return 0
