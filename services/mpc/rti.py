"""The real-time iteration: one Gauss–Newton SQP step per control period, shift-initialised.

Each period (:class:`RtiSolver`): shift last period's state and input trajectories one stage
(the last repeated) as the warm start, put the measured state first, linearise the learned
model at every stage in one batch (:meth:`~bris.services.mpc.model.NumpyModel.linearise`;
multiple shooting, so no sequential rollout), condense the states away (``x = c + G δu``)
and solve the dense QP of the Gauss–Newton model of :mod:`bris.services.mpc.problem` with
DAQP (dual active set, dense, in C); then take the full step. Decision variables are scaled
(δu by the input's σ, slacks by their unit) so the QP is well conditioned.

The iteration splits as RTI does (Diehl's *preparation* and *feedback* phases), so the
command does not wait for the linearisation: :meth:`RtiSolver.prepare`, run once the
period's command is out, shifts the plan, linearises at the *predicted* state and condenses;
:meth:`RtiSolver.feedback`, when the next measurement arrives, only runs the linearised
prediction from the measured state (:meth:`CondensedQp.at`, N small products) and solves the
QP.
:meth:`RtiSolver.solve` is both at once, at the measured state (a cold start, or whenever no
preparation fits).

:func:`objective` is the exact (nonlinear, rolled-out) cost of an input sequence: what
:mod:`bris.services.mpc.symbolic`'s IPOPT solve minimises too, so the two are comparable.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from bris.services.dynamics.export import INPUT_DIM, STATE_DIM
from bris.services.mpc.model import Linearisation, NumpyModel
from bris.services.mpc.problem import Lumen, LumenStages, MpcConfig, Reference, lumen_stages

INF = 1e30
#: DAQP ships no type information; its one entry point is ``solve``.
daqp: Any = importlib.import_module("daqp")


@dataclass(frozen=True)
class Objective:
    """The exact objective of one input sequence and its parts (optimal slacks)."""

    total: float
    tracking: float
    effort: float
    slack: float
    states: np.ndarray  # (N + 1, 6)


def objective(
    model: NumpyModel,
    config: MpcConfig,
    x0: np.ndarray,
    u: np.ndarray,
    *,
    u_prev: np.ndarray,
    ref: Reference,
    lumen: LumenStages | None,
    correction: np.ndarray | None = None,
) -> Objective:
    """The cost of ``u`` ``(N, 5)`` under the nonlinear model (slacks at their optimum),
    with a :class:`TendonPrior`'s ``correction`` where given."""
    w = config.weights
    xs = rollout(model, x0, u, np.clip(u_prev, config.u_lower(), config.u_upper()), correction)
    sw = config.stage_weights()
    ep = (xs[1:, :3] - ref.position_m) / w.position_m
    ev = (xs[1:, 3:] - ref.velocity_m_s) / w.velocity_m_s
    tracking = float(sw @ ((ep * ep).sum(axis=1) + (ev * ev).sum(axis=1)))
    eu = (u - config.u_rest()) / config.u_sigma()
    du = np.diff(np.vstack([u_prev, u]), axis=0) / config.du_sigma()
    effort = float((eu * eu).sum() + (du * du).sum())
    over = np.max(np.abs(xs[1:, 3:]), axis=1) - config.limits.tip_speed_m_s
    slack = _penalty(np.maximum(over, 0.0) / w.slack_speed_m_s, config)
    if lumen is not None:
        off = xs[1:, :3] - lumen.centre_m
        off -= (off * lumen.tangent).sum(axis=1, keepdims=True) * lumen.tangent
        out = np.linalg.norm(off, axis=1) - lumen.radius_m
        slack += _penalty(np.maximum(out, 0.0) / w.slack_m, config)
    return Objective(tracking + effort + slack, tracking, effort, slack, xs)


def _penalty(y: np.ndarray, config: MpcConfig) -> float:
    w = config.weights
    return float(w.slack_quadratic * (y * y).sum())


@dataclass(frozen=True)
class TendonPrior:
    """What the mechanism says, for one solve: pulling tendon k bends the tip toward its
    side of the camera image (``sides`` (4, 3), rig frame; :func:`.reference.tendon_sides`).

    A tendon-driven section is close to quasi-static: a change of torque moves the tip by
    about a fixed amount (a bend), it does not set it moving. The prediction model of both
    solvers is ``x[k+1] = f(x[k], z, u[k]) + C (u[k] − u[k−1])`` (``u[−1]`` = the input in
    force), with :meth:`correction` ``C`` (6, 5) held over the horizon like ``z``: each
    tendon's one-step effect along its side raised to at least ``floor_m_nm`` (m per N·m)
    at the current state. The velocity rows move with the position rows (the state's
    velocity is a finite difference, ``v⁺ = (p⁺ − p) / dt``). A learned effect already
    strong enough on its side is left as it is (C's column 0), cross-terms included.
    """

    sides: np.ndarray
    floor_m_nm: float

    def correction(self, b: np.ndarray, dt_s: float) -> np.ndarray:
        """``C`` from the learned ``∂f/∂u`` ``b`` (6, 5) at the current state."""
        tendons = self.sides.shape[0]
        along = (b[:3, :tendons] * self.sides.T).sum(axis=0)
        lift = np.maximum(self.floor_m_nm - along, 0.0)
        c = np.zeros_like(b)
        c[:3, :tendons] = lift[None, :] * self.sides.T
        c[3:, :tendons] = c[:3, :tendons] / dt_s
        return c


def previous_inputs(u: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """``u[k−1]`` for k = 0..N−1, ``u[−1]`` = ``u_prev``."""
    return np.vstack([u_prev[None, :], u[:-1]])


def corrected(
    lin: Linearisation, c: np.ndarray, u_bar: np.ndarray, u_prev: np.ndarray
) -> Linearisation:
    """The linearisation of ``f(x[k], u[k]) + C (u[k] − u[k−1])`` from that of ``f``."""
    du = u_bar - previous_inputs(u_bar, u_prev)
    return Linearisation(f=lin.f + du @ c.T, a=lin.a, b=lin.b + c, b_prev=-c)


def rollout(
    model: NumpyModel, x0: np.ndarray, u: np.ndarray, u_prev: np.ndarray, c: np.ndarray | None
) -> np.ndarray:
    """States ``(N + 1, 6)`` of the prediction model (``c`` None: the learned one alone)."""
    if c is None:
        return model.rollout(x0, u)
    xs = np.empty((len(u) + 1, STATE_DIM))
    xs[0] = x0
    before = previous_inputs(u, u_prev)
    for k in range(len(u)):
        xs[k + 1] = model.step(xs[k], u[k]) + c @ (u[k] - before[k])
    return xs


@dataclass(frozen=True)
class RtiResult:
    u: np.ndarray  # (N, 5): the new input sequence; u[0] is applied
    predicted: np.ndarray  # (N + 1, 6): the QP's predicted states (x[0] measured)
    model_cost: float  # the Gauss–Newton model's cost at the solution (no extra rollout)
    qp_status: int  # DAQP exit flag (≥ 1 solved)
    qp_iterations: int
    lumen_slack_m: np.ndarray  # (N,) the QP's lumen slacks (0 without a lumen)
    speed_slack_m_s: np.ndarray  # (N,)

    @property
    def solved(self) -> bool:
        return self.qp_status >= 1


@dataclass(frozen=True)
class Prepared:
    """One period's preparation: the plan shifted and linearised, the QP condensed at its
    predicted first state ``x_bar[0]``; what the feedback adds is the measurement."""

    x_bar: np.ndarray  # (N + 1, 6)
    u_bar: np.ndarray  # (N, 5)
    u_prev: np.ndarray  # (5,) the input in force, clipped: the feedback must be given it
    d: np.ndarray  # (6,) the disturbance estimate inside ``qp.f``
    qp: CondensedQp
    lumen: LumenStages | None


class RtiSolver:
    """Multiple-shooting RTI, condensed, for one model and config; ``solve`` each period.

    It keeps the state and input trajectories ``x̄``, ``ū`` between periods. Each period
    shifts them one stage (the last repeated), puts the measured state at ``x̄[0]``,
    linearises the model at all N stages in one batch (no sequential rollout: the
    shooting defects ``f(x̄[k], ū[k]) − x̄[k+1]`` enter the condensed prediction), solves
    one QP and takes the full step: ``ū += δu``, ``x̄`` = the QP's prediction.
    """

    def __init__(self, model: NumpyModel, config: MpcConfig) -> None:
        self.model = model
        self.config = config
        self._qp = QpBuilder(config)
        self._u: np.ndarray | None = None
        self._x: np.ndarray | None = None
        self._d = np.zeros(STATE_DIM)
        self._prepared: Prepared | None = None
        #: the last preparation's :class:`TendonPrior` correction ``C`` (None: no prior)
        self.correction: np.ndarray | None = None

    def reset(self) -> None:
        self._u = None
        self._x = None
        self._d = np.zeros(STATE_DIM)
        self._prepared = None

    def prepared_for(self, u_prev: np.ndarray) -> bool:
        """Whether a preparation waits that was made for this input in force."""
        p = self._prepared
        cfg = self.config
        return p is not None and np.array_equal(
            p.u_prev, np.clip(u_prev, cfg.u_lower(), cfg.u_upper())
        )

    @property
    def disturbance(self) -> np.ndarray:
        """The estimated per-step model error (offset-free tracking; 0 when off)."""
        return self._d.copy()

    def _update_disturbance(self, x0: np.ndarray) -> None:
        """Integrate the one-step prediction error ``x0 − x̂(t | t−1)`` (the prediction has
        ``d`` in it already, so the error is what ``d`` still misses) at ``disturbance_gain``."""
        cfg = self.config
        if cfg.disturbance_gain <= 0.0 or self._x is None:
            return
        self._d += cfg.disturbance_gain * (x0 - self._x[1])
        top = cfg.disturbance_max_m
        top_v = top / cfg.dt_s
        self._d = np.clip(self._d, [-top] * 3 + [-top_v] * 3, [top] * 3 + [top_v] * 3)

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(x̄, ū)`` after the last solve, or None before the first."""
        if self._x is None or self._u is None:
            return None
        return self._x.copy(), self._u.copy()

    def lumen_ahead(self, lumen: Lumen | None, x0: np.ndarray) -> LumenStages | None:
        """The lumen data for the next solve's stages 1..N: along the plan's prediction,
        shifted one stage (the tip ``x0`` held, before the first plan)."""
        if lumen is None:
            return None
        n = self.config.horizon
        if self._x is None:
            pred = np.tile(x0[:3], (n, 1))
        else:
            pred = np.vstack([self._x[2:, :3], self._x[-1:, :3]])
        return lumen_stages(lumen, pred, self.config.limits.lumen_margin_m)

    def warm_start(self, x0: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The shifted trajectories (or ``u_prev`` held and rolled out, the first time)."""
        cfg = self.config
        if self._u is None or self._x is None:
            u = np.tile(np.clip(u_prev, cfg.u_lower(), cfg.u_upper()), (cfg.horizon, 1))
            x = self.model.rollout(x0, u)
        else:
            u = np.vstack([self._u[1:], self._u[-1:]])
            x = np.vstack([self._x[1:], self._x[-1:]])
            x[0] = x0
        return x, u

    def prepare(
        self,
        u_prev: np.ndarray,
        lumen: LumenStages | None = None,
        prior: TendonPrior | None = None,
        *,
        x0: np.ndarray | None = None,
    ) -> bool:
        """The preparation phase for the next period (the model's latent already set): the
        last plan shifted one stage, or — given ``x0`` — the warm start from it (the first
        time: ``u_prev`` held and rolled out). False (nothing prepared) without a plan and
        without ``x0``."""
        cfg = self.config
        self._prepared = None
        if x0 is None and self._x is None:
            return False
        u_prev = np.clip(u_prev, cfg.u_lower(), cfg.u_upper())
        if x0 is None:
            assert self._x is not None
            x0 = self._x[1]  # the plan's prediction of the next state
        x_bar, u_bar = self.warm_start(x0, u_prev)
        lin = self.model.linearise(x_bar[:-1], u_bar)
        # C at the (predicted) first state and the first planned input: stage 0 of the batch
        self.correction = None if prior is None else prior.correction(lin.b[0], cfg.dt_s)
        if self.correction is not None:
            lin = corrected(lin, self.correction, u_bar, u_prev)
        d = self._d.copy()
        if cfg.disturbance_gain > 0.0:  # x[k+1] = f(x[k], z, u[k]) + d
            lin = Linearisation(f=lin.f + d, a=lin.a, b=lin.b, b_prev=lin.b_prev)
        qp = self._qp.condense(lin, x_bar=x_bar, u_bar=u_bar, u_prev=u_prev)
        self._prepared = Prepared(x_bar, u_bar, u_prev, d, qp, lumen)
        return True

    def feedback(self, x0: np.ndarray, ref: Reference) -> RtiResult:
        """The feedback phase: the prepared QP at the measured state ``x0``, solved, and the
        full step taken. Needs a :meth:`prepare` since the last feedback."""
        prepared, self._prepared = self._prepared, None
        if prepared is None:
            raise RuntimeError("feedback without a preparation")
        cfg = self.config
        n, nu = cfg.horizon, INPUT_DIM
        self._update_disturbance(x0)
        condensed = prepared.qp
        c = condensed.at(x0, self._d - prepared.d)
        qp = self._qp.build_at(condensed, c, ref=ref, lumen=prepared.lumen)
        u_bar = prepared.u_bar
        y, fval, status, info = daqp.solve(qp.h, qp.f, qp.a, qp.upper, qp.lower)
        iterations = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        zeros = np.zeros(n)
        if status < 1:  # no QP solution: keep the shifted warm start, report the failure
            self._u, self._x = u_bar, np.vstack([x0, qp.c])
            return RtiResult(u_bar, self._x, qp.cost0, int(status), iterations, zeros, zeros)
        y = np.asarray(y)
        du = (y[: n * nu] * qp.u_scale).reshape(n, nu)
        u_new = np.clip(u_bar + du, cfg.u_lower(), cfg.u_upper())  # clip: QP tolerance only
        x_new = np.vstack([x0, qp.c + (qp.g @ y[: n * nu]).reshape(n, -1)])
        self._u, self._x = u_new, x_new
        ws = cfg.weights
        slack = y[n * nu :]
        lumen_slack, speed_slack = zeros.copy(), zeros.copy()
        nl = len(qp.lumen_stages)
        lumen_slack[qp.lumen_stages] = np.maximum(slack[:nl], 0.0) * ws.slack_m
        speed_slack[qp.speed_stages] = np.maximum(slack[nl:], 0.0) * ws.slack_speed_m_s
        return RtiResult(
            u=u_new,
            predicted=x_new,
            model_cost=max(0.0, float(fval) + qp.cost0),
            qp_status=int(status),
            qp_iterations=iterations,
            lumen_slack_m=lumen_slack,
            speed_slack_m_s=speed_slack,
        )

    def solve(
        self,
        x0: np.ndarray,
        u_prev: np.ndarray,
        ref: Reference,
        lumen: LumenStages | None = None,
        prior: TendonPrior | None = None,
    ) -> RtiResult:
        """Both phases at the measured state: linearised at ``x0`` itself."""
        self.prepare(u_prev, lumen, prior, x0=x0)
        return self.feedback(x0, ref)


@dataclass(frozen=True)
class CondensedQp:
    """The part of the condensed QP fixed before the measurement: the linearisation's
    ``f`` and ``A`` along the plan (for the prediction from the measured state), the
    prediction's input matrix, the Hessian's input block, the fixed parts of the gradient
    and cost, the bounds on δu/σ."""

    f: np.ndarray  # (N, 6): f(x̄[k], ū[k]) (+ the disturbance estimate prepared with)
    a: np.ndarray  # (N, 6, 6)
    x_bar: np.ndarray  # (N + 1, 6)
    g: np.ndarray  # (N·6, N·5), scaled
    j_track: np.ndarray  # (N·6, N·5): g, rows weighted
    h_u: np.ndarray  # (N·5, N·5)
    f_fixed: np.ndarray  # (N·5,): effort and smoothness gradient
    cost_fixed: float
    lower: np.ndarray  # (N·5,)
    upper: np.ndarray
    rate_bar: np.ndarray  # (N·5,): the warm start's input steps

    def at(self, x0: np.ndarray, dd: np.ndarray) -> np.ndarray:
        """The condensed prediction ``c`` ``(N, 6)`` at δu = 0 from the measured state
        ``x0``, every step moved by ``dd`` (the disturbance estimate's change since the
        preparation): ``c[k] = f_k + dd + A_k (c[k−1] − x̄[k])``, ``c[−1] = x0``."""
        c = np.empty_like(self.f)
        prev = x0
        for k in range(len(self.f)):
            c[k] = self.f[k] + dd + self.a[k] @ (prev - self.x_bar[k])
            prev = c[k]
        return c


@dataclass(frozen=True)
class DenseQp:
    """``min ½ yᵀHy + fᵀy`` s.t. ``lower ≤ [y; A y] ≤ upper`` (DAQP's layout), and the
    condensed prediction ``x[1..N] = c + G y_u`` it came from."""

    h: np.ndarray
    f: np.ndarray
    a: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    u_scale: np.ndarray  # (N·5,): δu = u_scale · y_u
    c: np.ndarray  # (N, 6)
    g: np.ndarray  # (N·6, N·5)
    cost0: float  # the Gauss–Newton cost at y = 0
    lumen_stages: np.ndarray  # stage index of each lumen slack variable
    speed_stages: np.ndarray  # stage index of each speed slack variable


class QpBuilder:
    """The condensed Gauss–Newton QP; what does not change between periods is built once.

    Variables ``y = [δu/σ_u (N·5), s_lumen/σ_s, s_speed/σ_sv]``; cost ``‖r̄ + J y‖² + ρ‖y_s‖²``
    (the objective of :mod:`problem`, linearised); rows: rate limits (N·5), then tip speed
    and lumen rows with a slack each stage that has any. A speed or lumen row enters only
    where the prediction is within ``screen`` of its limit (``|v̄| ≥ screen · v_max``,
    ``‖P(p̄ − c)‖ ≥ screen · r``): the rest cannot become active in one step of the size the
    rate limits allow, and each row costs DAQP's set-up time. Without the linear penalty a
    slack needs no bound (a negative one only tightens its row), so none sits on a bound
    and costs the dual active set an iteration.
    """

    def __init__(self, cfg: MpcConfig, screen: float = 0.5) -> None:
        w = cfg.weights
        n, nu = cfg.horizon, INPUT_DIM
        self.cfg = cfg
        self.screen = screen
        self.n, self.nuu = n, n * nu
        nuu = self.nuu
        self.u_scale = np.tile(cfg.u_sigma(), n)
        self.du_sigma = np.tile(cfg.du_sigma(), n)
        self.du_max = np.tile(cfg.du_max(), n)
        self.diff = np.eye(nuu) - np.eye(nuu, k=-nu)  # u[k] − u[k−1]
        self.j_rate = self.diff * self.u_scale[None, :] / self.du_sigma[:, None]
        # effort (J = I) and smoothness parts of the Hessian do not depend on the state
        self.h_uu = 2.0 * (np.eye(nuu) + self.j_rate.T @ self.j_rate)
        self.a_rate = self.diff * self.u_scale[None, :]
        sqrt_w = np.sqrt(cfg.stage_weights())
        state_sigma = np.array([w.position_m] * 3 + [w.velocity_m_s] * 3)
        self.rows_scale = (sqrt_w[:, None] / state_sigma[None, :]).reshape(-1)  # (N·6,)
        self.u_lo, self.u_hi = cfg.u_lower(), cfg.u_upper()

    def condense(
        self,
        lin: Linearisation,
        *,
        x_bar: np.ndarray,
        u_bar: np.ndarray,
        u_prev: np.ndarray,
    ) -> CondensedQp:
        """Everything of the QP that does not depend on the measured state: the input matrix
        of the condensed prediction, the Hessian, the fixed gradient and cost, the bounds."""
        cfg = self.cfg
        n, nuu = self.n, self.nuu
        nu, nx = INPUT_DIM, STATE_DIM
        # condensing: x[k+1] = f_k + A_k (x[k] − x̄[k]) + B_k δu[k]; the part free of δu
        # (``c``) waits for the measured x[0] (:meth:`CondensedQp.at`)
        g = np.zeros((n, nx, nuu))
        g[0, :, :nu] = lin.b[0]
        for k in range(1, n):
            g[k, :, : k * nu] = lin.a[k] @ g[k - 1, :, : k * nu]
            g[k, :, k * nu : (k + 1) * nu] = lin.b[k]
            if lin.b_prev is not None:
                g[k, :, (k - 1) * nu : k * nu] += lin.b_prev
        g2 = g.reshape(n * nx, nuu) * self.u_scale[None, :]
        j_track = g2 * self.rows_scale[:, None]
        r_effort = ((u_bar - cfg.u_rest()) / cfg.u_sigma()).reshape(-1)
        rate_bar = np.diff(np.vstack([u_prev, u_bar]), axis=0).reshape(-1)
        r_rate = rate_bar / self.du_sigma
        # simple bounds on δu only (the warm start is in bounds: 0 lies inside)
        lo = np.minimum(((self.u_lo - u_bar) / cfg.u_sigma()).reshape(-1), 0.0)
        hi = np.maximum(((self.u_hi - u_bar) / cfg.u_sigma()).reshape(-1), 0.0)
        return CondensedQp(
            f=lin.f,
            a=lin.a,
            x_bar=x_bar,
            g=g2,
            j_track=j_track,
            h_u=self.h_uu + 2.0 * (j_track.T @ j_track),
            f_fixed=2.0 * (r_effort + self.j_rate.T @ r_rate),
            cost_fixed=float(r_effort @ r_effort + r_rate @ r_rate),
            lower=lo,
            upper=hi,
            rate_bar=rate_bar,
        )

    def build_at(
        self,
        condensed: CondensedQp,
        c: np.ndarray,
        *,
        ref: Reference,
        lumen: LumenStages | None,
    ) -> DenseQp:
        """The QP of a condensed preparation whose prediction (at the measured state) is
        ``c`` ``(N, 6)``: tracking terms, the screened soft rows, the assembled matrices."""
        w = self.cfg.weights
        cfg = self.cfg
        nuu = self.nuu
        nx = STATE_DIM
        g2 = condensed.g
        x_ref = np.hstack([ref.position_m, ref.velocity_m_s]).reshape(-1)
        r_track = (c.reshape(-1) - x_ref) * self.rows_scale
        f_u = 2.0 * (condensed.j_track.T @ r_track) + condensed.f_fixed
        cost0 = float(r_track @ r_track) + condensed.cost_fixed
        rate_bar = condensed.rate_bar

        # soft rows: tip speed per axis (both signs) and the lumen, screened
        vmax = cfg.limits.tip_speed_m_s
        v_bar = c[:, 3:]
        near = np.abs(v_bar) >= self.screen * vmax  # (N, 3)
        speed_stages = np.nonzero(near.any(axis=1))[0]
        rows_a: list[np.ndarray] = []
        rows_hi: list[np.ndarray] = []
        slack_rows: list[tuple[list[int], float]] = []  # per slack: its soft rows, its unit
        soft_rows = 0
        lumen_stages = np.zeros(0, dtype=np.int64)
        if lumen is not None:
            off = c[:, :3] - lumen.centre_m
            off -= (off * lumen.tangent).sum(axis=1, keepdims=True) * lumen.tangent
            dist = np.linalg.norm(off, axis=1)
            lumen_stages = np.nonzero((dist >= self.screen * lumen.radius_m) & (dist > 1e-9))[0]
            # ‖P(p − c)‖ ≤ r + s linearised at p̄: nᵀ G y − σ_s y_s ≤ r − ‖P(p̄ − c)‖
            for k in lumen_stages.tolist():
                normal = off[k] / dist[k]
                rows_a.append((normal @ g2[k * nx : k * nx + 3])[None, :])
                rows_hi.append(np.array([lumen.radius_m[k] - dist[k]]))
                slack_rows.append(([soft_rows], -w.slack_m))
                soft_rows += 1
        # |v_i| ≤ v_max + s: only the side the prediction is near (the other is ≥ 1.5 v_max
        # away); one slack per stage for its axes
        for k in speed_stages.tolist():
            axes = np.nonzero(near[k])[0]
            sign = np.sign(v_bar[k, axes])
            rows_a.append(sign[:, None] * g2[k * nx + 3 + axes])
            rows_hi.append(vmax - np.abs(v_bar[k, axes]))
            slack_rows.append((list(range(soft_rows, soft_rows + len(axes))), -w.slack_speed_m_s))
            soft_rows += len(axes)
        n_slack = len(slack_rows)
        nv = nuu + n_slack
        h = np.zeros((nv, nv))
        h[:nuu, :nuu] = condensed.h_u
        h[nuu:, nuu:] = np.eye(n_slack) * (2.0 * w.slack_quadratic)
        f = np.concatenate([f_u, np.zeros(n_slack)])
        # rate limits; always feasible: u[k] = u_prev meets every bound and rate limit
        a = np.zeros((nuu + soft_rows, nv))
        a[:nuu, :nuu] = self.a_rate
        if soft_rows:
            a[nuu:, :nuu] = np.vstack(rows_a)
            for j, (rows, unit) in enumerate(slack_rows):
                a[nuu + np.array(rows), nuu + j] = unit
        upper = np.concatenate([condensed.upper, self.du_max - rate_bar, *rows_hi])
        lower = np.concatenate([condensed.lower, -self.du_max - rate_bar, np.full(soft_rows, -INF)])
        return DenseQp(
            h=h,
            f=f,
            a=a,
            upper=upper,
            lower=lower,
            u_scale=self.u_scale,
            c=c,
            g=g2,
            cost0=cost0,
            lumen_stages=lumen_stages,
            speed_stages=speed_stages,
        )
