"""``bris console replay FILE.mcap``: the console's page driven by a recording, to scrub.

The file is read once into memory (only the streams the page shows: cameras, overlay,
assessment, phase, safety, backbone, faults, health, e-stops), so a trial of some minutes
fits easily; a file cut off by a crash is read up to the cut. The same
:class:`~.core.ConsoleCore` as live renders it: the log time (receive time) of each
message is its receive time and the playhead is "now", so staleness is what the console
would have shown at that moment.

Playing forward feeds the messages between two playhead positions; a seek (or a step
back) rebuilds the core at the new position from the newest message of each stream and
the events (faults, health, e-stops) of the ``HISTORY_S`` before it: every fault
publisher repeats its active faults at least once a second, so that window holds the
faults that were active then.

No bus is opened: a replay never publishes, and the page's action buttons are disabled.
"""

from __future__ import annotations

import bisect
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from bris.schemas.base import Message
from bris.schemas.messages import EStop, Fault, ServiceHealth
from bris.schemas.topics import Topic, Topics
from bris.services.console.core import (
    NS_PER_S,
    ActionRefusedError,
    ConsoleCore,
    ConsoleLimits,
    Stream,
    TimelineView,
    format_clock,
)
from bris.services.console.service import STREAM_TOPIC
from bris.services.console.web import (
    ActionQueue,
    ConsoleApp,
    Hub,
    WebServer,
    WebSettings,
    hosts_for,
)
from bris.shared import codec

log = logging.getLogger("bris.console.replay")

#: Events fed before a seek target when the core is rebuilt there (see the module doc).
HISTORY_S = 30.0
FRAME_RATE_HZ = 30.0
PROGRESS_EVERY = 5000
RATES = (0.1, 8.0)

EVENT_TOPICS: tuple[Topic[Any], ...] = (Topics.FAULT, Topics.HEALTH, Topics.ESTOP)
_STREAM_OF_TOPIC: dict[str, Stream] = {t.path: s for s, t in STREAM_TOPIC.items()}
_EVENT_PATHS = {t.path: t for t in EVENT_TOPICS}


@dataclass
class Channel:
    """One key's messages in log-time order (raw bytes; decoded when fed)."""

    topic: Topic[Any]
    stream: Stream | None  # None: an event topic
    times_ns: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)

    def add(self, log_time_ns: int, data: bytes) -> None:
        if self.times_ns and log_time_ns < self.times_ns[-1]:
            # A wall clock stepped back while recording: keep the order, not the time.
            log_time_ns = self.times_ns[-1]
        self.times_ns.append(log_time_ns)
        self.data.append(data)

    def last_at(self, t_ns: int) -> int | None:
        """Index of the newest message at or before ``t_ns``."""
        i = bisect.bisect_right(self.times_ns, t_ns) - 1
        return i if i >= 0 else None

    def between(self, t0_ns: int, t1_ns: int) -> range:
        """Indices of the messages in (t0, t1]."""
        return range(
            bisect.bisect_right(self.times_ns, t0_ns), bisect.bisect_right(self.times_ns, t1_ns)
        )


@dataclass
class Recording:
    file: str
    rig: str | None = None
    channels: dict[str, Channel] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    messages: int = 0
    skipped_rigs: set[str] = field(default_factory=set)
    truncation: str | None = None

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / NS_PER_S

    def add(self, key: str, log_time_ns: int, data: bytes) -> bool:
        """Keep a message if its key is one the page shows, on the recording's rig."""
        parts = key.split("/", 2)
        if len(parts) < 3:
            return False
        rig, path = parts[1], parts[2]
        channel = self.channels.get(key)
        if channel is None:
            stream = _STREAM_OF_TOPIC.get(path)
            topic = STREAM_TOPIC[stream] if stream is not None else _event_topic(path)
            if topic is None:
                return False
            if self.rig is None:
                self.rig = rig
            elif rig != self.rig:
                self.skipped_rigs.add(rig)
                return False
            channel = self.channels[key] = Channel(topic, stream)
        if self.messages == 0:
            self.start_ns = self.end_ns = log_time_ns
        channel.add(log_time_ns, data)
        self.start_ns = min(self.start_ns, log_time_ns)
        self.end_ns = max(self.end_ns, log_time_ns)
        self.messages += 1
        return True


def _event_topic(path: str) -> Topic[Any] | None:
    if path.startswith("health/") and path.count("/") == 1:
        return Topics.HEALTH
    return _EVENT_PATHS.get(path)


def load(path: Path) -> Recording:
    """Read the page's streams of an MCAP file (cut-off files up to the cut)."""
    from bris.services.recorder.tools import RecordingReader

    recording = Recording(file=path.name)
    with path.open("rb") as stream:
        reader = RecordingReader(stream)
        for n, entry in enumerate(reader.entries(), 1):
            recording.add(entry.channel.topic, entry.message.log_time, entry.message.data)
            if n % PROGRESS_EVERY == 0:
                print(f"read {n} messages", file=sys.stderr)
        recording.truncation = reader.truncation if not reader.footer else None
    return recording


class ReplayCore:
    """A :class:`ConsoleCore` kept at a playhead over a :class:`Recording`. Pure."""

    def __init__(self, recording: Recording, limits: ConsoleLimits) -> None:
        self.recording = recording
        self.limits = limits
        self.t_ns = recording.start_ns
        self.core = self._fresh()
        self._rejected: dict[Stream, int] = {}
        self.seek(recording.start_ns)

    def _fresh(self) -> ConsoleCore:
        return ConsoleCore(self.limits, mode="replay")

    def seek(self, t_ns: int) -> None:
        """Rebuild the core as it was at ``t_ns``."""
        t_ns = min(max(t_ns, self.recording.start_ns), self.recording.end_ns)
        self.core = self._fresh()
        self._rejected = {}
        since = t_ns - round(HISTORY_S * NS_PER_S)
        events: list[tuple[int, Channel, int]] = []
        for channel in self.recording.channels.values():
            if channel.stream is not None:
                i = channel.last_at(t_ns)
                if i is not None:
                    self._feed(channel, i, t_ns)
            else:
                events += [(channel.times_ns[i], channel, i) for i in channel.between(since, t_ns)]
        for _, channel, i in sorted(events, key=lambda e: e[0]):
            self._feed(channel, i, t_ns)
        self.t_ns = t_ns

    def advance_to(self, t_ns: int) -> None:
        """Move forward, feeding what happened in between (backwards: a seek)."""
        t_ns = min(max(t_ns, self.recording.start_ns), self.recording.end_ns)
        if t_ns < self.t_ns:
            self.seek(t_ns)
            return
        due: list[tuple[int, Channel, int]] = []
        for channel in self.recording.channels.values():
            span = channel.between(self.t_ns, t_ns)
            if channel.stream is not None and len(span):
                due.append((channel.times_ns[span[-1]], channel, span[-1]))  # newest only
            else:
                due += [(channel.times_ns[i], channel, i) for i in span]
        for _, channel, i in sorted(due, key=lambda e: e[0]):
            self._feed(channel, i, t_ns)
        self.t_ns = t_ns

    def _feed(self, channel: Channel, index: int, now_ns: int) -> None:
        recv = channel.times_ns[index]
        try:
            message: Message = codec.decode(channel.topic.model, channel.data[index])
        except codec.DecodeError:
            if channel.stream is not None:
                count = self._rejected.get(channel.stream, 0) + 1
                self._rejected[channel.stream] = count
                self.core.set_rejected(channel.stream, count, recv)
            return
        core = self.core
        if channel.stream is not None:
            core.put(channel.stream, message, recv)
        elif isinstance(message, Fault):
            core.put_fault(message, recv)
        elif isinstance(message, ServiceHealth):
            core.put_health(message, recv)
        elif isinstance(message, EStop):
            core.put_estop(message, recv)


@dataclass
class Playhead:
    """Where the replay is and how it moves. Pure: wall time comes in as ``dt``."""

    start_ns: int
    end_ns: int
    t_ns: int
    playing: bool = False
    rate: float = 1.0

    def tick(self, dt_ns: int) -> int:
        if self.playing:
            self.t_ns = min(self.end_ns, self.t_ns + round(dt_ns * self.rate))
            if self.t_ns >= self.end_ns:
                self.playing = False  # stop at the end rather than loop
        return self.t_ns

    def seek_s(self, t_s: float) -> int:
        if not math.isfinite(t_s):
            raise ActionRefusedError("seek needs a finite time in seconds")
        self.t_ns = min(self.end_ns, max(self.start_ns, self.start_ns + round(t_s * NS_PER_S)))
        return self.t_ns

    def set_rate(self, rate: float) -> None:
        if not (math.isfinite(rate) and RATES[0] <= rate <= RATES[1]):
            raise ActionRefusedError(f"rate must be within {RATES[0]} … {RATES[1]}")
        self.rate = rate

    def play(self) -> None:
        if self.t_ns >= self.end_ns:
            self.t_ns = self.start_ns  # play again from the start
        self.playing = True

    def timeline(self, file: str) -> TimelineView:
        t_s = (self.t_ns - self.start_ns) / NS_PER_S
        return TimelineView(
            duration_s=round((self.end_ns - self.start_ns) / NS_PER_S, 3),
            t_s=round(t_s, 3),
            t_text=format_clock(t_s),
            playing=self.playing,
            rate=self.rate,
            file=file,
        )


def apply(playhead: Playhead, args: dict[str, Any]) -> str:
    """A page's replay request (play, pause, seek, rate) on the playhead."""
    action = args.get("action")
    if action == "play":
        playhead.play()
    elif action == "pause":
        playhead.playing = False
    elif action == "seek":
        t_s = args.get("t_s")
        if not isinstance(t_s, int | float) or isinstance(t_s, bool):
            raise ActionRefusedError("seek needs t_s, seconds from the start")
        playhead.seek_s(float(t_s))
    elif action == "rate":
        rate = args.get("rate")
        if not isinstance(rate, int | float) or isinstance(rate, bool):
            raise ActionRefusedError("rate needs a number")
        playhead.set_rate(float(rate))
    else:
        raise ActionRefusedError(f"unknown replay action {action!r}; play, pause, seek or rate")
    return str(action)


def frames(period_ns: int, stop: threading.Event) -> Iterator[int]:
    """Monotonic times on a steady grid until ``stop``."""
    next_ns = time.monotonic_ns()
    while not stop.is_set():
        yield time.monotonic_ns()
        next_ns += period_ns
        delay_s = (next_ns - time.monotonic_ns()) / NS_PER_S
        if delay_s < 0:
            next_ns = time.monotonic_ns()
        elif stop.wait(delay_s):
            return


def main(path: Path, host: str, port: int, rate: float, play: bool) -> int:
    logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(message)s")
    if not path.is_file():
        print(f"bris console replay: {path}: no such file", file=sys.stderr)
        return 2
    from bris.services.recorder.tools import NotMcapError

    try:
        recording = load(path)
    except (NotMcapError, OSError) as exc:
        print(f"bris console replay: {path}: {exc}", file=sys.stderr)
        return 2
    if recording.messages == 0:
        print(f"bris console replay: {path}: nothing the console shows", file=sys.stderr)
        return 2
    if recording.skipped_rigs:
        log.warning("showing rig %s; skipped %s", recording.rig, sorted(recording.skipped_rigs))
    if recording.truncation:
        log.warning("%s is cut off: %s", path, recording.truncation)
    playhead = Playhead(recording.start_ns, recording.end_ns, recording.start_ns)
    try:
        playhead.set_rate(rate)
    except ActionRefusedError as exc:
        print(f"bris console replay: {exc}", file=sys.stderr)
        return 2
    playhead.playing = play
    replay = ReplayCore(recording, ConsoleLimits())
    hub, actions = Hub(), ActionQueue()
    settings = WebSettings(
        mode="replay",
        operators={},
        session_secret=b"replay",  # no logins in replay
        session_ttl_s=1.0,
        estop_open=False,
        actions=frozenset({"replay"}),
        allowed_hosts=hosts_for(host),
    )
    server = WebServer(ConsoleApp(settings, hub, actions).build(), hub, host, port)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        bound = server.start()
    except RuntimeError as exc:
        print(f"bris console replay: {exc}", file=sys.stderr)
        return 2
    log.info(
        "replaying %s (%d messages, %.1f s) on http://%s:%d/",
        path,
        recording.messages,
        recording.duration_s,
        host,
        bound,
    )
    try:
        last = time.monotonic_ns()
        for now in frames(round(NS_PER_S / FRAME_RATE_HZ), stop):
            for action in actions.drain():
                try:
                    action.result.set_result(apply(playhead, action.args))
                except ActionRefusedError as exc:
                    action.result.set_exception(exc)
            replay.advance_to(playhead.tick(now - last))
            last = now
            rendered = replay.core.render(replay.t_ns, playhead.timeline(recording.file))
            hub.publish(rendered.view.model_dump_json(), rendered.pictures)
    finally:
        server.stop()
    return 0
