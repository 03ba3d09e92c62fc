"""Baselines the learned model is measured against (numpy only).

- ``linear``: least squares (ridge) on the training transitions, ``x⁺ − x = [x, u, 1] θ``.
- ``constant_curvature``: the textbook kinematic model of a tendon-driven section. The
  articulation section (45 mm) bends as one circular arc of angles ``θ_ud = k_ud ·
  g(τ_up − τ_down)`` and ``θ_rl = k_rl · g(τ_right − τ_left)`` (``g`` a dead band ``δ``
  for the cables' slack and friction), the rigid tip (15 mm) straight on from it; the base
  frame is read from the backbone now (the point 60 mm behind the tip and the shaft's
  tangent there; lateral = the airway frame's y made normal to it) and moves along that
  tangent by the insertion velocity. It is quasi-static and used differentially: the tip
  moves from where it is by the change of the arc's tip between the last and the new
  torques. ``k_ud, k_rl, δ`` are fitted to the training sessions by search.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bris.services.dynamics.dataset import DT_S, Session
from bris.services.dynamics.export import BACKBONE_POINTS

TIP_LENGTH_M = 0.015
ARTICULATION_LENGTH_M = 0.045
#: Backbone length the sensor covers (m), proximal -> distal over 48 points.
SENSED_LENGTH_M = 0.10


def fit_linear(sessions: Sequence[Session], ridge: float = 1e-6) -> np.ndarray:
    """``θ`` (12, 6) with ``x⁺ = x + [x, u, 1] @ θ``; inputs scaled for conditioning."""
    xs = np.concatenate([s.states[:-1] for s in sessions])
    us = np.concatenate([s.u for s in sessions])
    dx = np.concatenate([np.diff(s.states, axis=0) for s in sessions])
    features = np.concatenate([xs, us, np.ones((len(xs), 1))], axis=1)
    scale = np.maximum(features.std(axis=0), 1e-9)
    scale[-1] = 1.0
    a = features / scale
    theta = np.linalg.solve(a.T @ a + ridge * len(a) * np.eye(a.shape[1]), a.T @ dx)
    out: np.ndarray = theta / scale[:, None]
    return out


def predict_linear(theta: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    features = np.concatenate([x, u, np.ones((*x.shape[:-1], 1))], axis=-1)
    out: np.ndarray = x + features @ theta
    return out


@dataclass(frozen=True)
class CcFrame:
    """The bending section's base now, per sample: point and frame (tangent, up, right)."""

    base_m: np.ndarray  # (N, 3)
    tangent: np.ndarray  # (N, 3)
    up: np.ndarray  # (N, 3)
    right: np.ndarray  # (N, 3)


def cc_frame(backbone_m: np.ndarray) -> CcFrame:
    """From backbones (N, 48, 3): the base 60 mm behind the tip and its frame."""
    spacing = SENSED_LENGTH_M / (BACKBONE_POINTS - 1)
    base_index = (BACKBONE_POINTS - 1) - (TIP_LENGTH_M + ARTICULATION_LENGTH_M) / spacing
    lo = int(np.floor(base_index))
    frac = base_index - lo
    base = (1 - frac) * backbone_m[:, lo] + frac * backbone_m[:, lo + 1]
    tangent = backbone_m[:, lo + 1] - backbone_m[:, max(lo - 4, 0)]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    lateral = np.array([0.0, 1.0, 0.0])
    right = lateral - (tangent @ lateral)[:, None] * tangent
    norm = np.linalg.norm(right, axis=1, keepdims=True)
    fallback = np.cross(tangent, np.array([0.0, 0.0, 1.0]))
    right = np.where(norm > 1e-6, right / np.maximum(norm, 1e-12), fallback)
    up = np.cross(tangent, right)
    return CcFrame(base, tangent, up, right)


def _deadband(value: np.ndarray, width: float) -> np.ndarray:
    out: np.ndarray = np.sign(value) * np.maximum(np.abs(value) - width, 0.0)
    return out


def cc_tip(frame: CcFrame, u: np.ndarray, params: np.ndarray) -> np.ndarray:
    """The arc's tip for torques ``u`` (N, 5) in the base frame; params (k_ud, k_rl, δ)."""
    k_ud, k_rl, width = (float(p) for p in params)
    a = k_ud * _deadband(u[:, 0] - u[:, 2], width)
    b = k_rl * _deadband(u[:, 1] - u[:, 3], width)
    theta = np.hypot(a, b)
    safe = np.maximum(theta, 1e-9)
    direction = (a / safe)[:, None] * frame.up + (b / safe)[:, None] * frame.right
    small = theta < 1e-6
    along = np.where(small, 1.0, np.sin(safe) / safe)
    across = np.where(small, 0.5 * theta, (1.0 - np.cos(safe)) / safe)
    arc = ARTICULATION_LENGTH_M * (along[:, None] * frame.tangent + across[:, None] * direction)
    tip = TIP_LENGTH_M * (
        np.cos(theta)[:, None] * frame.tangent + np.sin(theta)[:, None] * direction
    )
    out: np.ndarray = frame.base_m + arc + tip
    return out


def cc_rollout(
    frame: CcFrame,
    x0: np.ndarray,
    u_prev: np.ndarray,
    u_seq: np.ndarray,
    params: np.ndarray,
) -> np.ndarray:
    """States (N, H, 6) over the horizon from ``x0`` (N, 6) for inputs ``u_seq`` (N, H, 5)."""
    anchor = cc_tip(frame, u_prev, params)
    horizon = u_seq.shape[1]
    out = np.empty((x0.shape[0], horizon, 6))
    travel = np.zeros(x0.shape[0])
    last = x0[:, :3]
    for k in range(horizon):
        travel = travel + u_seq[:, k, 4] * DT_S
        p = x0[:, :3] + cc_tip(frame, u_seq[:, k], params) - anchor
        p = p + travel[:, None] * frame.tangent
        out[:, k, :3] = p
        out[:, k, 3:] = (p - last) / DT_S
        last = p
    return out


def fit_cc(
    frame: CcFrame, x0: np.ndarray, u_prev: np.ndarray, u_seq: np.ndarray, p_true: np.ndarray
) -> np.ndarray:
    """``(k_ud, k_rl, δ)`` minimising the tip error over the horizon (coordinate search)."""

    def error(params: np.ndarray) -> float:
        pred = cc_rollout(frame, x0, u_prev, u_seq, params)[:, :, :3]
        return float(np.mean(np.sum((pred - p_true) ** 2, axis=-1)))

    gains = np.linspace(-40.0, 40.0, 33)
    widths = np.array([0.0, 0.02, 0.04, 0.06, 0.08])
    best = np.array([0.0, 0.0, 0.04])
    best_error = error(best)
    for _ in range(2):
        for axis, grid in ((0, gains), (1, gains), (2, widths)):
            for value in grid:
                trial = best.copy()
                trial[axis] = value
                e = error(trial)
                if e < best_error:
                    best, best_error = trial, e
    return best
