"""The learned step ``f(x, z, u)`` in numpy, with its Jacobians by hand, batched.

The real-time iteration needs ``A = ∂f/∂x`` and ``B = ∂f/∂u`` at every stage of the
horizon each period. Through CasADi MX that linearisation costs ≈ 1.9 ms here; the same
chain rule in numpy over a batch of stages costs ≈ 0.1 ms (DESIGN.md "Budgets"). The
rollout is sequential (stage k + 1 needs stage k), the Jacobians are one batched pass.

The network (:class:`~bris.services.dynamics.export.ResidualMlp`):
``x⁺ = x + dx_mean + dx_std · MLP([(x − x_mean)/x_std, z, (u − u_mean)/u_std])``.
:mod:`bris.services.mpc.symbolic` builds the very same function in CasADi; a unit test checks
these Jacobians against CasADi's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bris.services.dynamics.export import INPUT_DIM, LATENT_DIM, STATE_DIM, ResidualMlp


def _act(name: str, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Activation and its derivative, elementwise."""
    if name == "tanh":
        h = np.tanh(a)
        return h, 1.0 - h * h
    if name == "relu":
        return np.maximum(a, 0.0), (a > 0.0).astype(a.dtype)
    sig = 1.0 / (1.0 + np.exp(-a))  # silu
    return a * sig, sig * (1.0 + a * (1.0 - sig))


@dataclass(frozen=True)
class Linearisation:
    """The model at stages k = 0..N−1: ``f(x̄[k], z, ū[k])`` and its Jacobians there."""

    f: np.ndarray  # (N, 6)
    a: np.ndarray  # (N, 6, 6): ∂f/∂x
    b: np.ndarray  # (N, 6, 5): ∂f/∂u
    #: (6, 5): ∂x[k+1]/∂u[k−1], the same at every stage k ≥ 1, where a step also depends
    #: on the input before (the tendon prior's correction; None: none). Stage 0's input
    #: before is u_prev, a constant.
    b_prev: np.ndarray | None = None


class NumpyModel:
    """Forward passes and Jacobians of one :class:`ResidualMlp` for one latent ``z``.

    The latent's contribution to the first layer is folded into its bias once per period
    (``set_latent``): ``z`` is held over the horizon, so every stage shares it. The batched
    linearisation runs in float32 (numpy's float32 GEMM and tanh are 2–5× faster here; the
    Jacobians feed a QP, where 1e-7 relative error is far below the model's own); the
    rollout, which the cost and the reference solver use, stays in float64.
    """

    def __init__(self, mlp: ResidualMlp) -> None:
        self.mlp = mlp
        w0 = mlp.weights[0]
        # first layer split by input block; x and u normalisation folded into the weights
        w0x = w0[:, :STATE_DIM] / mlp.x_std[None, :]
        self._w0z = w0[:, STATE_DIM : STATE_DIM + LATENT_DIM]
        w0u = w0[:, STATE_DIM + LATENT_DIM :] / mlp.u_std[None, :]
        self._b0 = mlp.biases[0] - w0x @ mlp.x_mean - w0u @ mlp.u_mean
        self._w0xu = np.ascontiguousarray(np.hstack([w0x, w0u]))
        self._w0xu_t = np.ascontiguousarray(self._w0xu.T)
        self._hidden_w = [np.ascontiguousarray(w) for w in mlp.weights[1:]]
        self._hidden_wt = [np.ascontiguousarray(w.T) for w in mlp.weights[1:]]
        self._hidden_b = list(mlp.biases[1:])
        f32 = np.float32
        self._w0xu32 = self._w0xu.astype(f32)
        self._w0xu_t32 = self._w0xu_t.astype(f32)
        self._hidden_w32 = [w.astype(f32) for w in self._hidden_w]
        self._hidden_wt32 = [w.astype(f32) for w in self._hidden_wt]
        self._hidden_b32 = [b.astype(f32) for b in self._hidden_b]
        self._scale = mlp.dx_std
        self._offset = mlp.dx_mean
        self._act = mlp.activation
        self._bias0 = self._b0.copy()
        self._bias0_32 = self._bias0.astype(f32)

    def set_latent(self, z: np.ndarray) -> None:
        if z.shape != (LATENT_DIM,):
            raise ValueError(f"latent must have shape ({LATENT_DIM},), got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError("latent is not finite")
        self._bias0 = self._b0 + self._w0z @ z
        self._bias0_32 = self._bias0.astype(np.float32)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, z, u)`` for the latent set last; rows are a batch (or single vectors)."""
        a = np.concatenate([x, u], axis=-1) @ self._w0xu_t + self._bias0
        h = _act(self._act, a)[0]
        last = len(self._hidden_w) - 1
        for i, (wt, b) in enumerate(zip(self._hidden_wt, self._hidden_b, strict=True)):
            a = h @ wt + b
            h = a if i == last else _act(self._act, a)[0]
        out: np.ndarray = x + self._offset + self._scale * h
        return out

    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States ``(N + 1, 6)`` from ``x0`` under inputs ``u`` ``(N, 5)``."""
        xs = np.empty((len(u) + 1, STATE_DIM))
        xs[0] = x0
        for k in range(len(u)):
            xs[k + 1] = self.step(xs[k], u[k])
        return xs

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        """``f``, ``∂f/∂x`` and ``∂f/∂u`` at every row of ``x`` ``(N, 6)``, ``u`` ``(N, 5)``:
        one batched forward pass that keeps the activation derivatives, then the chain rule
        ``J = I + dx_std · W_L · diag(d_{L−1}) · … · W_1 · diag(d_0) · W_0``, left to right
        (6 rows wide) as 2-D products over the whole batch."""
        n = len(x)
        f32 = np.float32
        a = np.concatenate([x, u], axis=-1).astype(f32) @ self._w0xu_t32 + self._bias0_32
        h, d = _act(self._act, a)
        derivs = [d]
        last = len(self._hidden_w32) - 1
        for i, (wt, b) in enumerate(zip(self._hidden_wt32, self._hidden_b32, strict=True)):
            a = h @ wt + b
            if i < last:
                h, d = _act(self._act, a)
                derivs.append(d)
            else:
                h = a
        f_next = x + self._offset + self._scale * h.astype(np.float64)
        width = self._hidden_w32[-1].shape[1]
        j = (derivs[-1][:, None, :] * self._hidden_w32[-1][None]).reshape(n * STATE_DIM, width)
        for w, dk in zip(self._hidden_w32[-2::-1], derivs[-2::-1], strict=True):
            j = ((j @ w).reshape(n, STATE_DIM, -1) * dk[:, None, :]).reshape(n * STATE_DIM, -1)
        jac = (j @ self._w0xu32).reshape(n, STATE_DIM, STATE_DIM + INPUT_DIM).astype(np.float64)
        jac *= self._scale[None, :, None]
        jac[:, :, :STATE_DIM] += np.eye(STATE_DIM)[None]
        return Linearisation(f=f_next, a=jac[:, :, :STATE_DIM], b=jac[:, :, STATE_DIM:])
