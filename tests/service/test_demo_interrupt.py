"""``bris demo`` stopped by Ctrl-C: every process stopped in order, the MCAP closed and
verified, the summary so far printed (``"interrupted": true``), exit code 130.

The demo runs as a real process, with a light stack in place of the full one (recorder, the
arm driver, the supervisor: the same launcher, shutdown and summary code), in a session of
its own; the SIGINT goes to its whole process group, as a terminal's Ctrl-C does. Also: a
signal during start-up, and the same stack run to its duration (the uninterrupted path).
Every wait is on a line or an exit, with a deadline.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from bris.services.recorder.tools import verify_report

pytestmark = pytest.mark.service

LIGHT_DEMO = """
import sys
from pathlib import Path
from bris.shared import demo
plan = [[("arm-driver", "arm-driver", [])], [("supervisor", "supervisor", [])]]
sys.exit(demo.main(float(sys.argv[2]), Path(sys.argv[1]), True, plan=plan, home=False))
"""
STARTED = "the procedure starts"
SERVICES = {"recorder", "arm-driver", "supervisor"}
START_S = 90.0  # loaded CI: three Python processes to import and connect
STOP_S = 60.0


@dataclass
class Demo:
    process: subprocess.Popen[bytes]
    lines: list[str] = field(default_factory=list)
    changed: threading.Condition = field(default_factory=threading.Condition)

    def read(self) -> None:
        assert self.process.stderr is not None
        for raw in self.process.stderr:
            with self.changed:
                self.lines.append(raw.decode(errors="replace"))
                self.changed.notify_all()

    def wait_line(self, text: str, timeout_s: float) -> None:
        with self.changed:
            found = self.changed.wait_for(
                lambda: any(text in line for line in self.lines) or self.process.poll() is not None,
                timeout_s,
            )
        assert found and self.process.poll() is None, f"no {text!r}: {self.stderr[-3000:]}"

    @property
    def stderr(self) -> str:
        with self.changed:
            return "".join(self.lines)


def processes(*, parent: int | None = None, session: int | None = None) -> list[int]:
    """Pids from /proc by parent or session (/proc/PID/stat after the name: state, ppid,
    pgrp, session). The children keep the demo's session in their own process groups, so
    one left behind after the demo exited (reparented) still shows by session."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] == "Z":
            continue  # exited, not yet reaped
        ppid, sid = int(fields[1]), int(fields[3])
        if (parent is None or ppid == parent) and (session is None or sid == session):
            out.append(int(entry.name))
    return out


@contextmanager
def light_demo(out: Path, duration_s: float = 300.0) -> Iterator[Demo]:
    process = subprocess.Popen(
        [sys.executable, "-c", LIGHT_DEMO, str(out), str(duration_s)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group, as a shell's foreground job
    )
    demo = Demo(process)
    reader = threading.Thread(target=demo.read, daemon=True)
    reader.start()
    try:
        yield demo
    finally:
        if process.poll() is None:  # a failed test: leave nothing behind
            process.kill()
        process.wait()
        for pid in processes(session=process.pid):
            os.kill(pid, signal.SIGKILL)
        reader.join(5.0)


def stopped(demo: Demo) -> tuple[int, dict[str, Any]]:
    """Exit code and the one JSON object on stdout."""
    assert demo.process.stdout is not None
    stdout = demo.process.stdout.read()  # to EOF: the demo has printed and exited
    code = demo.process.wait(STOP_S)
    return code, json.loads(stdout)  # exactly one JSON object, nothing else


def test_ctrl_c_stops_the_stack_cleanly_and_prints_the_summary(tmp_path: Path) -> None:
    with light_demo(tmp_path) as demo:
        demo.wait_line(STARTED, START_S)
        demo.wait_line("idle", 30.0)  # a progress line: the supervisor's phase has arrived
        children = processes(parent=demo.process.pid)
        assert len(children) == len(SERVICES), children
        own_group = os.getpgid(demo.process.pid)
        assert all(os.getpgid(c) != own_group for c in children)  # Ctrl-C reaches the demo only
        os.killpg(own_group, signal.SIGINT)  # what the terminal does on Ctrl-C
        code, summary = stopped(demo)
    stderr = demo.stderr
    assert code == 130, stderr[-3000:]
    assert "Traceback" not in stderr
    assert summary["interrupted"] is True and summary["signal"] == "SIGINT"
    assert summary["completed"] is False
    assert summary["exit_codes"] == dict.fromkeys(SERVICES, 0)  # each stopped cleanly
    assert summary["ok"] is True, summary
    assert [row["phase"] for row in summary["phases"]] == ["idle"]
    assert "final_et_carina_mm" in summary and "faults" in summary
    files = [Path(f) for f in summary["mcap_files"]]
    assert files
    for path in files:
        report = verify_report(path)
        assert report.ok and not report.truncated, report.to_json()
    assert list(summary["exit_codes"])[-1] == "recorder"  # stopped last, after the publishers
    assert processes(session=demo.process.pid) == []  # nothing left running


def test_an_interrupt_during_start_up_stops_whatever_was_started(tmp_path: Path) -> None:
    """However early the signal lands, the demo winds down and reports; nothing is left."""
    with light_demo(tmp_path) as demo:
        demo.wait_line("run directory", START_S)
        os.killpg(os.getpgid(demo.process.pid), signal.SIGINT)
        code, summary = stopped(demo)
    stderr = demo.stderr
    assert code == 130, stderr[-3000:]
    assert "Traceback" not in stderr
    assert summary["interrupted"] is True
    assert set(summary["exit_codes"]) <= SERVICES
    # a child still importing when the stop comes has no handler yet: SIGTERM ends it by
    # default (-15, seen under load in CI); anything else (a crash, a SIGKILL) is a failure
    assert all(c in (0, -signal.SIGTERM) for c in summary["exit_codes"].values()), summary[
        "exit_codes"
    ]
    for path in sorted((Path(summary["run_dir"]) / "mcap").glob("*.mcap")):
        assert verify_report(path).ok
    assert processes(session=demo.process.pid) == []


def test_without_an_interrupt_the_run_ends_at_its_duration(tmp_path: Path) -> None:
    """The same light stack to its --duration: exit 0, nothing interrupted, all in order."""
    with light_demo(tmp_path, duration_s=2.0) as demo:
        code, summary = stopped(demo)
        stderr = demo.stderr
        assert code == 0, stderr[-3000:]
        assert summary["interrupted"] is False and summary["signal"] is None
        assert summary["ok"] is True and summary["exit_codes"] == dict.fromkeys(SERVICES, 0)
        assert list(summary["exit_codes"])[-1] == "recorder"
        assert all(verify_report(Path(f)).ok for f in summary["mcap_files"])
        assert "Traceback" not in stderr
        assert processes(session=demo.process.pid) == []
