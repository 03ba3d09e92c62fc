"""A publisher process for the recorder's service tests.

``python -m tests.service.recorder_publisher --connect EP --count N --out FILE`` publishes N
messages on each of several topics through the typed bus, once every publisher has a
matching subscriber, and writes what it sent (key and the exact payload bytes, base64) as
JSON lines to FILE, which appears only once it is complete.

Its publishers are the services' (``ZenohSettings``' deep transmit queues for the DROP
streams included), so the test sees the recorder behind what the services would send.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
import time
from pathlib import Path

from bris.schemas.topics import NAME_SLOT, Topics
from bris.shared import codec
from bris.shared.bench.recorder_load import example_fields, jpeg_frame
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport

SOURCE = "recorder-test-pub"
#: Several kinds, so several QoS presets: sensor, image, command, safety, diagnostic.
TOPICS = (
    Topics.BACKBONE,
    Topics.TENDON_STATE,
    Topics.JOYSTICK,
    Topics.CAMERA_FOB,
    Topics.TENDON_REQUEST,
    Topics.SAFETY_STATE,
    Topics.MPC_DIAGNOSTICS,
    Topics.HEALTH,
)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--rig", default="rig1")
    parser.add_argument("--count", type=int, default=20)
    parser.add_argument("--hz", type=float, default=200.0, help="rounds per second")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    settings = ZenohSettings(connect=(args.connect,))

    jpeg = jpeg_frame(320, 240)
    bus = Bus(ZenohTransport(settings), rig=args.rig, source=SOURCE)
    try:
        publishers = [
            bus.publisher(t, name=SOURCE if NAME_SLOT in t.path else None) for t in TOPICS
        ]
        deadline = time.monotonic() + 20.0
        while not all(p.has_subscribers() for p in publishers):
            if time.monotonic() > deadline:
                print("recorder_publisher: no subscriber after 20 s", file=sys.stderr)
                return 1
            time.sleep(0.01)
        sent = []
        for _ in range(args.count):
            for publisher in publishers:
                message = publisher.send(**example_fields(publisher.topic, jpeg))
                payload = codec.encode(message)  # what publish() put on the wire
                sent.append({"key": publisher.key, "payload": base64.b64encode(payload).decode()})
            time.sleep(1.0 / args.hz)
    finally:
        bus.close()
    partial = args.out.with_suffix(".partial")
    partial.write_text("".join(json.dumps(row) + "\n" for row in sent))
    partial.rename(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
