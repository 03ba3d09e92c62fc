"""The optimal-control problem both solvers solve: weights, limits, references, the lumen.

Over the horizon ``k = 0 … N−1`` (``N = horizon``, ``dt_s`` apart) the controller chooses
inputs ``u[k] = [τ_up, τ_right, τ_down, τ_left, v_ins]`` and minimises, with
``x[k+1] = f(x[k], z, u[k])`` the learned step and ``z`` held,

``Σ_{k=1..N} w_k (‖(p[k] − p_ref[k]) / σ_p‖² + ‖(v[k] − v_ref[k]) / σ_v‖²)``  (stage and,
with ``w_N = terminal_weight``, terminal tracking cost)
``+ Σ_k ‖(u[k] − u_rest) / σ_u‖² + ‖(u[k] − u[k−1]) / σ_du‖²``  (effort and smoothness;
``u[−1]`` the command applied last, ``u_rest`` = pretension and no insertion)
``+ Σ_k ρ (s_lumen[k]/σ_s)² + ρ (s_speed[k]/σ_sv)²``  (soft limits, quadratic penalty)

subject to ``0 ≤ τ ≤ τ_max`` (a tendon only pulls), ``|v_ins| ≤ v_ins_max``, rate limits
``|u[k] − u[k−1]| ≤ du_max``, the tip-speed limit ``|v[k]_i| ≤ v_max + s_speed[k]`` per
axis, and, where the airway centreline is known, the keep-in-lumen constraint
``‖(I − t tᵀ)(p[k] − c[k])‖ ≤ r[k] − margin + s_lumen[k]`` with ``c``, ``t``, ``r`` the
centreline point nearest to the predicted tip, its tangent and the lumen radius there.
Slacks ``s ≥ 0`` keep the problem feasible when the tip is already outside (or too fast).

Every term is dimensionless (σ are the tolerated errors), so the weights read as units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class MpcWeights(BaseModel):
    """σ: the error counted as one unit of cost; ``terminal_weight`` multiplies stage N."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: `bris mpc track` tracks better in the trachea with 0.5 mm, σ_du 0.03 N·m and ρ 400,
    #: but one RTI step then lands far from the converged optimum (`bris bench mpc` cost
    #: gap ≈ 1 against ≤ 0.05): docs/control.md. The defaults keep the benchmark's goals.
    position_m: float = Field(default=0.001, gt=0.0, le=0.1)
    velocity_m_s: float = Field(default=0.005, gt=0.0, le=1.0)
    terminal_weight: float = Field(default=3.0, ge=1.0, le=100.0)
    #: 0.1 N·m (was 0.5): at 0.5 effort was nearly free against tracking and the MPC pulled
    #: antagonistic tendons together (all four at the 0.15 N·m clamp in a recorded trial),
    #: which bends nothing and adds friction; it also brings one RTI step nearer the optimum
    #: (`bris bench mpc` cost gap 0.027 → 0.009).
    torque_nm: float = Field(default=0.1, gt=0.0, le=10.0, description="effort about pretension")
    insertion_m_s: float = Field(default=0.02, gt=0.0, le=1.0, description="effort")
    torque_rate_nm: float = Field(default=0.01, gt=0.0, le=1.0, description="per period")
    insertion_rate_m_s: float = Field(default=0.005, gt=0.0, le=1.0, description="per period")
    slack_m: float = Field(default=0.0005, gt=0.0, le=0.01, description="lumen slack unit")
    slack_speed_m_s: float = Field(default=0.005, gt=0.0, le=0.1, description="speed slack unit")
    slack_quadratic: float = Field(default=100.0, gt=0.0, le=1e6, description="ρ")


class MpcLimits(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    tendon_max_nm: float = Field(
        default=0.25, gt=0.0, le=4.0, description="XM430: ≤ 4.2 N·m; the training data: ≤ 0.25"
    )
    pretension_nm: float = Field(default=0.02, ge=0.0, le=0.2, description="rest and fallback")
    insertion_max_m_s: float = Field(default=0.01, gt=0.0, le=0.05, description="lead screw")
    tendon_rate_nm_s: float = Field(default=2.0, gt=0.0, le=50.0)
    insertion_accel_m_s2: float = Field(default=0.5, gt=0.0, le=10.0)
    tip_speed_m_s: float = Field(default=0.03, gt=0.0, le=0.5, description="per axis")
    lumen_margin_m: float = Field(default=0.002, ge=0.0, le=0.01, description="from the wall")


class MpcConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    horizon: int = Field(default=10, ge=2, le=50)
    dt_s: float = Field(default=0.02, gt=0.0, le=0.2)
    weights: MpcWeights = Field(default_factory=MpcWeights)
    limits: MpcLimits = Field(default_factory=MpcLimits)
    disturbance_gain: float = Field(
        default=0.1,
        ge=0.0,
        le=1.0,
        description="offset-free tracking: low-pass gain of the one-step prediction error "
        "added to every predicted step (0 = off)",
    )
    disturbance_max_m: float = Field(default=0.0005, gt=0.0, le=0.01, description="per step")
    #: The learned model's tendon effect points the wrong way in ≈ 40 % of its validation
    #: states (projected on each tendon's side of the image, docs/control.md "Input prior"):
    #: where the camera frame is known, each tendon's one-step effect along its own side is
    #: raised to at least this (m of tip travel per N·m, per step; 0 = off).
    tendon_gain_floor_m_nm: float = Field(default=0.008, ge=0.0, le=0.05)

    def u_lower(self) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 0.0, -self.limits.insertion_max_m_s])

    def u_upper(self) -> np.ndarray:
        lim = self.limits
        return np.array([lim.tendon_max_nm] * 4 + [lim.insertion_max_m_s])

    def du_max(self) -> np.ndarray:
        lim = self.limits
        return np.array(
            [lim.tendon_rate_nm_s * self.dt_s] * 4 + [lim.insertion_accel_m_s2 * self.dt_s]
        )

    def u_rest(self) -> np.ndarray:
        """Pretension on every tendon, no insertion: the effort's zero and the fallback."""
        return np.array([self.limits.pretension_nm] * 4 + [0.0])

    def u_sigma(self) -> np.ndarray:
        w = self.weights
        return np.array([w.torque_nm] * 4 + [w.insertion_m_s])

    def du_sigma(self) -> np.ndarray:
        w = self.weights
        return np.array([w.torque_rate_nm] * 4 + [w.insertion_rate_m_s])

    def stage_weights(self) -> np.ndarray:
        """``w_k`` for k = 1..N (the last one terminal)."""
        w = np.ones(self.horizon)
        w[-1] = self.weights.terminal_weight
        return w


@dataclass(frozen=True)
class Lumen:
    """A known airway centreline: points ``(K, 3)``, unit tangents, lumen radii (m)."""

    centre_m: np.ndarray
    tangent: np.ndarray
    radius_m: np.ndarray

    @staticmethod
    def from_centreline(centre_m: np.ndarray, radius_m: np.ndarray) -> Lumen:
        centre = np.asarray(centre_m, dtype=float)
        radius = np.asarray(radius_m, dtype=float)
        if centre.ndim != 2 or centre.shape[1] != 3 or len(centre) < 2:
            raise ValueError("a centreline is at least 2 points of 3 coordinates")
        if radius.shape != (len(centre),) or np.any(radius <= 0.0):
            raise ValueError("one positive radius per centreline point")
        tangent = np.gradient(centre, axis=0)
        norms = np.linalg.norm(tangent, axis=1, keepdims=True)
        if np.any(norms < 1e-12):
            raise ValueError("centreline has repeated points")
        return Lumen(centre, tangent / norms, radius)

    def nearest(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each point: the nearest centreline point, its tangent, the radius there."""
        d2 = ((points_m[:, None, :] - self.centre_m[None, :, :]) ** 2).sum(axis=2)
        j = np.argmin(d2, axis=1)
        return self.centre_m[j], self.tangent[j], self.radius_m[j]


@dataclass(frozen=True)
class LumenStages:
    """The lumen constraint's data per stage k = 1..N (fixed for one solve)."""

    centre_m: np.ndarray  # (N, 3)
    tangent: np.ndarray  # (N, 3)
    radius_m: np.ndarray  # (N,): the radius less the margin


def lumen_stages(lumen: Lumen, predicted_m: np.ndarray, margin_m: float) -> LumenStages:
    c, t, r = lumen.nearest(predicted_m)
    return LumenStages(c, t, np.maximum(r - margin_m, 1e-4))


@dataclass(frozen=True)
class Reference:
    """Tip reference over the horizon, stages k = 1..N, in the model's (rig) frame."""

    position_m: np.ndarray  # (N, 3)
    velocity_m_s: np.ndarray  # (N, 3)

    @staticmethod
    def hold(position_m: np.ndarray, horizon: int) -> Reference:
        return Reference(np.tile(position_m, (horizon, 1)), np.zeros((horizon, 3)))
