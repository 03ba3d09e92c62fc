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

Ctrl-C (SIGINT; likewise SIGTERM and SIGHUP) stops the run early, at any point: every
process started so far is stopped in the same order (the children run in process groups of
their own, so the terminal's SIGINT reaches only the demo, which decides the order), the
MCAP is closed and verified, and the summary of what happened so far is printed, with
``"interrupted": true`` in the ``--json`` object; the exit code is 128 + the signal's number
(130 for SIGINT). A second signal while stopping is noted, not acted on: each process is
sent SIGTERM and killed if it has not exited 10 s later, so the stop is bounded.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.launch import Launcher

RECORDER = "recorder"
OPERATOR = "operator"
DONE = frozenset({m.Phase.COMPLETE, m.Phase.ABORTED})
#: The signals that stop a demo early (Ctrl-C, a plain ``kill``, the terminal closing).
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: How often a wait looks for an interrupt.
POLL_S = 0.1

#: (instance, service, --set assignments) of each process to start, by start stage.
Stage = list[tuple[str, str, list[str]]]


class DemoInterruptedError(Exception):
    """A stop signal arrived: the demo winds down and reports what it has."""


class Interrupt:
    """Turns stop signals into a flag the demo checks at safe points.

    The handler only records the first signal (and says so on stderr): raising from a
    handler could land between a child's start and its being tracked. Waits call
    :meth:`check` (raises :class:`DemoInterruptedError`) or :meth:`sleep`. A context
    manager that installs the handlers in the main thread and restores the previous ones.
    """

    def __init__(self, signals: Sequence[signal.Signals] = STOP_SIGNALS) -> None:
        self.signals = tuple(signals)
        self.received: signal.Signals | None = None
        self.stopping = False  # set once the demo is winding down: later signals only noted
        self._previous: dict[signal.Signals, Any] = {}

    def __enter__(self) -> Interrupt:
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        sig = signal.Signals(signum)
        if self.received is None:
            self.received = sig
            note = f"{sig.name}: stopping every service, then the summary"
        else:
            note = f"{sig.name}: already stopping (each process gets SIGTERM, SIGKILL after 10 s)"
        # OSError: the terminal is gone (SIGHUP). RuntimeError: the signal landed inside a
        # write to stderr (a reentrant call). Either way the note is not worth a crash.
        with contextlib.suppress(OSError, RuntimeError):
            print(f"bris demo: {note}", file=sys.stderr, flush=True)

    def check(self) -> None:
        if self.received is not None and not self.stopping:
            raise DemoInterruptedError(self.received.name)

    def sleep(self, seconds: float) -> None:
        """Sleep, waking every :data:`POLL_S` to :meth:`check`."""
        end = time.monotonic() + seconds
        while True:
            self.check()
            remaining = end - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(min(POLL_S, remaining))


def home_axes(
    launcher: Launcher, timeout_s: float = 60.0, poll: Callable[[], None] | None = None
) -> None:
    """Operator B's first step at the console: home both lead screws (the supervisor allows
    it only before the approach; the linear driver moves nothing until its axis is homed).
    ``poll`` is called every :data:`POLL_S` and may raise to give up."""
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
            until = time.monotonic() + 1.0
            while time.monotonic() < until:
                if poll is not None:
                    poll()
                time.sleep(POLL_S)
        raise TimeoutError(f"the lead screws were not homed within {timeout_s:.0f} s")
    finally:
        console.close()


def stages(run_dir: Path, airway: str, seed: int) -> list[Stage]:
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
    """What the demo follows on the bus while it runs (callbacks only store).

    Frozen when the demo starts stopping the stack: the faults that stopping raises (a
    driver's command deadline once the supervisor is gone, a lost service) are in the
    recording, not in the summary of the run.
    """

    started: float = field(default_factory=time.monotonic)
    phases: list[tuple[float, m.Phase]] = field(default_factory=list)
    truth: m.SimTruth | None = None
    assessment: m.AirwayAssessment | None = None
    faults: Counter[str] = field(default_factory=Counter)
    lock: threading.Lock = field(default_factory=threading.Lock)
    frozen: bool = False

    def freeze(self) -> None:
        with self.lock:
            self.frozen = True

    def restart(self) -> None:
        """The procedure starts now: the clock from here, the phase it starts in at 0 s."""
        with self.lock:
            self.started = time.monotonic()
            self.phases = [(0.0, p) for _, p in self.phases[-1:]]

    def on_phase(self, p: m.ProcedurePhase) -> None:
        with self.lock:
            if self.frozen:
                return
            if not self.phases or self.phases[-1][1] is not p.phase:
                self.phases.append((time.monotonic() - self.started, p.phase))

    def on_fault(self, f: m.Fault) -> None:
        if f.active:
            with self.lock:
                if not self.frozen:
                    self.faults[f"{f.component}:{f.code}"] += 1

    def on_truth(self, t: m.SimTruth) -> None:
        if not self.frozen:
            self.truth = t

    def on_assessment(self, a: m.AirwayAssessment) -> None:
        if not self.frozen:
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
    #: the signal that stopped the run early, if one did
    interrupted_by: signal.Signals | None = None

    @property
    def interrupted(self) -> bool:
        return self.interrupted_by is not None

    @property
    def exit_code(self) -> int:
        """0 ok, 1 not ok; 128 + N when signal N stopped it (130 for SIGINT, the shell's
        convention), whatever the run's soundness (reported beside it)."""
        if self.interrupted_by is not None:
            return 128 + int(self.interrupted_by)
        return 0 if self.ok else 1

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
            "interrupted": self.interrupted,
            "signal": None if self.interrupted_by is None else self.interrupted_by.name,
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
    duration_s: float,
    out_dir: Path,
    airway: str = "standard",
    seed: int = 0,
    *,
    plan: list[Stage] | None = None,
    home: bool = True,
) -> DemoResult:
    """One run; ``plan`` (default :func:`stages`) and ``home`` exist for tests that need a
    lighter stack: its last stage starts after the homing, when the procedure starts."""
    from bris.services.recorder.tools import verify_report

    # The handlers first: from the first line on, a Ctrl-C ends in the summary.
    with Interrupt() as interrupt:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        run_dir = (out_dir / f"demo-{stamp}").resolve()
        record_dir = run_dir / "mcap"
        (run_dir / "dev").mkdir(parents=True, exist_ok=True)
        print(f"bris demo: run directory {run_dir}", file=sys.stderr)
        exit_codes: dict[str, int] = {}
        watch = Watch()
        plan = stages(run_dir, airway, seed) if plan is None else plan
        with Launcher(log_dir=run_dir / "logs", new_process_group=True) as launcher:
            try:
                _run(
                    launcher,
                    plan,
                    record_dir=record_dir,
                    watch=watch,
                    interrupt=interrupt,
                    duration_s=duration_s,
                    home=home,
                )
            except DemoInterruptedError as why:
                print(f"bris demo: interrupted by {why}", file=sys.stderr)
            finally:
                # Whatever happened: publishers (last started first), then the recorder, so
                # it keeps their last messages and closes its file. Launcher.close() is the
                # backstop.
                interrupt.stopping = True
                watch.freeze()
                started = [name for stage in plan for name, _, _ in stage]
                for instance in reversed(started):
                    if instance in launcher.processes:
                        exit_codes[instance] = launcher.stop(instance)
                if RECORDER in launcher.processes:
                    exit_codes[RECORDER] = launcher.stop(RECORDER)
        files = sorted(record_dir.glob("*.mcap"))
        reports = [verify_report(path).to_json() for path in files]
    return DemoResult(
        run_dir,
        files,
        exit_codes,
        reports,
        list(watch.phases),
        watch.truth,
        dict(watch.faults),
        interrupt.received,
    )


def _run(
    launcher: Launcher,
    plan: list[Stage],
    *,
    record_dir: Path,
    watch: Watch,
    interrupt: Interrupt,
    duration_s: float,
    home: bool,
) -> None:
    """Start everything, run the procedure; a stop signal raises DemoInterruptedError."""
    interrupt.check()
    bus = launcher.bus
    bus.subscribe(Topics.PHASE, watch.on_phase)
    bus.subscribe(Topics.FAULT, watch.on_fault)
    bus.subscribe(Topics.SIM_TRUTH, watch.on_truth)
    bus.subscribe(Topics.ASSESSMENT, watch.on_assessment)
    launcher.start(RECORDER, [f"output_dir={json.dumps(str(record_dir))}"])
    launcher.wait_alive([RECORDER], poll=interrupt.check)
    *rig_stages, operator_stage = plan
    for stage in rig_stages:
        for instance, service, assignments in stage:
            interrupt.check()
            launcher.start(service, assignments, instance=instance)
        names = [instance for instance, _, _ in stage]
        launcher.wait_alive(names, timeout_s=90.0, poll=interrupt.check)
    if home:
        print("bris demo: all services alive; homing the lead screws", file=sys.stderr)
        home_axes(launcher, poll=interrupt.check)
    for instance, service, assignments in operator_stage:
        interrupt.check()
        launcher.start(service, assignments, instance=instance)
    names = [instance for instance, _, _ in operator_stage]
    launcher.wait_alive(names, timeout_s=90.0, poll=interrupt.check)
    print("bris demo: the operator is at the stick; the procedure starts", file=sys.stderr)
    watch.restart()
    while time.monotonic() - watch.started < duration_s and watch.phase not in DONE:
        interrupt.sleep(1.0)
        print(watch.line(), file=sys.stderr)
    time.sleep(0.5)  # the last phase and state reach the recorder


def main(
    duration_s: float,
    out_dir: Path,
    as_json: bool,
    airway: str = "standard",
    *,
    plan: list[Stage] | None = None,
    home: bool = True,
) -> int:
    """The ``bris demo`` command: 0 ok, 1 not ok, 2 bad arguments, 128 + N after signal N."""
    if duration_s <= 0:
        print("bris demo: --duration must be > 0 seconds", file=sys.stderr)
        return 2
    result = run_demo(duration_s, out_dir, airway, plan=plan, home=home)
    if as_json:
        print(json.dumps(result.to_json()))
        return result.exit_code
    summary = result.to_json()
    if result.interrupted_by is not None:
        print(f"interrupted by {result.interrupted_by.name}: the summary so far")
    print("phase timeline:")
    for row in summary["phases"]:
        print(f"  {row['t_s']:7.1f} s  {row['phase']}")
    final = summary["final_et_carina_mm"]
    print(
        "final tube-to-carina distance: "
        + ("unknown" if final is None else f"{final:.1f} mm (simulator truth)")
    )
    print("faults: " + (", ".join(f"{k} ×{n}" for k, n in result.faults.items()) or "none"))
    for name, exited in result.exit_codes.items():
        print(f"  {name:18s} exited {exited}")
    for path, report in zip(result.files, result.reports, strict=True):
        verdict = "OK" if report["ok"] else "PROBLEMS: " + "; ".join(report["problems"])
        print(f"  {path}\n    {report['messages']} messages — bris mcap verify: {verdict}")
    reached = summary["phases"][-1]["phase"] if summary["phases"] else "no phase"
    procedure = "completed" if result.completed else f"not completed (reached {reached})"
    verdict = "OK" if result.ok else "FAILED"
    if result.interrupted_by is not None:
        verdict = f"INTERRUPTED ({result.interrupted_by.name}; the run itself "
        verdict += "sound)" if result.ok else "not sound)"
    print(f"bris demo: {verdict}, procedure {procedure} — recording in {result.run_dir}")
    return result.exit_code
