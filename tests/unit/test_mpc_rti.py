"""The NMPC's real-time iteration: derivatives, cost decrease, limits, the soft lumen."""

from __future__ import annotations

import dataclasses
from typing import cast

import casadi as ca
import numpy as np
import pytest

from bris.services.dynamics.export import ResidualMlp, random_residual_mlp
from bris.services.mpc.model import Linearisation, NumpyModel
from bris.services.mpc.problem import Lumen, MpcConfig, Reference, lumen_stages
from bris.services.mpc.rti import RtiSolver, TendonPrior, corrected, objective, rollout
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


@pytest.mark.parametrize("with_prior", [False, True])
def test_ipopt_solves_the_same_problem_and_is_no_worse_than_one_rti_step(
    with_prior: bool,
) -> None:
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
    solver = RtiSolver(model, cfg)
    prior = TendonPrior(_sides(), 0.005) if with_prior else None
    rti = solver.solve(x0, u_prev, ref, stages, prior)
    c = solver.correction
    assert (c is not None and np.abs(c).max() > 0.0) == with_prior
    guess = np.tile(u_prev, (10, 1))
    ipopt = IpoptSolver(mlp, cfg).solve(
        x0, np.zeros(16), u_prev=u_prev, ref=ref, lumen=stages, guess=guess, correction=c
    )
    assert ipopt.success
    exact = objective(model, cfg, x0, ipopt.u, u_prev=u_prev, ref=ref, lumen=stages, correction=c)
    # the exact objective (slacks at their optimum) is IPOPT's objective at its solution
    assert exact.total == pytest.approx(ipopt.cost, rel=1e-4, abs=1e-6)
    j_rti = objective(
        model, cfg, x0, rti.u, u_prev=u_prev, ref=ref, lumen=stages, correction=c
    ).total
    assert ipopt.cost <= j_rti + 1e-6
    assert exact.slack > 0.0  # the reference leaves the lumen: the soft constraint acts


def _sides() -> np.ndarray:
    """Tendons 0..3 on the rig's −z, +y, +z, −y (a scope along +x)."""
    return np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def test_tendon_prior_raises_weak_or_wrong_effects_to_the_floor_and_keeps_the_rest() -> None:
    cfg = MpcConfig()
    model = _model(_mlp())
    rng = np.random.default_rng(4)
    x = rng.normal(scale=0.005, size=(cfg.horizon, 6))
    u_bar = np.abs(rng.normal(scale=0.05, size=(cfg.horizon, 5)))
    u_prev = u_bar[0].copy()
    lin = model.linearise(x, u_bar)
    sides = _sides()
    along = sides @ lin.b[0, :3, :4]  # (4, 4): row i = side i; the diagonal counts
    along = np.diag(along)
    floor = float(np.median(along))  # some tendons above it, some below
    assert (along > floor).any() and (along < floor).any()
    c = TendonPrior(sides, floor).correction(lin.b[0], cfg.dt_s)
    after = np.diag(sides @ (lin.b[0, :3, :4] + c[:3, :4]))
    np.testing.assert_allclose(after, np.maximum(along, floor), atol=1e-12)
    np.testing.assert_array_equal(c[:, :4][:, along >= floor], 0.0)  # strong: untouched
    np.testing.assert_allclose(c[3:], c[:3] / cfg.dt_s)  # v⁺ = Δp / dt
    assert np.all(c[:, 4] == 0.0)  # the insertion input is not a tendon
    out = corrected(lin, c, u_bar, u_prev)
    np.testing.assert_allclose(out.b, lin.b + c[None])
    np.testing.assert_allclose(out.a, lin.a)
    # x[k+1] = f(x[k], u[k]) + C (u[k] − u[k−1]): a bend per change of torque
    assert out.b_prev is not None  # ∂x[k+1]/∂u[k−1] (k ≥ 1; u[−1] = u_prev is no variable)
    np.testing.assert_allclose(out.b_prev, -c)
    before = np.vstack([u_prev, u_bar[:-1]])
    np.testing.assert_allclose(out.f, lin.f + (u_bar - before) @ c.T, atol=1e-15)
    np.testing.assert_allclose(out.f[0], lin.f[0], atol=1e-15)  # u_bar[0] = u_prev here
    xs = rollout(model, x[0], u_bar, u_prev, c)
    for k in range(cfg.horizon):
        expected = model.step(xs[k], u_bar[k]) + c @ (u_bar[k] - before[k])
        np.testing.assert_allclose(xs[k + 1], expected)


class _Coasting:
    """A model whose tendons do nothing: the tip coasts, ``p⁺ = p + v dt``, ``v⁺ = v``."""

    def __init__(self, dt_s: float) -> None:
        self.a = np.eye(6)
        self.a[:3, 3:] = dt_s * np.eye(3)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        out: np.ndarray = x @ self.a.T
        return out

    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        xs = [x0]
        for _ in u:
            xs.append(self.step(xs[-1], u[0]))
        return np.array(xs)

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        n = len(x)
        return Linearisation(self.step(x, u), np.tile(self.a, (n, 1, 1)), np.zeros((n, 6, 5)))


def test_with_the_prior_a_tendon_blind_model_pulls_the_one_on_the_reference_side() -> None:
    cfg = MpcConfig()
    model = cast(NumpyModel, _Coasting(cfg.dt_s))
    x0, u_prev = np.zeros(6), cfg.u_rest()
    sides = _sides()
    ref = _offset_reference(cfg, 0.002 * sides[1])
    without = RtiSolver(model, cfg).solve(x0, u_prev, ref)
    np.testing.assert_allclose(without.u[:, :4], np.tile(u_prev[:4], (cfg.horizon, 1)), atol=1e-9)
    prior = TendonPrior(sides, 0.012)
    solver_prior = RtiSolver(model, cfg)
    plan = solver_prior.solve(x0, u_prev, ref, prior=prior)
    first = plan.u[0]
    assert plan.solved
    assert first[1] > u_prev[1] + 1e-4  # the tendon on the reference's side pulls
    assert first[1] > max(first[0], first[2], first[3])
    assert first[3] <= u_prev[3] + 1e-9  # its antagonist does not
    # and the plan moves the tip toward the reference
    assert plan.predicted[-1, :3] @ sides[1] > 0.0005
    # the model is linear: the QP's condensed prediction (b_prev included) is exact
    assert solver_prior.correction is not None
    exact = rollout(model, x0, plan.u, u_prev, solver_prior.correction)
    np.testing.assert_allclose(plan.predicted, exact, atol=1e-12)


def _planned_solver(cfg: MpcConfig) -> tuple[RtiSolver, np.ndarray, Reference]:
    """A solver one period into a closed loop (a plan in it), and the reference it tracks."""
    solver = RtiSolver(_model(_mlp()), cfg)
    ref = _offset_reference(cfg, np.array([0.002, -0.001, 0.0]))
    u = solver.solve(np.zeros(6), cfg.u_rest(), ref).u[0]
    return solver, u, ref


@pytest.mark.parametrize("gain", [0.0, 0.3])
def test_prepare_then_feedback_at_the_predicted_state_is_the_full_solve(gain: float) -> None:
    cfg = MpcConfig.model_validate({"disturbance_gain": gain})
    split, u, ref = _planned_solver(cfg)
    full, _, _ = _planned_solver(cfg)
    traj = split.trajectory
    assert traj is not None
    predicted = traj[0][1]
    assert split.prepare(u) and split.prepared_for(u)
    assert not split.prepared_for(u + 0.01)
    a = split.feedback(predicted, ref)
    b = full.solve(predicted, u, ref)
    assert a.solved and b.solved
    np.testing.assert_allclose(a.u, b.u, atol=1e-10)
    np.testing.assert_allclose(a.predicted, b.predicted, atol=1e-12)
    assert not split.prepared_for(u)  # a preparation is used once
    with pytest.raises(RuntimeError, match="preparation"):
        split.feedback(predicted, ref)


def test_the_condensed_prediction_follows_the_measured_state_and_disturbance() -> None:
    cfg = MpcConfig()
    solver, u, _ = _planned_solver(cfg)
    traj = solver.trajectory
    assert traj is not None
    x_bar, u_bar = solver.warm_start(traj[0][1], u)
    lin = solver.model.linearise(x_bar[:-1], u_bar)
    condensed = solver._qp.condense(lin, x_bar=x_bar, u_bar=u_bar, u_prev=u)
    rng = np.random.default_rng(4)
    dx0 = rng.normal(scale=3e-4, size=6)
    dd = rng.normal(scale=1e-5, size=6)
    # the recursion the condensing stands for, from the moved state, every step + dd
    expected = np.empty((cfg.horizon, 6))
    x_prev = x_bar[0] + dx0
    for k in range(cfg.horizon):
        expected[k] = lin.f[k] + dd + lin.a[k] @ (x_prev - x_bar[k])
        x_prev = expected[k]
    c = condensed.at(x_bar[0] + dx0, dd)
    np.testing.assert_allclose(c, expected, atol=1e-14)
    assert np.abs(c - condensed.at(x_bar[0], np.zeros(6))).max() > 1e-5  # it did move


def test_feedback_off_the_prediction_is_close_to_relinearising_there() -> None:
    cfg = MpcConfig()
    split, u, ref = _planned_solver(cfg)
    full, _, _ = _planned_solver(cfg)
    traj = split.trajectory
    assert traj is not None
    measured = traj[0][1] + np.array([2e-4, -1e-4, 1e-4, 0.0, 0.0, 0.0])  # 0.25 mm off
    split.prepare(u)
    _, u_bar = split.warm_start(measured, u)
    a = split.feedback(measured, ref)
    b = full.solve(measured, u, ref)
    step = np.abs(b.u - u_bar).max()
    assert step > 1e-4  # the solve does move the inputs
    assert np.abs(a.u - b.u).max() < 0.05 * step
