"""``bris bench recorder``: does the recorder keep every sample at 10× the nominal rates?

The recorder runs as its own process (``bris run recorder``) and a load generator
(:mod:`bris.shared.bench.recorder_load`) in another publishes every nominal stream at 10×
its rate — backbone 500 Hz, tendon state 1 kHz, both cameras and the overlay 300 Hz of
640×480 JPEG, the rest likewise — for the measured time, once every publisher has matched
the recorder's subscription. The recorder is then stopped (SIGTERM), its MCAP files read
back and the load generator's samples counted per key: ``lost`` = sent − recorded (goal 0,
DESIGN.md budgets). ``recorder_cpu_share`` is the recorder's CPU time (user + system,
/proc/<pid>/stat) over the load window's wall time, as a fraction of one core.

``received`` (from the recorder's final health message) separates where a loss happened:
sent − received was lost before the recorder's callback (Zenoh dropped it: sensors and
images use DROP congestion control); received − recorded would be the recorder's own.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from bris.schemas.messages import ServiceHealth
from bris.schemas.topics import Topics
from bris.services.recorder.core import read_header
from bris.services.recorder.tools import RecordingReader, verify_report
from bris.shared.bench.recorder_load import SOURCE
from bris.shared.bench.stats import cpu_seconds
from bris.shared.launch import Launcher

DEFAULT_SECONDS = 12.0
MIN_SECONDS = 10.0
SCALE = 10.0
RECORDER = "recorder"
#: After the load stops, how long the recorder may take to drain its backlog.
DRAIN_TIMEOUT_S = 30.0


def _rusage(who: int = resource.RUSAGE_SELF) -> float:
    usage = resource.getrusage(who)
    return usage.ru_utime + usage.ru_stime


def count_recorded(files: list[Path], source: str) -> Counter[str]:
    """Messages per key whose header names ``source``."""
    counts: Counter[str] = Counter()
    for path in files:
        with path.open("rb") as stream:
            for entry in RecordingReader(stream).entries():
                header = read_header(entry.message.data)
                if header is not None and header.source == source:
                    counts[entry.channel.topic] += 1
    return counts


def _received(health: ServiceHealth | None, keys: set[str]) -> Counter[str] | None:
    if health is None:
        return None
    return Counter(
        {
            s.key: s.count + s.rejected
            for s in health.streams
            if s.direction == "in" and s.key in keys
        }
    )


def run(seconds: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bris-bench-recorder-") as tmp:
        out_dir = Path(tmp) / "mcap"
        with Launcher(log_dir=Path(tmp) / "logs", source="bench") as launcher:
            health = launcher.bus.latest(Topics.HEALTH, name=RECORDER)
            recorder = launcher.start(RECORDER, [f"output_dir={json.dumps(str(out_dir))}"])
            launcher.wait_alive([RECORDER])
            load = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "bris.shared.bench.recorder_load",
                    "--connect",
                    launcher.endpoint,
                    "--rig",
                    launcher.rig,
                    "--scale",
                    str(SCALE),
                    "--seconds",
                    str(seconds),
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            assert load.stderr is not None
            line = load.stderr.readline()
            while line and line.strip() != "started":
                print(line, end="", file=sys.stderr)
                line = load.stderr.readline()
            cpu_start, wall_start = cpu_seconds(recorder.pid), time.monotonic()
            children_start, self_start = _rusage(resource.RUSAGE_CHILDREN), _rusage()
            stdout, stderr = load.communicate(timeout=seconds + 120)
            cpu_end, wall_end = cpu_seconds(recorder.pid), time.monotonic()
            # The load generator is the only child reaped in between.
            load_cpu = _rusage(resource.RUSAGE_CHILDREN) - children_start
            own_cpu = _rusage() - self_start
            if load.returncode != 0:
                raise RuntimeError(f"load generator failed ({load.returncode}): {stderr}")
            sent: dict[str, int] = json.loads(stdout)["sent"]
            load_report = json.loads(stdout)
            _wait_drained(health, sent)
            cpu_drained = cpu_seconds(recorder.pid)
            recorder_exit = launcher.stop(RECORDER, timeout_s=60)
            final_health = health.get()
        files = sorted(out_dir.glob("*.mcap"))
        recorded = count_recorded(files, SOURCE)
        reports = [verify_report(path) for path in files]
        file_bytes = sum(p.stat().st_size for p in files)
    received = _received(final_health, set(sent))
    total_sent = sum(sent.values())
    total_recorded = sum(recorded[k] for k in sent)
    wall = wall_end - wall_start
    load_seconds = float(load_report["seconds"])
    return {
        "seconds": round(load_seconds, 3),
        "scale": SCALE,
        "sent": total_sent,
        "recorded": total_recorded,
        "lost": total_sent - total_recorded,
        "received": None if received is None else sum(received.values()),
        "recorder_cpu_share": round((cpu_end - cpu_start) / wall, 3),
        "recorder_cpu_s_draining": round(cpu_drained - cpu_end, 3),
        "load_generator_cpu_share": round(load_cpu / wall, 3),
        "bench_process_cpu_share": round(own_cpu / wall, 3),
        "messages_per_s": round(total_sent / load_seconds, 1),
        "recorded_mb_per_s": round(file_bytes / 1e6 / load_seconds, 2),
        "jpeg_bytes": load_report["jpeg_bytes"],
        "files": len(files),
        "file_bytes": file_bytes,
        "verify_ok": bool(reports) and all(r.ok for r in reports),
        "gaps_missing": sum(r.missing for r in reports),
        "recorder_exit": recorder_exit,
        "cpus": os.cpu_count(),
        "streams": {
            key: {
                "hz": load_report["target_hz"][key],
                "sent": n,
                "received": None if received is None else received[key],
                "recorded": recorded[key],
                "lost": n - recorded[key],
            }
            for key, n in sorted(sent.items())
        },
    }


def _wait_drained(health: Any, sent: dict[str, int]) -> None:
    """Until the recorder's health says it has taken in everything that reached it.

    It cannot know what never reached it, so it waits for its count to stop growing too.
    """
    total = sum(sent.values())
    deadline = time.monotonic() + DRAIN_TIMEOUT_S
    last: int | None = None
    while time.monotonic() < deadline:
        received = _received(health.get(), set(sent))
        now = None if received is None else sum(received.values())
        if now is not None and (now >= total or now == last):
            return
        last = now
        time.sleep(1.1)  # health comes once a second


def main(as_json: bool, seconds: float | None) -> int:
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if seconds < MIN_SECONDS:
        print(f"bris bench recorder: --seconds must be at least {MIN_SECONDS:.0f}", file=sys.stderr)
        return 2
    result = run(seconds)
    if as_json:
        print(json.dumps(result))
    else:
        print(
            f"recorder at {SCALE:.0f}x nominal rates for {result['seconds']:.1f} s "
            f"({result['messages_per_s']:.0f} msg/s, {result['recorded_mb_per_s']:.1f} MB/s):"
        )
        for key, row in result["streams"].items():
            print(
                f"  {key:40s} {row['hz']:7.0f} Hz  sent {row['sent']:7d}  "
                f"recorded {row['recorded']:7d}  lost {row['lost']:5d}"
            )
        print(
            f"sent {result['sent']}, recorded {result['recorded']}, lost {result['lost']}; "
            f"recorder CPU {result['recorder_cpu_share']:.0%} of a core; "
            f"verify {'OK' if result['verify_ok'] else 'PROBLEMS'}"
        )
    return 0
