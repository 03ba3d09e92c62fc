"""``bris dynamics collect``: teleoperation-like sessions in the simulator, in lockstep.

Each session is one :class:`~bris.services.sim.world.SimWorld` from rest at home (tip just
outside the incisors), driven at 50 Hz (10 physics steps of 2 ms) by a scripted operator
through the two inputs the rig has — four tendon goal torques (``set_goal_torque``, pull
only) and the FOB lead screw's velocity (``set_insertion_velocity``) — so the recorded
``u`` is exactly what the controller will command (see :mod:`.export`).

The operator strings together *phases* (each a tendon pattern and an insertion-velocity
pattern for a random duration) into one of these scenarios:

- ``straight``: insertions and retractions at a few cm/s with light, slowly varying
  pretension, no steering: the shaft rides along the walls round the oropharyngeal bend;
- ``autopilot``: the :class:`CentrelineAutopilot` steers (its currents clipped to pulls),
  with random torque perturbations on top, in and out along the airway;
- ``bends``: sharp bends — step torques on one or two adjacent tendons, held, released —
  in free space at home or after steering to a random depth;
- ``s_curve``: antagonist pairs in alternation (sinusoids, sometimes both pairs in
  quadrature: circles) while inserting and retracting slowly;
- ``contact``: steered to a depth, then strong bends into the wall while pushing in;
- ``random``: smoothed random torques (Ornstein-Uhlenbeck) with random insertion velocity.

Airways: ``standard`` and ``constrained``, each sometimes with seeded anatomical variation.
All randomness comes from the collection seed, so a seed gives the same files bit for bit.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

os.environ.setdefault("MUJOCO_GL", "egl")

from bris.services.dynamics.dataset import DT_S, Session, write_manifest, write_session
from bris.services.dynamics.export import BACKBONE_POINTS
from bris.services.sim.airway import AirwaySpec, builtin_spec, varied
from bris.services.sim.sensors import ShapeSensor
from bris.services.sim.world import N_TENDONS, CentrelineAutopilot, SimWorld

SCENARIOS = ("straight", "autopilot", "bends", "s_curve", "contact", "random")
#: Physics steps per 50 Hz transition (the world's 2 ms step).
STEPS_PER_TRANSITION = 10
#: Shortest session kept: a history, a 10-step horizon and some.
MIN_SESSION = 30


class CollectConfig(BaseModel):
    """Limits of the scripted operator; the defaults are what the dataset was collected with."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    transitions: int = Field(default=62_000, ge=10, description="total, as in the paper")
    session_transitions: int = Field(default=1000, ge=20, description="20 s at 50 Hz")
    seed: int = 0
    max_torque_nm: float = Field(default=0.25, gt=0.0, le=0.4)
    max_insertion_m_s: float = Field(default=0.04, gt=0.0, le=0.05, description="screw top 5")
    #: Insertion depth (m past home) a session does not drive beyond: the tip then sits
    #: around the carina at most.
    max_depth_m: float = Field(default=0.27, gt=0.0, le=0.33)
    varied_fraction: float = Field(default=0.3, ge=0.0, le=1.0)
    variation: float = Field(default=0.4, gt=0.0, le=1.0)
    #: Like a careful operator, stop pushing in (and back off) above this total wall force.
    push_force_limit_n: float = Field(default=10.0, gt=0.0)
    backoff_m_s: float = Field(default=0.005, ge=0.0)
    #: A tip step beyond this in one 20 ms transition (1 m/s) is a physics failure (the
    #: shaft punched through a wall), not FOB motion: the session ends before it.
    glitch_step_m: float = Field(default=0.02, gt=0.0)
    glitch_margin_transitions: int = Field(default=25, ge=0)


@dataclass
class _Phase:
    """A stretch of one tendon pattern and one insertion pattern."""

    duration_s: float
    tendons: Callable[[float, np.ndarray], np.ndarray]  # (t in phase, last torques) -> torques
    insertion: Callable[[float], float]  # t in phase -> m/s


class _PullOnlyPilot:
    """The centreline autopilot with its currents turned into pull-only torques.

    The autopilot pays the antagonist out with a negative current; the rig's tendon command is
    a non-negative torque, so its commands are captured (not applied) and clipped at zero."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self.currents_a = np.zeros(N_TENDONS)
        self._pilot = CentrelineAutopilot(cast(SimWorld, self))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._world, name)

    def set_goal_current(self, index: int, amps: float) -> None:
        self.currents_a[index] = amps

    def torques(self, dt_s: float) -> np.ndarray:
        self._pilot.update(dt_s)
        kt = self._world.servo.torque_constant_n_m_a
        out: np.ndarray = np.maximum(self.currents_a, 0.0) * kt
        return out


def _airway(rng: np.random.Generator, config: CollectConfig) -> tuple[str, AirwaySpec]:
    base = "standard" if rng.random() < 0.6 else "constrained"
    spec = builtin_spec(base)
    if rng.random() < config.varied_fraction:
        # a few seeds per variant, so worlds (MJCF builds, 1-2 s each) are reused
        seed = int(rng.integers(0, 4))
        spec = varied(spec.model_copy(update={"variation": config.variation, "seed": seed}))
        return f"{base}~{seed}", spec
    return base, spec


def _const(value: float) -> Callable[[float], float]:
    return lambda _t: value


class _Operator:
    """The scripted teleoperator of one session: phases drawn from the scenario."""

    def __init__(
        self, scenario: str, world: SimWorld, rng: np.random.Generator, config: CollectConfig
    ) -> None:
        self.scenario = scenario
        self.world = world
        self.rng = rng
        self.config = config
        self.pilot = _PullOnlyPilot(world)
        for i in range(N_TENDONS):
            world.set_torque_enabled(i, True)
        self.depth_cap_m = float(rng.uniform(0.08, config.max_depth_m))
        self._phases: list[_Phase] = []
        self._phase: _Phase | None = None
        self._phase_t = 0.0
        self._last = np.zeros(N_TENDONS)
        self._approached = scenario in ("straight", "random") or (
            scenario == "bends" and rng.random() < 0.35
        )  # these start at home (free space, or straight in); the rest steer in first

    # -- phase factories ------------------------------------------------------------------
    def _insert_profile(self, slow: bool = False) -> Callable[[float], float]:
        r = self.rng
        top = self.config.max_insertion_m_s * (0.4 if slow else 1.0)
        kind = r.choice(["still", "forward", "back", "sine"], p=[0.25, 0.4, 0.15, 0.2])
        if kind == "still":
            return _const(0.0)
        if kind == "forward":
            return _const(float(r.uniform(0.1, 1.0) * top))
        if kind == "back":
            return _const(-float(r.uniform(0.1, 0.7) * top))
        amp, freq = float(r.uniform(0.2, 1.0) * top), float(r.uniform(0.2, 1.0))
        return lambda t: amp * math.sin(2.0 * math.pi * freq * t)

    def _pilot_phase(self, perturb: bool) -> _Phase:
        r = self.rng
        speed = float(r.uniform(0.01, self.config.max_insertion_m_s))
        amp = float(r.uniform(0.0, 0.06)) if perturb else 0.0
        tau = float(r.uniform(0.2, 1.0))
        noise = np.zeros(N_TENDONS)

        def tendons(_t: float, _last: np.ndarray) -> np.ndarray:
            nonlocal noise
            a = math.exp(-DT_S / tau)
            noise = a * noise + amp * math.sqrt(1 - a * a) * r.standard_normal(N_TENDONS)
            return self.pilot.torques(DT_S) + np.maximum(noise, 0.0)

        if perturb:
            return _Phase(float(r.uniform(1.0, 4.0)), tendons, self._insert_profile())
        return _Phase(float(r.uniform(1.0, 3.0)), tendons, _const(speed))

    def _step_phase(self, strong: bool = False) -> _Phase:
        r = self.rng
        top = self.config.max_torque_nm
        low = 0.6 * top if strong else 0.04
        target = np.full(N_TENDONS, float(r.uniform(0.0, 0.03)))
        first = int(r.integers(N_TENDONS))
        target[first] = r.uniform(low, top)
        if r.random() < 0.35:  # a diagonal: an adjacent tendon as well
            target[(first + int(r.choice([1, 3]))) % N_TENDONS] = r.uniform(low, top)
        if r.random() < 0.2:
            target[:] = r.uniform(0.0, 0.04)  # release
        rate = float(r.uniform(0.3, 5.0))  # N·m/s: sharp steps to slow ramps

        def tendons(_t: float, last: np.ndarray) -> np.ndarray:
            out: np.ndarray = last + np.clip(target - last, -rate * DT_S, rate * DT_S)
            return out

        return _Phase(float(r.uniform(0.3, 2.0)), tendons, self._insert_profile(slow=not strong))

    def _sine_phase(self) -> _Phase:
        r = self.rng
        top = self.config.max_torque_nm
        amp = float(r.uniform(0.05, top))
        pre = float(r.uniform(0.0, 0.04))
        freq = float(r.uniform(0.15, 1.2))
        both = r.random() < 0.35
        pair = int(r.integers(2))
        phase0 = float(r.uniform(0, 2 * math.pi))

        def tendons(t: float, _last: np.ndarray) -> np.ndarray:
            out = np.full(N_TENDONS, pre)
            angle = 2.0 * math.pi * freq * t + phase0
            for k, wave in enumerate((math.sin(angle), math.cos(angle))):
                if k != pair and not both:
                    continue
                out[k] += amp * max(wave, 0.0)
                out[k + 2] += amp * max(-wave, 0.0)
            return out

        return _Phase(float(r.uniform(2.0, 6.0)), tendons, self._insert_profile(slow=True))

    def _random_phase(self) -> _Phase:
        r = self.rng
        top = self.config.max_torque_nm
        tau = float(r.uniform(0.1, 1.0))
        mean = r.uniform(0.0, 0.5 * top, size=N_TENDONS)
        spread = float(r.uniform(0.02, 0.5 * top))
        state = mean.copy()

        def tendons(_t: float, _last: np.ndarray) -> np.ndarray:
            nonlocal state
            a = math.exp(-DT_S / tau)
            state = (
                mean
                + a * (state - mean)
                + spread * math.sqrt(1 - a * a) * r.standard_normal(N_TENDONS)
            )
            out: np.ndarray = np.clip(state, 0.0, top)
            return out

        return _Phase(float(r.uniform(1.0, 4.0)), tendons, self._insert_profile())

    def _straight_phase(self) -> _Phase:
        r = self.rng
        level = r.uniform(0.0, 0.06, size=N_TENDONS)
        return _Phase(
            float(r.uniform(1.0, 4.0)),
            lambda _t, _last: level.copy(),
            _const(float(r.uniform(-0.3, 1.0) * self.config.max_insertion_m_s)),
        )

    def _next_phase(self) -> _Phase:
        r = self.rng
        if not self._approached:
            where = self.world.insertion_m
            goal = float(r.uniform(0.04, 1.0)) * self.depth_cap_m
            if where < goal:
                return self._pilot_phase(perturb=False)
            self._approached = True
        s = self.scenario
        if s == "straight":
            return self._straight_phase() if r.random() < 0.8 else self._step_phase()
        if s == "autopilot":
            return self._pilot_phase(perturb=True)
        if s == "bends":
            return self._step_phase()
        if s == "s_curve":
            return self._sine_phase() if r.random() < 0.8 else self._step_phase()
        if s == "contact":
            return self._step_phase(strong=True) if r.random() < 0.7 else self._pilot_phase(True)
        return self._random_phase()

    # -- one 50 Hz tick -------------------------------------------------------------------
    def command(self) -> np.ndarray:
        """``u`` for the next transition: applied to the world and returned."""
        if self._phase is None or self._phase_t >= self._phase.duration_s:
            self._phase = self._next_phase()
            self._phase_t = 0.0
        phase = self._phase
        torques = np.clip(phase.tendons(self._phase_t, self._last), 0.0, self.config.max_torque_nm)
        velocity = float(
            np.clip(
                phase.insertion(self._phase_t),
                -self.config.max_insertion_m_s,
                self.config.max_insertion_m_s,
            )
        )
        where = self.world.insertion_m
        if self.world.contacts().total_normal_n > self.config.push_force_limit_n:
            velocity = min(velocity, -self.config.backoff_m_s)
        if where >= self.depth_cap_m:
            velocity = min(velocity, 0.0)
        if where <= 0.0:
            velocity = max(velocity, 0.0)
        self._phase_t += DT_S
        self._last = torques
        for i in range(N_TENDONS):
            self.world.set_goal_torque(i, float(torques[i]))
        self.world.set_insertion_velocity(velocity)
        return np.concatenate([torques, [velocity]])


def run_session(
    world: SimWorld,
    scenario: str,
    transitions: int,
    rng: np.random.Generator,
    config: CollectConfig,
) -> dict[str, np.ndarray]:
    """Drive one session from rest; the arrays of :class:`Session` (without the ids). A
    physics failure (a tip step over ``glitch_step_m``) ends it early, a margin before."""
    world.reset()
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; one of {', '.join(SCENARIOS)}")
    operator = _Operator(scenario, world, rng, config)
    sensor = ShapeSensor(np.random.default_rng(rng.integers(2**63)))
    frames = transitions + 1
    backbone = np.empty((frames, BACKBONE_POINTS, 3))
    sensed = np.empty_like(backbone)
    tip = np.empty((frames, 3))
    u = np.empty((transitions, 5))
    count = np.empty(frames, dtype=np.int32)
    force = np.empty(frames)
    mouthpiece = np.empty(frames, dtype=np.int32)
    insertion = np.empty(frames)
    end = transitions
    for t in range(frames):
        backbone[t] = world.backbone_m(BACKBONE_POINTS)
        if t > 0 and np.linalg.norm(backbone[t, -1] - backbone[t - 1, -1]) > config.glitch_step_m:
            end = max(0, t - 1 - config.glitch_margin_transitions)
            break
        sensed[t] = sensor.sample(backbone[t], world.time_s)
        tip[t] = backbone[t, -1]
        contact = world.contacts()
        count[t], force[t] = contact.count, contact.total_normal_n
        mouthpiece[t] = world.contacts("mouthpiece").count
        insertion[t] = world.insertion_m
        if t == transitions:
            break
        u[t] = operator.command()
        world.step(STEPS_PER_TRANSITION)
    keep = slice(0, end + 1)
    tip = tip[keep]
    velocity = np.zeros_like(tip)
    velocity[1:] = np.diff(tip, axis=0) / DT_S
    return {
        "backbone_m": backbone[keep],
        "sensed_m": sensed[keep],
        "tip_p_m": tip,
        "tip_v_m_s": velocity,
        "u": u[:end],
        "contact_count": count[keep],
        "contact_force_n": force[keep],
        "mouthpiece_count": mouthpiece[keep],
        "insertion_m": insertion[keep],
    }


def _progress(text: str) -> None:
    print(f"bris dynamics collect: {text}", file=sys.stderr, flush=True)


def collect(
    out_dir: Path, config: CollectConfig, progress: Callable[[str], None] = _progress
) -> dict[str, Any]:
    """Write a dataset into ``out_dir``; a summary (sessions, transitions, times)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    entries: list[dict[str, Any]] = []
    start = time.perf_counter()
    done = 0
    index = 0
    dropped = 0
    while done < config.transitions:
        left = config.transitions - done
        length = min(left, config.session_transitions)
        if 0 < left - length < MIN_SESSION:  # no stub session at the end
            length = left
        # (after a cut session near the end, the total may pass the goal by < MIN_SESSION)
        length = max(length, MIN_SESSION)
        scenario = SCENARIOS[index % len(SCENARIOS)]
        session_rng = np.random.default_rng([config.seed, index])
        airway, spec = _airway(session_rng, config)
        world_seed = int(session_rng.integers(2**31))
        began = time.perf_counter()
        # the MJCF of a spec is cached by the sim; the rig's seeded spread is per session
        with SimWorld(spec, seed=world_seed) as world:
            arrays = run_session(world, scenario, length, session_rng, config)
        got = len(arrays["u"])
        if got < length:
            progress(f"session {index}: physics failure after {got} transitions, cut there")
        if got < MIN_SESSION:
            index += 1
            dropped += 1
            continue
        length = got
        session_id = f"{config.seed}-{index}"
        session = Session(session_id=session_id, scenario=scenario, airway=airway, **arrays)
        name = write_session(out_dir, index, session)
        wall = time.perf_counter() - began
        done += length
        entries.append(
            {
                "file": name,
                "id": session_id,
                "scenario": scenario,
                "airway": airway,
                "world_seed": world_seed,
                "transitions": length,
                "max_contact_count": int(arrays["contact_count"].max()),
                "max_insertion_m": round(float(arrays["insertion_m"].max()), 4),
            }
        )
        progress(
            f"session {index} {scenario:9s} {airway:13s} {length} transitions "
            f"in {wall:.1f} s ({length * DT_S / max(wall, 1e-9):.1f}x real time); "
            f"{done}/{config.transitions} total"
        )
        index += 1
    wall_s = time.perf_counter() - start
    write_manifest(
        out_dir,
        entries,
        {
            "seed": config.seed,
            "config": config.model_dump(),
            "transitions": done,
            "dropped_sessions": dropped,
        },
    )
    return {
        "out": str(out_dir),
        "sessions": len(entries),
        "transitions": done,
        "simulated_s": round(done * DT_S, 2),
        "wall_s": round(wall_s, 2),
        "realtime_factor": round(done * DT_S / max(wall_s, 1e-9), 2),
    }


def main(
    out_dir: Path, transitions: int, seed: int, session_transitions: int, as_json: bool
) -> int:
    import json

    try:
        config = CollectConfig(
            transitions=transitions, seed=seed, session_transitions=session_transitions
        )
    except ValueError as exc:
        print(f"bris dynamics collect: {exc}", file=sys.stderr)
        return 2
    summary = collect(out_dir, config)
    if as_json:
        print(json.dumps(summary))
    else:
        _progress(
            f"{summary['transitions']} transitions in {summary['sessions']} sessions, "
            f"{summary['simulated_s']} s simulated in {summary['wall_s']} s -> {out_dir}"
        )
    return 0
