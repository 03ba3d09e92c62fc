"""``bris demo``'s stop signals in-process: the flag, the checks, the summary's exit code.

(The whole shutdown with real processes is ``tests/service/test_demo_interrupt.py``.)
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.shared.demo import DemoInterruptedError, DemoResult, Interrupt, Watch


def result(*, ok: bool, interrupted_by: signal.Signals | None) -> DemoResult:
    report = {"ok": ok, "messages": 3}
    return DemoResult(
        run_dir=Path("/tmp/run"),
        files=[Path("/tmp/run/a.mcap")],
        exit_codes={"recorder": 0},
        reports=[report],
        phases=[(0.0, m.Phase.IDLE), (2.5, m.Phase.APPROACH)],
        final_truth=None,
        faults={"supervisor:stream_stale": 2},
        interrupted_by=interrupted_by,
    )


@pytest.mark.parametrize(
    ("ok", "by", "code"),
    [
        (True, None, 0),
        (False, None, 1),
        (True, signal.SIGINT, 130),
        (False, signal.SIGINT, 130),  # interrupted first; soundness is reported beside it
        (True, signal.SIGTERM, 143),
        (True, signal.SIGHUP, 129),
    ],
)
def test_exit_code_and_summary(ok: bool, by: signal.Signals | None, code: int) -> None:
    r = result(ok=ok, interrupted_by=by)
    assert r.exit_code == code
    summary = r.to_json()
    assert summary["interrupted"] is (by is not None)
    assert summary["signal"] == (by.name if by else None)
    assert summary["ok"] is ok
    assert summary["phases"] == [
        {"t_s": 0.0, "phase": "idle"},
        {"t_s": 2.5, "phase": "approach"},
    ]
    assert summary["final_et_carina_mm"] is None and summary["faults"]


def test_a_signal_is_recorded_then_raised_at_the_next_check() -> None:
    before = signal.getsignal(signal.SIGINT)
    with Interrupt() as interrupt:
        assert signal.getsignal(signal.SIGINT) != before
        interrupt.check()  # nothing yet
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)  # the handler runs in this (the main) thread at the next bytecode
        assert interrupt.received is signal.SIGINT
        with pytest.raises(DemoInterruptedError, match="SIGINT"):
            interrupt.check()
        interrupt.stopping = True
        os.kill(os.getpid(), signal.SIGTERM)  # while stopping: noted, not raised
        time.sleep(0.01)
        interrupt.check()
        assert interrupt.received is signal.SIGINT  # the first one counts
    assert signal.getsignal(signal.SIGINT) == before  # restored


SLEEP_S = 120.0


def test_sleep_wakes_on_a_signal() -> None:
    with Interrupt() as interrupt:
        timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM))
        timer.start()
        started = time.monotonic()
        with pytest.raises(DemoInterruptedError, match="SIGTERM"):
            interrupt.sleep(SLEEP_S)
        timer.join()
    # Not a speed goal: a sleep that only looked at the end would raise too, but not before.
    assert time.monotonic() - started < SLEEP_S


def test_the_watch_stops_counting_once_the_stack_is_being_stopped() -> None:
    """Faults raised by stopping the services are in the recording, not in the summary."""
    watch = Watch()
    h = Header(source="x", seq=0, stamp_ns=0, mono_ns=0)

    def fault(code: str) -> m.Fault:
        return m.Fault(
            header=h,
            code=code,
            component="arm-driver",
            severity=m.Severity.WARNING,
            message="",
            active=True,
        )

    def phase(p: m.Phase) -> m.ProcedurePhase:
        return m.ProcedurePhase(header=h, phase=p, entered_ns=0, allowed_next=())

    watch.on_fault(fault("command_refused"))
    watch.on_phase(phase(m.Phase.NAVIGATION))
    watch.freeze()
    watch.on_fault(fault("command_deadline"))  # the supervisor was stopped first
    watch.on_phase(phase(m.Phase.ABORTED))
    assert dict(watch.faults) == {"arm-driver:command_refused": 1}
    assert [p for _, p in watch.phases] == [m.Phase.NAVIGATION]
