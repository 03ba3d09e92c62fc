"""Re-training the CPU default: where the poses are drawn, the seeds, the loss, the command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bris.services.perception import train
from bris.services.perception.model import INPUT_PX, OUTPUT_PX


def test_poses_cover_the_far_band_and_the_pharynx() -> None:
    glottis_to_carina = 0.12
    stations = train._stations(
        np.random.default_rng(0), 4000, glottis_to_carina, oesophagus_fraction=0.0
    )
    above = np.array([-st.s_m for st in stations if st.path == "main"])
    bronchi = [st for st in stations if st.path != "main"]
    lo, hi = train.FAR_BAND_M
    in_band = np.mean((above >= lo) & (above <= hi))
    # the far band gets its own share on top of its part of the uniform draw
    uniform_share = train.MIX_ANYWHERE * (hi - lo) / (glottis_to_carina + 0.01)
    assert in_band * len(above) / len(stations) == pytest.approx(
        train.MIX_FAR_BAND + uniform_share, abs=0.03
    )
    pharynx = np.mean(above > glottis_to_carina + 0.01)
    assert pharynx > 0.5 * train.MIX_PHARYNX
    assert above.max() <= glottis_to_carina + train.PHARYNX_ABOVE_GLOTTIS_M
    share = 1.0 - train.MIX_ANYWHERE - train.MIX_FAR_BAND - train.MIX_PHARYNX
    assert len(bronchi) / len(stations) == pytest.approx(share, abs=0.03)
    assert {st.path for st in bronchi} == {"right_bronchus", "left_bronchus"}


def test_oesophagus_poses_run_to_its_cap_and_leave_the_mix_in_proportion() -> None:
    from bris.services.perception.dataset import OESOPHAGUS_CAP_CLEARANCE_M

    rng = np.random.default_rng(0)
    stations = train._stations(rng, 4000, 0.12, oesophagus_length_m=0.09, oesophagus_fraction=0.3)
    down = np.array([st.s_m for st in stations if st.path == "oesophagus"])
    assert len(down) / len(stations) == pytest.approx(0.3, abs=0.03)
    assert down.min() >= 0.0 and down.max() <= 0.09 - OESOPHAGUS_CAP_CLEARANCE_M
    assert down.max() > 0.08  # the capped end itself is in the set, where tiny went wrong
    rest = [st for st in stations if st.path != "oesophagus"]
    bronchi = sum(1 for st in rest if st.path != "main")
    share = 1.0 - train.MIX_ANYWHERE - train.MIX_FAR_BAND - train.MIX_PHARYNX
    assert bronchi / len(rest) == pytest.approx(share, abs=0.03)
    with pytest.raises(ValueError, match="oesophagus fraction"):
        train._stations(rng, 1, 0.12, oesophagus_fraction=1.5)


@pytest.mark.parametrize("first_seed", [0, 999, 1995, 2000])
def test_training_seeds_stay_in_their_range(first_seed: int) -> None:
    with pytest.raises(ValueError, match="training seeds"):
        train.generate(16, 8, first_seed=first_seed)


def frames(count: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    images = rng.integers(0, 255, (count, INPUT_PX, INPUT_PX, 3), dtype=np.uint8)
    depths = rng.uniform(0.005, 0.15, (count, OUTPUT_PX, OUTPUT_PX)).astype(np.float32)
    return {"images": images, "depths": depths}


def test_render_only_reuses_saved_frames_and_writes_no_weights(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for name, count in (("a.npz", 3), ("b.npz", 2)):
        np.savez_compressed(tmp_path / name, **frames(count))
    code = train.main(
        frames=0,
        seeds=1,
        epochs=0,
        out=tmp_path / "w.pt",
        data=[tmp_path / "a.npz", tmp_path / "b.npz"],
        as_json=True,
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report == {"weights": None, "frames": 5}
    assert not (tmp_path / "w.pt").exists()


def test_a_fine_tune_starts_from_the_given_weights(tmp_path: Path) -> None:
    import torch

    data = frames(8)
    model, figures = train.fit(data, epochs=1, init=train.WEIGHTS_PATH, threads=1)
    assert set(figures) == {"train_si_rmse", "val_si_rmse"}
    assert all(np.isfinite(v) for v in figures.values())
    shipped = torch.load(train.WEIGHTS_PATH, weights_only=True)
    tuned = model.state_dict()  # type: ignore[attr-defined]
    # one short epoch at a third of the rate moves the weights only a little
    key = "e1.0.weight"
    change = float((tuned[key] - shipped[key].float()).abs().mean())
    assert 0.0 < change < 0.5 * float(shipped[key].float().abs().mean())


def test_missing_init_weights_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    np.savez_compressed(tmp_path / "a.npz", **frames(2))
    code = train.main(
        frames=0,
        seeds=1,
        epochs=1,
        out=tmp_path / "w.pt",
        data=[tmp_path / "a.npz"],
        as_json=True,
        init=tmp_path / "nothing.pt",
    )
    assert code == 2 and "nothing.pt" in capsys.readouterr().err
