"""``bris bench mpc``: the real-time iteration against a full IPOPT solve, same problems.

Closed-loop episodes of 50 periods (1 s) in which the learned model is the plant, each from
the same start (the model's mean state) with a cold solver, the RTI run as the service runs
it — the feedback phase on a preparation made the period before (a full solve when there is
none: an episode's first period), then the next period's preparation; ``rti_*`` time both
phases of a period together (the MPC step of the budget), ``rti_feedback_*`` the feedback
alone (what the command waits for): a tip reference (a 4 mm circle
at one turn per 4 s, around the start, each episode 72° further round, in the plane normal
to the lumen axis) inside a
straight synthetic lumen (radius 5 mm, so the 2 mm wall margin makes the keep-in-lumen
constraint bite at the circle's rim), the state from the model's own step. Every period
the RTI controller solves (timed: wall clock and thread CPU time); every ``ipopt_every``-th
period IPOPT also solves the very same problem to convergence (the same state, reference,
previous input and lumen data), started from the RTI's previous plan, shifted (the RTI's
own warm start). The tendon prior is on as in the service (the scope straight along the
lumen axis, image-up as at the rig's mount; its correction ``C`` computed by the RTI each
period goes into IPOPT's model and the objective too). Both solutions are scored by the
exact objective (:func:`bris.services.mpc.rti.objective`); the cost gap per compared period is
``(J_rti − J_ipopt) / max(J_ipopt, 1)`` (1 = one stage 1 mm off, at the default weights),
the mean over those periods is ``cost_gap``. The latent is held at ``z = 0`` (the model's
inputs are normalised, so 0 is the latent's centre); the timing does not depend on it.

Pinned to one core (``os.sched_setaffinity``), BLAS threads 1 (set by the command before
numpy loads). Wall-clock percentiles include whatever else the machine runs; the CPU-time
ones do not, which is the fairer figure on a shared machine.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bris.services.dynamics.export import LATENT_DIM, ResidualMlp, random_residual_mlp
from bris.services.mpc.core import ControllerConfig
from bris.services.mpc.model import NumpyModel
from bris.services.mpc.problem import Lumen, MpcConfig, Reference
from bris.services.mpc.reference import camera_rotation, tendon_sides
from bris.services.mpc.rti import RtiSolver, TendonPrior, objective
from bris.services.mpc.symbolic import IpoptSolver
from bris.services.mpc.threads import single_thread_blas
from bris.shared.output import print_figures

CIRCLE_RADIUS_M = 0.004
CIRCLE_PERIOD_S = 4.0
LUMEN_RADIUS_M = 0.005
#: Periods per episode: the learned model as the plant leaves its data's region if run for
#: long (it is a one-step model, not a simulator), so the loop restarts from the start.
EPISODE_STEPS = 50
#: The first periods of an episode, where the solver starts cold (reported apart).
COLD_STEPS = 5


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


@dataclass(frozen=True)
class BenchModel:
    mlp: ResidualMlp
    source: str


def load_mlp(artifact: str | None, random_model: bool) -> BenchModel:
    """The trained network (``load_artifact``) or, with ``random_model``, an untrained one."""
    if random_model:
        return BenchModel(random_residual_mlp(0), "random_residual_mlp(0)")
    from bris.services.mpc.loading import load_model

    loaded = load_model(artifact)
    if loaded.model is None:
        raise SystemExit(f"bris bench mpc: {loaded.reason} (use --random for an untrained net)")
    return BenchModel(loaded.model.mlp, loaded.source)


def circle_reference(
    centre_m: np.ndarray, e1: np.ndarray, e2: np.ndarray, t_s: float, cfg: MpcConfig
) -> Reference:
    w = 2.0 * np.pi / CIRCLE_PERIOD_S
    t = t_s + cfg.dt_s * np.arange(1, cfg.horizon + 1)
    c, s = np.cos(w * t)[:, None], np.sin(w * t)[:, None]
    p = centre_m + CIRCLE_RADIUS_M * (c * e1 + s * e2)
    v = CIRCLE_RADIUS_M * w * (-s * e1 + c * e2)
    return Reference(p, v)


def run(
    *,
    steps: int,
    ipopt_every: int,
    artifact: str | None,
    random_model: bool,
    lumen_on: bool,
    cpu: int | None,
) -> dict[str, object]:
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    single_thread_blas()
    model = load_mlp(artifact, random_model)
    # the same problem for both solvers: no disturbance estimate (IPOPT has none)
    cfg = MpcConfig().model_copy(update={"disturbance_gain": 0.0})
    numpy_model = NumpyModel(model.mlp)
    z = np.zeros(LATENT_DIM)
    numpy_model.set_latent(z)
    rti = RtiSolver(numpy_model, cfg)
    print("building the IPOPT problem …", file=sys.stderr)
    ipopt = IpoptSolver(model.mlp, cfg)
    x = np.concatenate([model.mlp.x_mean[:3], np.zeros(3)])
    axis = np.array([1.0, 0.0, 0.0])
    e1, e2 = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    centre = x[:3].copy()
    line = centre + np.linspace(-0.1, 0.1, 201)[:, None] * axis
    lumen = Lumen.from_centreline(line, np.full(len(line), LUMEN_RADIUS_M)) if lumen_on else None
    base_up = np.array(ControllerConfig().camera_base_up)
    sides = tendon_sides(camera_rotation(line[: len(line) // 2 + 1], base_up))
    floor = cfg.tendon_gain_floor_m_nm
    prior = TendonPrior(sides, floor) if floor > 0.0 else None
    u_prev = cfg.u_rest()
    guess = np.tile(u_prev, (cfg.horizon, 1))
    wall, cpu_t, wall_ip, gaps, costs_rti, costs_ip, errors = [], [], [], [], [], [], []
    feedback_wall: list[float] = []
    failures = 0
    cold: list[bool] = []
    start = x.copy()
    for k in range(steps):
        if k % EPISODE_STEPS == 0:  # a new episode: back to the start, the solver cold
            x, u_prev = start.copy(), cfg.u_rest()
            rti.reset()
        phase_s = (k // EPISODE_STEPS) * CIRCLE_PERIOD_S / 5.0  # each episode 72° further
        ref = circle_reference(centre, e1, e2, phase_s + (k % EPISODE_STEPS) * cfg.dt_s, cfg)
        stages = rti.lumen_ahead(lumen, x)
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        split = rti.prepared_for(u_prev)  # as the service: the feedback on a preparation
        res = rti.feedback(x, ref) if split else rti.solve(x, u_prev, ref, stages, prior)
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        if split:
            feedback_wall.append((t1 - t0) / 1e6)
        period_wall, period_cpu = (t1 - t0) / 1e6, (c1 - c0) / 1e6
        if k % ipopt_every == 0:
            t2 = time.perf_counter_ns()
            c = rti.correction
            ip = ipopt.solve(x, z, u_prev=u_prev, ref=ref, lumen=stages, guess=guess, correction=c)
            wall_ip.append((time.perf_counter_ns() - t2) / 1e6)
            failures += 0 if ip.success else 1
            j_rti, j_ip = (
                objective(
                    numpy_model, cfg, x, u, u_prev=u_prev, ref=ref, lumen=stages, correction=c
                )
                for u in (res.u, ip.u)
            )
            costs_rti.append(j_rti.total)
            costs_ip.append(j_ip.total)
            gaps.append((j_rti.total - j_ip.total) / max(j_ip.total, 1.0))
            cold.append(k % EPISODE_STEPS < COLD_STEPS)
        # IPOPT's next guess: the RTI's shifted plan (IPOPT does not run every period)
        guess = np.vstack([res.u[1:], res.u[-1:]])
        errors.append(float(np.linalg.norm(x[:3] - ref.position_m[0])) * 1e3)
        # the plant is the prediction model itself: the learned step, and the prior's
        # correction where on (else the MPC would be benchmarked against a plant it
        # contradicts by design; the simulator's closed loop is `bris mpc track`)
        x = numpy_model.step(x, res.u[0])
        if rti.correction is not None:
            x = x + rti.correction @ (res.u[0] - np.clip(u_prev, cfg.u_lower(), cfg.u_upper()))
        u_prev = res.u[0]
        # the next period's preparation: part of this period's work, not of its latency
        stages_next = rti.lumen_ahead(lumen, x)  # untimed, as the solve's own above
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        rti.prepare(u_prev, stages_next, prior)
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        wall.append(period_wall + (t1 - t0) / 1e6)
        cpu_t.append(period_cpu + (c1 - c0) / 1e6)
        if k % ipopt_every == 0 and (k // ipopt_every) % 5 == 0:
            print(
                f"step {k + 1}/{steps}: rti {wall[-1]:.2f} ms, ipopt {wall_ip[-1]:.0f} ms, "
                f"gap {gaps[-1]:+.2e}",
                file=sys.stderr,
            )
    pct = np.percentile
    return {
        "rti_p50_ms": float(pct(wall, 50)),
        "rti_p99_ms": float(pct(wall, 99)),
        "rti_cpu_p50_ms": float(pct(cpu_t, 50)),
        "rti_cpu_p99_ms": float(pct(cpu_t, 99)),
        "rti_max_ms": float(np.max(wall)),
        "rti_feedback_p50_ms": float(pct(feedback_wall, 50)) if feedback_wall else None,
        "rti_feedback_p99_ms": float(pct(feedback_wall, 99)) if feedback_wall else None,
        "ipopt_p50_ms": float(pct(wall_ip, 50)),
        "ipopt_p99_ms": float(pct(wall_ip, 99)),
        "cost_gap": float(np.mean(gaps)),
        "cost_gap_p95": float(pct(gaps, 95)),
        "cost_gap_cold": _mean([g for g, c in zip(gaps, cold, strict=True) if c]),
        "cost_gap_warm": _mean([g for g, c in zip(gaps, cold, strict=True) if not c]),
        "cost_rti_mean": float(np.mean(costs_rti)),
        "cost_ipopt_mean": float(np.mean(costs_ip)),
        "ipopt_failures": failures,
        "ipopt_solves": len(wall_ip),
        "tracking_rmse_mm": float(np.sqrt(np.mean(np.square(errors)))),
        "steps": steps,
        "horizon": cfg.horizon,
        "lumen": lumen_on,
        "tendon_gain_floor_m_nm": floor,
        "model": model.source,
        "cpu": cpu,
        "goals": {"rti_p99_ms": 2.0, "cost_gap": 0.05},
    }


def main(
    *,
    as_json: bool,
    steps: int,
    ipopt_every: int,
    artifact: str | None,
    random_model: bool,
    lumen: bool,
    cpu: int | None,
    out: str | None = None,
) -> int:
    if steps < 1 or ipopt_every < 1:
        raise SystemExit("bris bench mpc: --steps and --ipopt-every must be at least 1")
    result = run(
        steps=steps,
        ipopt_every=ipopt_every,
        artifact=artifact,
        random_model=random_model,
        lumen_on=lumen,
        cpu=cpu,
    )
    text = json.dumps(result)
    if out:
        Path(out).write_text(text + "\n")
    print_figures(result, as_json)
    ok = result["rti_p99_ms"] <= 2.0 and result["cost_gap"] <= 0.05  # type: ignore[operator]
    print("goals met" if ok else "goals NOT met", file=sys.stderr)
    return 0
