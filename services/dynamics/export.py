"""The learned dynamics as plain arrays: the contract between training and the controller.

The MPC cannot call torch inside its solver, and should not need to. Training
(:mod:`bris.services.dynamics`) exports the residual network ``f(x, z, u)`` as a
:class:`ResidualMlp` (weights, activation, normalisation) and the TCN encoder as a callable
``encode(history) -> z``; the controller rebuilds ``f`` in CasADi or numpy from the arrays.

State and input, in the rig frame, SI units:

- ``x = [p (3), v (3)]``: tip position (m) and velocity (m/s, finite differences at 50 Hz);
- ``u = [τ_up, τ_right, τ_down, τ_left, v_ins]``: four tendon torques (N·m, a tendon only
  pulls: ≥ 0) and the FOB insertion velocity (m/s). The paper's fifth input is an insertion
  torque, but the rig's insertion axis is a stepper-driven lead screw under position/velocity
  control: the quantity the real driver can command, and the simulator's lead screw takes,
  is a velocity (:class:`bris.schemas.messages.LinearAxisCommand`, mode ``velocity``);
- ``z ∈ R^16``: the latent of the last ``L = 6`` backbone frames, held over the horizon.

The step is residual: ``x⁺ = x + dx_mean + dx_std · MLP([(x − x_mean)/x_std, z,
(u − u_mean)/u_std])``, hidden layers with ``activation``, the last layer linear.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

STATE_DIM = 6
INPUT_DIM = 5
LATENT_DIM = 16
HISTORY_FRAMES = 6
BACKBONE_POINTS = 48
#: Index of the insertion velocity in ``u``; the tendon torques come before it.
INSERTION_INPUT = 4
TENDON_INPUTS = slice(0, 4)

Activation = Literal["tanh", "relu", "silu"]
#: ``encode(history_m)``: history ``(HISTORY_FRAMES, BACKBONE_POINTS, 3)`` in m → ``z``.
Encoder = Callable[[np.ndarray], np.ndarray]


def _activate(name: Activation, h: np.ndarray) -> np.ndarray:
    out: np.ndarray
    if name == "tanh":
        out = np.tanh(h)
    elif name == "relu":
        out = np.maximum(h, 0.0)
    else:
        out = h / (1.0 + np.exp(-h))  # silu
    return out


@dataclass(frozen=True)
class ResidualMlp:
    """``f(x, z, u) → x⁺`` as arrays; layer ``i`` maps ``weights[i] @ h + biases[i]``."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: Activation
    x_mean: np.ndarray
    x_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    dx_mean: np.ndarray
    dx_std: np.ndarray
    dt_s: float = 0.02

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("one bias per weight matrix, at least one layer")
        if self.weights[0].shape[1] != STATE_DIM + LATENT_DIM + INPUT_DIM:
            raise ValueError(f"first layer takes {self.weights[0].shape[1]} inputs, not 27")
        if self.weights[-1].shape[0] != STATE_DIM:
            raise ValueError("last layer must output the 6-d state increment")
        for w, b, w_next in zip(self.weights, self.biases, (*self.weights[1:], None), strict=True):
            if b.shape != (w.shape[0],) or (w_next is not None and w_next.shape[1] != w.shape[0]):
                raise ValueError("layer shapes do not chain")
        for name, size in (("x", STATE_DIM), ("u", INPUT_DIM), ("dx", STATE_DIM)):
            for part in ("mean", "std"):
                if getattr(self, f"{name}_{part}").shape != (size,):
                    raise ValueError(f"{name}_{part} must have shape ({size},)")

    def predict(self, x: np.ndarray, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The next state; rows of ``x``, ``z``, ``u`` are a batch (or single vectors)."""
        h = np.concatenate(
            [(x - self.x_mean) / self.x_std, z, (u - self.u_mean) / self.u_std], axis=-1
        )
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w.T + b
            if i < last:
                h = _activate(self.activation, h)
        result: np.ndarray = x + self.dx_mean + self.dx_std * h
        return result


def random_residual_mlp(
    seed: int = 0, hidden: tuple[int, ...] = (128, 128), activation: Activation = "tanh"
) -> ResidualMlp:
    """An untrained network of the real shape, for controller tests that need no training."""
    rng = np.random.default_rng(seed)
    sizes = (STATE_DIM + LATENT_DIM + INPUT_DIM, *hidden, STATE_DIM)
    weights = tuple(
        rng.normal(0.0, 1.0 / np.sqrt(n_in), size=(n_out, n_in))
        for n_in, n_out in itertools.pairwise(sizes)
    )
    biases = tuple(np.zeros(n_out) for n_out in sizes[1:])
    return ResidualMlp(
        weights=weights,
        biases=biases,
        activation=activation,
        x_mean=np.zeros(STATE_DIM),
        x_std=np.array([0.01, 0.01, 0.01, 0.02, 0.02, 0.02]),
        u_mean=np.zeros(INPUT_DIM),
        u_std=np.array([0.05, 0.05, 0.05, 0.05, 0.005]),
        dx_mean=np.zeros(STATE_DIM),
        dx_std=np.full(STATE_DIM, 1e-4),
    )
