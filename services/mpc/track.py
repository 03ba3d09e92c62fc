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
  the tip is 2–4 cm past the start of the trachea (seeded), then held 0.4 s; there the tip moves
  against the tracheal wall (contact) and the keep-in-lumen constraint uses the airway's
  known centreline and radius.

References, in the image plane of the camera at the start, from the start position (see
:class:`Plane` for the axes e1, e2), scaled by an amplitude ``a``: ``step`` (``a`` along e1
and ``2a/3`` along e2 at 0.5 s), ``circle`` (radius ``a`` through the start, centred ``a``
along e1, 4 s a turn), ``figure8`` (a Lissajous ``±a`` along e2, ``±a/2`` along e1, 4 s;
inside the trachea moved ``a/2`` toward the lumen's axis, :func:`pattern_shift`).
``a`` is 8 mm in free space (:data:`FREE_AMPLITUDE_M`: a motionless tip scores 5–10 mm);
inside the trachea the asked 6 mm (:data:`TRACHEA_AMPLITUDE_M`) shrinks until every
reference point keeps the MPC's lumen margin from the wall (what the lumen allows). The
MPC gets the reference with preview over its horizon (position and velocity). The baseline
is the teleop's direct
joystick-to-tendon mapping (:class:`~bris.services.teleop.core.TeleopCore`, mode
``baseline``: the hat raises the pulled tendon's torque at ``tendon_rate_nm_s`` and drops
its antagonist to the pretension), driven by an ideal operator who presses the hat toward
the reference whenever the tip is more than ``deadband`` off it in the image plane, with
the same camera frame the MPC estimates from the backbone. The baseline has no insertion
axis (it holds still); the MPC also commands the insertion velocity. The baseline runs at
each rate of a small grid (:data:`BASELINE_RATES_NM_S`) and is reported at the rate with
the lowest mean lateral RMSE over the seeds of that scene and trajectory (its best, tuned
on the same runs: generous to the baseline).

Seeds vary each run: the world's seed; in free space the pattern's orientation in the image
plane (seed 0: as above, others turned by a seeded angle); inside the trachea where the tip
is handed over (seed 0: 3 cm past the start of the trachea, others 2–4 cm: another contact
with the wall, another start; :func:`trachea_depth_m`) and, for odd seeds, the side e2
points to.

Reported per run: tip position RMSE (3-D, mm) from the first period to the end, lateral
(image-plane) RMSE, the largest contact force, and the MPC's solve time and status count;
per scene and trajectory the mean ± SD over the seeds, the baseline's grid, and ``still``:
what a motionless tip would score (the RMSE of the reference's own offsets).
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
from bris.services.mpc.threads import single_thread_blas
from bris.services.sim.airway import builtin_spec
from bris.services.sim.world import CentrelineAutopilot, SimWorld
from bris.services.teleop.core import Input, Mapping, TeleopCore

DT_S = 0.02
PHYSICS_PER_PERIOD = 10
TRAJECTORIES = ("step", "circle", "figure8")
SCENES = ("free", "trachea")
#: Free scene: the right tendon's torque (N·m) that bends the tip to its operating point.
FREE_BEND_NM = 0.12


#: Reference amplitude in free space (m).
FREE_AMPLITUDE_M = 0.008
#: Reference amplitude asked for inside the trachea (m); shrunk to what the lumen allows.
TRACHEA_AMPLITUDE_M = 0.006
#: The smallest amplitude worth a run (m); below it the lumen leaves no room.
MIN_AMPLITUDE_M = 0.001
#: The baseline's tendon rates tried (N·m/s); it is reported at its best.
BASELINE_RATES_NM_S = (0.1, 0.2, 0.4, 0.8)
#: Where the trachea scene hands over: past the trachea's start (m), and the seeded range.
TRACHEA_DEPTH_M = 0.03
TRACHEA_DEPTH_RANGE_M = (0.02, 0.04)
PERIOD_S = 4.0


def reference_at(
    kind: str, t_s: float, amplitude_m: float = 0.003
) -> tuple[np.ndarray, np.ndarray]:
    """(e1, e2) offset (m) in the reference plane and its rate (m/s) at time ``t_s``."""
    w = 2.0 * np.pi / PERIOD_S
    a = amplitude_m
    if kind == "step":
        on = 1.0 if t_s >= 0.5 else 0.0
        return np.array([a, 2.0 * a / 3.0]) * on, np.zeros(2)
    if kind == "circle":  # through the start point, centred a along e1
        return (
            a * np.array([1.0 - np.cos(w * t_s), np.sin(w * t_s)]),
            a * w * np.array([np.sin(w * t_s), np.cos(w * t_s)]),
        )
    if kind == "figure8":  # the long lobes along e2
        return (
            np.array([0.5 * a * np.sin(2 * w * t_s), a * np.sin(w * t_s)]),
            np.array([a * w * np.cos(2 * w * t_s), a * w * np.cos(w * t_s)]),
        )
    raise ValueError(f"unknown trajectory {kind!r}; choose from {', '.join(TRAJECTORIES)}")


def pattern_shift(scene: str, kind: str) -> float:
    """The pattern's centre along e1, in amplitudes: inside the trachea the figure-eight
    (centred on its start, half of it toward the wall) is moved half an amplitude toward
    the lumen's axis, so its first point is that far off the tip; else 0."""
    return 0.5 if scene == "trachea" and kind == "figure8" else 0.0


def offset_at(
    kind: str, t_s: float, amplitude_m: float, shift: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reference_at` with the pattern moved ``shift`` amplitudes along e1."""
    offset, rate = reference_at(kind, t_s, amplitude_m)
    return offset + np.array([shift * amplitude_m, 0.0]), rate


def still_rmse_mm(kind: str, amplitude_m: float, duration_s: float, shift: float = 0.0) -> float:
    """What a tip that never moves scores: the RMSE of the reference's offsets (mm)."""
    times = DT_S * np.arange(round(duration_s / DT_S))
    offsets = np.array([offset_at(kind, t, amplitude_m, shift)[0] for t in times])
    return float(np.sqrt(np.mean(np.sum(offsets**2, axis=1))) * 1e3)


@dataclass
class Plane:
    """The reference plane: the start camera's image plane through the start tip position;
    ``e1`` image-right in free space, toward the lumen's axis in the trachea (so the
    references stay inside the lumen), ``e2`` ⟂ ``e1`` in the image plane."""

    origin_m: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    @staticmethod
    def at_start(
        world: SimWorld, lumen: Lumen | None, turn_rad: float = 0.0, mirror: bool = False
    ) -> Plane:
        # the camera's true axes: the harness sees what the image shows
        state = world.tip_state()
        tip = state.position_m.copy()
        right, up, forward = state.image_right, state.image_up, state.forward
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
        if lumen is None and turn_rad != 0.0:
            c, s_ = np.cos(turn_rad), np.sin(turn_rad)
            e1, e2 = c * e1 + s_ * e2, -s_ * e1 + c * e2
        if mirror:
            e2 = -e2
        return Plane(tip, e1, e2)

    def point(self, offset: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.origin_m + offset[0] * self.e1 + offset[1] * self.e2
        return out

    def vector(self, offset: np.ndarray) -> np.ndarray:
        out: np.ndarray = offset[0] * self.e1 + offset[1] * self.e2
        return out


def lumen_amplitude_m(
    plane: Plane,
    lumen: Lumen,
    kind: str,
    *,
    asked_m: float,
    margin_m: float,
    duration_s: float,
    shift: float = 0.0,
) -> float:
    """The largest amplitude up to ``asked_m`` (in 10 % steps) whose reference points all
    keep ``margin_m`` from the wall (or stay no nearer it than the start); 0 if none."""
    times = DT_S * np.arange(round(duration_s / DT_S))
    start_radial = _radial_m(lumen, plane.origin_m[None, :])[0]
    amplitude = asked_m
    while amplitude >= MIN_AMPLITUDE_M:
        points = np.array([plane.point(offset_at(kind, t, amplitude, shift)[0]) for t in times])
        _, _, radius = lumen.nearest(points)
        allowed = np.maximum(radius - margin_m, start_radial)
        if np.all(_radial_m(lumen, points) <= allowed + 1e-9):
            return amplitude
        amplitude *= 0.9
    return 0.0


def _radial_m(lumen: Lumen, points_m: np.ndarray) -> np.ndarray:
    """Distance of each point from the centreline's axis (m)."""
    centre, tangent, _ = lumen.nearest(points_m)
    d = points_m - centre
    d -= np.sum(d * tangent, axis=1, keepdims=True) * tangent
    out: np.ndarray = np.linalg.norm(d, axis=1)
    return out


def trachea_depth_m(seed: int) -> float:
    """How far past the start of the trachea the tip is handed over (seed 0: 3 cm; others
    drawn 2–4 cm: another wall contact, another start)."""
    if seed == 0:
        return TRACHEA_DEPTH_M
    return float(np.random.default_rng(seed).uniform(*TRACHEA_DEPTH_RANGE_M))


def free_turn_rad(seed: int) -> float:
    """The free-space pattern's orientation in the image plane for a seed (0: none)."""
    return 0.0 if seed == 0 else float(np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi))


def _world(scene: str, seed: int) -> SimWorld:
    world = SimWorld(builtin_spec("standard"), seed)
    for i in range(4):
        world.set_torque_enabled(i, True)
    if scene == "trachea":
        g = world.geometry
        depth_m = trachea_depth_m(seed)
        pilot = CentrelineAutopilot(world)
        world.set_insertion_velocity(0.03)
        for _ in range(600):
            pilot.update(DT_S)
            world.step(PHYSICS_PER_PERIOD)
            where = world.locate(world.tip_state().position_m)
            if where.path == "main" and where.s_m > g.trachea_start_s_m + depth_m:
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
    amplitude_mm: float = 0.0
    still_rmse_mm: float = 0.0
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
    amplitude_m: float | None = None,
) -> RunResult:
    """One closed-loop run; ``amplitude_m`` None: the scene's default (see the module)."""
    control = control or ControllerConfig()
    world = _world(scene, seed)
    g = world.geometry
    kt = world.servo.torque_constant_n_m_a
    seed_torque = np.array([max(0.0, world.servo_state(i)[2] * kt) for i in range(4)])
    lumen = Lumen.from_centreline(g.centreline_m, g.radius_m) if scene == "trachea" else None
    plane = Plane.at_start(world, lumen, free_turn_rad(seed), mirror=seed % 2 == 1)
    shift = pattern_shift(scene, trajectory)
    if lumen is not None:
        asked = TRACHEA_AMPLITUDE_M if amplitude_m is None else amplitude_m
        amplitude = lumen_amplitude_m(
            plane,
            lumen,
            trajectory,
            asked_m=asked,
            margin_m=control.mpc.limits.lumen_margin_m,
            duration_s=duration_s,
            shift=shift,
        )
    else:
        amplitude = FREE_AMPLITUDE_M if amplitude_m is None else amplitude_m
    core: MpcCore | None = None
    teleop: TeleopCore | None = None
    if controller == "mpc":
        if model is None:
            raise ValueError("the MPC needs a trained dynamics artifact")
        core = MpcCore(control, model, lumen)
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
        offset, _rate = offset_at(trajectory, t_s, amplitude, shift)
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
            refs = [offset_at(trajectory, t, amplitude, shift) for t in stage_t]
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
            core.prepare()  # the next period's preparation phase, as the service runs it
        else:
            assert teleop is not None
            # the ideal operator steers by what the image shows: the camera's true axes (an
            # estimate from the backbone flips in the trachea unless carried over time)
            view = world.tip_state()
            e_right, e_up = float(err @ view.image_right), float(err @ view.image_up)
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
        amplitude_mm=amplitude * 1e3,
        still_rmse_mm=still_rmse_mm(trajectory, amplitude, duration_s, shift),
    )
    if core is not None:
        result.statuses = statuses
        if solve_ms:
            result.solve_p50_ms = float(np.percentile(solve_ms, 50))
            result.solve_p99_ms = float(np.percentile(solve_ms, 99))
    world.close()
    return result


def mean_sd(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    return {
        "mean": round(float(v.mean()), 3),
        "sd": round(float(v.std(ddof=1)) if len(v) > 1 else 0.0, 3),
    }


def summarise(mpc: list[RunResult], baseline: dict[float, list[RunResult]]) -> dict[str, object]:
    """One scene × trajectory over its seeds: the MPC, the baseline at its best rate (lowest
    mean lateral RMSE) with the grid, the motionless tip, and the seeds the MPC wins."""
    grid = {
        rate: float(np.mean([r.lateral_rmse_mm for r in runs])) for rate, runs in baseline.items()
    }
    best = min(grid, key=lambda rate: grid[rate])
    base = baseline[best]
    wins = sum(m.lateral_rmse_mm < b.lateral_rmse_mm for m, b in zip(mpc, base, strict=True))
    return {
        "amplitude_mm": mean_sd([r.amplitude_mm for r in mpc]),
        "still_rmse_mm": mean_sd([r.still_rmse_mm for r in mpc]),
        "mpc": {
            "rmse_mm": mean_sd([r.rmse_mm for r in mpc]),
            "lateral_rmse_mm": mean_sd([r.lateral_rmse_mm for r in mpc]),
        },
        "baseline": {
            "rate_nm_s": best,
            "rmse_mm": mean_sd([r.rmse_mm for r in base]),
            "lateral_rmse_mm": mean_sd([r.lateral_rmse_mm for r in base]),
            "grid_lateral_rmse_mm": {str(k): round(v, 3) for k, v in grid.items()},
        },
        "mpc_wins": f"{wins}/{len(mpc)}",
    }


def run(
    *,
    artifact: str | None,
    trajectories: list[str] | None,
    scenes: list[str] | None,
    duration_s: float,
    seeds: list[int],
    baseline_rates: list[float] | None = None,
    control: ControllerConfig | None = None,
) -> dict[str, object]:
    single_thread_blas()
    control = control or ControllerConfig()
    loaded = load_model(artifact)
    if loaded.model is None:
        raise SystemExit(f"bris mpc track: {loaded.reason}")
    rates = list(baseline_rates or BASELINE_RATES_NM_S)
    rows = []
    for scene in scenes or SCENES:
        for trajectory in trajectories or TRAJECTORIES:
            mpc_runs: list[RunResult] = []
            base_runs: dict[float, list[RunResult]] = {rate: [] for rate in rates}
            per_seed: list[dict[str, object]] = []
            for seed in seeds:
                jobs: list[tuple[str, float]] = [("mpc", 0.0)] + [("baseline", r) for r in rates]
                entry: dict[str, object] = {"seed": seed}
                for controller, rate in jobs:
                    t0 = time.perf_counter()
                    res = run_one(
                        controller=controller,
                        scene=scene,
                        trajectory=trajectory,
                        duration_s=duration_s,
                        seed=seed,
                        model=loaded.model,
                        baseline_rate_nm_s=rate or 0.1,
                        control=control,
                    )
                    if controller == "mpc":
                        mpc_runs.append(res)
                        entry["mpc"] = res.__dict__
                    else:
                        base_runs[rate].append(res)
                        entry[f"baseline@{rate}"] = res.__dict__
                    label = controller if controller == "mpc" else f"base@{rate}"
                    print(
                        f"{scene:8s} {trajectory:8s} seed {seed} {label:10s} RMSE "
                        f"{res.rmse_mm:6.2f} mm (lateral {res.lateral_rmse_mm:5.2f}; still "
                        f"{res.still_rmse_mm:5.2f}, a {res.amplitude_mm:4.1f} mm), max contact "
                        f"{res.max_contact_n:5.2f} N [{time.perf_counter() - t0:.0f} s]",
                        file=sys.stderr,
                        flush=True,
                    )
                per_seed.append(entry)
            rows.append(
                {
                    "scene": scene,
                    "trajectory": trajectory,
                    **summarise(mpc_runs, base_runs),
                    "runs": per_seed,
                }
            )
    return {
        "table": rows,
        "duration_s": duration_s,
        "seeds": seeds,
        "baseline_rates_nm_s": rates,
        "mpc_config": control.mpc.model_dump(),
        "model": loaded.source,
    }


def main(
    *,
    as_json: bool,
    artifact: str | None,
    trajectories: list[str] | None,
    scenes: list[str] | None,
    duration_s: float,
    seeds: list[int] | None,
    out: str | None,
    baseline_rates: list[float] | None = None,
    mpc_config: str | None = None,
) -> int:
    if duration_s <= 0.0:
        print("bris mpc track: --duration must be > 0", file=sys.stderr)
        return 2
    if baseline_rates is not None and any(r <= 0.0 for r in baseline_rates):
        print("bris mpc track: --baseline-rate must be > 0", file=sys.stderr)
        return 2
    try:
        control = ControllerConfig.model_validate({"mpc": json.loads(mpc_config or "{}")})
    except (ValueError, TypeError) as exc:
        print(f"bris mpc track: --mpc-config: {exc}", file=sys.stderr)
        return 2
    result = run(
        control=control,
        artifact=artifact,
        trajectories=trajectories,
        scenes=scenes,
        duration_s=duration_s,
        seeds=seeds or [0, 1, 2],
        baseline_rates=baseline_rates,
    )
    text = json.dumps(result)
    if out:
        Path(out).write_text(text + "\n")
    if as_json:
        print(text)
    else:
        print(
            f"{'scene':8s} {'trajectory':10s} {'still':>6s} {'MPC lateral mm':>16s} "
            f"{'baseline lateral mm':>20s} {'rate':>5s} wins"
        )
        for row in result["table"]:  # type: ignore[attr-defined]
            m, b = row["mpc"]["lateral_rmse_mm"], row["baseline"]["lateral_rmse_mm"]
            print(
                f"{row['scene']:8s} {row['trajectory']:10s} {row['still_rmse_mm']['mean']:6.2f} "
                f"{m['mean']:9.2f} ± {m['sd']:4.2f} {b['mean']:13.2f} ± {b['sd']:4.2f} "
                f"{row['baseline']['rate_nm_s']:5.2f} {row['mpc_wins']}"
            )
    return 0
