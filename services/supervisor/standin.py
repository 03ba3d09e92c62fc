"""Stand-ins for the ``mpc`` and ``perception`` services, for fault tests and ``bench loop``.

Not registered services: processes started as ``python -m bris.services.supervisor.standin
ROLE --set ...`` (see :func:`command`) that hold the liveliness token and publish the
streams of the real service they stand in for, so killing one is what killing the real
one looks like to the supervisor:

- ``mpc``: for every backbone it receives, a tendon request at once (all four tendons at
  ``clip(x of the tip point, 0, max_torque_nm)``: a stand-in law that lets a bench tie each
  approved command to the backbone that caused it), and MpcDiagnostics each loop;
- ``perception``: an AirwayAssessment each loop (30 Hz) with a configured zone, cue and
  distance.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import Field

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition, run_service


class StandinConfig(LoopConfig):
    role: Literal["mpc", "perception"] = "mpc"
    max_torque_nm: float = Field(default=0.15, gt=0.0, le=1.0)
    mpc_status: m.MpcStatus = m.MpcStatus.OK
    zone: m.Zone = m.Zone.I
    cue: m.Cue = m.Cue.ADVANCE
    carina_distance_m: float | None = Field(default=0.06, ge=0.0)
    confidence: float = Field(default=0.9, ge=0.0, le=1.0)


class StandinNode:
    def __init__(self, config: StandinConfig, runtime: Runtime) -> None:
        self.config = config
        self._clock = runtime.clock
        self._stop = runtime.stop
        self._period_ns = round(1e9 / config.loop_hz)
        bus = runtime.bus
        self._wake = threading.Event()
        self._backbone = bus.latest(Topics.BACKBONE)
        bus.subscribe(Topics.BACKBONE, lambda _: self._wake.set())
        self._request = bus.publisher(Topics.TENDON_REQUEST)
        self._diagnostics = bus.publisher(Topics.MPC_DIAGNOSTICS)
        self._assessment = bus.publisher(Topics.ASSESSMENT)
        self._frames = 0

    def step(self, now_mono_ns: int) -> None:
        if self.config.role == "perception":
            self._assess()
            return
        self._diagnostics.send(
            solve_time_s=0.0005,
            cost=0.0,
            status=self.config.mpc_status,
            iterations=1,
            deadline_misses=0,
            horizon=10,
        )
        until = now_mono_ns + self._period_ns - self._period_ns // 10
        while not self._stop.is_set():
            self._answer()
            remaining = until - self._clock.monotonic_ns()
            if remaining <= 0 or not self._wake.wait(remaining / 1e9):
                return
            self._wake.clear()

    def _answer(self) -> None:
        backbone = self._backbone.take()
        if backbone is not None:
            x = float(np.clip(backbone.points_m[-1, 0], 0.0, self.config.max_torque_nm))
            self._request.send(torque_nm=np.full(m.TENDON_COUNT, x))

    def _assess(self) -> None:
        c = self.config
        self._assessment.send(
            frame_seq=self._frames,
            frame_stamp_ns=self._clock.now_ns(),
            carina_distance_m=c.carina_distance_m,
            zone=c.zone,
            cue=c.cue,
            lumen_center_px=None,
            misalignment_px=None,
            confidence=c.confidence,
            carina_detected=c.carina_distance_m is not None,
            backend="standin",
        )
        self._frames += 1  # a camera's seq: from 0

    def close(self) -> None:
        pass


DEFINITION = ServiceDefinition(
    name="standin",
    summary="a stand-in mpc or perception process (tests, bench loop)",
    config_type=StandinConfig,
    build=StandinNode,
)


def command(role: str, assignments: Sequence[str] = ()) -> list[str]:
    """The command line of a stand-in playing ``role`` (its bus name is the role)."""
    hz = "loop_hz=50" if role == "mpc" else "loop_hz=30"
    sets = [f"role={role}", f"instance={role}", hz, *assignments]
    out = [sys.executable, "-m", "bris.services.supervisor.standin"]
    for item in sets:
        out += ["--set", item]
    return out


if __name__ == "__main__":
    sys.exit(run_service(DEFINITION, sys.argv[1:]))
