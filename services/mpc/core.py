"""The mpc service's pure core: the latest sensors and reference in → one command out.

No bus, no clock, no threads. Each period the shell calls :meth:`MpcCore.solve` (times it)
and then :meth:`MpcCore.finish` with the time the solve took; ``finish`` decides what goes
out. In lockstep (``bris mpc track``) the same two calls run against the simulator.

What goes out, and when (the fallback policy, also in docs/control.md):

- **active** — a fresh TipReference (within ``reference_stale_s``), the model loaded, the
  backbone history long enough (``HISTORY_FRAMES`` model steps, by the samples' stamps:
  :mod:`.history`) and backbone and tip state fresh (``sensor_stale_s``): the RTI
  solves, its first input is the command (status ``ok``);
- **fallback** — the reference is fresh but the model is missing, the sensors are stale or
  the history is short (``fallback``), the QP failed (``failed``), or the solve overran its
  deadline ``deadline_s`` (``deadline_miss``; its result is discarded, the warm start is
  kept): the command is the last one sent, decaying toward the rest input — every tendon to
  the pretension at ``fallback_tendon_rate_nm_s``, the insertion velocity to 0 at
  ``fallback_insertion_decel_m_s2`` — never a jump;
- **released** — no fresh reference (teleop in baseline mode or driving the insertion
  itself, as in the FOB's withdrawal, or gone): the same decay; as soon as the insertion
  velocity is 0, one insertion STOP and no insertion request after it (the tendons decay
  on), and at the rest input silence, so the MPC never competes with teleop's own requests;
  re-engaging then starts from the measured tendon torques (``seed_command``), the solver
  cold. Diagnostics go out every period.

The supervisor approves or refuses every command; these are requests only.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bris.schemas.messages import MpcStatus
from bris.services.dynamics.export import HISTORY_FRAMES, Encoder, ResidualMlp
from bris.services.mpc.history import SampledHistory
from bris.services.mpc.model import NumpyModel
from bris.services.mpc.problem import Lumen, LumenStages, MpcConfig, Reference
from bris.services.mpc.reference import (
    CAMERA_FRAME,
    RIG_FRAME,
    FrameBackbone,
    ProximalUp,
    ReferenceTracker,
    camera_rotation,
    proximal_tangent,
    smooth_backbone,
    tendon_sides,
)
from bris.services.mpc.rti import RtiResult, RtiSolver, TendonPrior


class ControllerConfig(BaseModel):
    """The service's ``control.*`` settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mpc: MpcConfig = Field(default_factory=MpcConfig)
    deadline_s: float = Field(default=0.01, gt=0.0, le=0.1, description="solve budget")
    sensor_stale_s: float = Field(default=0.1, gt=0.0, le=2.0)
    reference_stale_s: float = Field(default=0.1, gt=0.0, le=2.0)
    fallback_tendon_rate_nm_s: float = Field(default=0.5, gt=0.0, le=10.0)
    fallback_insertion_decel_m_s2: float = Field(default=0.2, gt=0.0, le=10.0)
    leash_m: float = Field(default=0.003, gt=0.0, le=0.05, description="reference anchor")
    camera_base_up: tuple[float, float, float] = Field(
        default=(0.0, 0.0, -1.0),
        description="image-up at the proximal end of the sensed segment, rig frame",
    )
    frame_fit_degree: int = Field(
        default=8, ge=0, le=40, description="camera frame: polynomial along the backbone"
    )
    frame_average_gain: float = Field(
        default=0.2, gt=0.0, le=1.0, description="camera frame: backbone average, per sample"
    )


@dataclass(frozen=True)
class LoadedModel:
    encoder: Encoder
    mlp: ResidualMlp


@dataclass(frozen=True)
class TipReferenceInput:
    """The fields of one TipReference the core reads."""

    mode: Literal["position", "velocity"]
    position_m: np.ndarray | None
    velocity_m_s: np.ndarray | None
    frame_id: str


@dataclass(frozen=True)
class Proposal:
    """What :meth:`MpcCore.solve` found; :meth:`MpcCore.finish` turns it into the output."""

    reason: MpcStatus | None  # None: a solve ran; else why not
    result: RtiResult | None
    active: bool  # a fresh reference


@dataclass(frozen=True)
class Output:
    tendon_torque_nm: tuple[float, float, float, float] | None  # None: publish nothing
    insertion_m_s: float | None
    insertion_stop: bool  # one STOP of the insertion axis (release)
    status: MpcStatus
    cost: float
    iterations: int
    solve_time_s: float
    deadline_misses: int
    horizon: int


@dataclass
class _Stamped:
    value: np.ndarray
    recv_ns: int


@dataclass
class MpcCore:
    config: ControllerConfig
    model: LoadedModel | None
    lumen: Lumen | None = None
    deadline_misses: int = 0
    _backbone: _Stamped | None = None
    _tip: _Stamped | None = None
    _reference: TipReferenceInput | None = None
    _reference_ns: int | None = None
    _u_last: np.ndarray | None = None
    _released: bool = True
    #: released, the insertion at 0 and its STOP sent: no insertion request until re-engaged
    _insertion_let_go: bool = True
    _solver: RtiSolver | None = None
    _numpy_model: NumpyModel | None = None
    _rotation: np.ndarray | None = None  # camera_rotation of the newest frame, once computed

    def __post_init__(self) -> None:
        mpc = self.config.mpc
        #: the encoder's input, on the model's own step (see :mod:`.history`)
        step_s = self.model.mlp.dt_s if self.model is not None else mpc.dt_s
        self._history = SampledHistory(HISTORY_FRAMES, round(step_s * 1e9))
        self._tracker = ReferenceTracker(mpc.horizon, mpc.dt_s, self.config.leash_m)
        #: the camera's image-up at the sensed segment's proximal end, followed sample by
        #: sample (see :mod:`.reference`)
        self.proximal_up = ProximalUp(np.array(self.config.camera_base_up, dtype=float))
        #: the smoothed backbone the camera frame is estimated from (the model gets raw ones)
        self._frame = FrameBackbone(self.config.frame_fit_degree, self.config.frame_average_gain)
        self._frame_backbone: np.ndarray | None = None
        if self.model is not None:
            self._numpy_model = NumpyModel(self.model.mlp)
            self._solver = RtiSolver(self._numpy_model, mpc)

    # ------------------------------------------------------------------ inputs
    def on_backbone(self, points_m: np.ndarray, recv_ns: int, sample_ns: int | None = None) -> None:
        """The newest backbone, received at ``recv_ns`` (freshness) and sampled at
        ``sample_ns`` (its sender's stamp; None: ``recv_ns``), which places it in the
        encoder's history."""
        points = np.asarray(points_m, dtype=float)
        self._history.add(recv_ns if sample_ns is None else sample_ns, points)
        self._backbone = _Stamped(points, recv_ns)
        frame = self._frame.update(points)
        self._rotation = None
        with contextlib.suppress(ValueError):  # a backbone of coincident points: no tangent
            self.proximal_up.update(proximal_tangent(frame))
            self._frame_backbone = frame

    def add_backbone_sample(self, sample_ns: int, points_m: np.ndarray) -> None:
        """A backbone for the encoder's history only (one the period did not run on: it came
        between two periods); :meth:`on_backbone` gives the newest."""
        self._history.add(sample_ns, points_m)

    def on_tip(self, position_m: np.ndarray, velocity_m_s: np.ndarray, recv_ns: int) -> None:
        self._tip = _Stamped(np.concatenate([position_m, velocity_m_s]).astype(float), recv_ns)

    def on_reference(self, reference: TipReferenceInput, recv_ns: int) -> None:
        if reference.frame_id not in (RIG_FRAME, CAMERA_FRAME):
            raise ValueError(
                f"tip reference frame {reference.frame_id!r}: expected {RIG_FRAME!r} or "
                f"{CAMERA_FRAME!r}"
            )
        self._reference, self._reference_ns = reference, recv_ns

    def seed_command(self, tendon_torque_nm: np.ndarray) -> None:
        """The tendons' measured torques, where the first fallback decays from."""
        if self._u_last is None:
            t = np.clip(np.asarray(tendon_torque_nm, dtype=float), 0.0, None)
            self._u_last = np.concatenate([t, [0.0]])

    # ------------------------------------------------------------------ the period
    def _fresh(self, stamp_ns: int | None, now_ns: int, limit_s: float) -> bool:
        return stamp_ns is not None and now_ns - stamp_ns <= round(limit_s * 1e9)

    def solve(self, now_ns: int, preview: Reference | None = None) -> Proposal:
        """One period's solve. ``preview``: a reference trajectory over the horizon given
        directly (lockstep experiments), instead of the operator's TipReference."""
        cfg = self.config
        active = preview is not None or (
            self._reference is not None
            and self._fresh(self._reference_ns, now_ns, cfg.reference_stale_s)
        )
        if not active:
            self._tracker.reset()
            return Proposal(MpcStatus.FALLBACK, None, False)
        if self._solver is None or self.model is None or self._numpy_model is None:
            return Proposal(MpcStatus.FALLBACK, None, True)
        tip, backbone = self._tip, self._backbone
        if (
            tip is None
            or backbone is None
            or self._history.frames() is None
            or not self._fresh(tip.recv_ns, now_ns, cfg.sensor_stale_s)
            or not self._fresh(backbone.recv_ns, now_ns, cfg.sensor_stale_s)
        ):
            return Proposal(MpcStatus.FALLBACK, None, True)
        x0 = tip.value
        if preview is not None:
            ref = preview
        else:
            assert self._reference is not None
            ref = self.reference(self._reference, x0, backbone.value)
        u_prev = self._u_last if self._u_last is not None else self.config.mpc.u_rest()
        if self._solver.prepared_for(u_prev):  # the feedback phase only
            return Proposal(None, self._solver.feedback(x0, ref), True)
        self._set_latent()
        result = self._solver.solve(x0, u_prev, ref, self.lumen_for(x0), self.tendon_prior())
        return Proposal(None, result, True)

    def prepare(self) -> bool:
        """The next period's preparation phase, once this period's command is out: the
        latent from the backbone history, the plan shifted and linearised at its predicted
        state (:meth:`RtiSolver.prepare`), so the next :meth:`solve` is only the feedback.
        Nothing (False) unless a solve left a plan and a command is in force. The latent
        and the camera frame the tendon prior uses are this period's: one period old when
        the feedback runs (both change slowly against 20 ms)."""
        solver = self._solver
        if (
            solver is None
            or self._numpy_model is None
            or self._u_last is None
            or solver.trajectory is None
            or self._history.frames() is None
        ):
            return False
        self._set_latent()
        traj = solver.trajectory
        assert traj is not None
        return solver.prepare(self._u_last, self.lumen_for(traj[0][1]), self.tendon_prior())

    def _set_latent(self) -> None:
        assert self.model is not None and self._numpy_model is not None
        frames = self._history.frames()
        assert frames is not None  # the callers checked
        z = np.asarray(self.model.encoder(frames), dtype=float).reshape(-1)
        self._numpy_model.set_latent(z)

    def tendon_prior(self) -> TendonPrior | None:
        """The tendons' sides in the rig frame now, where the floor is on and the camera
        frame known (from :meth:`on_backbone`)."""
        floor = self.config.mpc.tendon_gain_floor_m_nm
        rotation = self._camera_rotation()
        if floor <= 0.0 or rotation is None:
            return None
        return TendonPrior(tendon_sides(rotation), floor)

    def _camera_rotation(self) -> np.ndarray | None:
        """The camera frame from the newest backbone (once per backbone: the reference and
        the prior both need it); None before a backbone came through :meth:`on_backbone`."""
        up, frame = self.proximal_up.up, self._frame_backbone
        if up is None or frame is None:
            return None
        if self._rotation is None:
            self._rotation = camera_rotation(frame, up)
        return self._rotation

    def reference(
        self, reference: TipReferenceInput, x0: np.ndarray, backbone_m: np.ndarray
    ) -> Reference:
        if reference.mode == "position":
            assert reference.position_m is not None
            return self._tracker.position(reference.position_m)
        assert reference.velocity_m_s is not None
        v = np.asarray(reference.velocity_m_s, dtype=float)
        if reference.frame_id == CAMERA_FRAME:
            rotation = self._camera_rotation()
            if rotation is None:  # a backbone given directly, not through on_backbone
                frame = smooth_backbone(backbone_m, self.config.frame_fit_degree)
                rotation = camera_rotation(frame, self.proximal_up.update(proximal_tangent(frame)))
            v = rotation @ v
        return self._tracker.velocity(v, x0[:3])

    def lumen_for(self, x0: np.ndarray) -> LumenStages | None:
        """The lumen data per stage, from the last prediction (or the tip, the first time)."""
        return None if self._solver is None else self._solver.lumen_ahead(self.lumen, x0)

    def _insertion_cap(self) -> float | None:
        """The fastest the operator's stick lets the FOB advance, m/s: a camera-frame
        velocity reference's forward component, and no advance at all while it holds or
        withdraws (the MPC steers the tip; how far in the scope goes is the operator's
        call — a caught tip once had the MPC pushing on while the operator backed off).
        None: no cap (a rig-frame or position reference, or a preview)."""
        ref = self._reference
        if ref is None or ref.mode != "velocity" or ref.frame_id != CAMERA_FRAME:
            return None
        if ref.velocity_m_s is None:
            return None
        return max(0.0, float(ref.velocity_m_s[2]))

    def finish(self, proposal: Proposal, solve_time_s: float) -> Output:
        cfg = self.config
        status = proposal.reason
        cost, iterations = 0.0, 0
        command: np.ndarray | None = None
        result = proposal.result
        if result is not None:
            iterations, cost = result.qp_iterations, result.model_cost
            if solve_time_s > cfg.deadline_s:
                status = MpcStatus.DEADLINE_MISS
                self.deadline_misses += 1
            elif not result.solved:
                status = MpcStatus.FAILED
            else:
                status = MpcStatus.OK
                command = result.u[0].copy()
                cap = self._insertion_cap()
                if cap is not None and command[4] > cap:
                    command[4] = cap
        assert status is not None
        diag = (status, cost, iterations, solve_time_s)
        if command is not None:
            self._released = self._insertion_let_go = False
            self._u_last = command
            return self._out(command, False, diag)
        if not proposal.active and self._released:
            return self._out(None, False, diag)  # nothing of ours is in force: stay silent
        command = self._decay()
        self._u_last = command
        if proposal.active:
            self._released = self._insertion_let_go = False
            return self._out(command, False, diag)
        # released: the insertion's lease ends (one STOP) as soon as it has decayed to 0
        let_go_before = self._insertion_let_go
        stop = command[4] == 0.0 and not let_go_before
        self._insertion_let_go = let_go_before or stop
        if np.array_equal(command, self.config.mpc.u_rest()):  # released and at rest
            self._released = True
            # forget our command and plan: re-engaging starts from the measured torques
            # (``seed_command``: someone else may have steered meanwhile), solver cold
            self._u_last = None
            if self._solver is not None:
                self._solver.reset()
        return self._out(command, stop, diag, insertion=not self._insertion_let_go)

    def _decay(self) -> np.ndarray:
        """The last command one period closer to the rest input (from rest if none yet)."""
        cfg, mpc = self.config, self.config.mpc
        rest = mpc.u_rest()
        last = rest if self._u_last is None else self._u_last
        step = np.array(
            [cfg.fallback_tendon_rate_nm_s * mpc.dt_s] * 4
            + [cfg.fallback_insertion_decel_m_s2 * mpc.dt_s]
        )
        out: np.ndarray = last + np.clip(rest - last, -step, step)
        return out

    def _out(
        self,
        command: np.ndarray | None,
        stop: bool,
        diag: tuple[MpcStatus, float, int, float],
        *,
        insertion: bool = True,
    ) -> Output:
        """``insertion`` False: the tendons only (the insertion's lease was let go)."""
        status, cost, iterations, solve_time_s = diag
        tendons = None
        insertion_m_s = None
        if command is not None:
            t = [max(0.0, float(c)) for c in command[:4]]
            tendons = (t[0], t[1], t[2], t[3])
            insertion_m_s = float(command[4]) if insertion and not stop else None
        return Output(
            tendon_torque_nm=tendons,
            insertion_m_s=insertion_m_s,
            insertion_stop=stop,
            status=status,
            cost=cost if math.isfinite(cost) else 0.0,
            iterations=iterations,
            solve_time_s=solve_time_s,
            deadline_misses=self.deadline_misses,
            horizon=self.config.mpc.horizon,
        )
