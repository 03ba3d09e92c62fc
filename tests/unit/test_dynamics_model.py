"""The learned dynamics' pieces: the torch model exports exactly to the numpy contract, the
normalisation survives the artifact, sessions split whole, bad artifacts fail clearly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bris.services.dynamics.artifact import (
    TcnEncoder,
    encoder_arrays,
    load_artifact,
    mlp_arrays,
    write_artifact,
)
from bris.services.dynamics.baselines import cc_frame, cc_tip, fit_linear, predict_linear
from bris.services.dynamics.dataset import DT_S, Session, split_by_session, windows
from bris.services.dynamics.export import (
    BACKBONE_POINTS,
    HISTORY_FRAMES,
    INPUT_DIM,
    LATENT_DIM,
    STATE_DIM,
    Activation,
)
from bris.services.dynamics.model import ResidualNet, TcnEncoderNet
from bris.services.dynamics.train import normalisation


def _norms(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "x_mean": rng.normal(0, 0.05, STATE_DIM),
        "x_std": rng.uniform(0.01, 0.05, STATE_DIM),
        "u_mean": rng.uniform(0, 0.1, INPUT_DIM),
        "u_std": rng.uniform(0.01, 0.05, INPUT_DIM),
        "dx_mean": rng.normal(0, 1e-4, STATE_DIM),
        "dx_std": rng.uniform(1e-4, 1e-3, STATE_DIM),
        "bb_mean": rng.normal(0, 0.05, BACKBONE_POINTS * 3),
        "bb_std": rng.uniform(0.005, 0.03, BACKBONE_POINTS * 3),
    }


def _session(rng: np.random.Generator, session_id: str, transitions: int) -> Session:
    frames = transitions + 1
    backbone = np.cumsum(rng.normal(0, 1e-3, (frames, BACKBONE_POINTS, 3)), axis=0)
    tip = backbone[:, -1].astype(np.float64)
    velocity = np.zeros_like(tip)
    velocity[1:] = np.diff(tip, axis=0) / DT_S
    u = np.concatenate(
        [rng.uniform(0, 0.2, (transitions, 4)), rng.uniform(-0.02, 0.02, (transitions, 1))], 1
    )
    return Session(
        session_id=session_id,
        scenario="random",
        airway="standard",
        backbone_m=backbone.astype(np.float32),
        sensed_m=backbone.astype(np.float32),
        tip_p_m=tip,
        tip_v_m_s=velocity,
        u=u,
        contact_count=np.zeros(frames, dtype=np.int32),
        contact_force_n=np.zeros(frames, dtype=np.float32),
        mouthpiece_count=np.zeros(frames, dtype=np.int32),
        insertion_m=np.zeros(frames, dtype=np.float32),
    )


@pytest.mark.parametrize("activation", ["tanh", "relu", "silu"])
def test_torch_model_exports_exactly(activation: Activation) -> None:
    rng = np.random.default_rng(1)
    norms = _norms(rng)
    torch.manual_seed(0)
    net = ResidualNet(norms, (32, 24), activation).double()
    encoder = TcnEncoderNet(
        norms["bb_mean"], norms["bb_std"], channels=16, activation=activation
    ).double()
    history = rng.normal(0, 0.05, (7, HISTORY_FRAMES, BACKBONE_POINTS, 3))
    x = rng.normal(0, 0.05, (7, STATE_DIM))
    u = rng.uniform(0, 0.2, (7, INPUT_DIM))
    with torch.no_grad():
        z_torch = encoder(torch.as_tensor(history.reshape(7, HISTORY_FRAMES, -1))).numpy()
        z_in = torch.as_tensor(z_torch)
        x_next_torch = net(torch.as_tensor(x), z_in, torch.as_tensor(u)).numpy()
    mlp = net.export(DT_S)
    enc = encoder.export()
    z_numpy = enc(history)
    assert z_numpy.shape == (7, LATENT_DIM)
    np.testing.assert_allclose(z_numpy, z_torch, rtol=0, atol=1e-10)
    np.testing.assert_allclose(mlp.predict(x, z_numpy, u), x_next_torch, rtol=0, atol=1e-12)
    # one sample at a time gives the same as the batch
    np.testing.assert_allclose(enc(history[3]), z_numpy[3], atol=1e-12)
    np.testing.assert_allclose(mlp.predict(x[3], z_numpy[3], u[3]), x_next_torch[3], atol=1e-12)
    # and the prediction depends on z (the latent is wired in)
    assert not np.allclose(mlp.predict(x, z_numpy + 1.0, u), x_next_torch)


def test_float32_training_weights_export_within_float_precision() -> None:
    rng = np.random.default_rng(2)
    norms = _norms(rng)
    torch.manual_seed(1)
    net = ResidualNet(norms)
    encoder = TcnEncoderNet(norms["bb_mean"], norms["bb_std"])
    history = rng.normal(0, 0.05, (5, HISTORY_FRAMES, BACKBONE_POINTS, 3))
    x = rng.normal(0, 0.05, (5, STATE_DIM))
    u = rng.uniform(0, 0.2, (5, INPUT_DIM))
    with torch.no_grad():
        h = torch.as_tensor(history.reshape(5, HISTORY_FRAMES, -1), dtype=torch.float32)
        z = encoder(h)
        x_next = net(torch.as_tensor(x, dtype=torch.float32), z, torch.as_tensor(u).float())
    z_np = encoder.export()(history)
    np.testing.assert_allclose(z_np, z.numpy(), atol=1e-4)
    np.testing.assert_allclose(net.export(DT_S).predict(x, z_np, u), x_next.numpy(), atol=1e-5)


def test_encoder_rejects_wrong_shapes() -> None:
    rng = np.random.default_rng(3)
    norms = _norms(rng)
    enc = TcnEncoderNet(norms["bb_mean"], norms["bb_std"]).export()
    with pytest.raises(ValueError, match="history must be"):
        enc(np.zeros((5, BACKBONE_POINTS, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        enc(np.full((HISTORY_FRAMES, BACKBONE_POINTS, 3), np.nan))
    with pytest.raises(ValueError, match="head"):
        TcnEncoder(
            conv_w=(np.zeros((8, 144, 3)),),
            conv_b=(np.zeros(8),),
            dilations=(1,),
            head_w=np.zeros((LATENT_DIM, 9)),
            head_b=np.zeros(LATENT_DIM),
            bb_mean=np.zeros(144),
            bb_std=np.ones(144),
            activation="tanh",
        )


def test_the_encoder_is_causal_over_the_six_frames() -> None:
    rng = np.random.default_rng(4)
    norms = _norms(rng)
    torch.manual_seed(2)
    enc = TcnEncoderNet(norms["bb_mean"], norms["bb_std"]).export()
    history = rng.normal(0, 0.05, (HISTORY_FRAMES, BACKBONE_POINTS, 3))
    base = enc(history)
    for frame in range(HISTORY_FRAMES):  # every frame of the window reaches z
        changed = history.copy()
        changed[frame] += 0.01
        assert not np.allclose(enc(changed), base), frame


def test_normalisation_round_trips_through_the_artifact(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    sessions = [_session(rng, f"0-{i}", 40) for i in range(3)]
    w = windows(sessions)
    norms = normalisation(w)
    x = w.states[w.index]
    standard = (x - norms["x_mean"]) / norms["x_std"]
    np.testing.assert_allclose(standard.mean(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(standard.std(0), 1.0, atol=1e-9)
    torch.manual_seed(0)
    net = ResidualNet(norms)
    encoder = TcnEncoderNet(norms["bb_mean"], norms["bb_std"])
    arrays = {**mlp_arrays("learned", net.export(DT_S)), **encoder_arrays(encoder.export())}
    meta = {"architecture": {"activation": "tanh", "dilations": [1, 1, 2]}, "dt_s": DT_S}
    path = write_artifact(tmp_path / "a.npz", arrays, meta)
    loaded = load_artifact(path)
    for name in ("x_mean", "x_std", "u_mean", "u_std", "dx_mean", "dx_std"):
        np.testing.assert_allclose(getattr(loaded.mlp, name), norms[name], rtol=1e-6)
    assert isinstance(loaded.encoder, TcnEncoder)
    np.testing.assert_allclose(loaded.encoder.bb_std, norms["bb_std"], rtol=1e-6)
    # the folder and the .json name the same artifact
    assert load_artifact(tmp_path / "a.json").metadata == loaded.metadata


def test_windows_have_full_histories_inside_one_session() -> None:
    rng = np.random.default_rng(6)
    sessions = [_session(rng, "0-0", 20), _session(rng, "0-1", 30)]
    w = windows(sessions, horizon=10)
    assert w.backbone_m.shape == (21 + 31, BACKBONE_POINTS, 3)
    # frame t needs t-5 .. t+10 in its own session
    assert len(w.index) == (21 - 5 - 10) + (31 - 5 - 10)
    starts = np.array([0, 21])
    for t, s in zip(w.index, w.session_of, strict=True):
        assert t - (HISTORY_FRAMES - 1) >= starts[s]
        assert t + 10 <= starts[s] + sessions[s].transitions


def test_split_by_session_keeps_sessions_whole() -> None:
    ids = [f"3-{i}" for i in range(20)]
    train, val = split_by_session(ids, 0.15, seed=0)
    assert not set(train) & set(val)
    assert sorted(train + val) == sorted(ids)
    assert len(val) == 3
    assert split_by_session(ids, 0.15, seed=0) == (train, val)
    assert split_by_session(ids, 0.15, seed=1) != (train, val)
    assert split_by_session(["a", "b"], 0.9, seed=0)[0]  # one each side at least
    with pytest.raises(ValueError, match="two sessions"):
        split_by_session(["a"], 0.2, seed=0)
    with pytest.raises(ValueError, match="unique"):
        split_by_session(["a", "a"], 0.2, seed=0)


def test_bad_artifacts_fail_clearly(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing"):
        load_artifact(tmp_path / "none.npz")
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    (tmp_path / "x.json").write_text("{not json", encoding="utf-8")
    with pytest.raises(ValueError, match="not JSON"):
        load_artifact(tmp_path / "x.npz")
    (tmp_path / "x.json").write_text(json.dumps({"format": "other"}), encoding="utf-8")
    with pytest.raises(ValueError, match="format"):
        load_artifact(tmp_path / "x.npz")
    write_artifact(tmp_path / "y.npz", {"a": np.zeros(3)}, {"architecture": {}})
    with pytest.raises(ValueError, match="malformed"):
        load_artifact(tmp_path / "y.npz")
    (tmp_path / "z.npz").write_bytes(b"not a zip")
    (tmp_path / "z.json").write_text(
        (tmp_path / "y.json").read_text(encoding="utf-8"), encoding="utf-8"
    )
    with pytest.raises(ValueError, match="npz"):
        load_artifact(tmp_path / "z.npz")


def test_linear_baseline_recovers_a_linear_system() -> None:
    rng = np.random.default_rng(7)
    a = np.eye(6) + rng.normal(0, 0.01, (6, 6))
    b = rng.normal(0, 0.01, (5, 6))
    sessions = []
    for i in range(3):
        s = _session(rng, f"0-{i}", 200)
        x = np.zeros((201, 6))
        x[0] = rng.normal(0, 0.01, 6)
        for t in range(200):
            x[t + 1] = x[t] @ a + s.u[t] @ b
        sessions.append(
            Session(**{**s.__dict__, "tip_p_m": x[:, :3].copy(), "tip_v_m_s": x[:, 3:].copy()})
        )
    theta = fit_linear(sessions, ridge=0.0)
    x0, u0 = rng.normal(0, 0.01, 6), rng.uniform(0, 0.2, 5)
    np.testing.assert_allclose(predict_linear(theta, x0, u0), x0 @ a + u0 @ b, atol=1e-9)


def test_constant_curvature_bends_the_tip_the_right_amount() -> None:
    # a straight backbone along -x: the arc's tip sits 60 mm ahead of the base when straight
    s = np.linspace(0.0, 0.10, BACKBONE_POINTS)
    backbone = np.stack([-s, np.zeros_like(s), np.zeros_like(s)], axis=1)[None]
    frame = cc_frame(backbone)
    straight = cc_tip(frame, np.zeros((1, 5)), np.array([10.0, 10.0, 0.0]))
    np.testing.assert_allclose(straight, backbone[:, -1], atol=1e-9)
    u = np.array([[0.1, 0.0, 0.0, 0.0, 0.0]])
    bent = cc_tip(frame, u, np.array([np.pi / 2 / 0.08, 0.0, 0.02]))  # 90 degrees
    # quarter circle of 45 mm then 15 mm straight at right angles to the shaft
    radius = 0.045 / (np.pi / 2)
    offset = bent[0] - frame.base_m[0]
    assert offset @ frame.tangent[0] == pytest.approx(radius, abs=1e-9)
    assert offset @ frame.up[0] == pytest.approx(radius + 0.015, abs=1e-9)
