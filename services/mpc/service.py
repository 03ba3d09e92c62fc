"""The ``mpc`` service: backbone, tip state and the operator's tip reference in → requests out.

Each period (``loop_hz``, 50 Hz, the horizon's ``dt``) the newest ``sense/backbone``,
``sense/tip`` and ``cmd/tip/reference`` go to :class:`~bris.services.mpc.core.MpcCore`,
which solves one real-time iteration of the NMPC (timed here with the monotonic clock;
over ``control.deadline_s`` → the result is discarded, see the core's fallback policy). Out:

- ``cmd/tendon/request`` (TendonCommand) and ``cmd/linear/request`` (LinearAxisCommand,
  FOB insertion, velocity mode) while the MPC steers or decays its last command, one
  insertion STOP when it lets go;
- ``mpc/diagnostics`` (MpcDiagnostics: solve time, cost, status, QP iterations, deadline
  misses, horizon) every period.

Requests only: the supervisor approves. ``artifact`` names the dynamics artifact (empty:
the one shipped with :mod:`bris.services.dynamics`); when it cannot be loaded the service
still runs, in fallback, and says why. ``lumen_file`` optionally gives the airway
centreline for the keep-in-lumen constraint: JSON ``{"centre_m": [[x, y, z], …],
"radius_m": [r, …]}`` in the rig frame.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
from pydantic import Field

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.mpc.core import ControllerConfig, MpcCore, Output, TipReferenceInput
from bris.services.mpc.loading import load_model
from bris.services.mpc.problem import Lumen
from bris.services.mpc.threads import single_thread_blas
from bris.shared.clock import is_lockstep
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition

log = logging.getLogger(__name__)

NAME = "mpc"


class MpcServiceConfig(LoopConfig):
    loop_hz: float = Field(default=50.0, ge=10.0, le=200.0, description="control rate")
    artifact: str = Field(default="", description="dynamics artifact path ('' = shipped)")
    lumen_file: str = Field(default="", description="airway centreline JSON ('' = none)")
    control: ControllerConfig = Field(default_factory=ControllerConfig)


def load_lumen(path: str) -> Lumen | None:
    if not path:
        return None
    data = json.loads(Path(path).read_text())
    return Lumen.from_centreline(np.array(data["centre_m"]), np.array(data["radius_m"]))


class MpcNode:
    def __init__(self, config: MpcServiceConfig, runtime: Runtime) -> None:
        bus = runtime.bus
        self._lockstep = is_lockstep(runtime.clock)
        if not single_thread_blas():
            log.warning("could not limit BLAS to one thread: solves may be slow")
        loaded = load_model(config.artifact or None)
        if loaded.model is None:
            log.warning("%s: running in fallback (no MPC commands but decay)", loaded.reason)
        else:
            log.info("dynamics: %s", loaded.reason)
        self._core = MpcCore(config.control, loaded.model, load_lumen(config.lumen_file))
        self._backbone = bus.latest(Topics.BACKBONE)
        self._tip = bus.latest(Topics.TIP_STATE)
        self._reference = bus.latest(Topics.TIP_REFERENCE)
        self._tendon_state = bus.latest(Topics.TENDON_STATE)
        self._tendon = bus.publisher(Topics.TENDON_REQUEST)
        self._linear = bus.publisher(Topics.LINEAR_REQUEST)
        self._diagnostics = bus.publisher(Topics.MPC_DIAGNOSTICS)
        self._last_status: m.MpcStatus | None = None

    def _recv_ns(self, age: int | None, now_ns: int) -> int:
        return now_ns - (age or 0)

    def step(self, now_mono_ns: int) -> None:
        core = self._core
        backbone = self._backbone.take()
        if backbone is not None:
            core.on_backbone(
                backbone.points_m, self._recv_ns(self._backbone.age_ns(now_mono_ns), now_mono_ns)
            )
        tip = self._tip.take()
        if tip is not None:
            core.on_tip(
                tip.position_m,
                tip.velocity_m_s,
                self._recv_ns(self._tip.age_ns(now_mono_ns), now_mono_ns),
            )
        ref = self._reference.take()
        if ref is not None:
            try:
                core.on_reference(
                    TipReferenceInput(ref.mode, ref.position_m, ref.velocity_m_s, ref.frame_id),
                    self._recv_ns(self._reference.age_ns(now_mono_ns), now_mono_ns),
                )
            except ValueError as exc:
                log.warning("tip reference ignored: %s", exc)
        state = self._tendon_state.get()
        if state is not None:
            core.seed_command(state.torque_nm)
        # the solve's own duration decides a deadline miss: a process clock, not the loop's;
        # in lockstep no wall-clock duration may change the run (it would depend on load)
        start = time.perf_counter_ns()
        proposal = core.solve(now_mono_ns)
        elapsed_s = (time.perf_counter_ns() - start) / 1e9
        out = core.finish(proposal, 0.0 if self._lockstep else elapsed_s)
        self._publish(out)

    def _publish(self, out: Output) -> None:
        if out.tendon_torque_nm is not None:
            self._tendon.send(torque_nm=np.array(out.tendon_torque_nm))
        if out.insertion_m_s is not None:
            self._linear.send(
                axis=m.AxisId.FOB_INSERTION,
                mode=m.AxisMode.VELOCITY,
                velocity_m_s=out.insertion_m_s,
            )
        if out.insertion_stop:
            self._linear.send(axis=m.AxisId.FOB_INSERTION, mode=m.AxisMode.STOP)
        self._diagnostics.send(
            solve_time_s=out.solve_time_s,
            cost=out.cost,
            status=out.status,
            iterations=out.iterations,
            deadline_misses=out.deadline_misses,
            horizon=out.horizon,
        )
        if out.status != self._last_status:
            level = logging.INFO if out.status is m.MpcStatus.OK else logging.WARNING
            log.log(level, "mpc status %s", out.status.value)
            self._last_status = out.status

    def close(self) -> None:
        pass


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="NMPC on the learned dynamics: tip reference → tendon and insertion requests",
    config_type=MpcServiceConfig,
    build=MpcNode,
)
