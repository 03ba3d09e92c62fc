"""The NMPC's real-time iteration: derivatives, cost decrease, limits, the soft lumen."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from bris.services.dynamics.export import ResidualMlp, random_residual_mlp
from bris.services.mpc.model import NumpyModel
from bris.services.mpc.problem import Lumen, MpcConfig, Reference, lumen_stages
from bris.services.mpc.rti import RtiSolver, objective
from bris.services.mpc.symbolic import casadi_step


def _mlp(
    activation: str = "tanh", seed: int = 3, hidden: tuple[int, ...] = (32, 32)
) -> ResidualMlp:
    """A small untrained net with steps of about a millimetre, so inputs move the tip."""
    mlp = random_residual_mlp(seed, hidden=hidden, activation=activation)  # type: ignore[arg-type]
    return dataclasses.replace(mlp, dx_std=np.array([1e-3, 1e-3, 1e-3, 0.02, 0.02, 0.02]))


def _model(mlp: ResidualMlp, z: np.ndarray | None = None) -> NumpyModel:
    model = NumpyModel(mlp)
    model.set_latent(np.zeros(16) if z is None else z)
    return model


@pytest.mark.parametrize("activation", ["tanh", "silu"])
def test_numpy_jacobians_match_casadi(activation: str) -> None:
    mlp = _mlp(activation)
    rng = np.random.default_rng(1)
    z = rng.normal(size=16)
    model = _model(mlp, z)
    x = rng.normal(scale=0.01, size=(10, 6))
    u = np.abs(rng.normal(scale=0.05, size=(10, 5)))
    lin = model.linearise(x, u)
    f = casadi_step(mlp)
    xs, zs, us = ca.SX.sym("x", 6), ca.SX.sym("z", 16), ca.SX.sym("u", 5)
    out = f(xs, zs, us)
    jac = ca.Function("j", [xs, zs, us], [ca.jacobian(out, xs), ca.jacobian(out, us)])
    for k in range(10):
        a_ref, b_ref = (np.array(m) for m in jac(x[k], z, u[k]))
        np.testing.assert_allclose(lin.a[k], a_ref, atol=1e-6, rtol=1e-4)
        np.testing.assert_allclose(lin.b[k], b_ref, atol=1e-6 * np.abs(b_ref).max(), rtol=1e-4)
        np.testing.assert_allclose(lin.f[k], np.array(f(x[k], z, u[k])).ravel(), atol=1e-8)
        np.testing.assert_allclose(lin.f[k], mlp.predict(x[k], z, u[k]), atol=1e-8)
    assert np.abs(lin.b).max() > 1e-3, "inputs must move the state for this test to mean much"


def _offset_reference(cfg: MpcConfig, target: np.ndarray) -> Reference:
    return Reference.hold(target, cfg.horizon)


def test_one_rti_step_lowers_the_cost_below_the_warm_start() -> None:
    cfg = MpcConfig()
    model = _model(_mlp())
    solver = RtiSolver(model, cfg)
    x0 = np.zeros(6)
    u_prev = cfg.u_rest()
    ref = _offset_reference(cfg, np.array([0.002, -0.001, 0.0]))
    _, warm_u = solver.warm_start(x0, u_prev)
    before = objective(model, cfg, x0, warm_u, u_prev=u_prev, ref=ref, lumen=None).total
    result = solver.solve(x0, u_prev, ref)
    after = objective(model, cfg, x0, result.u, u_prev=u_prev, ref=ref, lumen=None).total
    assert result.solved
    assert after < 0.9 * before


def test_bounds_and_rate_limits_hold_over_a_closed_loop() -> None:
    cfg = MpcConfig()
    model = _model(_mlp())
    solver = RtiSolver(model, cfg)
    x = np.zeros(6)
    u_prev = cfg.u_rest()
    lo, hi, du = cfg.u_lower(), cfg.u_upper(), cfg.du_max()
    far = _offset_reference(cfg, np.array([0.05, 0.05, -0.05]))  # unreachable: saturates
    saturated = False
    for _ in range(30):
        result = solver.solve(x, u_prev, far)
        u = result.u
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        steps = np.diff(np.vstack([u_prev, u]), axis=0)
        assert np.all(np.abs(steps) <= du + 1e-7)
        saturated |= bool(np.any(np.isclose(np.abs(steps), du, rtol=1e-3)))
        u_prev = u[0]
        x = model.step(x, u_prev)
    assert saturated, "the far reference must drive some input to its rate limit"


def test_tip_speed_limit_is_soft_and_acts() -> None:
    fast = {"weights": {"velocity_m_s": 0.05, "position_m": 0.0005}}
    cfg_free = MpcConfig.model_validate(fast)
    cfg_slow = MpcConfig.model_validate({**fast, "limits": {"tip_speed_m_s": 0.002}})
    model = _model(_mlp())
    ref = _offset_reference(cfg_free, np.array([0.01, 0.0, 0.0]))
    x0 = np.zeros(6)
    plan_free = RtiSolver(model, cfg_free).solve(x0, cfg_free.u_rest(), ref)
    plan_slow = RtiSolver(model, cfg_slow).solve(x0, cfg_slow.u_rest(), ref)
    speed_free = np.abs(plan_free.predicted[2:, 3:]).max()
    speed_slow = np.abs(plan_slow.predicted[2:, 3:]).max()
    assert speed_free > 0.004  # unconstrained, the plan is fast
    assert speed_slow < speed_free
    # soft: where the limit cannot be met the slack takes the excess, the QP stays solved
    assert plan_slow.solved and plan_slow.speed_slack_m_s.max() >= 0.0
    over = np.maximum(np.abs(plan_slow.predicted[1:, 3:]).max(axis=1) - 0.002, 0.0)
    assert np.all(plan_slow.speed_slack_m_s <= over + 1e-6)


def test_keep_in_lumen_slack_activates_when_the_tip_would_leave() -> None:
    cfg = MpcConfig.model_validate({"limits": {"lumen_margin_m": 0.0}})
    model = _model(_mlp())
    axis = np.linspace(-0.1, 0.1, 201)
    line = np.column_stack([axis, np.zeros_like(axis), np.zeros_like(axis)])
    lumen = Lumen.from_centreline(line, np.full(len(line), 0.003))
    # the tip starts 4 mm off the axis of a 3 mm lumen: stage 1 cannot be inside
    x0 = np.array([0.0, 0.004, 0.0, 0.0, 0.0, 0.0])
    ref = _offset_reference(cfg, np.array([0.0, 0.006, 0.0]))  # and the operator pulls out
    stages = lumen_stages(lumen, np.tile(x0[:3], (cfg.horizon, 1)), 0.0)
    with_lumen = RtiSolver(model, cfg).solve(x0, cfg.u_rest(), ref, stages)
    without = RtiSolver(model, cfg).solve(x0, cfg.u_rest(), ref, None)
    assert with_lumen.solved and without.solved
    assert with_lumen.lumen_slack_m.max() > 1e-4
    assert not without.lumen_slack_m.any()
    off_with = np.linalg.norm(with_lumen.predicted[1:, 1:3], axis=1)
    off_without = np.linalg.norm(without.predicted[1:, 1:3], axis=1)
    assert off_with[-1] < off_without[-1]  # the constraint pulls the tip in
    # the exact objective counts the violation
    u = with_lumen.u
    obj = objective(model, cfg, x0, u, u_prev=cfg.u_rest(), ref=ref, lumen=stages)
    assert obj.slack > 0.0


def test_disturbance_estimate_removes_a_model_bias() -> None:
    model = _model(_mlp())
    bias = np.array([1e-4, 0.0, 0.0, 0.0, 0.0, 0.0])  # the plant drifts 0.1 mm per period

    def closed_loop(gain: float) -> float:
        cfg = MpcConfig.model_validate({"disturbance_gain": gain})
        solver = RtiSolver(model, cfg)
        target = np.array([0.001, 0.0, 0.0])
        ref = _offset_reference(cfg, target)
        x, u = np.zeros(6), cfg.u_rest()
        for _ in range(60):
            u = solver.solve(x, u, ref).u[0]
            x = model.step(x, u) + bias
        if gain > 0.0:  # the estimate converges on the bias itself
            np.testing.assert_allclose(solver.disturbance, bias, rtol=0.05, atol=1e-6)
        return float(np.linalg.norm(x[:3] - target))

    assert closed_loop(0.3) < 0.8 * closed_loop(0.0)


def test_ipopt_solves_the_same_problem_and_is_no_worse_than_one_rti_step() -> None:
    from bris.services.mpc.symbolic import IpoptSolver

    cfg = MpcConfig()
    mlp = _mlp()
    model = _model(mlp)
    axis = np.linspace(-0.1, 0.1, 201)
    line = np.column_stack([axis, np.zeros_like(axis), np.zeros_like(axis)])
    lumen = Lumen.from_centreline(line, np.full(len(line), 0.004))
    x0 = np.array([0.0, 0.002, 0.0, 0.0, 0.0, 0.0])
    ref = _offset_reference(cfg, np.array([0.0, 0.005, 0.001]))
    stages = lumen_stages(lumen, np.tile(x0[:3], (cfg.horizon, 1)), cfg.limits.lumen_margin_m)
    u_prev = cfg.u_rest()
    rti = RtiSolver(model, cfg).solve(x0, u_prev, ref, stages)
    ipopt = IpoptSolver(mlp, cfg).solve(
        x0, np.zeros(16), u_prev=u_prev, ref=ref, lumen=stages, guess=np.tile(u_prev, (10, 1))
    )
    assert ipopt.success
    exact = objective(model, cfg, x0, ipopt.u, u_prev=u_prev, ref=ref, lumen=stages)
    # the exact objective (slacks at their optimum) is IPOPT's objective at its solution
    assert exact.total == pytest.approx(ipopt.cost, rel=1e-4, abs=1e-6)
    j_rti = objective(model, cfg, x0, rti.u, u_prev=u_prev, ref=ref, lumen=stages).total
    assert ipopt.cost <= j_rti + 1e-6
    assert exact.slack > 0.0  # the reference leaves the lumen: the soft constraint acts
