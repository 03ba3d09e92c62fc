"""Fault injection on real processes: each fault, its documented safe reaction, its latency
(measured, printed, bounded generously: the machine is loaded), and every event in the MCAP.

The stack, started once for the module on the launcher's Zenoh:

- ``recorder`` (everything on ``bris/**`` to MCAP), ``supervisor``;
- ``tendon-driver`` on the real ``dynamixel-sdk`` against the emulated XM430 bus, and
  ``linear-driver`` against the emulated stepper board, both served on ptys by this process
  (so the test reads the devices' own registers and can pull the port away);
- stand-ins for ``mpc`` and ``perception`` (:mod:`bris.services.supervisor.standin`; the
  real services are not registered yet): separate processes that this test kills;
- from this process, on their own buses and source names: the shape sensor (backbone at
  50 Hz), the arm driver's state (50 Hz, the arm stopped at the approach waypoint, as
  approach → fine_alignment needs), ``teleop`` (liveliness and requests) and the
  ``console`` (phases, e-stop).

Tests run in file order on the one stack and leave it as they found it (armed, idle).
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Message
from bris.schemas.topics import Topic, Topics
from bris.services.recorder.tools import RecordingReader
from bris.services.sim.wire.dynamixel_bus import xm430_bus
from bris.services.sim.wire.pty_device import PtyDevice
from bris.services.sim.wire.stepper_board import BoardConfig, StepperBoard
from bris.services.supervisor import standin
from bris.services.supervisor.core import TendonLimits
from bris.services.tendon_driver.core import CURRENT_UNIT_A, DATASHEET_TORQUE_CONSTANT_NM_PER_A
from bris.shared import codec
from bris.shared.bench.drivers import RegisterWatch
from bris.shared.bus import Bus, Publisher
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until

pytestmark = [pytest.mark.service, pytest.mark.timeout(120)]

P = m.Phase
V = m.Verdict
RIG = "rig1"
EXPECTED = ["tendon-driver", "linear-driver", "teleop", "perception", "mpc"]
#: Deadlines for a loaded 2-core machine (the defaults are tighter).
DEADLINES = {
    "backbone_s": 0.25,
    "assessment_s": 0.3,
    "mpc_diagnostics_s": 0.25,
    "linear_state_s": 0.25,
    "tendon_state_s": 0.3,
    "arm_state_s": 0.25,
    "request_max_age_s": 0.5,
}
#: Every reaction must come within this (generous; the figures printed are the real ones).
BOUND_S = 1.5
TORQUE = 0.05  # the mpc stand-in's answer to our backbone (its tip x coordinate)
PERCEPTION_NAV = ["zone=I", "cue=advance", "carina_distance_m=0.06"]
PERCEPTION_TARGET = ["zone=II", "cue=maintain", "carina_distance_m=0.02"]
LATENCIES: dict[str, float] = {}
#: The arm driver's state as it reads stopped at the approach waypoint.
ARM_AT_APPROACH = {
    "position_m": np.array([0.50, 0.0, 0.25]),
    "orientation_xyzw": np.array([0.0, 0.0, 0.0, 1.0]),
    "linear_velocity_m_s": np.zeros(3),
    "mode": m.ArmMode.IDLE,
    "at_waypoint": m.APPROACH_WAYPOINT,
}


def record_latency(name: str, seconds: float) -> None:
    LATENCIES[name] = seconds
    print(f"\nfault latency {name}: {seconds * 1e3:.1f} ms")
    assert seconds < BOUND_S, f"{name} took {seconds:.3f} s"


class Pump:
    """Publishes a message at ``hz`` from a thread while running (like a service loop)."""

    def __init__(self, publisher: Publisher[Any], fields: Callable[[], dict[str, Any]], hz: float):
        self._publisher, self._fields, self._period = publisher, fields, 1.0 / hz
        self._running = threading.Event()
        self._stop = threading.Event()
        self.sent: list[Message] = []
        self.last_sent_mono = 0.0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            if self._running.is_set():
                self.sent.append(self._publisher.send(**self._fields()))
                self.last_sent_mono = time.monotonic()

    def play(self) -> None:
        self._running.set()

    def pause(self) -> float:
        self._running.clear()
        time.sleep(2 * self._period)  # a send in flight lands
        return self.last_sent_mono

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@dataclass
class Seen:
    lock: threading.Lock = field(default_factory=threading.Lock)
    items: dict[str, list[tuple[float, Any]]] = field(default_factory=dict)

    def on(self, bus: Bus, topic: Topic[Any]) -> None:
        self.items[topic.path] = []

        def keep(msg: Message) -> None:
            with self.lock:
                self.items[topic.path].append((time.monotonic(), msg))

        bus.subscribe(topic, keep)

    def first(self, topic: Topic[Any], match: Callable[[Any], bool], since: float) -> Any:
        """(receive time, message) of the first match received after ``since``."""
        with self.lock:
            return next(
                ((t, x) for t, x in self.items[topic.path] if t >= since and match(x)), None
            )

    #: Raises when a process of the stack has died (set by the fixture): fail fast, naming it.
    guard: Callable[[], None] = lambda: None

    def wait(
        self, topic: Topic[Any], match: Callable[[Any], bool], what: str, since: float = 0.0
    ) -> tuple[float, Any]:
        def met() -> bool:
            self.guard()
            return self.first(topic, match, since) is not None

        wait_until(met, what, 20.0)
        found = self.first(topic, match, since)
        assert found is not None
        return found  # type: ignore[no-any-return]


@dataclass
class Stack:
    launcher: Launcher
    out_dir: Path
    dxl: PtyDevice[RegisterWatch]
    board: PtyDevice[StepperBoard]
    seen: Seen
    buses: dict[str, Bus]
    backbone: Pump
    pumps: list[Pump] = field(default_factory=list)
    publishers: dict[tuple[str, str], Publisher[Any]] = field(default_factory=dict)

    # -- the bus ---------------------------------------------------------------------------
    def pump(self, role: str, topic: Topic[Any], fields: Callable[[], dict[str, Any]]) -> Pump:
        p = Pump(self.publisher(role, topic), fields, 50.0)
        self.pumps.append(p)
        return p

    def publisher(self, role: str, topic: Topic[Any]) -> Publisher[Any]:
        """One per role and topic, matched to a subscriber before its first use."""
        key = (role, topic.path)
        if key not in self.publishers:
            pub = self.buses[role].publisher(topic)
            wait_until(pub.has_subscribers, f"a subscriber to {role}'s {topic.path}", 20.0)
            self.publishers[key] = pub
        return self.publishers[key]

    def send(self, role: str, topic: Topic[Any], **fields: Any) -> Any:
        return self.publisher(role, topic).send(**fields)

    def decision(
        self,
        source: str,
        key_topic: Topic[Any],
        match: Callable[[Any], bool],
        what: str,
        since: float = 0.0,
    ) -> tuple[float, m.CommandDecision]:
        key = key_topic.key(RIG)
        return self.seen.wait(
            Topics.DECISION,
            lambda d: d.request_key == key and d.request_source == source and match(d),
            what,
            since,
        )

    def fault(
        self, code: str, active: bool, since: float, component: str | None = None
    ) -> tuple[float, m.Fault]:
        return self.seen.wait(
            Topics.FAULT,
            lambda f: (
                f.code == code
                and f.active is active
                and (component is None or f.component == component)
            ),
            f"fault {code} active={active}",
            since,
        )

    # -- the procedure ---------------------------------------------------------------------
    def phase(self, target: m.Phase) -> None:
        since = time.monotonic()
        self.send("console", Topics.PHASE_REQUEST, target=target, operator="operator-a")
        self.seen.wait(Topics.PHASE, lambda p: p.phase is target, f"phase {target.value}", since)

    def to_navigation(self) -> None:
        for target in (P.APPROACH, P.FINE_ALIGNMENT, P.NAVIGATION):
            self.phase(target)

    def back_to_idle(self) -> None:
        self.phase(P.ABORTED)
        self.phase(P.IDLE)

    def armed(self, since: float = 0.0) -> None:
        self.seen.wait(
            Topics.SAFETY_STATE, lambda s: s.level is m.SafetyLevel.ARMED, "armed", since
        )

    # -- processes -------------------------------------------------------------------------
    def start_standin(self, role: str, extra: list[str] = ()) -> None:  # type: ignore[assignment]
        log = (self.out_dir.parent / f"{role}.log").open("ab")
        command = standin.command(role, [*self.launcher.child_zenoh, *extra])
        self.launcher.processes[role] = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log
        )
        self.launcher.wait_alive([role], timeout_s=30.0)

    def kill(self, name: str) -> float:
        t = time.monotonic()
        self.launcher.kill(name)
        return t

    def registers(self, name: str) -> tuple[int, ...]:
        with self.dxl.exclusive() as watch:
            return tuple(s.get(name) for s in watch.bus.servos)

    # -- the recording ---------------------------------------------------------------------
    def recorded(self, topic: Topic[Any]) -> list[Any]:
        key = topic.key(RIG)
        out = []
        for path in sorted(self.out_dir.glob("*.mcap")):
            with path.open("rb") as stream:
                for entry in RecordingReader(stream).entries():
                    if entry.channel.topic == key:
                        out.append(codec.decode(topic.model, entry.message.data))
        return out

    def wait_recorded(self, topic: Topic[Any], match: Callable[[Any], bool], what: str) -> None:
        wait_until(lambda: any(match(x) for x in self.recorded(topic)), f"{what} in the MCAP", 10.0)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("faults")
    out_dir = tmp / "rec"
    axes = tuple(a.model_copy(update={"start_um": 2000.0}) for a in BoardConfig().axes)
    with (
        Launcher(log_dir=tmp / "logs") as launcher,
        PtyDevice(RegisterWatch(xm430_bus()), link=tmp / "dxl", name="dxl-faults") as dxl,
        PtyDevice(StepperBoard(BoardConfig(axes=axes)), link=tmp / "stp", name="stp") as board,
    ):
        seen = Seen()
        for topic in (
            Topics.DECISION,
            Topics.FAULT,
            Topics.SAFETY_STATE,
            Topics.PHASE,
            Topics.TENDON_STATE,
            Topics.LINEAR_STATE,
            Topics.TENDON_APPROVED,
        ):
            seen.on(launcher.bus, topic)
        roles = ("shape-sensing", "arm-driver", "teleop", "console")
        buses = {r: launcher.role_bus(r) for r in roles}
        buses["teleop"].declare_alive("teleop")
        launcher.start("recorder", [f"output_dir={json.dumps(str(out_dir))}"])
        launcher.start(
            "tendon-driver",
            [
                f"port={dxl.port}",
                "command_deadline_s=0.2",
                "watchdog_ms=500",
                "latency_timer_ms=40",
                "reconnect_max_s=0.4",
            ],
        )
        launcher.start("linear-driver", [f"port={board.port}", "command_deadline_s=0.3"])
        policy = [
            f"policy.expected_services={json.dumps(EXPECTED)}",
            *(f"policy.deadlines.{k}={v}" for k, v in DEADLINES.items()),
        ]
        launcher.start("supervisor", policy)
        launcher.wait_alive(["recorder", "tendon-driver", "linear-driver", "supervisor"], 30.0)
        points = np.zeros((m.BACKBONE_POINTS, 3))
        points[-1, 0] = TORQUE
        backbone = Pump(
            buses["shape-sensing"].publisher(Topics.BACKBONE), lambda: {"points_m": points}, 50.0
        )
        backbone.play()
        s = Stack(launcher, out_dir, dxl, board, seen, buses, backbone)
        s.pump("arm-driver", Topics.ARM_STATE, lambda: ARM_AT_APPROACH).play()

        def guard() -> None:
            for name in ("tendon-driver", "linear-driver", "supervisor", "recorder"):
                code = launcher.processes[name].poll()
                if code is not None:
                    log = tmp / "logs" / f"{name}.log"
                    tail = "\n".join(log.read_text(errors="replace").splitlines()[-6:])
                    raise AssertionError(f"{name} exited with {code}:\n{tail}")

        seen.guard = guard
        s.start_standin("mpc")
        s.start_standin("perception", PERCEPTION_NAV)
        s.armed()
        try:
            yield s
        finally:
            for p in [backbone, *s.pumps]:
                p.close()
            launcher.stop_all()
            if LATENCIES:
                print(
                    "\nfault latencies (ms):", {k: round(v * 1e3, 1) for k, v in LATENCIES.items()}
                )


# --- the faults ---------------------------------------------------------------------------


def test_out_of_range_value_and_forged_source_are_refused(stack: Stack) -> None:
    t0 = time.monotonic()
    bad = stack.send(
        "teleop",
        Topics.LINEAR_REQUEST,
        axis=m.AxisId.ET_ADVANCE,
        mode=m.AxisMode.VELOCITY,
        velocity_m_s=0.5,
    )
    t, d = stack.decision(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda d: d.request_seq == bad.header.seq,
        "the out-of-range decision",
    )
    assert d.verdict is V.REFUSED and "out of range" in d.reason
    record_latency("out_of_range_refused", t - t0)

    mallory = stack.launcher.role_bus("mallory")
    forger = mallory.publisher(Topics.TENDON_REQUEST)
    wait_until(forger.has_subscribers, "the supervisor to hear mallory", 20.0)
    # A new session's first sample can be lost while its route is still being set up
    # (seen once in CI): the forger tries again every 0.5 s; the first decision counts.
    key = Topics.TENDON_REQUEST.key(RIG)
    found = None
    for _ in range(40):
        t0 = time.monotonic()
        forger.send(torque_nm=np.full(4, 0.1))
        deadline = t0 + 0.5
        while found is None and time.monotonic() < deadline:
            found = stack.seen.first(
                Topics.DECISION,
                lambda d: d.request_key == key and d.request_source == "mallory",
                t0,
            )
            time.sleep(0.002)
        if found is not None:
            break
    assert found is not None, "no decision on mallory's forged request in 20 s"
    t, d = found
    assert d.verdict is V.REFUSED and "not allowed" in d.reason
    record_latency("forged_source_refused", t - t0)
    stack.fault("forged_source", True, t0)
    # Nothing of theirs got through: every approval came from the MPC's 0.05 N·m.
    for _, approved in stack.seen.items[Topics.TENDON_APPROVED.path]:
        assert approved.header.source == "supervisor"
        assert np.all(approved.torque_nm <= TORQUE + 1e-9)
    stack.wait_recorded(Topics.DECISION, lambda d: d.request_source == "mallory", "forged")
    stack.wait_recorded(Topics.FAULT, lambda f: f.code == "forged_source", "forged fault")


def test_estop_during_railroading(stack: Stack) -> None:
    def homed() -> bool:
        found = stack.seen.first(
            Topics.LINEAR_STATE,
            lambda s: s.et_advance.homed and s.fob_insertion.homed and not s.fob_insertion.moving,
            time.monotonic() - 0.2,
        )
        return found is not None

    for _ in range(5):  # homing (idle only); asked again if a loaded machine lost it
        stack.armed()
        for axis in (m.AxisId.FOB_INSERTION, m.AxisId.ET_ADVANCE):
            stack.send("console", Topics.LINEAR_REQUEST, axis=axis, mode=m.AxisMode.HOME)
        try:
            wait_until(homed, "both axes homed", 5.0)
            break
        except AssertionError:
            continue
    key = Topics.LINEAR_REQUEST.key(RIG)
    said = [d.reason for _, d in stack.seen.items[Topics.DECISION.path] if d.request_key == key]
    assert homed(), f"the axes never homed; the supervisor said {said[-4:]}"

    stack.launcher.stop("perception")
    stack.start_standin("perception", PERCEPTION_TARGET)
    stack.to_navigation()  # → target_reached on its own: Zone II, 20 mm
    stack.seen.wait(Topics.PHASE, lambda p: p.phase is P.TARGET_REACHED, "target reached")
    stack.phase(P.FOB_HOLD)
    stack.phase(P.RAILROADING)
    et = stack.pump(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda: {"axis": m.AxisId.ET_ADVANCE, "mode": m.AxisMode.VELOCITY, "velocity_m_s": 0.004},
    )
    et.play()
    stack.decision(
        "teleop", Topics.LINEAR_REQUEST, lambda d: d.verdict is V.APPROVED, "an approved ET advance"
    )
    stack.seen.wait(Topics.LINEAR_STATE, lambda s: s.et_advance.moving, "the ET tube moving")

    estop = stack.send("console", Topics.ESTOP, engaged=True, reason="test", operator="operator-b")
    assert estop.header.mono_ns is not None
    t0 = estop.header.mono_ns / 1e9
    wait_until(lambda: stack.board.device.estop_latched, "the stepper board e-stopped", 5.0)
    t_board = time.monotonic()
    wait_until(lambda: stack.registers("torque_enable") == (0,) * 4, "tendon torque off", 5.0)
    t_tendon = max(e.t_ns for e in stack.dxl.device.events if e.torque_enable == 0) / 1e9
    t_state, _ = stack.seen.wait(Topics.SAFETY_STATE, lambda s: s.estop_latched, "ESTOP", t0)
    t_refused, _ = stack.decision(
        "teleop", Topics.LINEAR_REQUEST, lambda d: d.reason == "e-stop latched", "refused", t0
    )
    record_latency("estop_to_board_estopped_upper_bound", t_board - t0)
    record_latency("estop_to_tendon_torque_off", t_tendon - t0)
    record_latency("estop_to_supervisor_state", t_state - t0)
    record_latency("estop_to_first_refusal", t_refused - t0)
    et.pause()
    assert stack.registers("goal_current") == (0,) * 4
    stack.wait_recorded(Topics.ESTOP, lambda e: e.engaged, "the e-stop")
    stack.wait_recorded(Topics.FAULT, lambda f: f.code == "estop_latched", "estop fault")

    since = time.monotonic()
    stack.send("console", Topics.ESTOP, engaged=False, reason="clear", operator="operator-b")
    stack.armed(since)
    stack.back_to_idle()
    stack.launcher.stop("perception")
    stack.start_standin("perception", PERCEPTION_NAV)


def test_backbone_stall(stack: Stack) -> None:
    stack.to_navigation()
    fob = stack.pump(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda: {
            "axis": m.AxisId.FOB_INSERTION,
            "mode": m.AxisMode.VELOCITY,
            "velocity_m_s": -0.001,
        },
    )
    fob.play()
    stack.decision(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda d: d.verdict is V.APPROVED,
        "FOB withdrawal approved while the backbone flows",
    )
    t0 = stack.backbone.pause()  # the last backbone left at t0
    t_fault, _ = stack.fault("stream_stale", True, t0, component="backbone")
    t_refused, d = stack.decision(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda d: "backbone stale" in d.reason,
        "insertion held",
        t0,
    )
    assert d.verdict is V.REFUSED
    record_latency("backbone_stall_to_fault", t_fault - t0)
    record_latency("backbone_stall_to_insertion_held", t_refused - t0)
    # The MPC stand-in answers backbones only: no requests, no approvals → the driver's
    # own deadline leaves the tendons slack.
    wait_until(lambda: stack.registers("goal_current") == (0,) * 4, "tendons slack", 5.0)
    fob.pause()
    t1 = time.monotonic()
    stack.backbone.play()
    stack.fault("stream_stale", False, t1, component="backbone")
    stack.wait_recorded(
        Topics.FAULT,
        lambda f: f.code == "stream_stale" and f.component == "backbone",
        "stall fault",
    )
    stack.back_to_idle()


def test_dynamixel_port_vanishes(stack: Stack) -> None:
    stack.to_navigation()
    since = time.monotonic()
    stack.seen.wait(Topics.TENDON_APPROVED, lambda a: True, "tendon approvals", since)
    t0 = time.monotonic()
    stack.dxl.disconnect()
    t_state, _ = stack.seen.wait(Topics.TENDON_STATE, lambda s: not s.connected, "disconnected", t0)
    t_refused, _ = stack.decision(
        "mpc", Topics.TENDON_REQUEST, lambda d: "disconnected" in d.reason, "steering lost", t0
    )
    t_fault, _ = stack.fault("steering_lost", True, t0)
    record_latency("port_vanished_to_driver_state", t_state - t0)
    record_latency("port_vanished_to_tendon_refusal", t_refused - t0)
    record_latency("port_vanished_to_supervisor_fault", t_fault - t0)
    stack.fault("port_lost", True, t0)  # the driver's own
    t1 = time.monotonic()
    stack.dxl.reconnect()
    stack.fault("steering_lost", False, t1)
    stack.seen.wait(Topics.TENDON_APPROVED, lambda a: True, "approvals again", t1)
    stack.wait_recorded(Topics.FAULT, lambda f: f.code == "steering_lost", "steering fault")
    stack.wait_recorded(Topics.FAULT, lambda f: f.code == "port_lost", "port fault")
    stack.back_to_idle()


def test_kill_perception_mid_navigation(stack: Stack) -> None:
    stack.to_navigation()
    fob = stack.pump(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda: {
            "axis": m.AxisId.FOB_INSERTION,
            "mode": m.AxisMode.VELOCITY,
            "velocity_m_s": 0.002,
        },
    )
    fob.play()
    stack.decision(
        "teleop",
        Topics.LINEAR_REQUEST,
        lambda d: d.verdict is V.APPROVED,
        "FOB advance approved under guidance",
    )
    t0 = stack.kill("perception")
    t_refused, _ = stack.decision(
        "teleop", Topics.LINEAR_REQUEST, lambda d: "no fresh" in d.reason, "advance refused", t0
    )
    t_fault, _ = stack.fault("service_lost", True, t0, component="perception")
    record_latency("perception_killed_to_no_advancement", t_refused - t0)
    record_latency("perception_killed_to_fault", t_fault - t0)
    fob.pause()
    stack.start_standin("perception", PERCEPTION_NAV)
    stack.wait_recorded(
        Topics.FAULT,
        lambda f: f.code == "service_lost" and f.component == "perception",
        "perception fault",
    )
    stack.back_to_idle()


def test_kill_the_mpc(stack: Stack) -> None:
    stack.to_navigation()
    baseline = stack.pump(
        "teleop", Topics.TENDON_REQUEST, lambda: {"torque_nm": np.array([0.12, 0.0, 0.0, 0.0])}
    )
    baseline.play()
    stack.decision(
        "teleop",
        Topics.TENDON_REQUEST,
        lambda d: "steering by mpc" in d.reason,
        "baseline refused while the MPC steers",
    )
    t0 = stack.kill("mpc")
    t_fallback, d = stack.decision(
        "teleop", Topics.TENDON_REQUEST, lambda d: d.verdict is V.CLAMPED, "fallback approval", t0
    )
    assert "fallback" in d.reason
    t_fault, _ = stack.fault("mpc_unavailable", True, t0)
    # The fallback cap (0.08 N·m, not the 0.12 asked) is what reaches the servo.
    cap = round(0.08 / DATASHEET_TORQUE_CONSTANT_NM_PER_A / CURRENT_UNIT_A)
    wait_until(lambda: stack.registers("goal_current") == (cap, 0, 0, 0), "baseline pull", 5.0)
    record_latency("mpc_killed_to_fallback_approval", t_fallback - t0)
    record_latency("mpc_killed_to_fault", t_fault - t0)
    for _, a in stack.seen.items[Topics.TENDON_APPROVED.path]:
        assert float(a.torque_nm.max()) <= TendonLimits().max_torque_nm + 1e-9
    baseline.pause()
    stack.start_standin("mpc")
    stack.wait_recorded(Topics.FAULT, lambda f: f.code == "mpc_unavailable", "mpc fault")
    stack.back_to_idle()
