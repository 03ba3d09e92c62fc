"""``bris mpc sides``: does the learned network know which way each tendon bends the tip?

For every ``every``-th state of the artifact's held-out sessions (a dynamics dataset on
disk), the camera frame is estimated from the sensed backbone exactly as the service does
(:class:`~bris.services.mpc.reference.FrameBackbone`, :class:`ProximalUp`), the learned
one-step effect ``∂p⁺/∂τ_k`` at the recorded state and input is projected on tendon k's
side of the image (:func:`~bris.services.mpc.reference.tendon_sides`), and the projections
are summarised: the fraction pointing the wrong way (< 0), percentiles, in contact and in
free space. The mechanism's answer is known (tendon k bends the tip toward side k,
``tests/unit/test_sim_world.py``); this is why the MPC has a tendon prior (docs/control.md).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bris.services.dynamics.dataset import Session
from bris.services.dynamics.export import HISTORY_FRAMES
from bris.services.mpc.core import ControllerConfig, LoadedModel
from bris.services.mpc.model import NumpyModel
from bris.services.mpc.reference import (
    FrameBackbone,
    ProximalUp,
    camera_rotation,
    proximal_tangent,
    tendon_sides,
)
from bris.shared.output import print_figures


@dataclass(frozen=True)
class SideGains:
    """Per sampled state: the learned effect along each tendon's side, m per N·m per step."""

    along_m_nm: np.ndarray  # (n, 4)
    in_contact: np.ndarray  # (n,) bool


def side_gains(
    model: LoadedModel, sessions: Sequence[Session], config: ControllerConfig, every: int = 5
) -> SideGains:
    numpy_model = NumpyModel(model.mlp)
    along: list[np.ndarray] = []
    contact: list[bool] = []
    for session in sessions:
        frame = FrameBackbone(config.frame_fit_degree, config.frame_average_gain)
        up = ProximalUp(np.array(config.camera_base_up, dtype=float))
        states = session.states
        for t in range(session.transitions):
            backbone = frame.update(session.sensed_m[t].astype(float))
            up.update(proximal_tangent(backbone))
            if t + 1 < HISTORY_FRAMES or t % every:
                continue
            history = session.sensed_m[t + 1 - HISTORY_FRAMES : t + 1].astype(float)
            z = np.asarray(model.encoder(history), dtype=float).reshape(-1)
            numpy_model.set_latent(z)
            b = numpy_model.linearise(states[t][None, :], session.u[t][None, :]).b[0]
            assert up.up is not None
            sides = tendon_sides(camera_rotation(backbone, up.up))
            along.append(np.einsum("ik,ki->k", b[:3, :4], sides))
            contact.append(bool(session.contact_count[t] > 0))
    if not along:
        raise ValueError("no states to sample: sessions too short or none")
    return SideGains(np.array(along), np.array(contact))


def summary(gains: SideGains) -> dict[str, object]:
    def part(mask: np.ndarray) -> dict[str, object]:
        g = gains.along_m_nm[mask] * 1e3  # mm per N·m per step
        if g.size == 0:
            return {"states": 0}
        return {
            "states": int(mask.sum()),
            "wrong_sign": float(np.mean(g < 0.0)),
            "wrong_sign_per_tendon": [float(np.mean(g[:, k] < 0.0)) for k in range(4)],
            "along_mm_nm_p10": float(np.percentile(g, 10)),
            "along_mm_nm_p50": float(np.median(g)),
            "along_mm_nm_p90": float(np.percentile(g, 90)),
        }

    every = np.ones(len(gains.in_contact), dtype=bool)
    return {
        "all": part(every),
        "contact": part(gains.in_contact),
        "free": part(~gains.in_contact),
        "tendons": ["up", "right", "down", "left"],
    }


def main(*, as_json: bool, data: str, artifact: str | None, every: int) -> int:
    from bris.services.dynamics.artifact import load_artifact
    from bris.services.dynamics.dataset import load_dataset

    if every < 1:
        raise SystemExit("bris mpc sides: --every must be at least 1")
    try:
        loaded = load_artifact(None if artifact is None else Path(artifact))
        dataset = load_dataset(Path(data))
    except (OSError, ValueError) as exc:
        raise SystemExit(f"bris mpc sides: {exc}") from None
    held_out = list(loaded.metadata.get("sessions", {}).get("validation", []))
    sessions = dataset.select(held_out)
    if not sessions:
        raise SystemExit(
            f"bris mpc sides: none of the artifact's {len(held_out)} held-out sessions is in {data}"
        )
    print(f"{len(sessions)} held-out sessions, every {every}-th state …", file=sys.stderr)
    gains = side_gains(LoadedModel(loaded.encoder, loaded.mlp), sessions, ControllerConfig(), every)
    result = {"sessions": len(sessions), "every": every, **summary(gains)}
    print_figures(result, as_json)
    return 0
