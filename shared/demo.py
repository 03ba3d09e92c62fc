"""``bris demo``, the main job: one full simulated intubation, every service its own process.

What runs, on an embedded Zenoh (loopback), in this order: the recorder; the simulator
(the rig at the wire: the Dynamixel bus and the stepper board on pseudo-terminals, the
shape sensor, the FOB and mouthpiece cameras, the ground truth); the tendon, linear and arm
drivers; perception and the MPC; the supervisor and teleop; then, as Operator B would at
the console, both lead screws are homed; and a simulated Operator A takes the stick
(``sim-operator``) and confirms each phase. The procedure runs from the approach
to the arm's retraction; the demo stops when the supervisor reports it complete (or
aborted, or at ``--duration``), stops every process (publishers before the recorder, so it
keeps their last messages), verifies the MCAP and prints a summary: the phase timeline, the
final tube-to-carina distance (the simulator's truth), faults.

Order matters for "nothing lost": the recorder starts first and is waited for (liveliness)
before any publisher starts. Progress goes to stderr once a second.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.launch import Launcher

RECORDER = "recorder"
OPERATOR = "operator"
DONE = frozenset({m.Phase.COMPLETE, m.Phase.ABORTED})


def home_axes(launcher: Launcher, timeout_s: float = 60.0) -> None:
    """Operator B's first step at the console: home both lead screws (the supervisor allows
    it only before the approach; the linear driver moves nothing until its axis is homed)."""
    console = Bus(
        ZenohTransport(ZenohSettings(connect=(launcher.endpoint,))),
        rig=launcher.rig,
        source="console",
    )
    try:
        states = launcher.bus.latest(Topics.LINEAR_STATE)
        requests = console.publisher(Topics.LINEAR_REQUEST)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            state = states.get()
            if state is not None and state.fob_insertion.homed and state.et_advance.homed:
                return
            for axis in (m.AxisId.FOB_INSERTION, m.AxisId.ET_ADVANCE):
                if state is None or not getattr(state, axis.value).homed:
                    requests.send(axis=axis, mode=m.AxisMode.HOME)
            time.sleep(1.0)
        raise TimeoutError(f"the lead screws were not homed within {timeout_s:.0f} s")
    finally:
        console.close()


def stages(run_dir: Path, airway: str, seed: int) -> list[list[tuple[str, str, list[str]]]]:
    """(instance, service, --set assignments) of every publishing service, by start stage."""
    dxl, stepper = run_dir / "dev" / "dynamixel-bus", run_dir / "dev" / "stepper-board"
    return [
        [
            (
                "sim",
                "sim",
                [
                    f"dynamixel_link={json.dumps(str(dxl))}",
                    f"stepper_link={json.dumps(str(stepper))}",
                    f"airway={json.dumps(airway)}",
                    f"seed={seed}",
                ],
            )
        ],
        [
            ("tendon-driver", "tendon-driver", [f"port={json.dumps(str(dxl))}"]),
            ("linear-driver", "linear-driver", [f"port={json.dumps(str(stepper))}"]),
            ("arm-driver", "arm-driver", []),
        ],
        [("perception", "perception", []), ("mpc", "mpc", [])],
        [("supervisor", "supervisor", []), ("teleop", "teleop", [])],
        [(OPERATOR, "sim-operator", [f"seed={seed}"])],
    ]


def publishers_of(run_dir: Path, airway: str = "standard", seed: int = 0) -> list[str]:
    return [instance for stage in stages(run_dir, airway, seed) for instance, _, _ in stage]


@dataclass
class Watch:
    """What the demo follows on the bus while it runs (callbacks only store)."""

    started: float = field(default_factory=time.monotonic)
    phases: list[tuple[float, m.Phase]] = field(default_factory=list)
    truth: m.SimTruth | None = None
    assessment: m.AirwayAssessment | None = None
    faults: Counter[str] = field(default_factory=Counter)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def restart(self) -> None:
        """The procedure starts now: the clock from here, the phase it starts in at 0 s."""
        with self.lock:
            self.started = time.monotonic()
            self.phases = [(0.0, p) for _, p in self.phases[-1:]]

    def on_phase(self, p: m.ProcedurePhase) -> None:
        with self.lock:
            if not self.phases or self.phases[-1][1] is not p.phase:
                self.phases.append((time.monotonic() - self.started, p.phase))

    def on_fault(self, f: m.Fault) -> None:
        if f.active:
            with self.lock:
                self.faults[f"{f.component}:{f.code}"] += 1

    def on_truth(self, t: m.SimTruth) -> None:
        self.truth = t

    def on_assessment(self, a: m.AirwayAssessment) -> None:
        self.assessment = a

    @property
    def phase(self) -> m.Phase | None:
        with self.lock:
            return self.phases[-1][1] if self.phases else None

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        t, a = self.truth, self.assessment
        fob = f"FOB tip {1e3 * t.tip_carina_distance_m:6.1f} mm above the carina" if t else ""
        seen = (
            f"perception {a.zone.value}/{a.cue.value}"
            + (f" {1e3 * a.carina_distance_m:.0f} mm" if a.carina_distance_m is not None else "")
            if a
            else "no assessment"
        )
        phase = self.phase.value if self.phase else "—"
        return f"[{elapsed:5.1f} s] {phase:15s} {fob}; {seen}"


@dataclass
class DemoResult:
    run_dir: Path
    files: list[Path]
    exit_codes: dict[str, int]
    reports: list[dict[str, Any]]
    phases: list[tuple[float, m.Phase]]
    final_truth: m.SimTruth | None
    faults: dict[str, int]

    @property
    def completed(self) -> bool:
        return any(p is m.Phase.COMPLETE for _, p in self.phases)

    @property
    def ok(self) -> bool:
        """The run was sound: every process stopped cleanly and the recording verifies. How
        far the procedure got is reported beside it (``completed``, the phase timeline)."""
        return (
            bool(self.files)
            and all(code == 0 for code in self.exit_codes.values())
            and all(report["ok"] for report in self.reports)
        )

    def to_json(self) -> dict[str, Any]:
        t = self.final_truth
        return {
            "ok": self.ok,
            "completed": self.completed,
            "run_dir": str(self.run_dir),
            "phases": [{"t_s": round(s, 2), "phase": p.value} for s, p in self.phases],
            "final_et_carina_mm": None if t is None else 1e3 * t.et_tip_carina_distance_m,
            "faults": self.faults,
            "mcap_files": [str(p) for p in self.files],
            "messages": sum(int(r["messages"]) for r in self.reports),
            "verify": self.reports,
            "exit_codes": self.exit_codes,
        }


def run_demo(
    duration_s: float, out_dir: Path, airway: str = "standard", seed: int = 0
) -> DemoResult:
    from bris.services.recorder.tools import verify_report

    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = (out_dir / f"demo-{stamp}").resolve()
    record_dir = run_dir / "mcap"
    (run_dir / "dev").mkdir(parents=True, exist_ok=True)
    print(f"bris demo: run directory {run_dir}", file=sys.stderr)
    exit_codes: dict[str, int] = {}
    watch = Watch()
    plan = stages(run_dir, airway, seed)
    with Launcher(log_dir=run_dir / "logs") as launcher:
        bus = launcher.bus
        bus.subscribe(Topics.PHASE, watch.on_phase)
        bus.subscribe(Topics.FAULT, watch.on_fault)
        bus.subscribe(Topics.SIM_TRUTH, watch.on_truth)
        bus.subscribe(Topics.ASSESSMENT, watch.on_assessment)
        launcher.start(RECORDER, [f"output_dir={json.dumps(str(record_dir))}"])
        launcher.wait_alive([RECORDER])
        *rig_stages, operator_stage = plan
        for stage in rig_stages:
            for instance, service, assignments in stage:
                launcher.start(service, assignments, instance=instance)
            launcher.wait_alive([instance for instance, _, _ in stage], timeout_s=90.0)
        print("bris demo: all services alive; homing the lead screws", file=sys.stderr)
        home_axes(launcher)
        for instance, service, assignments in operator_stage:
            launcher.start(service, assignments, instance=instance)
        launcher.wait_alive([instance for instance, _, _ in operator_stage], timeout_s=90.0)
        print("bris demo: the operator is at the stick; the procedure starts", file=sys.stderr)
        watch.restart()
        while time.monotonic() - watch.started < duration_s and watch.phase not in DONE:
            time.sleep(1.0)
            print(watch.line(), file=sys.stderr)
        time.sleep(0.5)  # the last phase and state reach the recorder
        for stage in reversed(plan):
            for instance, _, _ in reversed(stage):
                exit_codes[instance] = launcher.stop(instance)
        exit_codes[RECORDER] = launcher.stop(RECORDER)
    files = sorted(record_dir.glob("*.mcap"))
    reports = [verify_report(path).to_json() for path in files]
    return DemoResult(
        run_dir, files, exit_codes, reports, list(watch.phases), watch.truth, dict(watch.faults)
    )


def main(duration_s: float, out_dir: Path, as_json: bool, airway: str = "standard") -> int:
    if duration_s <= 0:
        print("bris demo: --duration must be > 0 seconds", file=sys.stderr)
        return 2
    result = run_demo(duration_s, out_dir, airway)
    if as_json:
        print(json.dumps(result.to_json()))
        return 0 if result.ok else 1
    summary = result.to_json()
    print("phase timeline:")
    for row in summary["phases"]:
        print(f"  {row['t_s']:7.1f} s  {row['phase']}")
    final = summary["final_et_carina_mm"]
    print(
        "final tube-to-carina distance: "
        + ("unknown" if final is None else f"{final:.1f} mm (simulator truth)")
    )
    print("faults: " + (", ".join(f"{k} ×{n}" for k, n in result.faults.items()) or "none"))
    for name, code in result.exit_codes.items():
        print(f"  {name:18s} exited {code}")
    for path, report in zip(result.files, result.reports, strict=True):
        verdict = "OK" if report["ok"] else "PROBLEMS: " + "; ".join(report["problems"])
        print(f"  {path}\n    {report['messages']} messages — bris mcap verify: {verdict}")
    reached = summary["phases"][-1]["phase"] if summary["phases"] else "no phase"
    procedure = "completed" if result.completed else f"not completed (reached {reached})"
    verdict = "OK" if result.ok else "FAILED"
    print(f"bris demo: {verdict}, procedure {procedure} — recording in {result.run_dir}")
    return 0 if result.ok else 1
