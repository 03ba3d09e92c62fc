"""The supervisor's shell in lockstep: memory bus, manual clock (as the trials run it)."""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.supervisor.service import DEFINITION, SupervisorConfig
from bris.shared.bus import Bus, MemoryNetwork, MemoryTransport
from bris.shared.clock import ManualClock
from bris.shared.service import ServiceHost


class NeverWait(threading.Event):
    def wait(self, timeout: float | None = None) -> bool:
        raise AssertionError("a lockstep node waited on real time")


def _memory_buses() -> tuple[ManualClock, Callable[[str], Bus]]:
    """A manual clock and a factory of buses on one in-memory network."""
    clock = ManualClock()
    network = MemoryNetwork(clock)

    def bus(source: str) -> Bus:
        return Bus(MemoryTransport(network), rig="rig1", source=source, clock=clock)

    return clock, bus


def _baseline_supervisor(
    bus: Callable[[str], Bus], clock: ManualClock
) -> ServiceHost[SupervisorConfig]:
    config = SupervisorConfig.model_validate(
        {"policy": {"expected_services": ["teleop"], "steering": "baseline"}}
    )
    return ServiceHost(DEFINITION, config, bus("supervisor"), clock)


def test_lockstep_ticks_gate_requests_without_waiting_on_real_time() -> None:
    clock, bus = _memory_buses()
    host = _baseline_supervisor(bus, clock)
    teleop, observer = bus("teleop"), bus("observer")
    approved = observer.queue(Topics.ARM_VELOCITY_APPROVED, maxlen=10)
    decisions = observer.queue(Topics.DECISION, maxlen=10)
    states = observer.queue(Topics.SAFETY_STATE, maxlen=10)
    request = teleop.publisher(Topics.ARM_VELOCITY_REQUEST)

    def send(speed: float) -> None:
        request.send(
            linear_velocity_m_s=np.array([speed, 0.0, 0.0]), angular_velocity_rad_s=np.zeros(3)
        )

    send(0.01)
    host.tick()
    assert decisions.pop() is not None and approved.pop() is None  # disarmed: refused
    first = states.pop()
    assert first is not None and first.level is m.SafetyLevel.DISARMED
    teleop.declare_alive("teleop")
    clock.advance(0.02)
    send(0.2)
    host.tick()
    out = approved.pop()
    assert out is not None and np.allclose(out.linear_velocity_m_s, [0.05, 0.0, 0.0])
    decision = decisions.pop()
    assert decision is not None and decision.verdict is m.Verdict.CLAMPED
    # No real-time waits: under a manual clock the wake event is never waited on.
    host.node._wake = NeverWait()  # type: ignore[attr-defined]
    send(0.01)
    clock.advance(0.02)
    host.tick()
    assert decisions.pop() is not None
    host.close()


def test_the_arm_state_on_the_bus_reaches_the_arm_guard() -> None:
    clock, bus = _memory_buses()
    host = _baseline_supervisor(bus, clock)
    console, arm, observer = bus("console"), bus("arm-driver"), bus("observer")
    bus("teleop").declare_alive("teleop")
    decisions = observer.queue(Topics.DECISION, maxlen=10)
    phase_request = console.publisher(Topics.PHASE_REQUEST)
    arm_state = arm.publisher(Topics.ARM_STATE)

    def ask(target: m.Phase) -> m.CommandDecision:
        phase_request.send(target=target, operator="a")
        clock.advance(0.02)
        host.tick()
        found = [d for d in decisions.drain() if d.request_key.endswith("phase/request")]
        assert len(found) == 1
        return found[0]

    host.tick()
    assert ask(m.Phase.APPROACH).verdict is m.Verdict.APPROVED
    refused = ask(m.Phase.FINE_ALIGNMENT)
    assert refused.verdict is m.Verdict.REFUSED and "no arm state" in refused.reason
    arm_state.send(
        position_m=np.array([0.5, 0.0, 0.25]),
        orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        linear_velocity_m_s=np.zeros(3),
        mode=m.ArmMode.IDLE,
        at_waypoint="approach",
    )
    assert ask(m.Phase.FINE_ALIGNMENT).verdict is m.Verdict.APPROVED
    host.close()
