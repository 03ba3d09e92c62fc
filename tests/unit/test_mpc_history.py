"""The encoder's backbone history, read on the model's time grid by the samples' stamps."""

from __future__ import annotations

import numpy as np
import pytest

from bris.services.dynamics.export import HISTORY_FRAMES, random_residual_mlp
from bris.services.mpc.core import ControllerConfig, LoadedModel, MpcCore
from bris.services.mpc.history import SampledHistory

DT_NS = 20_000_000
POINTS = 48


def moving(t_ns: int) -> np.ndarray:
    """A backbone translating at a constant 10 mm/s along x, bending a little in time."""
    t = t_ns / 1e9
    s = np.linspace(0.0, 0.1, POINTS)
    return np.stack([s + 0.01 * t, 0.002 * t * s, np.zeros(POINTS)], axis=1)


def test_samples_on_the_grid_come_back_as_they_are() -> None:
    history = SampledHistory(HISTORY_FRAMES, DT_NS)
    samples = [moving(k * DT_NS) for k in range(10)]
    for k, points in enumerate(samples):
        history.add(k * DT_NS, points)
    frames = history.frames()
    assert frames is not None and frames.shape == (HISTORY_FRAMES, POINTS, 3)
    for got, want in zip(frames, samples[-HISTORY_FRAMES:], strict=True):
        assert np.array_equal(got, want)  # bit for bit: the lockstep trials do not change


def test_jittered_samples_are_read_back_on_the_grid() -> None:
    rng = np.random.default_rng(0)
    stamps = np.cumsum(rng.uniform(5e6, 70e6, 30)).astype(int)  # 5–70 ms apart
    history = SampledHistory(HISTORY_FRAMES, DT_NS)
    for t in stamps:
        history.add(int(t), moving(int(t)))
    frames = history.frames()
    assert frames is not None
    grid = [int(stamps[-1]) - k * DT_NS for k in range(HISTORY_FRAMES - 1, -1, -1)]
    for got, t in zip(frames, grid, strict=True):
        np.testing.assert_allclose(got, moving(t), atol=1e-12)  # linear in time: exact
    # the last six messages, as before, would be up to 6 × 70 ms = 420 ms of motion
    last_six = [moving(int(t)) for t in stamps[-HISTORY_FRAMES:]]
    assert not np.allclose(np.stack(last_six), frames, atol=1e-5)


def test_too_short_a_span_is_no_history_and_duplicates_and_late_samples_are_placed() -> None:
    history = SampledHistory(HISTORY_FRAMES, DT_NS)
    for k in range(HISTORY_FRAMES - 1):
        history.add(k * DT_NS, moving(k * DT_NS))
    assert history.frames() is None  # 80 ms of samples: the grid needs 100 ms
    history.add(0, moving(0) + 1.0)  # the same sample again: ignored
    assert len(history) == HISTORY_FRAMES - 1
    history.add(7 * DT_NS, moving(7 * DT_NS))  # a gap: interpolated across
    history.add(6 * DT_NS - DT_NS // 2, moving(6 * DT_NS - DT_NS // 2))  # arrives late
    frames = history.frames()
    assert frames is not None
    np.testing.assert_allclose(frames[-1], moving(7 * DT_NS))
    np.testing.assert_allclose(frames[-2], moving(6 * DT_NS), atol=1e-12)
    np.testing.assert_allclose(frames[0], moving(2 * DT_NS))


def test_it_keeps_a_bounded_number_of_samples() -> None:
    history = SampledHistory(HISTORY_FRAMES, DT_NS, keep=10)
    for k in range(100):
        history.add(k * DT_NS, moving(k * DT_NS))
    assert len(history) == 10
    with pytest.raises(ValueError):
        SampledHistory(HISTORY_FRAMES, DT_NS, keep=HISTORY_FRAMES - 1)


def test_the_core_gives_the_encoder_the_grid_not_the_last_messages() -> None:
    seen: list[np.ndarray] = []

    def encoder(frames: np.ndarray) -> np.ndarray:
        seen.append(np.array(frames))
        return np.zeros(16)

    core = MpcCore(ControllerConfig(), LoadedModel(encoder, random_residual_mlp(0)))
    stamps = [0, 10, 45, 60, 95, 100, 130, 150][:]  # ms, irregular
    for ms in stamps[:-1]:
        core.add_backbone_sample(ms * 1_000_000, moving(ms * 1_000_000))
    core.on_backbone(moving(150_000_000), recv_ns=0, sample_ns=150_000_000)
    core._set_latent()  # what a solve and the preparation run
    assert seen, "the encoder was not called"
    expected = np.stack([moving((50 + 20 * k) * 1_000_000) for k in range(HISTORY_FRAMES)])
    np.testing.assert_allclose(seen[-1], expected, atol=1e-12)
