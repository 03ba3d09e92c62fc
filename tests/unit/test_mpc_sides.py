"""`bris mpc sides`: the learned tendon effects projected on each tendon's image side."""

from __future__ import annotations

import numpy as np
import pytest

from bris.services.dynamics.dataset import Session
from bris.services.dynamics.export import random_residual_mlp
from bris.services.mpc.core import ControllerConfig, LoadedModel
from bris.services.mpc.model import NumpyModel
from bris.services.mpc.reference import camera_rotation, smooth_backbone, tendon_sides
from bris.services.mpc.sides import SideGains, side_gains, summary


def _straight_session(transitions: int, contact_from: int) -> Session:
    """A scope lying still along −x (the simulator's home pose), inputs varying."""
    frames = transitions + 1
    line = np.column_stack([np.linspace(0.11, 0.01, 48), np.zeros(48), np.zeros(48)])
    backbone = np.repeat(line[None], frames, axis=0)
    tip = backbone[:, -1].astype(np.float64)
    rng = np.random.default_rng(2)
    u = np.concatenate([rng.uniform(0, 0.2, (transitions, 4)), np.zeros((transitions, 1))], 1)
    contact = np.zeros(frames, dtype=np.int32)
    contact[contact_from:] = 2
    return Session(
        session_id="0-0",
        scenario="straight",
        airway="standard",
        backbone_m=backbone.astype(np.float32),
        sensed_m=backbone.astype(np.float32),
        tip_p_m=tip,
        tip_v_m_s=np.zeros_like(tip),
        u=u,
        contact_count=contact,
        contact_force_n=np.zeros(frames, dtype=np.float32),
        mouthpiece_count=np.zeros(frames, dtype=np.int32),
        insertion_m=np.zeros(frames, dtype=np.float32),
    )


def test_side_gains_project_the_learned_effect_on_each_tendons_side() -> None:
    mlp = random_residual_mlp(5)
    model = LoadedModel(lambda history: np.zeros(16), mlp)
    session = _straight_session(40, contact_from=20)
    gains = side_gains(model, [session], ControllerConfig(), every=5)
    # states 5, 10, …, 35 (the history needs 6 frames)
    assert gains.along_m_nm.shape == (7, 4)
    np.testing.assert_array_equal(gains.in_contact, [False] * 3 + [True] * 4)
    # by hand at state 10: the frame of a still, straight scope, and the learned B there
    numpy_model = NumpyModel(mlp)
    numpy_model.set_latent(np.zeros(16))
    b = numpy_model.linearise(session.states[10][None], session.u[10][None]).b[0]
    cfg = ControllerConfig()
    backbone = smooth_backbone(session.sensed_m[10].astype(float), cfg.frame_fit_degree)
    sides = tendon_sides(camera_rotation(backbone, np.array(cfg.camera_base_up)))
    expected = np.einsum("ik,ki->k", b[:3, :4], sides)
    np.testing.assert_allclose(gains.along_m_nm[1], expected, rtol=1e-6, atol=1e-12)


def test_summary_counts_the_wrong_signs_by_part() -> None:
    along = np.array([[1.0, -1.0, 2.0, 3.0], [-1.0, -1.0, 1.0, 1.0]]) * 1e-3
    out = summary(SideGains(along, np.array([True, False])))
    everything = out["all"]
    assert isinstance(everything, dict)
    assert everything["states"] == 2
    assert everything["wrong_sign"] == pytest.approx(3 / 8)
    assert everything["wrong_sign_per_tendon"] == pytest.approx([0.5, 1.0, 0.0, 0.0])
    assert everything["along_mm_nm_p50"] == pytest.approx(1.0)
    assert out["contact"]["wrong_sign"] == pytest.approx(0.25)  # type: ignore[index]
    assert out["free"]["wrong_sign"] == pytest.approx(0.5)  # type: ignore[index]
    with pytest.raises(ValueError, match="no states"):
        side_gains(
            LoadedModel(lambda h: np.zeros(16), random_residual_mlp(0)), [], ControllerConfig()
        )
