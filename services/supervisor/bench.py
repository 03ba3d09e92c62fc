"""``bris bench loop``: the control loop on loopback, and the e-stop to every actuator.

Real processes on the launcher's Zenoh: ``supervisor``; ``tendon-driver`` on the real
``dynamixel-sdk`` against the emulated XM430 bus and ``linear-driver`` against the emulated
stepper board (both served on ptys by this process, which stamps, on the monotonic clock
all processes share, the moment a register or the board's e-stop latch changes);
``arm-driver`` (sim backend); and the MPC: the real ``mpc`` service if it is registered,
else the stand-in (:mod:`bris.services.supervisor.standin`) that answers each backbone with
a tendon request at once. The JSON says which (``chain``).

- ``loop_*_ms``: a backbone published here (its header ``mono_ns``) → the approved tendon
  command it caused landing in servo 1's Goal Current: mpc (or the request publisher) →
  ``cmd/tendon/request`` → supervisor gate → ``cmd/tendon/approved`` → the driver's Sync
  Write. With the stand-in each backbone carries a distinct value the chain passes through,
  so every landing is matched to its backbone; with the real MPC, to the first approval
  received after the backbone (``approved_rx_*`` then measure publish → approval received
  here). Backbones at 50 Hz, dithered.
- ``estop_*_ms``: an ``EStop(engaged=True)`` published → every actuator in its safe state:
  all four servos' Torque Enable 0, the stepper board's e-stop latched, and the arm's
  ``ArmState`` out of velocity mode (the arm driver's own publish stamp: an upper bound),
  the slowest of the three per trial; per actuator too. Each trial is reset and the
  actuators running again before the next.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.wire.dynamixel_bus import xm430_bus
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.stepper_board import StepperBoard
from bris.shared.bench.drivers import RegisterWatch
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.launch import Launcher

DEFAULT_SECONDS = 10.0
MIN_SECONDS = 1.0
BACKBONE_HZ = 50.0
WARMUP_S = 1.0
CYCLE = 40  # distinct Goal Current values (units 1..40 stay under the 0.15 N·m clamp)
ESTOP_TRIALS = 20
STARTUP_S = 30.0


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
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}; see {where}")
        time.sleep(0.002)


def _bus(launcher: Launcher, source: str) -> Bus:
    settings = ZenohSettings(connect=(launcher.endpoint,))
    return Bus(ZenohTransport(settings), rig=launcher.rig, source=source)


def run(seconds: float, chain_choice: str = "auto") -> dict[str, Any]:
    from bris.services.registry import SERVICES
    from bris.services.supervisor import standin
    from bris.services.tendon_driver.core import CURRENT_UNIT_A
    from bris.services.tendon_driver.service import TendonDriverConfig

    kt = TendonDriverConfig().torque_constant_nm_per_a
    real_mpc = chain_choice == "mpc" or (chain_choice == "auto" and "mpc" in SERVICES)
    chain = "mpc" if real_mpc else "standin-mpc"
    with (
        tempfile.TemporaryDirectory(prefix="bris-bench-loop-") as tmp,
        PtyDevice(RegisterWatch(xm430_bus()), link=Path(tmp) / "dxl", name="dxl-loop") as dxl,
        PtyDevice(StampedBoard(), link=Path(tmp) / "stp", name="stp-loop") as board,
        Launcher(log_dir=Path(tmp) / "logs") as launcher,
    ):
        logs = f"{tmp}/logs"
        shape, teleop, console = (_bus(launcher, s) for s in ("shape-sensing", "teleop", "console"))
        try:
            teleop.declare_alive("teleop")
            approved: list[tuple[int, m.TendonCommand]] = []
            arm_states: list[m.ArmState] = []
            lock = threading.Lock()

            def on_approved(msg: m.TendonCommand) -> None:
                with lock:
                    approved.append((time.monotonic_ns(), msg))

            def on_arm(msg: m.ArmState) -> None:
                with lock:
                    arm_states.append(msg)

            launcher.bus.subscribe(Topics.TENDON_APPROVED, on_approved)
            launcher.bus.subscribe(Topics.ARM_STATE, on_arm)
            states = launcher.bus.latest(Topics.SAFETY_STATE)
            expected = ["tendon-driver", "linear-driver", "arm-driver", "teleop", "mpc"]
            launcher.start("tendon-driver", [f"port={dxl.port}"])
            launcher.start("linear-driver", [f"port={board.port}"])
            launcher.start("arm-driver", [])
            launcher.start("supervisor", [f"policy.expected_services={json.dumps(expected)}"])
            if real_mpc:
                launcher.start("mpc", [])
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
            k = 0
            while (now := time.monotonic_ns()) < end_ns:
                units = 1 + k % CYCLE
                if not real_mpc:
                    points[-1, 0] = units * CURRENT_UNIT_A * kt
                msg = backbone.send(points_m=points)
                tip.send(position_m=points[-1], velocity_m_s=np.zeros(3))
                if now >= window_ns and msg.header.mono_ns is not None:
                    sent.append((msg.header.mono_ns, units))
                k += 1
                next_ns = start_ns + k * period_ns + int(rng.integers(0, period_ns // 2))
                time.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))
            loop_ns, rx_ns = _match(
                sent, dxl.device, approved=approved, lock=lock, real_mpc=real_mpc, kt=kt
            )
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
            estop_ns, per = _estops(
                console, dxl, board=board.device, arm_states=arm_states, lock=lock, logs=logs
            )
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
        finally:
            for bus in (shape, teleop, console):
                bus.close()
    return {
        "loop_p50_ms": _pct(loop_ns, 50),
        "loop_p99_ms": _pct(loop_ns, 99),
        "loop_max_ms": max(loop_ns) / 1e6 if loop_ns else math.nan,
        "approved_rx_p50_ms": _pct(rx_ns, 50),
        "approved_rx_p99_ms": _pct(rx_ns, 99),
        "estop_p50_ms": _pct(estop_ns, 50),
        "estop_p99_ms": _pct(estop_ns, 99),
        "estop_max_ms": max(estop_ns) / 1e6 if estop_ns else math.nan,
        "estop_tendon_p99_ms": _pct(per["tendon"], 99),
        "estop_linear_p99_ms": _pct(per["linear"], 99),
        "estop_arm_p99_ms": _pct(per["arm"], 99),
        "backbones_sent": len(sent),
        "loop_matched": len(loop_ns),
        "approved_matched": len(rx_ns),
        "estop_trials": len(estop_ns),
        "chain": chain,
        "chain_detail": (
            "backbone → mpc (its own 50 Hz period: the first landing after each backbone) → "
            "cmd/tendon/request → supervisor → cmd/tendon/approved → tendon-driver Sync "
            "Write (servo register)"
            if real_mpc
            else "backbone → stand-in mpc request publisher → cmd/tendon/request → supervisor "
            "→ cmd/tendon/approved → tendon-driver Sync Write (servo register)"
        ),
        "seconds": seconds,
        "goals_ms": {"loop_p99": 5.0, "estop_p99": 10.0},
    }


def _match(
    sent: list[tuple[int, int]],
    watch: RegisterWatch,
    *,
    approved: list[tuple[int, m.TendonCommand]],
    lock: threading.Lock,
    real_mpc: bool,
    kt: float,
) -> tuple[list[int], list[int]]:
    """Backbone → landing in servo 1 (and → approval received here)."""
    from bris.services.tendon_driver.core import CURRENT_UNIT_A

    time.sleep(0.3)  # the last commands land
    landings = [(e.t_ns, e.goal_current) for e in list(watch.events) if e.servo_id == 1]
    with lock:
        rx = list(approved)
    loop: list[int] = []
    rx_out: list[int] = []
    j = i = 0
    for published_ns, units in sent:
        while j < len(landings) and landings[j][0] < published_ns:
            j += 1
        while i < len(rx) and rx[i][0] < published_ns:
            i += 1
        if real_mpc:  # the first landing (approval) after the backbone, within 100 ms
            if j < len(landings) and landings[j][0] - published_ns < 100_000_000:
                loop.append(landings[j][0] - published_ns)
            if i < len(rx) and rx[i][0] - published_ns < 100_000_000:
                rx_out.append(rx[i][0] - published_ns)
            continue
        for t_ns, value in landings[j:]:
            if t_ns - published_ns > 500_000_000:
                break
            if value == units:
                loop.append(t_ns - published_ns)
                break
        want = units * CURRENT_UNIT_A * kt
        for t_ns, msg in rx[i:]:
            if t_ns - published_ns > 500_000_000:
                break
            if abs(float(msg.torque_nm[0]) - want) < 1e-9:
                rx_out.append(t_ns - published_ns)
                break
    return loop, rx_out


def _estops(
    console: Bus,
    dxl: PtyDevice[RegisterWatch],
    *,
    board: StampedBoard,
    arm_states: list[m.ArmState],
    lock: threading.Lock,
    logs: str,
) -> tuple[list[int], dict[str, list[int]]]:
    estop = console.publisher(Topics.ESTOP)
    watch = dxl.device
    rng = np.random.default_rng(1)
    total: list[int] = []
    per: dict[str, list[int]] = {"tendon": [], "linear": [], "arm": []}

    def torque_all(value: int, since_ns: int) -> int | None:
        times: dict[int, int] = {}
        for e in list(watch.events):
            if e.t_ns >= since_ns and e.torque_enable == value:
                times.setdefault(e.servo_id, e.t_ns)
        if len(times) == len(watch.bus.servos):
            return max(times.values())
        # Already there without a change since (say the driver had dropped the torque on a
        # bus error): now is an upper bound.
        with dxl.exclusive() as device:
            there = all(s.get("torque_enable") == value for s in device.bus.servos)
        return time.monotonic_ns() if there else None

    def board_latch(value: bool, since_ns: int) -> int | None:
        return next((t for t, v in list(board.latched_at) if t >= since_ns and v is value), None)

    def arm_mode(stopped: bool, since_ns: int) -> int | None:
        with lock:
            states = list(arm_states)
        for s in states:
            mono = s.header.mono_ns or 0
            if mono >= since_ns and (s.mode is not m.ArmMode.VELOCITY) is stopped:
                return mono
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
                if torque_all(1, r0) is not None and not board.estop_latched:
                    break
                time.sleep(0.005)
            else:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the actuators did not come back after a reset; see {logs}")
                continue
            break
    return total, per


def main(as_json: bool, seconds: float | None, chain: str = "auto") -> int:
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if seconds < MIN_SECONDS:
        print(f"bris bench loop: --seconds must be at least {MIN_SECONDS:.0f}", file=sys.stderr)
        return 2
    result = run(seconds, chain)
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
