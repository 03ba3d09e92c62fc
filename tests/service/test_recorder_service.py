"""The recorder as a process over Zenoh on loopback: what it writes, what it survives.

Every test waits on liveliness, matching or the recorder's own health message (1 Hz), not
on fixed sleeps.
"""

from __future__ import annotations

import base64
import json
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.schemas.topics import Topics
from bris.services.recorder.core import Recorder, RecorderSettings, read_header
from bris.services.recorder.tools import Entry, RecordingReader, verify_report
from bris.shared import codec
from bris.shared.bus import Bus, LatestReader, RawSample, ZenohSettings, ZenohTransport
from bris.shared.launch import Launcher
from tests.service.recorder_publisher import SOURCE as PUBLISHER_SOURCE

pytestmark = pytest.mark.service

REPO = Path(__file__).resolve().parents[2]
RECORDER = "recorder"
POINTS = np.linspace(0.0, 0.1, m.BACKBONE_POINTS * 3).reshape(m.BACKBONE_POINTS, 3)


@pytest.fixture
def sender(launcher: Launcher, tmp_path: Path) -> Iterator[Bus]:
    """This test process on the launcher's Zenoh, with the services' settings."""
    settings = ZenohSettings(connect=(launcher.endpoint,))
    bus = Bus(ZenohTransport(settings), rig=launcher.rig, source="test-sender")
    yield bus
    bus.close()


def wait_for(
    condition: Callable[[], bool], timeout_s: float, what: str | Callable[[], str]
) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            said = what if isinstance(what, str) else what()
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {said}")
        time.sleep(0.02)


def start_recorder(launcher: Launcher, out_dir: Path) -> LatestReader[m.ServiceHealth]:
    health = launcher.bus.latest(Topics.HEALTH, name=RECORDER)
    launcher.start(RECORDER, [f"output_dir={json.dumps(str(out_dir))}"])
    launcher.wait_alive([RECORDER])
    return health


def stream_counts(health: LatestReader[m.ServiceHealth]) -> dict[str, tuple[int, int]]:
    """(count, rejected) per key the recorder has taken in, from its latest health."""
    latest = health.get()
    if latest is None:
        return {}
    return {s.key: (s.count, s.rejected) for s in latest.streams if s.direction == "in"}


def recorded(out_dir: Path) -> list[Entry]:
    entries: list[Entry] = []
    for path in sorted(out_dir.glob("*.mcap")):
        with path.open("rb") as stream:
            entries += RecordingReader(stream).entries()
    return entries


def source_of(entry: Entry) -> str | None:
    header = read_header(entry.message.data)
    return None if header is None else header.source


def test_a_publisher_process_is_recorded_byte_for_byte(launcher: Launcher, tmp_path: Path) -> None:
    out_dir = tmp_path / "rec"
    health = start_recorder(launcher, out_dir)
    sent_file = tmp_path / "sent.jsonl"
    count = 25
    publisher = subprocess.run(
        [
            sys.executable,
            "-m",
            "tests.service.recorder_publisher",
            "--connect",
            launcher.endpoint,
            "--rig",
            launcher.rig,
            "--count",
            str(count),
            "--out",
            str(sent_file),
        ],
        cwd=REPO,
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert publisher.returncode == 0, publisher.stderr
    sent: dict[str, list[bytes]] = defaultdict(list)
    for line in sent_file.read_text().splitlines():
        row = json.loads(line)
        sent[row["key"]].append(base64.b64decode(row["payload"]))
    assert len(sent) == 8 and all(len(v) == count for v in sent.values())

    wait_for(
        lambda: all(stream_counts(health).get(k, (0, 0))[0] >= count for k in sent),
        15.0,
        lambda: f"every sample in the recorder's health: {stream_counts(health)}",
    )
    assert launcher.stop(RECORDER) == 0

    got: dict[str, list[Entry]] = defaultdict(list)
    for entry in recorded(out_dir):
        if source_of(entry) == PUBLISHER_SOURCE:
            got[entry.channel.topic].append(entry)
    assert {k: [e.message.data for e in v] for k, v in got.items()} == sent
    now = time.time_ns()
    for key, entries in got.items():
        for entry in entries:
            header = codec.unpack(entry.message.data)["header"]
            schema = entry.schema
            assert schema is not None and schema.encoding == "jsonschema", key
            assert entry.channel.message_encoding == "msgpack"
            assert entry.message.publish_time == header["stamp_ns"]
            assert entry.message.sequence == header["seq"]
            # log time = receive time, on the same host's wall clock: after the stamp.
            assert header["stamp_ns"] <= entry.message.log_time <= now
    for path in out_dir.glob("*.mcap"):
        report = verify_report(path)
        assert report.ok, report.all_problems()


def _wire_backbone(
    seq: int, points: np.ndarray | None = None, shape: list[int] | None = None
) -> bytes:
    data = (POINTS if points is None else points).astype("<f8")
    fields = {
        "header": {"source": "fault-injector", "seq": seq, "stamp_ns": time.time_ns()},
        "points_m": {"dtype": "<f8", "shape": shape or [48, 3], "data": data.tobytes()},
        "frame_id": "rig",
    }
    packed: bytes = msgpack.packb(fields, use_bin_type=True)
    return packed


def test_bad_input_is_counted_and_the_recorder_keeps_recording(
    launcher: Launcher, sender: Bus, tmp_path: Path
) -> None:
    out_dir = tmp_path / "rec"
    health = start_recorder(launcher, out_dir)
    bus = sender
    key = Topics.BACKBONE.key(launcher.rig)
    probe = bus.publisher(Topics.BACKBONE)
    wait_for(probe.has_subscribers, 10.0, "the recorder's subscription")

    encoding = codec.encoding_for(m.Backbone)
    nan_points = POINTS.copy()
    nan_points[3, 1] = np.nan
    good = [_wire_backbone(seq) for seq in range(5, 10)]
    assert codec.decode(m.Backbone, good[0])  # the good ones are good
    bad = {
        "unknown schema": (_wire_backbone(0), "application/msgpack;bris.NoSuchType/1"),
        "truncated msgpack": (good[0][:-11], encoding),
        "NaN in an array": (_wire_backbone(1, nan_points), encoding),
        "wrong array shape": (_wire_backbone(2, POINTS[:47], shape=[47, 3]), encoding),
        "oversized": (b"\x91" + bytes(9 * 1024 * 1024), encoding),
    }
    for payload, enc in bad.values():
        bus.put_raw(key, payload, enc, Topics.BACKBONE)
    for payload in good:
        bus.put_raw(key, payload, encoding, Topics.BACKBONE)

    wait_for(
        lambda: stream_counts(health).get(key) == (len(good), len(bad)),
        15.0,
        f"the recorder's health to count {len(good)} good and {len(bad)} rejected on {key}",
    )
    latest = health.get()
    assert latest is not None and latest.service == RECORDER
    assert launcher.stop(RECORDER) == 0  # it survived all of it and shut down cleanly

    payloads = [e.message.data for e in recorded(out_dir) if e.channel.topic == key]
    # Good samples after the bad ones are all there, in order; the bad ones are kept as
    # evidence, verbatim.
    assert [p for p in payloads if p in good] == good
    assert sorted(p for p in payloads if p not in good) == sorted(p for p, _ in bad.values())
    [path] = out_dir.glob("*.mcap")
    report = verify_report(path)
    assert not report.ok
    assert dict(report.invalid) == {"msgpack": 1, "invalid": 2, "oversize": 1}
    assert any("without a schema" in p for p in report.problems)


def test_sigkill_leaves_a_file_that_verify_reads_up_to_the_last_second(
    launcher: Launcher, sender: Bus, tmp_path: Path
) -> None:
    out_dir = tmp_path / "rec"
    start_recorder(launcher, out_dir)
    publisher = sender.publisher(Topics.BACKBONE)
    wait_for(publisher.has_subscribers, 10.0, "the recorder's subscription")
    sent_at: list[tuple[int, float]] = []
    period_s = 1 / 200
    start = time.monotonic()
    while time.monotonic() - start < 2.5:
        message = publisher.send(points_m=POINTS)
        sent_at.append((message.header.seq, time.monotonic()))
        time.sleep(period_s)
    killed_at = time.monotonic()
    launcher.kill(RECORDER)

    [path] = out_dir.glob("*.mcap")
    verify = subprocess.run(
        [sys.executable, "-m", "bris.shared.cli", "mcap", "verify", "--json", str(path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert verify.returncode == 1, verify.stderr
    report = json.loads(verify.stdout)
    assert report["truncated"] is True
    # The truncation is the only problem: every message read decodes, no gaps.
    assert report["problem_count"] == 1, report["problems"]
    assert f"truncated after {report['messages']} messages" in report["problems"][0]

    seqs = {
        codec.unpack(e.message.data)["header"]["seq"]
        for e in recorded(out_dir)
        if e.channel.topic == publisher.key and source_of(e) == sender.source
    }
    older = {seq for seq, at in sent_at if at <= killed_at - 1.0}
    assert len(older) > 100
    assert older <= seqs, f"lost {len(older - seqs)} messages older than 1 s"


def test_replay_republishes_a_recording_verbatim_with_its_timing(
    launcher: Launcher, tmp_path: Path
) -> None:
    # A recording of 20 backbones 60 ms apart (written by the core directly).
    spacing_ns = 60_000_000
    t0 = time.time_ns() - 10_000_000_000
    original = Recorder(RecorderSettings(output_dir=tmp_path / "orig", fsync=False))
    payloads = []
    for seq in range(20):
        msg = m.Backbone(header=Header(source="sim", seq=seq, stamp_ns=t0), points_m=POINTS)
        payloads.append(codec.encode(msg))
        key = Topics.BACKBONE.key(launcher.rig)
        encoding = codec.encoding_for(m.Backbone)
        original.record(RawSample(key, payloads[-1], encoding, t0 + seq * spacing_ns, 0))
    original.close()

    out_dir = tmp_path / "rec"
    health = start_recorder(launcher, out_dir)
    rate = 2.0
    replay = subprocess.run(
        [
            sys.executable,
            "-m",
            "bris.shared.cli",
            "replay",
            str(original.stats.files[0]),
            "--rate",
            str(rate),
            "--connect",
            launcher.endpoint,
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert replay.returncode == 0, replay.stderr
    wait_for(
        lambda: stream_counts(health).get(key, (0, 0))[0] >= len(payloads),
        15.0,
        "the replayed samples at the recorder",
    )
    assert launcher.stop(RECORDER) == 0

    entries = [e for e in recorded(out_dir) if e.channel.topic == key]
    assert [e.message.data for e in entries] == payloads
    assert {e.schema.name for e in entries if e.schema} == {m.Backbone.schema_id()}
    gaps_ms = np.diff([e.message.log_time for e in entries]) / 1e6
    expected_ms = spacing_ns / rate / 1e6
    assert abs(float(np.median(gaps_ms)) - expected_ms) < 5.0, gaps_ms
    span_ms = (entries[-1].message.log_time - entries[0].message.log_time) / 1e6
    assert abs(span_ms - 19 * expected_ms) < 100.0, span_ms
