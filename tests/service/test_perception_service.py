"""The perception service as a real process on Zenoh: FOB frames in, assessment and overlay out;
stale frames dropped and counted; a corrupt frame gives no guidance."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.schemas.topics import Topics
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until

pytestmark = pytest.mark.service

SIZE = 256


def airway_jpeg() -> bytes:
    """A lit tube seen down its axis: bright wall, dark lumen, a little texture."""
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    r = np.hypot(x - 127.5, y - 127.5) / 128.0
    light = np.clip(r * 1.3, 0.0, 1.0) ** 1.5
    rng = np.random.default_rng(0)
    grey = np.clip(light * 210.0 + rng.normal(0.0, 3.0, light.shape), 0, 255)
    bgr = np.stack([grey * 0.55, grey * 0.6, grey], axis=-1).astype(np.uint8)
    ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return bytes(buffer.tobytes())


def test_frames_in_assessment_and_overlay_out(launcher: Launcher) -> None:
    bus = launcher.bus
    assessments = bus.queue(Topics.ASSESSMENT, maxlen=100)
    overlays = bus.queue(Topics.OVERLAY, maxlen=100)
    health = bus.queue(Topics.HEALTH, maxlen=100, name="perception")
    frames = bus.publisher(Topics.CAMERA_FOB)
    linear = bus.publisher(Topics.LINEAR_STATE)
    launcher.start("perception", ["health_period_s=0.2", "max_frame_age_s=1.0"])
    launcher.wait_alive(["perception"], timeout_s=60.0)
    wait_until(frames.has_subscribers, "perception subscribed to camera/fob", 10.0)
    data = airway_jpeg()
    axis = {
        "position_m": 0.2,
        "velocity_m_s": 0.0,
        "homed": True,
        "moving": False,
        "at_limit": False,
    }
    fields = {
        "camera": m.CameraId.FOB,
        "encoding": m.ImageEncoding.JPEG,
        "width_px": SIZE,
        "height_px": SIZE,
    }

    # a fresh frame: one assessment for it, and an overlay
    linear.send(fob_insertion=axis, et_advance=axis, connected=True)
    sent = frames.send(data=data, **fields)
    got: list[m.AirwayAssessment] = []

    def assessed(seq: int) -> bool:
        got.extend(a for a in assessments.drain() if isinstance(a, m.AirwayAssessment))
        return any(a.frame_seq == seq for a in got)

    wait_until(lambda: assessed(sent.header.seq), "an assessment of the frame", 30.0)
    first = next(a for a in got if a.frame_seq == sent.header.seq)
    assert first.backend == "tiny"
    assert first.frame_stamp_ns == sent.header.stamp_ns
    assert first.lumen_center_px is not None and first.misalignment_px is not None
    assert first.cue is not m.Cue.ADVANCE or first.confidence >= 0.5
    wait_until(lambda: len(overlays) > 0, "an overlay frame", 10.0)
    overlay = overlays.pop()
    assert isinstance(overlay, m.ImageFrame) and overlay.encoding is m.ImageEncoding.JPEG
    picture = cv2.imdecode(np.frombuffer(overlay.data, np.uint8), cv2.IMREAD_COLOR)
    assert picture is not None and picture.shape == (overlay.height_px, overlay.width_px, 3)

    # a stale frame (stamped 5 s ago): dropped, counted, never assessed
    old = time.time_ns() - 5_000_000_000
    stale = m.ImageFrame(header=Header(source="test", seq=9000, stamp_ns=old), data=data, **fields)
    frames.publish(stale)

    def stale_counted() -> bool:
        for message in health.drain():
            assert isinstance(message, m.ServiceHealth)
            for stream in message.streams:
                if (
                    stream.key.endswith("camera/fob")
                    and stream.direction == "in"
                    and stream.dropped >= 1
                ):
                    return True
        return False

    wait_until(stale_counted, "the stale frame counted as dropped in health", 10.0)

    # a corrupt frame: assessed as unknown, no guidance, no confidence
    corrupt = frames.send(data=b"\xff\xd8\xff\xe0 not a jpeg", **fields)
    wait_until(lambda: assessed(corrupt.header.seq), "an assessment of the corrupt frame", 10.0)
    bad = next(a for a in got if a.frame_seq == corrupt.header.seq)
    assert bad.zone is m.Zone.UNKNOWN and bad.cue is m.Cue.NONE and bad.confidence == 0.0
    assert not any(a.frame_seq == 9000 for a in got)
    assert launcher.stop("perception") == 0
