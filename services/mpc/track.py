"""``bris mpc track``: closed-loop tip tracking in the simulator, MPC against the baseline.

Lockstep: :class:`~bris.services.sim.world.SimWorld` (the standard airway, seeded) steps
10 × 2 ms per 20 ms control period; each period the controller reads the noise-free
backbone (48 points) and the tip position (velocity by finite differences at 50 Hz, as
in the training data), and sets the four tendon goal torques and the insertion velocity.

Scenes:

- ``free``: the FOB at its home pose, the tip 1 cm outside the incisors, in the air in
  front of the mouthpiece — the most room the simulated rig gives the tip — bent first to
  an operating point (the right tendon at 0.12 N·m for 2 s: about 13 mm right of straight),
  because from straight the cables' slack and friction let go in one snap;
- ``trachea``: the FOB driven in first (the simulator's centreline autopilot, 3 cm/s) until
  the tip is 3 cm past the start of the trachea, then held 0.4 s; there the tip moves
  against the tracheal wall (contact) and the keep-in-lumen constraint uses the airway's
  known centreline and radius.

References, in the image plane of the camera at the start, from the start position (see
:class:`Plane` for the axes e1, e2): ``step`` (3 mm along e1 and 2 mm along e2 at 0.5 s),
``circle`` (radius 3 mm through the start, centred 3 mm along e1, 4 s a turn),
``figure8`` (a Lissajous ±3 mm along e2, ±1.5 mm along e1, 4 s). The MPC gets the
reference with preview over its horizon (position and velocity). The baseline is the teleop's direct
joystick-to-tendon mapping (:class:`~bris.services.teleop.core.TeleopCore`, mode
``baseline``: the hat raises the pulled tendon's torque at ``tendon_rate_nm_s`` and drops
its antagonist to the pretension), driven by an ideal operator who presses the hat toward
the reference whenever the tip is more than ``deadband`` off it in the image plane, with
the same camera frame the MPC estimates from the backbone. The baseline has no insertion
axis (it holds still); the MPC also commands the insertion velocity.

Reported per run: tip position RMSE (3-D, mm) from the first period to the end, lateral
(image-plane) RMSE, the largest contact force, and the MPC's solve time and status count.
Deadline checks use the solve's thread CPU time (the machine is shared; lockstep is not
real time).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bris.schemas.messages import MpcStatus
from bris.services.mpc.core import ControllerConfig, LoadedModel, MpcCore
from bris.services.mpc.loading import load_model
from bris.services.mpc.problem import Lumen, Reference
from bris.services.mpc.reference import camera_rotation
from bris.services.mpc.threads import single_thread_blas
from bris.services.sim.airway import builtin_spec
from bris.services.sim.world import CentrelineAutopilot, SimWorld
from bris.services.teleop.core import Input, Mapping, TeleopCore

DT_S = 0.02
PHYSICS_PER_PERIOD = 10
TRAJECTORIES = ("step", "circle", "figure8")
SCENES = ("free", "trachea")
BASE_UP = np.array([0.0, 0.0, -1.0])
#: Free scene: the right tendon's torque (N·m) that bends the tip to its operating point.
FREE_BEND_NM = 0.12


def reference_at(kind: str, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(e1, e2) offset (m) in the reference plane and its rate (m/s) at time ``t_s``."""
    w = 2.0 * np.pi / 4.0
    if kind == "step":
        on = 1.0 if t_s >= 0.5 else 0.0
        return np.array([0.003, 0.002]) * on, np.zeros(2)
    if kind == "circle":
        r = 0.003  # through the start point, centred 3 mm along e1
        return (
            r * np.array([1.0 - np.cos(w * t_s), np.sin(w * t_s)]),
            r * w * np.array([np.sin(w * t_s), np.cos(w * t_s)]),
        )
    if kind == "figure8":
        a = 0.003  # the long lobes along e2
        return (
            np.array([0.5 * a * np.sin(2 * w * t_s), a * np.sin(w * t_s)]),
            np.array([a * w * np.cos(2 * w * t_s), a * w * np.cos(w * t_s)]),
        )
    raise ValueError(f"unknown trajectory {kind!r}; choose from {', '.join(TRAJECTORIES)}")


@dataclass
class Plane:
    """The reference plane: the start camera's image plane through the start tip position;
    ``e1`` image-right in free space, toward the lumen's axis in the trachea (so the
    references stay inside the lumen), ``e2`` ⟂ ``e1`` in the image plane."""

    origin_m: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    @staticmethod
    def at_start(world: SimWorld, lumen: Lumen | None) -> Plane:
        rot = camera_rotation(world.backbone_m(), BASE_UP)
        tip = world.tip_state().position_m.copy()
        right, up, forward = rot[:, 0], -rot[:, 1], rot[:, 2]
        e1 = right
        if lumen is not None:
            centre, _, _ = lumen.nearest(tip[None, :])
            toward = centre[0] - tip
            toward -= float(toward @ forward) * forward
            if np.linalg.norm(toward) > 1e-4:
                e1 = toward / np.linalg.norm(toward)
        e2 = np.cross(forward, e1)
        if float(e2 @ up) < 0.0:
            e2 = -e2
        return Plane(tip, e1, e2)

    def point(self, offset: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.origin_m + offset[0] * self.e1 + offset[1] * self.e2
        return out

    def vector(self, offset: np.ndarray) -> np.ndarray:
        out: np.ndarray = offset[0] * self.e1 + offset[1] * self.e2
        return out


def _world(scene: str, seed: int) -> SimWorld:
    world = SimWorld(builtin_spec("standard"), seed)
    for i in range(4):
        world.set_torque_enabled(i, True)
    if scene == "trachea":
        g = world.geometry
        pilot = CentrelineAutopilot(world)
        world.set_insertion_velocity(0.03)
        for _ in range(600):
            pilot.update(DT_S)
            world.step(PHYSICS_PER_PERIOD)
            where = world.locate(world.tip_state().position_m)
            if where.path == "main" and where.s_m > g.trachea_start_s_m + 0.03:
                break
        world.set_insertion_velocity(0.0)
        for _ in range(20):
            pilot.update(DT_S)
            world.step(PHYSICS_PER_PERIOD)
        # hand over with the pilot's pulls as torques (its payout currents are not torques)
        kt = world.servo.torque_constant_n_m_a
        for i in range(4):
            world.set_goal_torque(i, max(0.0, world.servo_state(i)[2] * kt))
    else:
        # out of the straight pose first: from straight, the cables' slack and friction
        # let go in one snap (0 → 13 mm at ≈ 0.08 N·m); bent, the tip answers smoothly
        for k in range(100):
            world.set_goal_torque(1, FREE_BEND_NM * min(1.0, k / 50))
            world.step(PHYSICS_PER_PERIOD)
    return world


@dataclass
class RunResult:
    rmse_mm: float
    lateral_rmse_mm: float
    max_contact_n: float
    solve_p50_ms: float | None = None
    solve_p99_ms: float | None = None
    statuses: dict[str, int] | None = None


def run_one(
    *,
    controller: str,
    scene: str,
    trajectory: str,
    duration_s: float,
    seed: int,
    model: LoadedModel | None,
    deadband_m: float = 0.0005,
    baseline_rate_nm_s: float = 0.1,
    control: ControllerConfig | None = None,
) -> RunResult:
    world = _world(scene, seed)
    g = world.geometry
    kt = world.servo.torque_constant_n_m_a
    seed_torque = np.array([max(0.0, world.servo_state(i)[2] * kt) for i in range(4)])
    lumen = Lumen.from_centreline(g.centreline_m, g.radius_m) if scene == "trachea" else None
    plane = Plane.at_start(world, lumen)
    core: MpcCore | None = None
    teleop: TeleopCore | None = None
    if controller == "mpc":
        if model is None:
            raise ValueError("the MPC needs a trained dynamics artifact")
        core = MpcCore(control or ControllerConfig(), model, lumen)
        core.seed_command(seed_torque)
    else:
        mapping = Mapping(
            steering="baseline",
            tendon_max_nm=0.25,
            tendon_rate_nm_s=baseline_rate_nm_s,
            tendon_pretension_nm=0.0,
            stale_after_s=1.0,
        )
        teleop = TeleopCore(mapping)
        seed4 = (
            float(seed_torque[0]),
            float(seed_torque[1]),
            float(seed_torque[2]),
            float(seed_torque[3]),
        )
        teleop.set_mode("mpc")
        teleop.set_mode("baseline", seed4)
    periods = round(duration_s / DT_S)
    prev_tip = world.tip_state().position_m.copy()
    errors, lateral, forces, solve_ms = [], [], [], []
    statuses: dict[str, int] = {}
    for k in range(periods):
        now_ns = round(k * DT_S * 1e9)
        t_s = k * DT_S
        bb = world.backbone_m()
        tip = world.tip_state().position_m.copy()
        vel = (tip - prev_tip) / DT_S
        prev_tip = tip
        offset, _rate = reference_at(trajectory, t_s)
        target = plane.point(offset)
        err = target - tip
        errors.append(float(np.linalg.norm(err)))
        lateral.append(float(np.hypot(err @ plane.e1, err @ plane.e2)))
        forces.append(world.contacts().max_normal_n)
        if core is not None:
            core.on_backbone(bb, now_ns)
            core.on_tip(tip, vel, now_ns)
            horizon = core.config.mpc.horizon
            stage_t = t_s + DT_S * np.arange(1, horizon + 1)
            refs = [reference_at(trajectory, t) for t in stage_t]
            preview = Reference(
                np.array([plane.point(o) for o, _ in refs]),
                np.array([plane.vector(r) for _, r in refs]),
            )
            c0 = time.thread_time_ns()
            proposal = core.solve(now_ns, preview)  # fallback until 6 frames of history
            elapsed_s = (time.thread_time_ns() - c0) / 1e9
            out = core.finish(proposal, elapsed_s)
            statuses[out.status.value] = statuses.get(out.status.value, 0) + 1
            if out.status is MpcStatus.OK:
                solve_ms.append(elapsed_s * 1e3)
            if out.tendon_torque_nm is not None:
                for i, torque in enumerate(out.tendon_torque_nm):
                    world.set_goal_torque(i, torque)
            if out.insertion_m_s is not None:
                world.set_insertion_velocity(out.insertion_m_s)
        else:
            assert teleop is not None
            rot = camera_rotation(bb, BASE_UP)
            e_right, e_up = float(err @ rot[:, 0]), float(err @ -rot[:, 1])
            hat = (
                int(np.sign(e_right)) if abs(e_right) > deadband_m else 0,
                int(np.sign(e_up)) if abs(e_up) > deadband_m else 0,
            )
            teleop.on_joystick(Input((0.0, 0.0, 0.0), 0.0, hat, ()), now_ns)
            step = teleop.step(now_ns)
            if step.tendon_torque_nm is not None:
                for i, torque in enumerate(step.tendon_torque_nm):
                    world.set_goal_torque(i, torque)
            world.set_insertion_velocity(0.0)
        world.step(PHYSICS_PER_PERIOD)
    e = np.array(errors)
    result = RunResult(
        rmse_mm=float(np.sqrt(np.mean(e**2)) * 1e3),
        lateral_rmse_mm=float(np.sqrt(np.mean(np.square(lateral))) * 1e3),
        max_contact_n=float(np.max(forces)),
    )
    if core is not None:
        result.statuses = statuses
        if solve_ms:
            result.solve_p50_ms = float(np.percentile(solve_ms, 50))
            result.solve_p99_ms = float(np.percentile(solve_ms, 99))
    world.close()
    return result


def run(
    *,
    artifact: str | None,
    trajectories: list[str] | None,
    scenes: list[str] | None,
    duration_s: float,
    seed: int,
) -> dict[str, object]:
    single_thread_blas()
    loaded = load_model(artifact)
    if loaded.model is None:
        raise SystemExit(f"bris mpc track: {loaded.reason}")
    rows = []
    for scene in scenes or SCENES:
        for trajectory in trajectories or TRAJECTORIES:
            row: dict[str, object] = {"scene": scene, "trajectory": trajectory}
            for controller in ("mpc", "baseline"):
                t0 = time.perf_counter()
                res = run_one(
                    controller=controller,
                    scene=scene,
                    trajectory=trajectory,
                    duration_s=duration_s,
                    seed=seed,
                    model=loaded.model,
                )
                row[controller] = res.__dict__
                print(
                    f"{scene:8s} {trajectory:8s} {controller:9s} RMSE {res.rmse_mm:6.2f} mm "
                    f"(lateral {res.lateral_rmse_mm:5.2f}), max contact {res.max_contact_n:5.2f} N"
                    f" [{time.perf_counter() - t0:.0f} s]",
                    file=sys.stderr,
                )
            rows.append(row)
    return {"runs": rows, "duration_s": duration_s, "seed": seed, "model": loaded.source}


def main(
    *,
    as_json: bool,
    artifact: str | None,
    trajectories: list[str] | None,
    scenes: list[str] | None,
    duration_s: float,
    seed: int,
    out: str | None,
) -> int:
    result = run(
        artifact=artifact,
        trajectories=trajectories,
        scenes=scenes,
        duration_s=duration_s,
        seed=seed,
    )
    text = json.dumps(result)
    if out:
        Path(out).write_text(text + "\n")
    if as_json:
        print(text)
    else:
        print(f"{'scene':8s} {'trajectory':10s} {'MPC mm':>8s} {'baseline mm':>12s}")
        for row in result["runs"]:  # type: ignore[attr-defined]
            mpc, base = row["mpc"], row["baseline"]
            print(
                f"{row['scene']:8s} {row['trajectory']:10s} {mpc['rmse_mm']:8.2f} "
                f"{base['rmse_mm']:12.2f}"
            )
    return 0
