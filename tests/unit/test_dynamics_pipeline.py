"""collect → train → eval end to end on a tiny dataset: the files are what the docs say, a
seed gives the same data and the same weights, eval prints one JSON object per the issue."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from bris.services.dynamics.artifact import load_artifact, read_artifact
from bris.services.dynamics.collect import CollectConfig, collect
from bris.services.dynamics.dataset import DT_S, data_hash, load_dataset
from bris.services.dynamics.evaluate import MODELS
from bris.services.dynamics.export import HISTORY_FRAMES, LATENT_DIM, STATE_DIM
from bris.services.dynamics.train import TrainConfig, train
from bris.shared.cli import main as bris_main

SESSION = 50
CONFIG = CollectConfig(transitions=3 * SESSION, session_transitions=SESSION, seed=11)


def _quiet(_text: str) -> None:
    pass


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dyn") / "data"
    summary = collect(out, CONFIG, progress=_quiet)
    assert summary["transitions"] == 3 * SESSION
    return out


@pytest.fixture(scope="module")
def artifact(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("art") / "dynamics.npz"
    train(data_dir, out, TrainConfig(epochs=2, validation_fraction=0.34), progress=_quiet)
    return out


def test_the_dataset_is_as_documented(data_dir: Path) -> None:
    dataset = load_dataset(data_dir)
    assert dataset.transitions == 3 * SESSION
    ids = [s.session_id for s in dataset.sessions]
    assert ids == ["11-0", "11-1", "11-2"]
    scenarios = [entry["scenario"] for entry in dataset.manifest["sessions"]]
    assert scenarios == ["straight", "autopilot", "bends"]
    for s in dataset.sessions:
        assert s.backbone_m.shape == (SESSION + 1, 48, 3)
        assert s.u.shape == (SESSION, 5)
        assert np.all(s.u[:, :4] >= 0.0)  # a tendon only pulls
        assert np.all(np.abs(s.u[:, 4]) <= CONFIG.max_insertion_m_s)
        # the tip is the distal backbone point; v by finite differences at 50 Hz
        np.testing.assert_allclose(s.tip_p_m, s.backbone_m[:, -1], atol=1e-6)
        np.testing.assert_allclose(s.tip_v_m_s[1:], np.diff(s.tip_p_m, axis=0) / DT_S)
        assert np.all(s.tip_v_m_s[0] == 0.0)
        # the sensed copy is the truth plus sensor noise (about 0.5 mm), not a copy
        noise = s.sensed_m - s.backbone_m
        assert 1e-4 < float(noise.std()) < 5e-3
    # the FOB went somewhere: insertion and tendons did act
    assert max(float(s.insertion_m.max()) for s in dataset.sessions) > 0.005
    assert max(float(s.u[:, :4].max()) for s in dataset.sessions) > 0.03


def test_collection_is_deterministic_for_a_seed(data_dir: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    collect(again, CONFIG.model_copy(update={"transitions": SESSION}), progress=_quiet)
    first = np.load(data_dir / "session_0000.npz")
    second = np.load(again / "session_0000.npz")
    assert sorted(first.files) == sorted(second.files)
    for key in first.files:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)


def test_train_writes_a_loadable_artifact_with_metadata(data_dir: Path, artifact: Path) -> None:
    loaded = load_artifact(artifact)
    z = loaded.encoder(np.zeros((HISTORY_FRAMES, 48, 3)))
    assert z.shape == (LATENT_DIM,)
    x_next = loaded.mlp.predict(np.zeros(STATE_DIM), z, np.zeros(5))
    assert x_next.shape == (STATE_DIM,)
    assert np.all(np.isfinite(x_next))
    meta = loaded.metadata
    assert meta["data"]["hash_sha256"] == data_hash(data_dir)
    assert meta["config"]["epochs"] == 2
    assert meta["code_version"]
    train_ids, val_ids = meta["sessions"]["train"], meta["sessions"]["validation"]
    assert not set(train_ids) & set(val_ids)
    assert sorted(train_ids + val_ids) == ["11-0", "11-1", "11-2"]
    assert set(meta["metrics"]["validation"]) >= set(MODELS)
    size = artifact.stat().st_size + artifact.with_suffix(".json").stat().st_size
    assert size < 2_000_000


def test_training_is_deterministic_for_a_seed(
    data_dir: Path, artifact: Path, tmp_path: Path
) -> None:
    again = tmp_path / "again.npz"
    train(data_dir, again, TrainConfig(epochs=2, validation_fraction=0.34), progress=_quiet)
    _, first, _ = read_artifact(artifact)
    _, second, _ = read_artifact(again)
    assert sorted(first) == sorted(second)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)


def test_eval_prints_one_json_object_for_the_held_out_sessions(
    data_dir: Path, artifact: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = bris_main(
        ["dynamics", "eval", "--data", str(data_dir), "--artifact", str(artifact), "--json"]
    )
    captured = capsys.readouterr()
    assert code == 0
    result = json.loads(captured.out)  # exactly one object on stdout
    assert list(result) == list(MODELS)
    for row in result.values():
        assert set(row) == {"rmse_1step_mm", "rmse_10step_mm"}
        assert all(np.isfinite(v) and v >= 0.0 for v in row.values())
    assert "held-out sessions" in captured.err


def test_eval_refuses_when_every_session_was_trained_on(
    data_dir: Path, artifact: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    meta_path = tmp_path / "all.json"
    npz = tmp_path / "all.npz"
    npz.write_bytes(artifact.read_bytes())
    meta = json.loads(artifact.with_suffix(".json").read_text(encoding="utf-8"))
    meta["sessions"]["train"] = ["11-0", "11-1", "11-2"]
    meta_path.write_text(json.dumps(meta), encoding="utf-8")
    code = bris_main(["dynamics", "eval", "--data", str(data_dir), "--artifact", str(npz)])
    assert code == 2
    assert "every session" in capsys.readouterr().err


def test_collect_and_train_reject_bad_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert bris_main(["dynamics", "collect", "--out", str(tmp_path), "--transitions", "3"]) == 2
    assert bris_main(["dynamics", "train", "--data", str(tmp_path), "--out", "x.npz"]) == 2
    assert "manifest.json" in capsys.readouterr().err


def test_a_warm_started_learned_model_starts_as_the_tip_only_network(data_dir: Path) -> None:
    """Staged training: the learned network copies tip-only's weights with z's inputs zeroed,
    so before it learns anything its prediction is tip-only's, whatever z is."""
    import torch

    from bris.services.dynamics.dataset import split_by_session, windows
    from bris.services.dynamics.train import normalisation, train_network

    dataset = load_dataset(data_dir)
    train_ids, val_ids = split_by_session([s.session_id for s in dataset.sessions], 0.34, seed=0)
    train_w = windows(dataset.select(train_ids))
    val_w = windows(dataset.select(val_ids))
    norms = normalisation(train_w)
    config = TrainConfig(epochs=1)
    tip_net, _, _ = train_network(
        config, norms, train_w, val_w, with_encoder=False, progress=_quiet, label="t"
    )
    frozen = TrainConfig(epochs=1, learning_rate=1e-12)  # one step that changes nothing
    net, encoder, _ = train_network(
        frozen, norms, train_w, val_w, with_encoder=True, progress=_quiet, label="l", init=tip_net
    )
    assert encoder is not None
    x = torch.as_tensor(train_w.states[train_w.index[:32]], dtype=torch.float32)
    u = torch.as_tensor(train_w.u[train_w.index[:32]], dtype=torch.float32)
    z = torch.randn(32, LATENT_DIM)
    # without the warm start the same z moves the prediction
    cold, _, _ = train_network(
        frozen, norms, train_w, val_w, with_encoder=True, progress=_quiet, label="c"
    )
    with torch.no_grad():
        expected = tip_net(x, torch.zeros_like(z), u)
        torch.testing.assert_close(net(x, z, u), expected, atol=1e-6, rtol=0.0)
        assert float((cold(x, z, u) - cold(x, torch.zeros_like(z), u)).abs().max()) > 1e-4


def test_warm_start_needs_the_tip_only_network(data_dir: Path, tmp_path: Path) -> None:
    config = TrainConfig(epochs=1, warm_start=True, tip_only=False, validation_fraction=0.34)
    with pytest.raises(ValueError, match="warm_start"):
        train(data_dir, tmp_path / "a.npz", config, progress=_quiet)
