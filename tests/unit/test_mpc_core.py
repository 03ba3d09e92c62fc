"""The mpc core: fallback (missing model, stale input, deadline), release, references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bris.schemas.messages import MpcStatus
from bris.services.dynamics.export import random_residual_mlp
from bris.services.mpc.core import (
    ControllerConfig,
    LoadedModel,
    MpcCore,
    Output,
    TipReferenceInput,
)
from bris.services.mpc.loading import load_model
from bris.services.mpc.reference import (
    ProximalUp,
    ReferenceTracker,
    camera_rotation,
    proximal_tangent,
    smooth_backbone,
    tendon_sides,
)
from bris.services.sim.airway import load_spec
from bris.services.sim.world import SimWorld
from bris.services.synthetic.core import backbone_points, tip_state

PERIOD_NS = 20_000_000


def _zero_latent(history: np.ndarray) -> np.ndarray:
    assert history.shape == (6, 48, 3)
    return np.zeros(16)


def _model() -> LoadedModel:
    return LoadedModel(_zero_latent, random_residual_mlp(0))


def _velocity_ref(v: tuple[float, float, float] = (0.0, -0.005, 0.0)) -> TipReferenceInput:
    return TipReferenceInput("velocity", None, np.array(v), "fob_camera")


def _feed(core: MpcCore, k: int, reference: bool = True) -> None:
    now = k * PERIOD_NS
    t_s = now / 1e9
    core.on_backbone(backbone_points(t_s), now)
    p, v = tip_state(t_s)
    core.on_tip(p, v, now)
    if reference:
        core.on_reference(_velocity_ref(), now)


def _period(core: MpcCore, k: int, solve_time_s: float = 0.0) -> Output:
    return core.finish(core.solve(k * PERIOD_NS), solve_time_s)


def test_active_with_a_model_after_six_frames() -> None:
    core = MpcCore(ControllerConfig(), _model())
    outs = []
    for k in range(10):
        _feed(core, k)
        outs.append(_period(core, k))
    assert [o.status for o in outs[:5]] == [MpcStatus.FALLBACK] * 5  # history filling
    assert all(o.status is MpcStatus.OK for o in outs[5:])
    last = outs[-1]
    assert last.tendon_torque_nm is not None and last.insertion_m_s is not None
    assert min(last.tendon_torque_nm) >= 0.0
    assert last.iterations > 0 and last.cost >= 0.0 and last.horizon == 10


def test_missing_model_decays_the_seed_to_pretension_without_a_jump() -> None:
    cfg = ControllerConfig()
    core = MpcCore(cfg, None)
    core.seed_command(np.array([0.2, 0.0, 0.05, 0.1]))
    rate = cfg.fallback_tendon_rate_nm_s * cfg.mpc.dt_s
    previous = np.array([0.2, 0.0, 0.05, 0.1])
    pretension = cfg.mpc.limits.pretension_nm
    for k in range(40):
        _feed(core, k)
        out = _period(core, k)
        assert out.status is MpcStatus.FALLBACK
        assert out.tendon_torque_nm is not None
        torque = np.array(out.tendon_torque_nm)
        assert np.all(np.abs(torque - previous) <= rate + 1e-12)
        previous = torque
    np.testing.assert_allclose(previous, pretension)


def test_missing_artifact_path_gives_no_model_and_a_reason(tmp_path: object) -> None:
    loaded = load_model("/nonexistent/dynamics.npz")
    assert loaded.model is None and "no dynamics artifact" in loaded.reason


def test_deadline_miss_discards_the_solve_and_counts() -> None:
    cfg = ControllerConfig()
    core = MpcCore(cfg, _model())
    for k in range(8):
        _feed(core, k)
        ok = _period(core, k)
    assert ok.status is MpcStatus.OK and ok.tendon_torque_nm is not None
    _feed(core, 8)
    proposal = core.solve(8 * PERIOD_NS)
    assert proposal.result is not None
    late = core.finish(proposal, cfg.deadline_s * 2)
    assert late.status is MpcStatus.DEADLINE_MISS and late.deadline_misses == 1
    assert late.tendon_torque_nm is not None
    step = cfg.fallback_tendon_rate_nm_s * cfg.mpc.dt_s
    held = np.array(ok.tendon_torque_nm)
    assert np.all(np.abs(np.array(late.tendon_torque_nm) - held) <= step + 1e-12)
    assert late.tendon_torque_nm != tuple(float(x) for x in proposal.result.u[0][:4])


def test_stale_sensors_fall_back() -> None:
    core = MpcCore(ControllerConfig(), _model())
    for k in range(8):
        _feed(core, k)
        _period(core, k)
    # the reference keeps coming, the sensors stop
    for k in range(8, 20):
        core.on_reference(_velocity_ref(), k * PERIOD_NS)
        out = _period(core, k)
    assert out.status is MpcStatus.FALLBACK and out.tendon_torque_nm is not None


def test_without_a_reference_it_decays_then_stops_once_then_stays_silent() -> None:
    cfg = ControllerConfig()
    core = MpcCore(cfg, _model())
    for k in range(8):
        _feed(core, k)
        _period(core, k)
    outs = []
    for k in range(8, 80):
        _feed(core, k, reference=False)
        outs.append(_period(core, k))
    stops = [o for o in outs if o.insertion_stop]
    assert len(stops) == 1
    stop = outs.index(stops[0])
    # the insertion decays to 0, its STOP goes out, and no insertion request after it:
    # teleop may drive the axis itself (the FOB's withdrawal) while the tendons decay on
    assert all(o.insertion_m_s is not None for o in outs[:stop])
    assert all(o.insertion_m_s is None for o in outs[stop:])
    step = cfg.fallback_insertion_decel_m_s2 * cfg.mpc.dt_s
    assert abs(outs[stop - 1].insertion_m_s or 0.0) <= step + 1e-12  # decayed, not cut
    sending = [o for o in outs if o.tendon_torque_nm is not None]
    last = outs.index(sending[-1])
    assert last >= stop and all(o.tendon_torque_nm is not None for o in outs[: last + 1])
    assert all(o.tendon_torque_nm is None for o in outs[last + 1 :])  # at rest: silence
    np.testing.assert_allclose(sending[-1].tendon_torque_nm, [cfg.mpc.limits.pretension_nm] * 4)


def test_a_reference_in_an_unknown_frame_is_refused() -> None:
    core = MpcCore(ControllerConfig(), _model())
    with pytest.raises(ValueError, match="frame"):
        core.on_reference(TipReferenceInput("velocity", None, np.zeros(3), "world"), 0)


def test_camera_rotation_of_a_straight_scope_and_the_teleop_convention() -> None:
    # straight along -x with image-up -z at the base (the simulator's home pose)
    pts = np.column_stack([np.linspace(0.11, 0.01, 48), np.zeros(48), np.zeros(48)])
    rot = camera_rotation(pts, np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(rot[:, 2], [-1.0, 0.0, 0.0], atol=1e-12)  # forward
    np.testing.assert_allclose(rot[:, 1], [0.0, 0.0, 1.0], atol=1e-12)  # down = −up
    np.testing.assert_allclose(np.linalg.det(rot), 1.0)
    # hat up in teleop: camera velocity (0, −s, 0) → the tip moves image-up in the rig
    np.testing.assert_allclose(rot @ np.array([0.0, -0.005, 0.0]), [0.0, 0.0, -0.005])


def test_tendon_sides_of_a_straight_scope_follow_the_image() -> None:
    pts = np.column_stack([np.linspace(0.11, 0.01, 48), np.zeros(48), np.zeros(48)])
    rot = camera_rotation(pts, np.array([0.0, 0.0, -1.0]))
    sides = tendon_sides(rot)
    np.testing.assert_allclose(sides[0], [0.0, 0.0, -1.0], atol=1e-12)  # up: image-up
    np.testing.assert_allclose(sides[1], rot[:, 0], atol=1e-12)  # right: image-right
    np.testing.assert_allclose(sides[2], -sides[0], atol=1e-12)
    np.testing.assert_allclose(sides[3], -sides[1], atol=1e-12)
    np.testing.assert_allclose(sides @ rot[:, 2], 0.0, atol=1e-12)  # all across the scope


def test_the_tendon_prior_points_where_the_simulated_tendons_pull() -> None:
    """In the simulator, bent by its right tendon: the sides the core infers from the
    backbone are the camera's image directions (the mechanism: tendon k bends the tip
    toward side k, tests/unit/test_sim_world.py)."""
    world = SimWorld(load_spec("standard"), seed=3)
    try:
        world.set_torque_enabled(1, True)
        world.set_goal_current(1, 0.08)
        core = MpcCore(ControllerConfig(), _model())
        for _ in range(30):
            world.step(10)
            core.on_backbone(world.backbone_m(), 0)
        tip = world.tip_state()
        prior = core.tendon_prior()
        assert prior is not None
        assert prior.floor_m_nm == ControllerConfig().mpc.tendon_gain_floor_m_nm > 0.0
        truth = np.stack([tip.image_up, tip.image_right, -tip.image_up, -tip.image_right])
        cosines = np.einsum("ki,ki->k", prior.sides, truth)
        assert np.all(cosines > math.cos(math.radians(10.0)))
    finally:
        world.close()
    off = ControllerConfig.model_validate({"mpc": {"tendon_gain_floor_m_nm": 0.0}})
    quiet = MpcCore(off, _model())
    quiet.on_backbone(backbone_points(0.0), 0)
    assert quiet.tendon_prior() is None


def test_velocity_reference_integrates_and_is_leashed() -> None:
    tracker = ReferenceTracker(horizon=10, dt_s=0.02, leash_m=0.003)
    tip = np.zeros(3)
    v = np.array([0.01, 0.0, 0.0])
    for _ in range(100):  # the tip does not move: the anchor stops 3 mm ahead
        ref = tracker.velocity(v, tip)
    assert ref.position_m[0][0] == pytest.approx(0.003 + 0.0002)
    np.testing.assert_allclose(ref.velocity_m_s, np.tile(v, (10, 1)))
    held = tracker.velocity(np.zeros(3), np.array([0.001, 0.0, 0.0]))
    np.testing.assert_allclose(held.position_m, np.tile([0.003, 0.0, 0.0], (10, 1)))


def test_re_engaging_after_release_starts_from_the_measured_torques() -> None:
    cfg = ControllerConfig()
    core = MpcCore(cfg, None)  # fallback: the command is the decay, easy to predict
    for k in range(3):
        _feed(core, k)
        _period(core, k)
    for k in range(3, 10):  # released: decays to rest, STOP, silence
        _feed(core, k, reference=False)
        _period(core, k)
    measured = np.array([0.15, 0.02, 0.02, 0.02])  # teleop steered meanwhile
    core.seed_command(measured)
    _feed(core, 10)
    out = _period(core, 10)
    assert out.tendon_torque_nm is not None
    step = cfg.fallback_tendon_rate_nm_s * cfg.mpc.dt_s
    np.testing.assert_allclose(out.tendon_torque_nm, [0.15 - step, 0.02, 0.02, 0.02])


def test_the_proximal_up_is_carried_through_a_bend_that_points_the_segment_along_base_up() -> None:
    """Past 90° of bend toward ``base_up`` (the trachea, seen from the mount) projecting
    ``base_up`` flips the image; carried over time it turns with the scope."""
    base_up = np.array([0.0, 0.0, -1.0])

    def segment(angle: float) -> np.ndarray:  # straight, its direction turned about +y
        return np.outer(np.linspace(0.0, 0.1, 48), [math.cos(angle), 0.0, -math.sin(angle)])

    carried = ProximalUp(base_up)
    angles = np.radians(np.linspace(0.0, 100.0, 101))
    for angle in angles:
        up = carried.update(proximal_tangent(segment(float(angle))))
    a = float(angles[-1])
    truth = np.array([-math.sin(a), 0.0, -math.cos(a)])  # (0, 0, -1) turned with the scope
    assert np.allclose(up, truth, atol=1e-9)
    projected = ProximalUp(base_up).update(proximal_tangent(segment(a)))
    assert np.allclose(projected, -truth, atol=1e-9)  # what a fresh projection gives
    rot = camera_rotation(segment(a), up)
    assert np.allclose(rot[:, 1], -truth, atol=1e-9)  # image down


@pytest.mark.parametrize(("forward_m_s", "cap_m_s"), [(0.0, 0.0), (-0.004, 0.0), (0.003, 0.003)])
def test_the_mpc_never_inserts_faster_than_the_operator_asks(
    forward_m_s: float, cap_m_s: float
) -> None:
    core = MpcCore(ControllerConfig(), _model())
    outs = []
    for k in range(12):
        _feed(core, k, reference=False)
        core.on_reference(_velocity_ref((0.004, 0.0, forward_m_s)), k * PERIOD_NS)
        outs.append(_period(core, k))
    solved = [o for o in outs if o.status is MpcStatus.OK]
    assert solved and all(
        o.insertion_m_s is not None and o.insertion_m_s <= cap_m_s + 1e-12 for o in solved
    )


def test_the_sensors_noise_does_not_drift_the_roll() -> None:
    rng = np.random.default_rng(0)
    straight = np.outer(np.linspace(0.0, 0.1, 48), [1.0, 0.0, 0.0])  # along +x, up is -z
    tracker = ProximalUp(np.array([0.0, 0.0, -1.0]))
    for _ in range(3000):  # a minute at 50 Hz, 1 mm of noise on every point
        up = tracker.update(proximal_tangent(straight + rng.normal(0.0, 1e-3, straight.shape)))
    assert float(up @ np.array([0.0, 0.0, -1.0])) > math.cos(math.radians(5.0))


def _bent_scope(bend_deg: float, points: int = 48) -> np.ndarray:
    """A 10 cm scope along +x whose distal 4 cm bend by ``bend_deg`` toward -z and then
    sideways toward +y (out of the first bend's plane: the roll matters)."""
    s = np.linspace(0.0, 0.1, points)
    out = np.zeros((points, 3))
    heading = np.array([1.0, 0.0, 0.0])
    rate = np.radians(bend_deg) / 0.04
    ds = s[1] - s[0]
    for k in range(1, points):
        if s[k] > 0.06:
            axis = np.array([0.0, 1.0, 0.0]) if s[k] < 0.08 else np.array([0.0, 0.0, 1.0])
            angle = rate * ds
            heading = (
                heading * math.cos(angle)
                + np.cross(axis, heading) * math.sin(angle)
                + axis * float(axis @ heading) * (1.0 - math.cos(angle))
            )
        out[k] = out[k - 1] + heading * ds
    return out


def _roll_error_deg(rot: np.ndarray, truth: np.ndarray) -> float:
    """The angle between two estimates' image-down axes (their forward axes agree)."""
    return math.degrees(math.acos(max(-1.0, min(1.0, float(rot[:, 1] @ truth[:, 1])))))


def test_the_camera_frame_is_estimated_from_a_smoothed_backbone() -> None:
    """The sensor's 0.5 mm noise, transported raw, rolls the frame by tens of degrees; the
    core's smoothed backbone keeps it within a few."""
    rng = np.random.default_rng(1)
    scope = _bent_scope(60.0)
    base_up = np.array([0.0, 0.0, -1.0])
    truth = camera_rotation(scope, base_up)
    raw_errors, core_errors = [], []
    core = MpcCore(ControllerConfig(), _model())
    ref = TipReferenceInput("velocity", None, np.array([0.0, 1.0, 0.0]), "fob_camera")
    for _ in range(200):
        noisy = scope + rng.normal(0.0, 5e-4, scope.shape)
        raw_errors.append(_roll_error_deg(camera_rotation(noisy, base_up), truth))
        core.on_backbone(noisy, 0)
        v_rig = core.reference(ref, np.zeros(6), noisy).velocity_m_s[0]
        core_errors.append(math.degrees(math.acos(float(np.clip(v_rig @ truth[:, 1], -1, 1)))))
    assert np.percentile(raw_errors, 90) > 20.0  # why the smoothing is there
    assert np.percentile(core_errors[20:], 90) < 6.0


def test_smooth_backbone_keeps_a_polynomial_and_refuses_bad_input() -> None:
    s = np.linspace(0.0, 1.0, 48)
    cubic = np.stack([s, s**2, s**3], axis=1)
    np.testing.assert_allclose(smooth_backbone(cubic, 3), cubic, atol=1e-12)
    np.testing.assert_allclose(smooth_backbone(cubic, 60), cubic)
    with pytest.raises(ValueError, match="degree"):
        smooth_backbone(cubic, -1)
    with pytest.raises(ValueError, match="backbone"):
        smooth_backbone(cubic[:, :2], 3)


def test_after_prepare_the_next_solve_is_the_feedback_and_a_changed_input_solves_in_full(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    core = MpcCore(ControllerConfig(), _model())
    solver = core._solver
    assert solver is not None
    calls: list[str] = []
    for name in ("solve", "feedback"):
        original = getattr(solver, name)

        def spy(*args: object, _f: object = original, _n: str = name) -> object:
            calls.append(_n)
            return _f(*args)  # type: ignore[operator]

        monkeypatch.setattr(solver, name, spy)
    for k in range(8):
        _feed(core, k)
        _period(core, k)
        core.prepare()
    assert calls[0] == "solve" and set(calls[1:]) == {"feedback"}  # cold once, then split
    assert core._u_last is not None and solver.prepared_for(core._u_last)
    calls.clear()
    _feed(core, 8)
    assert _period(core, 8).status is MpcStatus.OK
    assert calls == ["feedback"] and not solver.prepared_for(core._u_last)
    # a preparation made for one input in force is not used for another
    assert core.prepare()
    core._u_last = core._u_last + 0.01
    calls.clear()
    _feed(core, 9)
    assert _period(core, 9).status is MpcStatus.OK
    assert calls[0] == "solve"


def test_prepare_needs_a_plan_and_a_command() -> None:
    core = MpcCore(ControllerConfig(), _model())
    assert not core.prepare()  # nothing solved yet
    for k in range(3):
        _feed(core, k)
        _period(core, k)
    assert not core.prepare()  # history still filling: no plan
