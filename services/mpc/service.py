"""The ``mpc`` service: backbone, tip state and the operator's tip reference in → requests out.

Each control period the newest ``sense/backbone``, ``sense/tip`` and ``cmd/tip/reference``
go to :class:`~bris.services.mpc.core.MpcCore`, which solves one real-time iteration of the
NMPC (timed here with the monotonic clock; over ``control.deadline_s`` → the result is
discarded, see the core's fallback policy). The iteration is split: the period's solve is
the feedback phase on the measurement, and once its requests are out the core prepares the
next one (:meth:`~bris.services.mpc.core.MpcCore.prepare`: latent, shift, linearisation,
condensing) — on a backbone trigger ``prepare_delay_s`` later, so that on a small machine the
supervisor and the driver are not competing with it for the CPU while the command passes
through them — so the command waits only for the QP; ``solve_time_s`` is the feedback phase.

When a period starts (``trigger``):

- ``backbone`` (the default): the shape sensor (50 Hz) is the loop's clock. A period starts
  the moment a backbone arrives, once the tip state sampled with it is in too (the sensor
  publishes it right after the backbone; waited for up to ``tip_wait_s``), so the command
  does not wait up to a period of a free-running timer. When backbones stop, a timer takes
  over: a period ``fallback_after_periods`` periods after the last one, then one every
  ``1/loop_hz``, so the core still sees the sensors go stale and runs its fallback.
  Backbones that arrive together start one period, on the newest. The periods run on
  the service's control thread (the host's tick only starts it and surfaces its failure):
  a host sleeping between ticks would hold a backbone that arrives meanwhile;
- ``timer``: a period every ``1/loop_hz``, on the newest samples.

In lockstep (a manual clock: ``services/trials``) a period runs on each tick of the host
(``loop_hz``) whatever ``trigger`` says: nothing may wait on real time there, and a trial
stays the same sequence of events it was. Out:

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
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.schemas.topics import Topics
from bris.services.mpc.core import ControllerConfig, MpcCore, Output, TipReferenceInput
from bris.services.mpc.loading import load_model
from bris.services.mpc.problem import Lumen
from bris.services.mpc.threads import single_thread_blas
from bris.shared.clock import is_lockstep
from bris.shared.service import LoopConfig, Runtime, ServiceDefinition, stop_worker

log = logging.getLogger(__name__)

NAME = "mpc"
#: Backbones held between two periods for the encoder's history (a period runs late: a
#: few; the fallback timer's gaps: a second's worth at 50 Hz is far more than it reads).
BACKBONE_QUEUE = 64


def sample_stamp_ns(header: Header) -> int:
    """When a sample was taken, on its sender's clock: the monotonic stamp where it sent
    one (intervals only are used), else the wall stamp."""
    return header.stamp_ns if header.mono_ns is None else header.mono_ns


class MpcServiceConfig(LoopConfig):
    loop_hz: float = Field(
        default=50.0, ge=10.0, le=200.0, description="control rate (the fallback timer's)"
    )
    artifact: str = Field(default="", description="dynamics artifact path ('' = shipped)")
    lumen_file: str = Field(default="", description="airway centreline JSON ('' = none)")
    trigger: Literal["backbone", "timer"] = Field(
        default="backbone", description="a period starts on each backbone, or on a timer"
    )
    fallback_after_periods: float = Field(
        default=1.5,
        ge=1.0,
        le=10.0,
        description="no backbone for this many periods → the timer starts periods",
    )
    tip_wait_s: float = Field(
        default=0.002,
        ge=0.0,
        le=0.01,
        description="after a backbone, how long to wait for the tip state sampled with it",
    )
    prepare_delay_s: float = Field(
        default=0.004,
        ge=0.0,
        le=0.01,
        description="after the requests are out, wait this long (or for the next backbone) "
        "before preparing the next period: the approval and the driver's write go first",
    )
    control: ControllerConfig = Field(default_factory=ControllerConfig)


@dataclass
class FallbackTimer:
    """When the next period is due if no backbone starts one (pure: times in, times out).

    After a backbone-started period the timer waits ``fallback_ns`` (more than a sensor
    period: a late backbone still starts its own period); after a timer-started one, one
    ``period_ns``: the loop's rate while the sensor is silent."""

    period_ns: int
    fallback_ns: int
    _due_ns: int | None = None

    def ran(self, now_ns: int, *, by_backbone: bool) -> None:
        self._due_ns = now_ns + (self.fallback_ns if by_backbone else self.period_ns)

    def due_ns(self, now_ns: int) -> int:
        """The next timer period (``now_ns`` before the first period: at once)."""
        return now_ns if self._due_ns is None else self._due_ns


def load_lumen(path: str) -> Lumen | None:
    if not path:
        return None
    data = json.loads(Path(path).read_text())
    return Lumen.from_centreline(np.array(data["centre_m"]), np.array(data["radius_m"]))


class MpcNode:
    def __init__(self, config: MpcServiceConfig, runtime: Runtime) -> None:
        bus = runtime.bus
        self._clock = runtime.clock
        self._stop = runtime.stop
        self._lockstep = is_lockstep(runtime.clock)
        self._by_backbone = config.trigger == "backbone" and not self._lockstep
        period_ns = round(1e9 / config.loop_hz)
        self._period_ns = period_ns
        self._timer = FallbackTimer(period_ns, round(period_ns * config.fallback_after_periods))
        self._tip_wait_ns = round(config.tip_wait_s * 1e9)
        self._prepare_delay_ns = round(config.prepare_delay_s * 1e9)
        if not single_thread_blas():
            log.warning("could not limit BLAS to one thread: solves may be slow")
        loaded = load_model(config.artifact or None)
        if loaded.model is None:
            log.warning("%s: running in fallback (no MPC commands but decay)", loaded.reason)
        else:
            log.info("dynamics: %s", loaded.reason)
        self._core = MpcCore(config.control, loaded.model, load_lumen(config.lumen_file))
        self._backbone = bus.latest(Topics.BACKBONE)
        #: every backbone, for the encoder's history: a period sees only the newest
        self._backbone_samples = bus.queue(Topics.BACKBONE, maxlen=BACKBONE_QUEUE)
        self._tip = bus.latest(Topics.TIP_STATE)
        self._reference = bus.latest(Topics.TIP_REFERENCE)
        self._tendon_state = bus.latest(Topics.TENDON_STATE)
        self._tendon = bus.publisher(Topics.TENDON_REQUEST)
        self._linear = bus.publisher(Topics.LINEAR_REQUEST)
        self._diagnostics = bus.publisher(Topics.MPC_DIAGNOSTICS)
        self._last_status: m.MpcStatus | None = None
        #: set by each backbone's arrival (Zenoh's thread); the loop starts a period on it
        self._wake = threading.Event()
        #: sample stamps (header ``stamp_ns``) of the newest backbone and tip state received
        self._backbone_stamp_ns = 0
        self._tip_stamp_ns = 0
        self._tip_in = threading.Event()
        #: periods run, by what started them
        self.periods = {"backbone": 0, "timer": 0}
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._failure: BaseException | None = None
        if self._by_backbone:
            bus.subscribe(Topics.BACKBONE, self._on_backbone)
            bus.subscribe(Topics.TIP_STATE, self._on_tip)

    # ---------------------------------------------------------------- hand-over (Zenoh's thread)
    def _on_backbone(self, msg: m.Backbone) -> None:
        self._backbone_stamp_ns = msg.header.stamp_ns
        self._wake.set()

    def _on_tip(self, msg: m.TipState) -> None:
        self._tip_stamp_ns = msg.header.stamp_ns
        self._tip_in.set()

    def _recv_ns(self, age: int | None, now_ns: int) -> int:
        return now_ns - (age or 0)

    def step(self, now_mono_ns: int) -> None:
        """One host tick. Timer (or lockstep): one period. Backbone: the control thread runs
        the periods (started here, once); a tick only surfaces its failure."""
        if not self._by_backbone:
            self._period(now_mono_ns)
            self.periods["timer"] += 1
            return
        if self._failure is not None:
            raise RuntimeError("the mpc control thread failed") from self._failure
        if self._thread is None:
            self._thread = threading.Thread(target=self._control, name="mpc-control")
            self._thread.start()

    def _control(self) -> None:
        """The control thread: a period on each backbone, the fallback timer when they stop.
        Its own thread, not the host's tick: a host that sleeps between ticks would hold a
        backbone that arrives meanwhile, and backbones keep one phase to the tick."""
        clock = self._clock
        try:
            while not (self._stop.is_set() or self._closing.is_set()):
                due_ns = self._timer.due_ns(clock.monotonic_ns())
                if clock.wait_event(self._wake, due_ns):
                    self._wake.clear()
                    if self._closing.is_set():
                        return
                    self._await_tip()
                    self._run_period(by_backbone=True)
                elif clock.monotonic_ns() >= due_ns:
                    self._run_period(by_backbone=False)
        except BaseException as exc:  # the next tick raises it: the process fails as before
            log.exception("mpc control thread failed")
            self._failure = exc

    def _await_tip(self) -> None:
        """The tip state sampled with the newest backbone: it follows it on the wire."""
        if self._tip_wait_ns <= 0:
            return
        deadline_ns = self._clock.monotonic_ns() + self._tip_wait_ns
        while self._tip_stamp_ns < self._backbone_stamp_ns:
            self._tip_in.clear()
            if self._tip_stamp_ns >= self._backbone_stamp_ns:
                return
            if not self._clock.wait_event(self._tip_in, deadline_ns):
                return

    def _run_period(self, *, by_backbone: bool) -> None:
        now_ns = self._clock.monotonic_ns()
        self._period(now_ns)
        self._timer.ran(now_ns, by_backbone=by_backbone)
        self.periods["backbone" if by_backbone else "timer"] += 1

    def _period(self, now_mono_ns: int) -> None:
        """One control period on the newest samples: inputs → solve → requests out."""
        core = self._core
        for sample in self._backbone_samples.drain():
            core.add_backbone_sample(sample_stamp_ns(sample.header), sample.points_m)
        backbone = self._backbone.take()
        if backbone is not None:
            core.on_backbone(
                backbone.points_m,
                self._recv_ns(self._backbone.age_ns(now_mono_ns), now_mono_ns),
                sample_stamp_ns(backbone.header),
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
        if self._by_backbone:  # let the supervisor and the driver have the CPU first
            self._clock.wait_event(self._wake, self._clock.monotonic_ns() + self._prepare_delay_ns)
        core.prepare()  # the next period's linearisation, off the measurement-to-command path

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
        thread, self._thread = self._thread, None
        stop_worker(thread, self._closing, self._wake, "the mpc control thread")


DEFINITION = ServiceDefinition(
    name=NAME,
    summary="NMPC on the learned dynamics: tip reference → tendon and insertion requests",
    config_type=MpcServiceConfig,
    build=MpcNode,
)
