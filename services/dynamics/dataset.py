"""The dynamics dataset on disk: one ``.npz`` per session and a ``manifest.json``.

A session is one continuous teleoperation-like run of the simulator in lockstep, sampled at
50 Hz. With ``T`` transitions it holds ``T + 1`` frames (arrays are float32 unless noted):

==================  ===============  ==========================================================
key                 shape            meaning
==================  ===============  ==========================================================
``backbone_m``      (T+1, 48, 3)     true backbone, proximal -> distal (the last point is the tip)
``sensed_m``        (T+1, 48, 3)     the same through the shape-sensor model (0.5 mm noise, drift)
``tip_p_m``         (T+1, 3)         tip position (float64)
``tip_v_m_s``       (T+1, 3)         tip velocity by finite differences, ``(p_t - p_{t-1}) / dt``
                                     (0 at frame 0, where the FOB starts at rest; float64)
``u``               (T, 5)           input applied from frame t to t+1: four tendon torques N·m
                                     (>= 0; up, right, down, left) and the FOB insertion velocity
                                     m/s (float64)
``contact_count``   (T+1,)           FOB contacts with the airway walls (int32)
``contact_force_n`` (T+1,)           total normal force of those contacts, N
``mouthpiece_count`` (T+1,)          FOB contacts with the mouthpiece channel (int32)
``insertion_m``     (T+1,)           FOB axis position (m past home)
==================  ===============  ==========================================================

``manifest.json`` lists the sessions (file, id, scenario, airway, seed, transitions), the
collection seed and ``dt_s``. Session ids are ``"<collection seed>-<index>"``, unique across
collections with different seeds, so an artifact's held-out list means the same sessions in
any directory.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bris.services.dynamics.export import BACKBONE_POINTS, HISTORY_FRAMES, INPUT_DIM

MANIFEST = "manifest.json"
FORMAT = "bris.dynamics.dataset/1"
DT_S = 0.02


@dataclass(frozen=True)
class Session:
    """One session's arrays (see the module docstring)."""

    session_id: str
    scenario: str
    airway: str
    backbone_m: np.ndarray
    sensed_m: np.ndarray
    tip_p_m: np.ndarray
    tip_v_m_s: np.ndarray
    u: np.ndarray
    contact_count: np.ndarray
    contact_force_n: np.ndarray
    mouthpiece_count: np.ndarray
    insertion_m: np.ndarray

    @property
    def transitions(self) -> int:
        return int(self.u.shape[0])

    @property
    def states(self) -> np.ndarray:
        """``x_t = [p_t, v_t]`` per frame, (T+1, 6)."""
        out: np.ndarray = np.concatenate([self.tip_p_m, self.tip_v_m_s], axis=1)
        return out

    def validate(self) -> None:
        frames = self.transitions + 1
        expected = {
            "backbone_m": (frames, BACKBONE_POINTS, 3),
            "sensed_m": (frames, BACKBONE_POINTS, 3),
            "tip_p_m": (frames, 3),
            "tip_v_m_s": (frames, 3),
            "u": (self.transitions, INPUT_DIM),
            "contact_count": (frames,),
            "contact_force_n": (frames,),
            "mouthpiece_count": (frames,),
            "insertion_m": (frames,),
        }
        for key, shape in expected.items():
            value: np.ndarray = getattr(self, key)
            if value.shape != shape:
                raise ValueError(
                    f"session {self.session_id}: {key} has shape {value.shape}, not {shape}"
                )
            if not np.all(np.isfinite(value)):
                raise ValueError(f"session {self.session_id}: {key} has non-finite values")
        if np.any(self.u[:, :4] < 0.0):
            raise ValueError(
                f"session {self.session_id}: negative tendon torque (a tendon only pulls)"
            )

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "backbone_m": self.backbone_m.astype(np.float32),
            "sensed_m": self.sensed_m.astype(np.float32),
            "tip_p_m": self.tip_p_m.astype(np.float64),
            "tip_v_m_s": self.tip_v_m_s.astype(np.float64),
            "u": self.u.astype(np.float64),
            "contact_count": self.contact_count.astype(np.int32),
            "contact_force_n": self.contact_force_n.astype(np.float32),
            "mouthpiece_count": self.mouthpiece_count.astype(np.int32),
            "insertion_m": self.insertion_m.astype(np.float32),
        }


def session_file(index: int) -> str:
    return f"session_{index:04d}.npz"


def write_session(directory: Path, index: int, session: Session) -> str:
    session.validate()
    name = session_file(index)
    np.savez_compressed(directory / name, **session.arrays())  # type: ignore[arg-type]
    return name


def write_manifest(
    directory: Path, entries: Sequence[dict[str, Any]], meta: dict[str, Any]
) -> Path:
    path = directory / MANIFEST
    body = {"format": FORMAT, "dt_s": DT_S, **meta, "sessions": list(entries)}
    path.write_text(json.dumps(body, indent=1) + "\n", encoding="utf-8")
    return path


@dataclass(frozen=True)
class Dataset:
    directory: Path
    manifest: dict[str, Any]
    sessions: tuple[Session, ...]

    @property
    def transitions(self) -> int:
        return sum(s.transitions for s in self.sessions)

    def select(self, ids: Sequence[str]) -> tuple[Session, ...]:
        wanted = set(ids)
        return tuple(s for s in self.sessions if s.session_id in wanted)


def load_dataset(directory: Path) -> Dataset:
    """Read a dataset written by ``bris dynamics collect``; clear errors if it is not one."""
    path = directory / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(
            f"{directory}: no {MANIFEST} (not a dataset from `bris dynamics collect`)"
        )
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: format is not {FORMAT!r}")
    sessions = []
    for entry in manifest["sessions"]:
        file = directory / entry["file"]
        if not file.is_file():
            raise FileNotFoundError(f"{file}: listed in {MANIFEST} but missing")
        with np.load(file) as data:
            arrays = {key: data[key] for key in data.files}
        try:
            session = Session(
                session_id=str(entry["id"]),
                scenario=str(entry["scenario"]),
                airway=str(entry["airway"]),
                **arrays,
            )
        except TypeError as exc:
            raise ValueError(f"{file}: wrong arrays: {exc}") from None
        session.validate()
        sessions.append(session)
    if not sessions:
        raise ValueError(f"{directory}: the dataset has no sessions")
    return Dataset(directory=directory, manifest=manifest, sessions=tuple(sessions))


def data_hash(directory: Path) -> str:
    """sha256 over the manifest and every session file, in manifest order."""
    digest = hashlib.sha256()
    manifest_path = directory / MANIFEST
    manifest_bytes = manifest_path.read_bytes()
    digest.update(manifest_bytes)
    for entry in json.loads(manifest_bytes)["sessions"]:
        digest.update((directory / entry["file"]).read_bytes())
    return digest.hexdigest()


def split_by_session(
    ids: Sequence[str], validation_fraction: float, seed: int
) -> tuple[list[str], list[str]]:
    """Train and validation session ids: whole sessions on one side, at least one each side
    when there are two or more sessions."""
    if not 0.0 < validation_fraction < 1.0:
        raise ValueError("validation_fraction must be in (0, 1)")
    if len(set(ids)) != len(ids):
        raise ValueError("session ids must be unique")
    if len(ids) < 2:
        raise ValueError("need at least two sessions to split train/validation by session")
    order = np.random.default_rng(seed).permutation(len(ids))
    count = min(len(ids) - 1, max(1, round(validation_fraction * len(ids))))
    val = sorted(ids[i] for i in order[:count])
    train = sorted(ids[i] for i in order[count:])
    return train, val


@dataclass(frozen=True)
class Windows:
    """Transitions as flat arrays for training: frame ``t`` of the concatenated sessions has a
    full history (``t - L + 1 .. t`` in the same session) and a successor ``t + 1``."""

    backbone_m: np.ndarray  # (F, 48, 3) all frames, sessions concatenated
    states: np.ndarray  # (F, 6)
    u: np.ndarray  # (F, 5): u of frame t (zeros on each session's last frame)
    index: np.ndarray  # (N,) int64 frame index t of each usable transition
    session_of: np.ndarray  # (N,) int64 session number (position in the list)


def windows(sessions: Sequence[Session], *, sensed: bool = False, horizon: int = 1) -> Windows:
    """Usable transitions: history of ``HISTORY_FRAMES`` frames and ``horizon`` successors."""
    if horizon < 1:
        raise ValueError("horizon must be >= 1")
    frames, states, inputs, index, owner = [], [], [], [], []
    offset = 0
    for number, s in enumerate(sessions):
        count = s.transitions + 1
        frames.append(s.sensed_m if sensed else s.backbone_m)
        states.append(s.states)
        inputs.append(np.vstack([s.u, np.zeros((1, INPUT_DIM))]))
        t = np.arange(HISTORY_FRAMES - 1, count - horizon)
        index.append(offset + t)
        owner.append(np.full(t.shape, number))
        offset += count
    if not frames:
        raise ValueError("no sessions")
    return Windows(
        backbone_m=np.concatenate(frames).astype(np.float32),
        states=np.concatenate(states).astype(np.float64),
        u=np.concatenate(inputs).astype(np.float64),
        index=np.concatenate(index).astype(np.int64),
        session_of=np.concatenate(owner).astype(np.int64),
    )
