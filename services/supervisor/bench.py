"""``bris bench loop``: the control loop on loopback, and the e-stop to every actuator.

Real processes on the launcher's Zenoh: ``supervisor``; ``tendon-driver`` on the real
``dynamixel-sdk`` against the emulated XM430 bus and ``linear-driver`` against the emulated
stepper board (both served on ptys by a child process of this one, the devices' own, which
stamps, on the monotonic clock all processes share, the moment a register or the board's
e-stop latch changes, and streams the stamps here: the emulators do not wait for this
process's interpreter, busy with its Zenoh sessions and bookkeeping); ``arm-driver``
(sim backend); and the MPC: the real ``mpc`` service if it is registered, else the
stand-in (:mod:`bris.services.supervisor.standin`) that answers each backbone with a
tendon request at once. The JSON says which (``chain``).

- ``loop_*_ms``: a backbone published here (its header ``mono_ns``) → the approved tendon
  command it caused landing in servo 1's Goal Current: mpc (or the request publisher) →
  ``cmd/tendon/request`` → supervisor gate → ``cmd/tendon/approved`` → the driver's Sync
  Write. Each backbone is followed hop by hop: the first tendon request published after it
  (with the stand-in, the one carrying the backbone's distinct value), the approval of that
  request (the one published just before the supervisor's decision on it), and the first
  Sync Write of Goal Current that carries the approval's value (every Sync Write is
  stamped, changed or not).
  ``hops_ms`` splits the loop at the publishers' header stamps (the monotonic clock every
  process shares): ``mpc`` backbone → request (delivery, the tip wait, the solve),
  ``supervisor`` request → approval, ``driver`` approval → the servo's register;
  ``approved_rx_*``: backbone → the approval received here. ``mpc_solve_*_ms`` are the
  MPC's own solve times (its diagnostics), ``tendon_requests_refused`` the supervisor's
  refusals in the window. Backbones at 50 Hz, dithered.
- ``estop_*_ms``: an ``EStop(engaged=True)`` published → every actuator in its safe state:
  all four servos' Torque Enable 0, the stepper board's e-stop latched, and the arm's
  ``ArmState`` out of velocity mode (the arm driver's own publish stamp: an upper bound),
  the slowest of the three per trial; per actuator too (``estop_trials_ms``: every trial).
  Each trial is reset and the actuators running again before the next.

The wire is a pty: on a loaded machine the kernel's pty data path itself stalls (a bare pty
pair, 5 ms writes, in its own process during a bench run at load 6.5: p50 0.05 ms, p99
157 ms, max 261 ms), and the tendon and linear e-stops of one trial then land late
together while the drivers' logs show them written within a millisecond; the arm (no pty)
is not affected. Run it on an unloaded machine for figures to hold against the goals.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import json
import math
import os
import re
import select
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import astuple, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.wire.dynamixel_bus import xm430_bus
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.stepper_board import StepperBoard
from bris.shared.bench.drivers import RegisterEvent, RegisterWatch
from bris.shared.bus import Bus
from bris.shared.config import ServiceConfig
from bris.shared.launch import Launcher

DEFAULT_SECONDS = 10.0
MIN_SECONDS = 1.0
BACKBONE_HZ = 50.0
WARMUP_S = 1.0
CYCLE = 40  # distinct Goal Current values (units 1..40 stay under the 0.15 N·m clamp)
ESTOP_TRIALS = 20
STARTUP_S = 30.0
POLL_S = 0.005
MATCH_WINDOW_NS = 100_000_000  # a hop's answer must come within this, or none is matched
#: A Sync Write (0x83) of Goal Current (address 102, 2 bytes) to the broadcast id.
GOAL_SYNC_WRITE = re.compile(rb"\xff\xff\xfd\x00\xfe..\x83\x66\x00\x02\x00", re.DOTALL)


class LandingWatch(RegisterWatch):
    """The register watch, also stamping every Sync Write of Goal Current as it lands (with
    servo 1's value after it), whether or not the value changed."""

    def __init__(self, bus: Any) -> None:
        super().__init__(bus)
        self.goal_writes: collections.deque[tuple[int, int]] = collections.deque(maxlen=200_000)
        self._servo1 = bus.servo(1)

    def feed(self, data: bytes, now_s: float) -> bytes:
        out = super().feed(data, now_s)
        if GOAL_SYNC_WRITE.search(data):
            self.goal_writes.append((time.monotonic_ns(), self._servo1.get("goal_current")))
        return out


class StampedBoard(StepperBoard):
    """The emulated stepper board, stamping each change of its e-stop latch."""

    def __init__(self) -> None:
        super().__init__()
        self.latched_at: list[tuple[int, bool]] = []
        self._was = False

    def feed(self, data: bytes, now_s: float) -> bytes:
        out = super().feed(data, now_s)
        if self.estop_latched != self._was:
            self._was = self.estop_latched
            self.latched_at.append((time.monotonic_ns(), self._was))
        return out


def _say(text: str) -> None:
    print(f"bris bench loop: {text}", file=sys.stderr, flush=True)


def _pct(samples_ns: list[int], q: float) -> float:
    if not samples_ns:
        return math.nan
    return float(np.percentile(np.asarray(samples_ns, dtype=np.float64), q)) / 1e6


def _wait(condition: Any, what: str, timeout_s: float, where: str) -> None:
    """Poll ``condition``; the times measured are the emulators' and publishers' stamps, not
    this poll's, so it need not be fast (it shares this process with the emulators)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}; see {where}")
        time.sleep(POLL_S)


DEVICE_PUSH_S = 0.005  # the devices' process sends what it stamped this often
DEVICE_NICE = -10


def serve_devices(folder: str) -> int:
    """The devices' process (``python -c``, see :class:`Devices`): the emulated bus and board
    on ptys under ``folder``; their ports as the first line on stdout, then every
    ``DEVICE_PUSH_S`` a JSON line of what they stamped since (with the servos' Torque
    Enable and the board's latch now), until stdin closes."""
    stop = threading.Event()
    # It stands in for hardware, which has processors of its own: ahead of the services in
    # the queue for the CPU, where allowed (a Sync Write to its landing, this process alone
    # at load 7.6: p99 16 ms at nice 0, 10.5 ms at -10; max 70 ms either way).
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, DEVICE_NICE)

    def until_stdin_closes() -> None:
        sys.stdin.read()
        stop.set()

    with (
        PtyDevice(LandingWatch(xm430_bus()), link=Path(folder) / "dxl", name="dxl-loop") as dxl,
        PtyDevice(StampedBoard(), link=Path(folder) / "stp", name="stp-loop") as board,
    ):
        out = sys.stdout
        out.write(json.dumps([dxl.port, board.port]) + "\n")
        out.flush()
        threading.Thread(target=until_stdin_closes, daemon=True).start()
        watch, stepper = dxl.device, board.device
        sent = [0, 0, 0]
        while not stop.wait(DEVICE_PUSH_S):
            with dxl.lock, board.lock:
                events = [astuple(e) for e in _tail(watch.events, sent[0])]
                writes = _tail(watch.goal_writes, sent[1])
                latches = stepper.latched_at[sent[2] :]
                torque = [int(v.get("torque_enable")) for v in watch.bus.servos]
                latched = stepper.estop_latched
            sent = [sent[0] + len(events), sent[1] + len(writes), sent[2] + len(latches)]
            line = [time.monotonic_ns(), events, writes, latches, torque, latched]
            try:
                out.write(json.dumps(line) + "\n")
                out.flush()
            except BrokenPipeError:
                break
    return 0


def _tail(items: collections.deque[Any], start: int) -> list[Any]:
    """The items from index ``start`` on (a deque indexed from its young end)."""
    return [items[k] for k in range(start, len(items))]


class Devices:
    """The devices' process, seen from here: its ports and what it stamped so far (a plain
    child process on pipes: it must not depend on how this one was started)."""

    def __init__(self, folder: str, stderr: Path) -> None:
        code = f"import sys; from {__name__} import serve_devices as s; sys.exit(s(sys.argv[1]))"
        self._process = subprocess.Popen(
            [sys.executable, "-c", code, folder],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=stderr.open("ab"),
            text=True,
        )
        assert self._process.stdout is not None
        self._out = self._process.stdout
        ready, _, _ = select.select([self._out], [], [], STARTUP_S)
        first = self._out.readline() if ready else ""
        if not first:
            self.close()
            raise RuntimeError(f"the emulated devices did not start; see {stderr}")
        self.dxl_port, self.board_port = json.loads(first)
        self.servos = len(xm430_bus().servos)
        self.lock = threading.Lock()
        self.events: list[RegisterEvent] = []
        self.goal_writes: list[tuple[int, int]] = []
        self.latched_at: list[tuple[int, bool]] = []
        #: (when, every servo's Torque Enable), and the board's latch, as last reported
        self.torque_now: tuple[int, list[int]] = (0, [])
        self.board_latched = False
        self._reader = threading.Thread(target=self._read, name="bench-devices", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self._out:
            stamp, events, writes, latches, torque, latched = json.loads(line)
            with self.lock:
                self.events += [RegisterEvent(*e) for e in events]
                self.goal_writes += [(t, v) for t, v in writes]
                self.latched_at += [(t, v) for t, v in latches]
                self.torque_now = (stamp, torque)
                self.board_latched = latched

    def close(self) -> None:
        process = self._process
        if process.stdin is not None:
            with contextlib.suppress(OSError):
                process.stdin.close()
        try:
            process.wait(5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        if hasattr(self, "_reader"):
            self._reader.join(1.0)
        self._out.close()

    def __enter__(self) -> Devices:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _log_file(launcher: Launcher, name: str) -> Path:
    assert launcher.log_dir is not None
    launcher.log_dir.mkdir(parents=True, exist_ok=True)
    return launcher.log_dir / f"{name}.log"


def run(
    seconds: float,
    chain_choice: str = "auto",
    log_dir: Path | None = None,
    realtime_priority: int = 0,
) -> dict[str, Any]:
    """The bench; ``log_dir``: keep the services' logs there (else a temporary folder);
    ``realtime_priority``: the MPC and the supervisor run SCHED_FIFO at it (``0``: not)."""
    from bris.services.registry import SERVICES
    from bris.services.supervisor import standin
    from bris.services.tendon_driver.core import CURRENT_UNIT_A
    from bris.services.tendon_driver.service import TendonDriverConfig

    kt = TendonDriverConfig().torque_constant_nm_per_a
    real_mpc = chain_choice == "mpc" or (chain_choice == "auto" and "mpc" in SERVICES)
    chain = "mpc" if real_mpc else "standin-mpc"
    with (
        tempfile.TemporaryDirectory(prefix="bris-bench-loop-") as tmp,
        Launcher(log_dir=log_dir or Path(tmp) / "logs") as launcher,
        Devices(tmp, stderr=_log_file(launcher, "devices")) as devices,
    ):
        logs = str(launcher.log_dir)
        shape, teleop, console = (
            launcher.role_bus(s) for s in ("shape-sensing", "teleop", "console")
        )
        try:
            teleop.declare_alive("teleop")
            approved: list[tuple[int, m.TendonCommand]] = []
            requests: list[m.TendonCommand] = []
            solve_s: list[float] = []
            refused: list[m.CommandDecision] = []
            arm_states: list[m.ArmState] = []
            lock = threading.Lock()
            request_key = Topics.TENDON_REQUEST.key(launcher.rig)

            def on_approved(msg: m.TendonCommand) -> None:
                with lock:
                    approved.append((time.monotonic_ns(), msg))

            def on_request(msg: m.TendonCommand) -> None:
                with lock:
                    requests.append(msg)

            def on_diagnostics(msg: m.MpcDiagnostics) -> None:
                with lock:
                    solve_s.append(msg.solve_time_s)

            decisions: dict[tuple[str, int], m.CommandDecision] = {}

            def on_decision(msg: m.CommandDecision) -> None:
                if msg.request_key != request_key:
                    return
                with lock:
                    decisions[(msg.request_source, msg.request_seq)] = msg
                    if msg.verdict is m.Verdict.REFUSED:
                        refused.append(msg)

            def on_arm(msg: m.ArmState) -> None:
                with lock:
                    arm_states.append(msg)

            launcher.bus.subscribe(Topics.TENDON_APPROVED, on_approved)
            launcher.bus.subscribe(Topics.ARM_STATE, on_arm)
            launcher.bus.subscribe(Topics.TENDON_REQUEST, on_request)
            launcher.bus.subscribe(Topics.MPC_DIAGNOSTICS, on_diagnostics)
            launcher.bus.subscribe(Topics.DECISION, on_decision)
            states = launcher.bus.latest(Topics.SAFETY_STATE)
            expected = ["tendon-driver", "linear-driver", "arm-driver", "teleop", "mpc"]
            launcher.start("tendon-driver", [f"port={devices.dxl_port}"])
            launcher.start("linear-driver", [f"port={devices.board_port}"])
            launcher.start("arm-driver", [])
            # the tendon driver never: the Dynamixel SDK busy-waits on its port
            realtime = [f"realtime_priority={realtime_priority}"]
            launcher.start(
                "supervisor", [f"policy.expected_services={json.dumps(expected)}", *realtime]
            )
            if real_mpc:
                launcher.start("mpc", realtime)
            else:
                launcher.processes["mpc"] = subprocess.Popen(
                    standin.command("mpc", launcher.child_zenoh),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=(Path(logs) / "mpc.log").open("ab"),
                )
            _say(f"starting the stack ({chain})")
            launcher.wait_alive([*expected, "supervisor"], STARTUP_S)
            _wait(
                lambda: (s := states.get()) is not None and s.level is m.SafetyLevel.ARMED,
                "the supervisor to arm",
                STARTUP_S,
                logs,
            )

            # The arm moves slowly under approved velocities (so an e-stop has work to do).
            arm_stop = threading.Event()
            arm_pub = teleop.publisher(Topics.ARM_VELOCITY_REQUEST)
            # A real MPC tracks the operator's tip reference (hold still here).
            reference = teleop.publisher(Topics.TIP_REFERENCE)

            def arm_loop() -> None:
                sign = 1.0
                while not arm_stop.wait(0.02):
                    sign = -sign if np.random.default_rng().random() < 0.02 else sign
                    arm_pub.send(
                        linear_velocity_m_s=np.array([0.0, 0.0, 0.002 * sign]),
                        angular_velocity_rad_s=np.zeros(3),
                    )
                    # a slow circle in the image: the MPC's command changes every period
                    phase_rad = time.monotonic() * 2.0
                    v = 0.002 * np.array([np.cos(phase_rad), np.sin(phase_rad), 0.0])
                    reference.send(mode="velocity", velocity_m_s=v, frame_id="fob_camera")

            arm_thread = threading.Thread(target=arm_loop, daemon=True)
            arm_thread.start()

            backbone = shape.publisher(Topics.BACKBONE)
            tip = shape.publisher(Topics.TIP_STATE)
            # A straight FOB along +y (0.1 m); the stand-in reads the tip's x as its torque.
            points = np.zeros((m.BACKBONE_POINTS, 3))
            points[:, 1] = np.linspace(0.0, 0.1, m.BACKBONE_POINTS)
            period_ns = round(1e9 / BACKBONE_HZ)
            sent: list[tuple[int, int]] = []
            rng = np.random.default_rng(0)
            start_ns = time.monotonic_ns()
            window_ns = start_ns + round(WARMUP_S * 1e9)
            end_ns = window_ns + round(seconds * 1e9)
            _say(f"{WARMUP_S:.0f} s warm-up, then {seconds:.0f} s of backbones at 50 Hz")
            window_counts: dict[str, int] = {}
            k = 0
            while (now := time.monotonic_ns()) < end_ns:
                units = 1 + k % CYCLE
                if not real_mpc:
                    points[-1, 0] = units * CURRENT_UNIT_A * kt
                msg = backbone.send(points_m=points)
                tip.send(position_m=points[-1], velocity_m_s=np.zeros(3))
                if now >= window_ns and msg.header.mono_ns is not None:
                    if not sent:
                        with lock:
                            window_counts = {"solves": len(solve_s), "refused": len(refused)}
                    sent.append((msg.header.mono_ns, units))
                k += 1
                next_ns = start_ns + k * period_ns + int(rng.integers(0, period_ns // 2))
                time.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))
            with lock:  # what came during the window (the MPC then falls back: stale)
                solves = solve_s[window_counts.get("solves", 0) :]
                refusals = refused[window_counts.get("refused", 0) :]
            time.sleep(0.3)  # the last commands land
            with lock, devices.lock:
                chain_in = Chain(
                    requests=sorted(requests, key=lambda r: r.header.mono_ns or 0),
                    approved=list(approved),
                    writes=list(devices.goal_writes),
                    decisions=dict(decisions),
                )
            matched = _match(sent, chain_in, real_mpc=real_mpc, kt=kt)
            loop_ns, rx_ns = matched.loop_ns, matched.rx_ns
            _say(f"{len(loop_ns)}/{len(sent)} backbones matched; e-stop trials")
            if not rx_ns:
                for name in ("mpc", "supervisor"):
                    text = (Path(logs) / f"{name}.log").read_text(errors="replace")
                    _say(f"no approvals; {name}.log ends:\n" + "\n".join(text.splitlines()[-6:]))

            # Backbones keep flowing (the tendons run) through the e-stop trials.
            bb_stop = threading.Event()

            def bb_loop() -> None:
                while not bb_stop.wait(0.02):
                    if not real_mpc:
                        points[-1, 0] = 10 * CURRENT_UNIT_A * kt
                    backbone.send(points_m=points)

            bb_thread = threading.Thread(target=bb_loop, daemon=True)
            bb_thread.start()
            estop_ns, per = _estops(console, devices, arm_states=arm_states, lock=lock, logs=logs)
            arm_stop.set()
            bb_stop.set()
            arm_thread.join(1.0)
            bb_thread.join(1.0)
        except RuntimeError:
            for log_file in sorted(Path(logs).glob("*.log")):
                tail = log_file.read_text(errors="replace").splitlines()[-8:]
                _say(f"--- {log_file.name}\n" + "\n".join(tail))
            exited = {
                n: p.returncode for n, p in launcher.processes.items() if p.poll() is not None
            }
            if exited:
                _say(f"processes that exited during the bench: {exited}")
            raise
    return {
        "loop_p50_ms": _pct(loop_ns, 50),
        "loop_p99_ms": _pct(loop_ns, 99),
        "loop_max_ms": max(loop_ns) / 1e6 if loop_ns else math.nan,
        "approved_rx_p50_ms": _pct(rx_ns, 50),
        "approved_rx_p99_ms": _pct(rx_ns, 99),
        "hops_ms": {
            name: {"p50": _pct(v, 50), "p99": _pct(v, 99), "n": len(v)}
            for name, v in matched.hops_ns.items()
        },
        "mpc_solve_p50_ms": _pct([round(t * 1e9) for t in solves], 50),
        "mpc_solve_p99_ms": _pct([round(t * 1e9) for t in solves], 99),
        "tendon_requests_refused": len(refusals),
        "tendon_refusal_reasons": dict(
            collections.Counter(r.reason.split(":")[0][:80] for r in refusals).most_common(3)
        ),
        "estop_p50_ms": _pct(estop_ns, 50),
        "estop_p99_ms": _pct(estop_ns, 99),
        "estop_max_ms": max(estop_ns) / 1e6 if estop_ns else math.nan,
        "estop_tendon_p99_ms": _pct(per["tendon"], 99),
        "estop_linear_p99_ms": _pct(per["linear"], 99),
        "estop_arm_p99_ms": _pct(per["arm"], 99),
        "estop_trials_ms": {k: [round(t / 1e6, 2) for t in v] for k, v in per.items()},
        "backbones_sent": len(sent),
        "loop_matched": len(loop_ns),
        "approved_matched": len(rx_ns),
        "estop_trials": len(estop_ns),
        "chain": chain,
        "realtime_priority": realtime_priority,
        "chain_detail": (
            "backbone → mpc (a period per backbone: the first request after it) → "
            "cmd/tendon/request → supervisor → cmd/tendon/approved → tendon-driver Sync "
            "Write (servo register)"
            if real_mpc
            else "backbone → stand-in mpc request publisher → cmd/tendon/request → supervisor "
            "→ cmd/tendon/approved → tendon-driver Sync Write (servo register)"
        ),
        "seconds": seconds,
        "goals_ms": {"loop_p99": 5.0, "estop_p99": 10.0},
    }


@dataclass
class Chain:
    """What the bench saw of the chain: requests (by publish stamp), approvals received here
    (receive time, message), every Goal Current Sync Write (stamp, servo 1's value) and the
    supervisor's decisions."""

    requests: list[m.TendonCommand]
    approved: list[tuple[int, m.TendonCommand]]
    writes: list[tuple[int, int]]
    #: the supervisor's decision on each request, by (source, seq)
    decisions: dict[tuple[str, int], m.CommandDecision]


@dataclass
class Matched:
    loop_ns: list[int]
    rx_ns: list[int]
    hops_ns: dict[str, list[int]]


def _first(stamps: list[int], after_ns: int) -> int:
    """Index of the first stamp at or after ``after_ns`` (stamps ascending)."""
    return bisect.bisect_left(stamps, after_ns)


def _match(sent: list[tuple[int, int]], chain: Chain, *, real_mpc: bool, kt: float) -> Matched:
    """Each backbone, hop by hop (see the module notes); a hop with no answer within
    ``MATCH_WINDOW_NS`` ends that backbone's chain."""
    from bris.services.tendon_driver.core import CURRENT_UNIT_A
    from bris.services.tendon_driver.service import TendonDriverConfig

    calibration = TendonDriverConfig().calibration()
    req_ns = [r.header.mono_ns or 0 for r in chain.requests]
    by_publish = sorted(chain.approved, key=lambda a: a[1].header.mono_ns or 0)
    app_ns = [a.header.mono_ns or 0 for _, a in by_publish]
    write_ns = [t for t, _ in chain.writes]
    rx_sorted = sorted(t for t, _ in chain.approved)
    out = Matched([], [], {"mpc": [], "supervisor": [], "driver": []})
    for published_ns, units in sent:
        want = None if real_mpc else units * CURRENT_UNIT_A * kt
        request = None
        for j in range(_first(req_ns, published_ns), len(req_ns)):
            if req_ns[j] - published_ns > MATCH_WINDOW_NS:
                break
            if want is None or abs(float(chain.requests[j].torque_nm[0]) - want) < 1e-9:
                request = chain.requests[j]
                break
        if request is None:
            continue
        r_ns = request.header.mono_ns or 0
        decision = chain.decisions.get((request.header.source, request.header.seq))
        if decision is None or decision.verdict is m.Verdict.REFUSED:
            continue
        # the approval goes out just before its decision, from the same thread
        j = bisect.bisect_right(app_ns, decision.header.mono_ns or 0) - 1
        if j < 0 or app_ns[j] < r_ns:
            continue
        approval = by_publish[j][1]
        a_ns = approval.header.mono_ns or 0
        goal = calibration.goal_units(approval.torque_nm.tolist())[0]
        landed = None
        for j in range(_first(write_ns, a_ns), len(write_ns)):
            if write_ns[j] - a_ns > MATCH_WINDOW_NS:
                break
            if chain.writes[j][1] == goal:
                landed = write_ns[j]
                break
        k = _first(rx_sorted, a_ns)
        if k < len(rx_sorted) and rx_sorted[k] - a_ns < MATCH_WINDOW_NS:
            out.rx_ns.append(rx_sorted[k] - published_ns)
        if landed is None:
            continue
        out.loop_ns.append(landed - published_ns)
        out.hops_ns["mpc"].append(r_ns - published_ns)
        out.hops_ns["supervisor"].append(a_ns - r_ns)
        out.hops_ns["driver"].append(landed - a_ns)
    return out


def _since(
    items: Sequence[Any], since_ns: int, stamp: Callable[[Any], int] = lambda e: e.t_ns
) -> list[Any]:
    """The items stamped at or after ``since_ns``, oldest first (items in stamp order)."""
    out: list[Any] = []
    for k in range(len(items) - 1, -1, -1):
        item = items[k]
        if stamp(item) < since_ns:
            break
        out.append(item)
    out.reverse()
    return out


def _estops(
    console: Bus,
    devices: Devices,
    *,
    arm_states: list[m.ArmState],
    lock: threading.Lock,
    logs: str,
) -> tuple[list[int], dict[str, list[int]]]:
    estop = console.publisher(Topics.ESTOP)
    rng = np.random.default_rng(1)
    total: list[int] = []
    per: dict[str, list[int]] = {"tendon": [], "linear": [], "arm": []}

    def torque_all(value: int, since_ns: int) -> int | None:
        times: dict[int, int] = {}
        with devices.lock:  # newest first, back to since_ns only (polled every few ms)
            recent = _since(devices.events, since_ns)
            stamp, torque = devices.torque_now
        for e in recent:
            if e.torque_enable == value:
                times.setdefault(e.servo_id, e.t_ns)
        if len(times) == devices.servos:
            return max(times.values())
        # Already there without a change since (say the driver had dropped the torque on a
        # bus error): when the devices last reported it is an upper bound.
        there = stamp >= since_ns and len(torque) == devices.servos
        return stamp if there and all(t == value for t in torque) else None

    def board_latch(value: bool, since_ns: int) -> int | None:
        found = None
        with devices.lock:
            latches = list(_since(devices.latched_at, since_ns, stamp=lambda e: e[0]))
        for t, v in reversed(latches):
            if t < since_ns:
                break
            if v is value:
                found = t
        return found

    def arm_mode(stopped: bool, since_ns: int) -> int | None:
        with lock:
            recent = list(_since(arm_states, since_ns, stamp=lambda s: s.header.mono_ns or 0))
        for s in recent:
            if (s.mode is not m.ArmMode.VELOCITY) is stopped:
                return s.header.mono_ns or 0
        return None

    for _ in range(ESTOP_TRIALS):
        start = time.monotonic_ns()
        _wait(lambda s=start: arm_mode(False, s) is not None, "the arm moving", 10.0, logs)
        time.sleep(0.05 + float(rng.uniform(0.0, 0.02)))  # any phase of the loops
        sent = estop.send(engaged=True, reason="bench", operator="bench")
        t0 = sent.header.mono_ns or 0
        found: dict[str, int] = {}

        def all_safe(t0: int = t0, found: dict[str, int] = found) -> bool:
            if "tendon" not in found and (t := torque_all(0, t0)) is not None:
                found["tendon"] = t
            if "linear" not in found and (t := board_latch(True, t0)) is not None:
                found["linear"] = t
            if "arm" not in found and (t := arm_mode(True, t0)) is not None:
                found["arm"] = t
            return len(found) == 3

        try:
            _wait(all_safe, "every actuator in its safe state", 5.0, logs)
        except RuntimeError as exc:
            raise RuntimeError(f"{exc} (safe so far: {sorted(found)})") from None
        for name, t in found.items():
            per[name].append(t - t0)
        total.append(max(found.values()) - t0)
        # A reset the linear driver gets while its link is down is dropped (the board
        # cannot confirm it): on a loaded machine, ask again until everything is back.
        deadline = time.monotonic() + 10.0
        while True:
            reset = estop.send(engaged=False, reason="bench", operator="bench")
            r0 = reset.header.mono_ns or 0
            until = time.monotonic() + 0.5
            while time.monotonic() < until:
                if torque_all(1, r0) is not None and not devices.board_latched:
                    break
                time.sleep(0.005)
            else:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the actuators did not come back after a reset; see {logs}")
                continue
            break
    return total, per


def main(
    as_json: bool,
    seconds: float | None,
    chain: str = "auto",
    log_dir: Path | None = None,
    realtime_priority: int = 0,
) -> int:
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if seconds < MIN_SECONDS:
        print(f"bris bench loop: --seconds must be at least {MIN_SECONDS:.0f}", file=sys.stderr)
        return 2
    try:  # the services' own field says what a priority may be
        ServiceConfig(realtime_priority=realtime_priority)
    except ValidationError as exc:
        print(f"bris bench loop: --realtime: {exc.errors()[0]['msg']}", file=sys.stderr)
        return 2
    result = run(seconds, chain, log_dir, realtime_priority)
    if as_json:
        clean = {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in result.items()
        }
        print(json.dumps(clean, allow_nan=False))
    else:
        print(
            f"control loop ({result['chain']}), {seconds:.0f} s:\n"
            f"  backbone → approved command in the servo  p50 {result['loop_p50_ms']:.2f} ms, "
            f"p99 {result['loop_p99_ms']:.2f} ms ({result['loop_matched']}/"
            f"{result['backbones_sent']} matched; goal p99 ≤ 5 ms)\n"
            f"  e-stop → every actuator safe  p50 {result['estop_p50_ms']:.2f} ms, "
            f"p99 {result['estop_p99_ms']:.2f} ms (tendon {result['estop_tendon_p99_ms']:.2f}, "
            f"linear {result['estop_linear_p99_ms']:.2f}, arm {result['estop_arm_p99_ms']:.2f}; "
            f"goal p99 ≤ 10 ms)"
        )
    return 0
