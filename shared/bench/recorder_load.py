"""Load generator for ``bris bench recorder``: every nominal stream at a multiple of its rate.

Run as ``python -m bris.shared.bench.recorder_load --connect ENDPOINT --scale 10 --seconds S``.
It waits until every publisher has a matching subscriber (so start-up is not counted as
loss), publishes for S seconds, and prints one JSON object on stdout: how many it sent per
key. A line ``started`` goes to stderr when publishing begins.

Each stream's message is built and validated once; per sample only the header changes, so
the payload is packed from the pre-packed body (exactly what :func:`codec.encode` would
give: see :class:`HeaderStamper`). Camera frames are a 640×480 JPEG encoded once.
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np

from bris.schemas import messages as m
from bris.schemas.base import Header, Message
from bris.schemas.topics import NAME_SLOT, Topic, Topics
from bris.shared import codec
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport
from bris.shared.bus.transport import RawPublisher

M = TypeVar("M", bound=Message)

SOURCE = "bench-load"
IMAGE_WIDTH = 640
IMAGE_HEIGHT = 480
SUBSCRIBER_TIMEOUT_S = 20.0
#: Distinct frames each image stream cycles through: identical frames back to back would
#: compress to almost nothing in an MCAP chunk, which real video never does.
FRAMES_PER_STREAM = 8


def jpeg_frame(width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT, seed: int = 7) -> bytes:
    """A textured synthetic image as JPEG (tens of kB, like a real endoscope frame)."""
    import cv2

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    # A dark lumen in a pink wall, rings, and sensor noise: JPEG cannot flatten it away.
    r = np.hypot(x - width / 2, y - height / 2)
    wall = 150 + 60 * np.sin(r / 9.0)
    noise = rng.normal(0, 5, (height, width))
    image = np.stack([wall * 0.7 + noise, wall * 0.55 + noise, wall + noise], axis=-1)
    image[r < height / 6] *= 0.25
    ok, encoded = cv2.imencode(
        ".jpg", np.clip(image, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 80]
    )
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return bytes(encoded)


def _axis(position_m: float) -> m.AxisState:
    return m.AxisState(
        position_m=position_m, velocity_m_s=0.001, homed=True, moving=True, at_limit=False
    )


def example_fields(topic: Topic[M], jpeg: bytes) -> dict[str, Any]:
    """Valid fields (all but the header) of a typical message on ``topic``."""
    model = topic.model
    four = np.array([0.11, 0.22, 0.33, 0.44])
    three = np.array([0.01, -0.02, 0.3])
    if model is m.Backbone:
        return {"points_m": np.linspace(0.0, 0.12, m.BACKBONE_POINTS * 3).reshape(-1, 3)}
    if model is m.TipState:
        return {"position_m": three, "velocity_m_s": three / 10}
    if model is m.JoystickState:
        return {"axes": (0.1, -0.2, 0.0), "throttle": 0.5, "hat": (0, 1), "buttons": (False,) * 8}
    if model is m.TendonState:
        return {
            "position_rad": four,
            "velocity_rad_s": -four,
            "current_a": four / 10,
            "torque_nm": four / 100,
            "hardware_error": (0, 0, 0, 0),
            "torque_enabled": True,
            "connected": True,
        }
    if model is m.LinearAxesState:
        return {"fob_insertion": _axis(0.12), "et_advance": _axis(0.0), "connected": True}
    if model is m.ArmState:
        return {
            "position_m": three,
            "orientation_xyzw": np.array([0.0, 0.0, 0.0, 1.0]),
            "linear_velocity_m_s": three / 100,
            "mode": m.ArmMode.VELOCITY,
        }
    if model is m.ImageFrame:
        camera = m.CameraId.MOUTHPIECE if topic is Topics.CAMERA_MOUTHPIECE else m.CameraId.FOB
        return {
            "camera": camera,
            "encoding": m.ImageEncoding.JPEG,
            "width_px": IMAGE_WIDTH,
            "height_px": IMAGE_HEIGHT,
            "data": jpeg,
        }
    if model is m.TendonCommand:
        return {"torque_nm": four}
    if model is m.ArmVelocityCommand:
        return {"linear_velocity_m_s": three / 100, "angular_velocity_rad_s": np.zeros(3)}
    if model is m.TipReference:
        return {"mode": "velocity", "velocity_m_s": three / 100}
    if model is m.AirwayAssessment:
        return {
            "frame_seq": 1,
            "frame_stamp_ns": 1,
            "carina_distance_m": 0.021,
            "zone": m.Zone.II,
            "cue": m.Cue.MAINTAIN,
            "lumen_center_px": np.array([322.0, 241.0]),
            "misalignment_px": np.array([2.0, 1.0]),
            "confidence": 0.9,
            "carina_detected": True,
            "backend": "bench",
        }
    if model is m.MpcDiagnostics:
        return {
            "solve_time_s": 0.0012,
            "cost": 0.5,
            "status": m.MpcStatus.OK,
            "iterations": 1,
            "deadline_misses": 0,
            "horizon": 10,
        }
    if model is m.ProcedurePhase:
        return {
            "phase": m.Phase.NAVIGATION,
            "entered_ns": 1,
            "allowed_next": (m.Phase.TARGET_REACHED, m.Phase.ABORTED),
        }
    if model is m.SafetyState:
        return {"level": m.SafetyLevel.ARMED, "estop_latched": False}
    if model is m.ServiceHealth:
        return {
            "service": SOURCE,
            "state": m.HealthState.RUNNING,
            "uptime_s": 1.0,
            "loop_rate_hz": 50.0,
            "deadline_misses": 0,
        }
    if model is m.SimTruth:
        return {
            "tip_position_m": three,
            "tip_carina_distance_m": 0.02,
            "zone": m.Zone.II,
            "et_tip_position_m": three,
            "et_tip_carina_distance_m": 0.05,
            "contact_count": 1,
            "contact_force_max_n": 0.1,
            "contact_force_total_n": 0.2,
        }
    if model is m.SimContacts:
        return {
            "fob_count": 1,
            "fob_force_max_n": 0.1,
            "fob_force_total_n": 0.2,
            "et_count": 0,
            "et_force_max_n": 0.0,
            "et_force_total_n": 0.0,
        }
    raise KeyError(
        f"no example for {model.__name__} (topic {topic.path}): add one to "
        "bris.shared.bench.recorder_load.example_fields"
    )


def example_message(topic: Topic[M], header: Header, jpeg: bytes) -> M:
    return topic.model(header=header, **example_fields(topic, jpeg))


class HeaderStamper:
    """Packs a fixed message body with a new header each time, as codec.encode would.

    The body is the codec's own packing of a validated message, unpacked once; a new header
    is put in its place (first key, the same order of fields) and the map packed again.
    """

    def __init__(self, message: Message) -> None:
        self._body: dict[str, Any] = msgpack.unpackb(codec.encode(message), raw=False)

    def encode(self, source: str, seq: int, stamp_ns: int, mono_ns: int) -> bytes:
        body = dict(self._body)
        body["header"] = {"source": source, "seq": seq, "stamp_ns": stamp_ns, "mono_ns": mono_ns}
        packed: bytes = msgpack.packb(body, use_bin_type=True)
        return packed


def nominal_topics() -> list[Topic[Message]]:
    """Every stream with a nominal rate: what runs continuously in a procedure."""
    return [t for t in Topics.all() if t.nominal_hz is not None]


@dataclass
class _Stream:
    key: str
    hz: float
    stampers: list[HeaderStamper]
    publisher: RawPublisher
    sent: int = 0

    def next_payload(self, stamp_ns: int, mono_ns: int) -> bytes:
        stamper = self.stampers[self.sent % len(self.stampers)]
        return stamper.encode(SOURCE, self.sent, stamp_ns, mono_ns)


def run(connect: Sequence[str], rig: str, scale: float, seconds: float) -> dict[str, Any]:
    header = Header(source=SOURCE, seq=0, stamp_ns=0)
    settings = ZenohSettings(connect=tuple(connect))
    bus = Bus(ZenohTransport(settings), rig=rig, source=SOURCE)
    try:
        streams = []
        jpeg_sizes = []
        for index, topic in enumerate(nominal_topics()):
            if topic.nominal_hz is None:
                continue
            key = topic.key(rig, SOURCE) if NAME_SLOT in topic.path else topic.key(rig)
            frames = [b"\xff\xd8"]  # only image messages use it
            if topic.model is m.ImageFrame:
                frames = [jpeg_frame(seed=index * 100 + i) for i in range(FRAMES_PER_STREAM)]
                jpeg_sizes += [len(f) for f in frames]
            stampers = [HeaderStamper(example_message(topic, header, f)) for f in frames]
            raw = bus.transport.publisher(key, codec.encoding_for(topic.model), bus.qos(topic))
            streams.append(_Stream(key, topic.nominal_hz * scale, stampers, raw))
        deadline = time.monotonic() + SUBSCRIBER_TIMEOUT_S
        while not all(s.publisher.has_subscribers() for s in streams):
            if time.monotonic() > deadline:
                missing = [s.key for s in streams if not s.publisher.has_subscribers()]
                raise TimeoutError(f"no subscriber after {SUBSCRIBER_TIMEOUT_S} s: {missing}")
            time.sleep(0.01)
        print("started", file=sys.stderr, flush=True)
        start = time.monotonic_ns()
        end = start + round(seconds * 1e9)
        # (due time, index): the next sample of each stream, earliest first.
        due = [(start, i) for i in range(len(streams))]
        heapq.heapify(due)
        periods = [round(1e9 / s.hz) for s in streams]
        while due:
            when, i = due[0]
            if when >= end:
                break
            now = time.monotonic_ns()
            if when > now:
                time.sleep((when - now) / 1e9)
                continue
            stream = streams[i]
            stream.publisher.put(stream.next_payload(time.time_ns(), now))
            stream.sent += 1
            heapq.heapreplace(due, (when + periods[i], i))
        elapsed = (time.monotonic_ns() - start) / 1e9
        return {
            "source": SOURCE,
            "seconds": elapsed,
            "scale": scale,
            "jpeg_bytes": round(sum(jpeg_sizes) / max(1, len(jpeg_sizes))),
            "sent": {s.key: s.sent for s in streams},
            "target_hz": {s.key: s.hz for s in streams},
        }
    finally:
        bus.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    parser.add_argument("--connect", action="append", required=True, help="Zenoh endpoint")
    parser.add_argument("--rig", default="rig1")
    parser.add_argument("--scale", type=float, default=10.0, help="multiple of nominal rates")
    parser.add_argument("--seconds", type=float, default=12.0)
    args = parser.parse_args(argv)
    if args.scale <= 0 or args.seconds <= 0:
        print("recorder_load: --scale and --seconds must be > 0", file=sys.stderr)
        return 2
    print(json.dumps(run(args.connect, args.rig, args.scale, args.seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
