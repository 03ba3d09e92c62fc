"""One simulated intubation, in lockstep, from approach to arm retraction.

The stack is the deployed one (:func:`trial_services`): the lockstep rig (simulator plus the
tendon and axis drivers' behaviour), the arm driver on its simulator backend, perception,
the MPC, the supervisor, teleop and the simulated operator at the stick — each node the
same code as its process, on an in-process bus and one manual clock
(:mod:`~bris.services.trials.lockstep`). Three conditions, as in the paper:

- ``guided``: the full system — shape-aware MPC steering, the operator sees the guidance;
- ``baseline``: no shape-aware dynamics — teleop's direct hat → tendon mapping (and the
  supervisor steering by it), guidance shown;
- ``unguided``: the full control stack, but the operator sees no cue, zone, distance or
  arrow (the ablation).

While it runs, the harness listens on the bus like the recorder would (phase, truth,
assessments, the stick) and scores the log (:mod:`~bris.services.trials.metrics`). With
``record_dir`` the recorder runs in the stack too and every message goes to MCAP.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.airway import load_spec, varied
from bris.services.trials.lockstep import LockstepStack, assignment
from bris.services.trials.metrics import TrialLog, TrialResult, score
from bris.services.trials.rig import DEFINITION as RIG_DEFINITION

log = logging.getLogger(__name__)

Condition = Literal["guided", "baseline", "unguided"]
CONDITIONS: tuple[Condition, ...] = ("guided", "baseline", "unguided")
#: The operator's instance name: the supervisor accepts phase requests from "operator".
OPERATOR = "operator"
RIG = "lockstep-rig"
DONE = frozenset({m.Phase.COMPLETE, m.Phase.ABORTED})


@dataclass(frozen=True)
class TrialSpec:
    airway: str
    seed: int
    condition: Condition = "guided"
    perception_backend: str | None = None  # None: the service's default
    max_sim_s: float = 240.0
    fob_camera_hz: float = 10.0
    target_m: float = 0.02
    #: Seeded anatomical variation (fraction of each range's half-width; 0: the spec as is).
    variation: float = 0.3
    record_dir: Path | None = None


def trial_airway(spec: TrialSpec, work_dir: Path) -> str:
    """The airway the rig loads: the spec with this trial's anatomical variation, as a file."""
    if spec.variation <= 0:
        return spec.airway
    base = load_spec(spec.airway)
    trial = varied(base.model_copy(update={"variation": spec.variation, "seed": spec.seed}))
    path = work_dir / f"airway-{base.name}-{spec.seed}.json"
    path.write_text(trial.model_dump_json(), encoding="utf-8")
    return str(path)


def trial_services(spec: TrialSpec, airway: str) -> list[tuple[str, str | None, list[str]]]:
    """(service, instance, --set assignments) of every node in a trial, in start order."""
    steering = "baseline" if spec.condition == "baseline" else "mpc"
    expected = [RIG, "arm-driver", "teleop", "perception"]
    if steering == "mpc":
        expected.append("mpc")
    services: list[tuple[str, str | None, list[str]]] = []
    if spec.record_dir is not None:
        services.append(("recorder", None, [assignment("output_dir", str(spec.record_dir))]))
    services += [
        (
            RIG,
            None,
            [
                assignment("airway", airway),
                f"seed={spec.seed}",
                f"fob_camera_hz={spec.fob_camera_hz}",
            ],
        ),
        ("arm-driver", None, []),
        (
            "perception",
            None,
            []
            if spec.perception_backend is None
            else [assignment("backend", spec.perception_backend)],
        ),
        (
            "supervisor",
            None,
            [
                assignment("policy.expected_services", expected),
                assignment("policy.steering", steering),
                f"policy.target_carina_distance_m={spec.target_m}",
            ],
        ),
        ("teleop", None, [assignment("mapping.steering", steering)]),
        (
            "sim-operator",
            OPERATOR,
            [
                f"seed={spec.seed}",
                f"guidance={'false' if spec.condition == 'unguided' else 'true'}",
                f"operator.target_distance_m={spec.target_m}",
            ],
        ),
    ]
    if steering == "mpc":
        services.insert(-3, ("mpc", None, []))
    return services


def _observe(stack: LockstepStack) -> TrialLog:
    trial = TrialLog()
    bus = stack.bus

    def on_phase(p: m.ProcedurePhase) -> None:
        if not trial.phases or trial.phases[-1][1] is not p.phase:
            trial.phases.append((stack.time_s, p.phase))

    bus.subscribe(Topics.PHASE, on_phase)
    bus.subscribe(Topics.SIM_TRUTH, lambda s: trial.truth.append((stack.time_s, s)))
    bus.subscribe(Topics.ASSESSMENT, lambda a: trial.assessments.append((stack.time_s, a)))
    bus.subscribe(
        Topics.JOYSTICK,
        lambda j: trial.stick.append((stack.time_s, float(j.hat[0]), float(j.hat[1]), j.axes[1])),
    )

    def on_fault(f: m.Fault) -> None:
        if f.active and f.severity in (m.Severity.ERROR, m.Severity.CRITICAL):
            trial.faults.append(f"{stack.time_s:.2f} {f.component}:{f.code}")

    bus.subscribe(Topics.FAULT, on_fault)
    return trial


def run_trial(spec: TrialSpec) -> TrialResult:
    stack = LockstepStack()
    work = tempfile.TemporaryDirectory(prefix="bris-trial-")
    try:
        trial = _observe(stack)
        airway = trial_airway(spec, Path(work.name))
        for service, instance, assignments in trial_services(spec, airway):
            definition = RIG_DEFINITION if service == RIG else None
            stack.add(service, assignments, instance=instance, definition=definition)
        start_s = stack.time_s
        stack.run(lambda: bool(trial.phases) and trial.phases[-1][1] in DONE, spec.max_sim_s)
        operator = stack.node(OPERATOR)
        trial.corrective_withdrawals = operator.corrective_withdrawals
        result = score(
            trial,
            airway=spec.airway,
            seed=spec.seed,
            condition=spec.condition,
            target_m=spec.target_m,
            sim_time_s=stack.time_s - start_s,
        )
        log.info(
            "trial %s seed %d %s: %s, ET %.1f mm above the carina, %.0f s",
            spec.airway,
            spec.seed,
            spec.condition,
            "success" if result.success else f"failed in {result.final_phase}",
            result.final_et_carina_mm or float("nan"),
            result.sim_time_s,
        )
        return result
    finally:
        stack.close()
        work.cleanup()
