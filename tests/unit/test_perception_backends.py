"""Depth backends: the Depth Anything V2 code path with a small randomly initialised config of
the real architecture (shapes, dtype, device, preprocessing, local-only loading), the shipped
CPU default, and the oracle."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

from bris.services.perception import backends
from bris.services.perception.backends import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BackendUnavailableError,
    DepthAnythingBackend,
    OracleBackend,
    TinyDepthBackend,
    depth_anything_source,
    disparity_to_depth,
    make_backend,
    preprocess,
)


def tiny_depth_anything() -> DepthAnythingForDepthEstimation:
    """The real architecture (DINOv2 ViT backbone + DPT neck and head), shrunk, random."""
    torch.manual_seed(0)
    backbone = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=56,
        out_indices=[1, 2, 3, 4],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
    )
    return DepthAnythingForDepthEstimation(config)


def picture(height: int = 80, width: int = 96) -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.integers(0, 255, (height, width, 3), dtype=np.uint8)


def test_preprocess_resizes_normalises_and_puts_channels_first() -> None:
    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[..., 0] = 255
    x = preprocess(rgb, 56)
    assert x.shape == (3, 56, 56) and x.dtype == np.float32
    expected = [(1.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0], -IMAGENET_MEAN[1] / IMAGENET_STD[1]]
    assert float(x[0].mean()) == pytest.approx(expected[0], abs=1e-3)
    assert float(x[1].mean()) == pytest.approx(expected[1], abs=1e-3)


def test_preprocess_needs_a_multiple_of_the_patch() -> None:
    with pytest.raises(ValueError, match="14"):
        preprocess(picture(), 50)


def test_depth_anything_path_on_cpu_shapes_and_dtype() -> None:
    backend = DepthAnythingBackend("small", model=tiny_depth_anything(), input_px=56, device="cpu")
    assert backend.device.type == "cpu" and backend.dtype == torch.float32
    assert next(backend.model.parameters()).dtype == torch.float32
    assert not backend.model.training
    x = backend.inputs(picture())
    assert tuple(x.shape) == (1, 3, 56, 56) and x.dtype == torch.float32
    disparity = backend.disparity(picture())
    assert disparity.shape == (80, 96)  # back at the frame's size
    result = backend.estimate(picture())
    assert result.depth.shape == (80, 96) and result.depth.dtype == np.float32
    assert np.isfinite(result.depth).all() and (result.depth > 0).all()
    assert not result.metric
    assert backend.name == "depth-anything-small"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (the GPU host)")
def test_depth_anything_half_precision_on_cuda() -> None:
    backend = DepthAnythingBackend("base", model=tiny_depth_anything(), input_px=56)
    assert backend.device.type == "cuda" and backend.dtype == torch.float16
    assert backend.inputs(picture()).dtype == torch.float16
    assert backend.estimate(picture()).depth.dtype == np.float32


def test_depth_anything_half_precision_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where CUDA is present it is chosen with fp16 (checked here without a GPU: the model's
    move is intercepted)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    moves: list[dict[str, Any]] = []
    model = tiny_depth_anything()
    monkeypatch.setattr(model, "to", lambda **kw: moves.append(kw) or model)
    backend = DepthAnythingBackend("small", model=model, input_px=56)
    assert backend.device.type == "cuda" and backend.dtype == torch.float16
    assert moves == [{"device": torch.device("cuda"), "dtype": torch.float16}]


def test_disparity_becomes_depth_far_where_disparity_is_small() -> None:
    disparity = np.linspace(0.0, 10.0, 100, dtype=np.float32).reshape(10, 10)
    depth = disparity_to_depth(disparity)
    flat = depth.ravel()
    assert (np.diff(flat) <= 1e-6).all()  # monotonically nearer as disparity grows
    assert np.isfinite(flat).all() and flat.max() <= 50.0 + 1e-3


def test_weights_directory_is_found_first(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    folder = tmp_path / "small"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    monkeypatch.setenv(backends.DEPTH_ANYTHING_DIR_ENV, str(tmp_path))
    assert depth_anything_source("small", None) == (str(folder), folder)
    # no directory: the Hugging Face repository id, looked up in the local cache only
    assert depth_anything_source("base", None) == (backends.DEPTH_ANYTHING_REPOS["base"], None)
    with pytest.raises(ValueError, match="size"):
        depth_anything_source("huge", None)


def test_loading_is_local_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, dict[str, Any]]] = []

    def fake(source: str, **kwargs: Any) -> DepthAnythingForDepthEstimation:
        calls.append((source, kwargs))
        return tiny_depth_anything()

    monkeypatch.setattr(DepthAnythingForDepthEstimation, "from_pretrained", fake)
    backend = DepthAnythingBackend("base", weights_dir=tmp_path / "none", input_px=56, device="cpu")
    assert calls == [(backends.DEPTH_ANYTHING_REPOS["base"], {"local_files_only": True})]
    assert backend.name == "depth-anything-base"


def test_missing_weights_say_where_they_go(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv(backends.DEPTH_ANYTHING_DIR_ENV, str(tmp_path / "weights"))
    with pytest.raises(BackendUnavailableError, match="depth-anything"):
        make_backend("depth-anything-small")


def test_the_cpu_default_ships_and_gives_relative_depth() -> None:
    backend = make_backend("tiny")
    assert isinstance(backend, TinyDepthBackend) and not backend.metric
    result = backend.estimate(picture(256, 256))
    assert result.depth.shape == (64, 64) and result.depth.dtype == np.float32
    assert np.isfinite(result.depth).all() and (result.depth > 0).all()


def test_tiny_backend_without_weights_says_how_to_train(tmp_path: Path) -> None:
    with pytest.raises(BackendUnavailableError, match="bris perception train"):
        TinyDepthBackend(tmp_path / "missing.pt")


def test_oracle_passes_the_simulator_depth_through_and_needs_it() -> None:
    truth = np.full((8, 8), 0.02, np.float32)
    truth[0, 0] = np.nan
    result = OracleBackend().estimate(picture(8, 8), truth)
    assert result.metric and np.isfinite(result.depth).all()
    assert result.depth[1, 1] == pytest.approx(0.02)
    with pytest.raises(ValueError, match="evaluation"):
        OracleBackend().estimate(picture(8, 8))


def test_unknown_backend_is_named() -> None:
    with pytest.raises(ValueError, match="choose one of"):
        make_backend("midas")
