"""Replay mode's pure parts: reading a recording, the core at a playhead, the playhead."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header, Message
from bris.schemas.topics import Topic, Topics
from bris.services.console.core import NS_PER_S, ActionRefusedError, ConsoleLimits, Status
from bris.services.console.replay import Playhead, ReplayCore, apply, load
from bris.services.recorder.core import Recorder, RecorderSettings
from bris.services.synthetic.core import camera_loop
from bris.shared import codec
from bris.shared.bus import RawSample

RIG = "rig1"
START_NS = 1_800_000_000 * NS_PER_S
#: (start, end, zone, cue, distance) of the recorded assessments: the FOB advancing.
ZONES = ((0.0, 1.0, m.Zone.I, m.Cue.ADVANCE, 0.05), (1.0, 2.0, m.Zone.II, m.Cue.MAINTAIN, 0.02))
ZONES += ((2.0, 3.0, m.Zone.III, m.Cue.WITHDRAW, 0.005),)


class TrialWriter:
    """Writes messages to an MCAP through the real recorder, at chosen log times."""

    def __init__(self, directory: Path) -> None:
        self.recorder = Recorder(RecorderSettings(output_dir=directory, fsync=False))
        self.seq: dict[str, int] = {}

    def put(self, topic: Topic[Any], t_s: float, name: str | None = None, **fields: Any) -> None:
        key = topic.key(RIG, name)
        seq = self.seq.get(key, 0)
        self.seq[key] = seq + 1
        t_ns = START_NS + round(t_s * NS_PER_S)
        message: Message = topic.model(
            header=Header(source="trial", seq=seq, stamp_ns=t_ns), **fields
        )
        self.raw(key, codec.encode(message), codec.encoding_for(topic.model), t_ns)

    def raw(self, key: str, payload: bytes, encoding: str, t_ns: int) -> None:
        self.recorder.record(RawSample(key, payload, encoding, t_ns, t_ns))

    def close(self) -> Path:
        path = self.recorder.current_path
        self.recorder.close()
        assert path is not None
        return path


def write_trial(directory: Path) -> Path:
    """Three seconds: FOB frames for two, the zone going I → II → III, a fault at 1.5 s,
    phases, health, an e-stop at 2.5 s, and one undecodable mouthpiece sample."""
    w = TrialWriter(directory)
    jpeg = camera_loop(m.CameraId.FOB, frames=1)[0]
    for i in range(31):
        t = i / 10
        if t < 2.0:
            w.put(
                Topics.CAMERA_FOB,
                t,
                camera=m.CameraId.FOB,
                encoding=m.ImageEncoding.JPEG,
                width_px=640,
                height_px=480,
                data=jpeg,
            )
        for start, end, zone, cue, distance in ZONES:
            if start <= t < end:
                w.put(
                    Topics.ASSESSMENT,
                    t,
                    frame_seq=i,
                    frame_stamp_ns=0,
                    carina_distance_m=distance,
                    zone=zone,
                    cue=cue,
                    lumen_center_px=np.array([330.0, 250.0]),
                    misalignment_px=np.array([10.0, 10.0]),
                    confidence=0.8,
                    carina_detected=zone is not m.Zone.I,
                    backend="recorded",
                )
        w.put(
            Topics.PHASE,
            t,
            phase=m.Phase.NAVIGATION,
            entered_ns=START_NS,
            allowed_next=(m.Phase.TARGET_REACHED, m.Phase.ABORTED),
        )
        if t >= 1.5:
            w.put(
                Topics.FAULT,
                t,
                code="zone_iii",
                severity=m.Severity.WARNING,
                component="supervisor",
                message="zone III",
                active=t < 2.8,
            )
        if i % 10 == 0:
            w.put(
                Topics.HEALTH,
                t,
                name="camera",
                service="camera",
                state=m.HealthState.RUNNING,
                uptime_s=t,
                loop_rate_hz=200.0,
                deadline_misses=0,
            )
    w.put(Topics.ESTOP, 2.5, engaged=True, reason="debrief", operator="operator-b")
    w.raw(
        Topics.CAMERA_MOUTHPIECE.key(RIG),
        b"\x93garbage",
        codec.encoding_for(m.ImageFrame),
        START_NS + NS_PER_S // 2,
    )
    # Another rig's stream and a stream the console does not show are left out.
    w.put(Topics.JOYSTICK, 0.1, axes=(0.0, 0.0, 0.0), throttle=0.5, hat=(0, 0), buttons=())
    return w.close()


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_trial(tmp_path_factory.mktemp("trial"))


def at(replay: ReplayCore, t_s: float) -> int:
    return replay.recording.start_ns + round(t_s * NS_PER_S)


def test_load_keeps_what_the_page_shows(trial: Path) -> None:
    recording = load(trial)
    assert recording.rig == RIG and recording.truncation is None
    assert recording.duration_s == pytest.approx(3.0)
    keys = {k.split("/", 2)[2] for k in recording.channels}
    assert keys == {
        "camera/fob",
        "camera/mouthpiece",
        "perception/assessment",
        "safety/phase",
        "safety/fault",
        "health/camera",
        "safety/estop",
    }


def test_seek_shows_the_state_at_that_time(trial: Path) -> None:
    replay = ReplayCore(load(trial), ConsoleLimits())
    zones = []
    for t in (0.5, 1.5, 2.5, 0.2):
        replay.seek(at(replay, t))
        zones.append(replay.core.view(replay.t_ns).guidance.zone)
    assert zones == [m.Zone.I, m.Zone.II, m.Zone.III, m.Zone.I]

    replay.seek(at(replay, 1.0))
    view = replay.core.view(replay.t_ns)
    assert view.fob.stream.status is Status.LIVE
    assert view.phase.phase is m.Phase.NAVIGATION
    assert not view.actions_enabled and view.mode == "replay"
    assert [s.name for s in view.services] == ["camera"]
    assert view.faults == ()
    # The undecodable mouthpiece sample at 0.5 s is counted as bad data.
    assert view.mouthpiece.stream.bad_data and view.mouthpiece.stream.status is Status.MISSING


def test_the_recordings_own_gaps_show_as_stale(trial: Path) -> None:
    replay = ReplayCore(load(trial), ConsoleLimits())
    replay.seek(at(replay, 2.9))
    view = replay.core.view(replay.t_ns)
    # FOB frames stopped at 1.9 s in the recording: at 2.9 s the picture is a second old.
    assert view.fob.stream.status is Status.STALE
    assert view.fob.stream.age_text == "1.0 s"
    assert view.estop.last_seen is not None and "operator-b" in view.estop.last_seen


def test_playing_forward_matches_seeking(trial: Path) -> None:
    played = ReplayCore(load(trial), ConsoleLimits())
    for i in range(1, 80):
        played.advance_to(at(played, i * 0.033))
    sought = ReplayCore(load(trial), ConsoleLimits())
    sought.seek(played.t_ns)
    a, b = played.core.view(played.t_ns), sought.core.view(sought.t_ns)
    assert a.guidance == b.guidance and a.fob.stream == b.fob.stream
    assert [f.code for f in a.faults] == [f.code for f in b.faults] == ["zone_iii"]
    assert a.faults[0].active
    # Backwards is a seek.
    played.advance_to(at(played, 0.5))
    assert played.core.view(played.t_ns).guidance.zone is m.Zone.I


def test_playhead() -> None:
    head = Playhead(start_ns=0, end_ns=3 * NS_PER_S, t_ns=0)
    assert head.tick(NS_PER_S) == 0  # paused
    apply(head, {"action": "play"})
    apply(head, {"action": "rate", "rate": 2})
    assert head.tick(NS_PER_S) == 2 * NS_PER_S
    assert head.tick(NS_PER_S) == 3 * NS_PER_S and not head.playing  # stops at the end
    apply(head, {"action": "play"})
    assert head.t_ns == 0 and head.playing  # from the start again
    apply(head, {"action": "seek", "t_s": 1.25})
    timeline = head.timeline("trial.mcap")
    assert timeline.t_s == 1.25 and timeline.t_text in ("0:01.2", "0:01.3")
    apply(head, {"action": "seek", "t_s": 99})
    assert head.t_ns == 3 * NS_PER_S
    apply(head, {"action": "pause"})
    assert not head.playing
    for bad in (
        {"action": "seek"},
        {"action": "seek", "t_s": True},
        {"action": "rate", "rate": 100},
        {"action": "jump"},
    ):
        with pytest.raises(ActionRefusedError):
            apply(head, bad)
