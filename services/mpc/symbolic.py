"""The same model and problem in CasADi: the reference (IPOPT) solve and derivative checks.

:func:`casadi_step` rebuilds ``f(x, z, u)`` of a :class:`ResidualMlp` as a CasADi SX
function, the exact function :class:`~bris.services.mpc.model.NumpyModel` evaluates;
CasADi's algorithmic derivatives of it check the hand-written numpy Jacobians (a unit test).
:class:`IpoptSolver` is the full nonlinear solve of the problem of
:mod:`bris.services.mpc.problem` (single shooting over the inputs, the slacks explicit,
exact Hessian), which ``bris bench mpc`` compares the real-time iteration against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from bris.services.dynamics.export import INPUT_DIM, LATENT_DIM, STATE_DIM, ResidualMlp
from bris.services.mpc.problem import LumenStages, MpcConfig, Reference

#: A lumen "radius" that no prediction reaches: how a solve without a lumen is posed.
NO_LUMEN_RADIUS_M = 10.0


def _activation(name: str, a: ca.SX) -> ca.SX:
    if name == "tanh":
        return ca.tanh(a)
    if name == "relu":
        return ca.fmax(a, 0.0)
    return a / (1.0 + ca.exp(-a))  # silu


def casadi_step(mlp: ResidualMlp) -> ca.Function:
    """``f(x, z, u) → x⁺`` as a CasADi SX function of the network's arrays."""
    x = ca.SX.sym("x", STATE_DIM)
    z = ca.SX.sym("z", LATENT_DIM)
    u = ca.SX.sym("u", INPUT_DIM)
    h = ca.vertcat((x - mlp.x_mean) / mlp.x_std, z, (u - mlp.u_mean) / mlp.u_std)
    last = len(mlp.weights) - 1
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases, strict=True)):
        h = ca.mtimes(ca.DM(w), h) + ca.DM(b)
        if i < last:
            h = _activation(mlp.activation, h)
    out = x + ca.DM(mlp.dx_mean) + ca.DM(mlp.dx_std) * h
    return ca.Function("f", [x, z, u], [out], ["x", "z", "u"], ["x_next"])


@dataclass(frozen=True)
class IpoptResult:
    u: np.ndarray  # (N, 5)
    cost: float
    success: bool
    iterations: int
    status: str


class IpoptSolver:
    """The full nonlinear problem, solved to convergence by IPOPT (warm-started)."""

    def __init__(
        self,
        mlp: ResidualMlp,
        config: MpcConfig,
        tol: float = 1e-8,
        max_iter: int = 200,
        hessian: str = "exact",
    ) -> None:
        cfg, w = config, config.weights
        n, nu = cfg.horizon, INPUT_DIM
        self.config = config
        f = casadi_step(mlp)
        u = ca.MX.sym("u", nu, n)
        s_l = ca.MX.sym("s_l", n)
        s_v = ca.MX.sym("s_v", n)
        x0 = ca.MX.sym("x0", STATE_DIM)
        z = ca.MX.sym("z", LATENT_DIM)
        u_prev = ca.MX.sym("u_prev", nu)
        p_ref = ca.MX.sym("p_ref", 3, n)
        v_ref = ca.MX.sym("v_ref", 3, n)
        c_l = ca.MX.sym("c_l", 3, n)
        t_l = ca.MX.sym("t_l", 3, n)
        r_l = ca.MX.sym("r_l", n)
        c_prior = ca.MX.sym("c_prior", STATE_DIM, nu)  # TendonPrior's C (0: none)
        stage_w = cfg.stage_weights()
        u_rest, u_sigma, du_sigma = cfg.u_rest(), cfg.u_sigma(), cfg.du_sigma()
        vmax = cfg.limits.tip_speed_m_s
        xs = ca.MX.sym("x", STATE_DIM, n)  # multiple shooting: the states are variables
        cost = 0
        g = []
        lbg: list[float] = []
        ubg: list[float] = []
        du_max = cfg.du_max()
        for k in range(n):
            uk = u[:, k]
            before = u_prev if k == 0 else u[:, k - 1]
            x = xs[:, k]
            step = f(x0 if k == 0 else xs[:, k - 1], z, uk) + ca.mtimes(c_prior, uk - before)
            g.append(step - x)
            lbg += [0.0] * STATE_DIM
            ubg += [0.0] * STATE_DIM
            ep = (x[:3] - p_ref[:, k]) / w.position_m
            ev = (x[3:] - v_ref[:, k]) / w.velocity_m_s
            cost += stage_w[k] * (ca.sumsqr(ep) + ca.sumsqr(ev))
            cost += ca.sumsqr((uk - u_rest) / u_sigma) + ca.sumsqr((uk - before) / du_sigma)
            cost += w.slack_quadratic * (
                (s_l[k] / w.slack_m) ** 2 + (s_v[k] / w.slack_speed_m_s) ** 2
            )
            g.append(uk - before)
            lbg += list(-du_max)
            ubg += list(du_max)
            # tip speed per axis: |v_i| ≤ v_max + s_v
            g.append(x[3:] - s_v[k])
            lbg += [-ca.inf] * 3
            ubg += [vmax] * 3
            g.append(x[3:] + s_v[k])
            lbg += [-vmax] * 3
            ubg += [ca.inf] * 3
            # keep-in-lumen: ‖(I − t tᵀ)(p − c)‖ ≤ r + s_l (smoothed norm)
            off = x[:3] - c_l[:, k]
            off = off - ca.dot(off, t_l[:, k]) * t_l[:, k]
            g.append(ca.sqrt(ca.sumsqr(off) + 1e-12) - r_l[k] - s_l[k])
            lbg.append(-ca.inf)
            ubg.append(0.0)
        params = ca.vertcat(
            x0,
            z,
            u_prev,
            ca.vec(p_ref),
            ca.vec(v_ref),
            ca.vec(c_l),
            ca.vec(t_l),
            r_l,
            ca.vec(c_prior),
        )
        dec = ca.vertcat(ca.vec(u), s_l, s_v, ca.vec(xs))
        self._model = f
        nlp: dict[str, Any] = {"x": dec, "p": params, "f": cost, "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": tol,
            "ipopt.max_iter": max_iter,
            "ipopt.sb": "yes",
            "ipopt.warm_start_init_point": "yes",
            "ipopt.hessian_approximation": hessian,
        }
        self._solver = ca.nlpsol("mpc_ipopt", "ipopt", nlp, opts)
        free = np.full(STATE_DIM * n, np.inf)
        lo = np.concatenate([np.tile(cfg.u_lower(), n), np.zeros(2 * n), -free])
        hi = np.concatenate([np.tile(cfg.u_upper(), n), np.full(2 * n, np.inf), free])
        self._lbx, self._ubx = lo, hi
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._n = n

    def solve(
        self,
        x0: np.ndarray,
        z: np.ndarray,
        *,
        u_prev: np.ndarray,
        ref: Reference,
        lumen: LumenStages | None,
        guess: np.ndarray,
        correction: np.ndarray | None = None,
    ) -> IpoptResult:
        """Solve from the input sequence ``guess`` ``(N, 5)``; ``correction``: a
        :class:`~bris.services.mpc.rti.TendonPrior`'s ``C`` in the model (None: none)."""
        n = self._n
        cfg = self.config
        u_prev = np.clip(u_prev, cfg.u_lower(), cfg.u_upper())
        if lumen is None:
            c = np.zeros((n, 3))
            t = np.tile([1.0, 0.0, 0.0], (n, 1))
            r = np.full(n, NO_LUMEN_RADIUS_M)
        else:
            c, t, r = lumen.centre_m, lumen.tangent, lumen.radius_m
        p = np.concatenate(
            [
                x0,
                z,
                u_prev,
                ref.position_m.reshape(-1),
                ref.velocity_m_s.reshape(-1),
                c.reshape(-1),
                t.reshape(-1),
                r,
                (np.zeros((STATE_DIM, INPUT_DIM)) if correction is None else correction).reshape(
                    -1, order="F"
                ),  # ca.vec stacks columns
            ]
        )
        u_init = np.clip(guess, cfg.u_lower(), cfg.u_upper())
        states = [x0]
        for k in range(n):  # roll the guess out: a feasible start for the states
            x_next = np.array(self._model(states[-1], z, u_init[k])).reshape(-1)
            if correction is not None:
                x_next = x_next + correction @ (u_init[k] - (u_prev if k == 0 else u_init[k - 1]))
            states.append(x_next)
        x_init = np.concatenate([u_init.reshape(-1), np.zeros(2 * n), np.concatenate(states[1:])])
        args: dict[str, Any] = {
            "x0": x_init,
            "p": p,
            "lbx": self._lbx,
            "ubx": self._ubx,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        out: dict[str, Any] = self._solver(**args)
        stats = self._solver.stats()
        u = np.array(out["x"]).reshape(-1)[: n * INPUT_DIM].reshape(n, INPUT_DIM)
        return IpoptResult(
            u=u,
            cost=float(out["f"]),
            success=bool(stats.get("success", False)),
            iterations=int(stats.get("iter_count", 0)),
            status=str(stats.get("return_status", "")),
        )
