"""``bris bench drivers``: the tendon driver's state rate and command-to-servo latency.

The real ``tendon-driver`` runs as its own process (``bris run tendon-driver``) on the real
``dynamixel-sdk`` against the emulated XM430 bus (:mod:`bris.services.sim.wire`), served
on a pty by a thread of this process. This process publishes approved tendon commands at
50 Hz (the topic's nominal rate) on the launcher's Zenoh, each with a new Goal Current, and
the emulator stamps (monotonic clock, shared by both processes on Linux) the moment each
Goal Current lands in a servo's register:

- ``cmd_latency_*_ms``: publish (the command header's ``mono_ns``) → the Goal Current of
  servo 1 holding that command's value in the emulator: Zenoh delivery, the driver's
  hand-over and one Sync Write (the driver writes a new command on arrival between its
  cycles, ``write_on_arrival``; otherwise add up to one loop period). Publish times are
  dithered so they do not lock to one phase of the driver's loop;
- ``estop_latency_*_ms``: an ``EStop(engaged=True)`` published → Torque Enable 0 in all
  four servos, over ``ESTOP_TRIALS`` engage/reset cycles after the command window;
- ``state_rate_hz``: ``state/tendon`` messages with ``connected=True`` received here per
  second over the same window (the driver's loop publishes one per successful bus cycle).
- ``driver_cpu_share``: the driver process' CPU time (user + system) over the command
  window, as a fraction of one core.

Over a pty the emulator answers in well under a millisecond, far faster than a 1 Mbaud line
(a four-servo Sync Read is ~1 ms of line time there); these are the driver's own costs.
Progress goes to stderr; ``--json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.wire.dynamixel_bus import DynamixelBus, xm430_bus
from bris.services.sim.wire.pty_device import PtyDevice
from bris.shared.bench.stats import cpu_seconds
from bris.shared.launch import Launcher

DEFAULT_SECONDS = 10.0
MIN_SECONDS = 1.0
COMMAND_HZ = 50.0
WARMUP_S = 0.5
SERVICE = "tendon-driver"
#: Distinct Goal Current values the commands cycle through (consecutive ones differ).
CYCLE = 50
ESTOP_TRIALS = 10


@dataclass(frozen=True, slots=True)
class RegisterEvent:
    """A servo's Goal Current or Torque Enable changed (``t_ns``: monotonic)."""

    t_ns: int
    servo_id: int
    goal_current: int
    torque_enable: int


class RegisterWatch:
    """A :class:`~bris.services.sim.wire.pty_device.Device` around a Dynamixel bus that
    stamps every change of Goal Current or Torque Enable the moment it lands."""

    def __init__(self, bus: DynamixelBus, maxlen: int = 200_000) -> None:
        self.bus = bus
        self.events: collections.deque[RegisterEvent] = collections.deque(maxlen=maxlen)
        self._last: dict[int, tuple[int, int]] = {}
        self._note()

    def feed(self, data: bytes, now_s: float) -> bytes:
        out = self.bus.feed(data, now_s)
        self._note()
        return out

    def tick(self, now_s: float) -> bytes:
        out = self.bus.tick(now_s)
        self._note()
        return out

    def _note(self) -> None:
        now_ns = time.monotonic_ns()
        for servo in self.bus.servos:
            value = (servo.get("goal_current"), servo.get("torque_enable"))
            if self._last.get(servo.id) != value:
                self._last[servo.id] = value
                self.events.append(RegisterEvent(now_ns, servo.id, *value))


def _say(text: str) -> None:
    print(f"bris bench drivers: {text}", file=sys.stderr, flush=True)


def _percentile_ms(samples_ns: list[int], q: float) -> float:
    if not samples_ns:
        return math.nan
    return float(np.percentile(np.asarray(samples_ns, dtype=np.float64), q)) / 1e6


def _all_torque(watch: RegisterWatch, since_ns: int, value: int) -> int | None:
    """When every servo's Torque Enable had become ``value`` after ``since_ns`` (or None)."""
    times: dict[int, int] = {}
    recent: list[RegisterEvent] = []
    for event in reversed(watch.events):  # newest first; stop at the ones before since_ns
        if event.t_ns < since_ns:
            break
        recent.append(event)
    for event in reversed(recent):
        if event.torque_enable == value:
            times.setdefault(event.servo_id, event.t_ns)
    return max(times.values()) if len(times) == len(watch.bus.servos) else None


def _estop_latencies(launcher: Launcher, watch: RegisterWatch) -> list[int]:
    """E-stop published → Torque Enable 0 in all four servos, ``ESTOP_TRIALS`` times (each
    followed by a reset and the torque back on)."""
    estop = launcher.bus.publisher(Topics.ESTOP)  # anyone may engage
    reset_by = launcher.role_bus("console").publisher(Topics.ESTOP)  # a source that may reset
    deadline = time.monotonic() + 10.0
    while not reset_by.has_subscribers():  # a new session: wait until the driver is matched
        if time.monotonic() > deadline:
            raise RuntimeError("the tendon driver never subscribed to the console's e-stop")
        time.sleep(0.01)
    out: list[int] = []
    rng = np.random.default_rng(1)
    for _ in range(ESTOP_TRIALS):
        time.sleep(0.05 + float(rng.uniform(0.0, 0.01)))  # any phase of the driver's loop
        sent = estop.send(engaged=True, reason="bench", operator="bench")
        assert sent.header.mono_ns is not None
        deadline = time.monotonic() + 2.0
        while (landed := _all_torque(watch, sent.header.mono_ns, 0)) is None:
            if time.monotonic() > deadline:
                raise RuntimeError("the e-stop did not turn the torque off within 2 s")
            time.sleep(0.01)  # the landing time is the emulator's stamp, not this poll's
        out.append(landed - sent.header.mono_ns)
        # The reset is asked again every 0.5 s until the torque is back (a reset is
        # idempotent; a new session's first sample can be lost while its route is set up).
        first = reset_by.send(engaged=False, reason="bench", operator="bench")
        assert first.header.mono_ns is not None
        deadline, again = time.monotonic() + 3.0, time.monotonic() + 0.5
        while _all_torque(watch, first.header.mono_ns, 1) is None:
            if time.monotonic() > deadline:
                raise RuntimeError("the torque did not come back within 3 s of the reset")
            if time.monotonic() > again:
                reset_by.send(engaged=False, reason="bench", operator="bench")
                again = time.monotonic() + 0.5
            time.sleep(0.005)
    return out


def run(seconds: float) -> dict[str, Any]:
    from bris.services.tendon_driver.core import CURRENT_UNIT_A
    from bris.services.tendon_driver.service import TendonDriverConfig

    config = TendonDriverConfig()
    kt = config.torque_constant_nm_per_a
    with (
        tempfile.TemporaryDirectory(prefix="bris-bench-drivers-") as tmp,
        PtyDevice(RegisterWatch(xm430_bus()), link=Path(tmp) / "dxl", name="dxl-bench") as pty,
        Launcher(log_dir=Path(tmp) / "logs") as launcher,
    ):
        watch = pty.device
        states: list[tuple[int, m.TendonState]] = []
        lock = threading.Lock()

        def on_state(state: m.TendonState) -> None:
            with lock:
                states.append((time.monotonic_ns(), state))

        launcher.bus.subscribe(Topics.TENDON_STATE, on_state)
        health = launcher.bus.latest(Topics.HEALTH, name=SERVICE)
        commands = launcher.bus.publisher(Topics.TENDON_APPROVED)
        _say(f"starting {SERVICE} on {pty.port}")
        driver = launcher.start(SERVICE, [f"port={pty.port}"])
        launcher.wait_alive([SERVICE])
        deadline = time.monotonic() + 10.0
        while not any(s.connected and s.torque_enabled for _, s in list(states)):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{SERVICE} did not connect; see {tmp}/logs")
            time.sleep(0.01)
        _say(f"connected; {WARMUP_S:.1f} s warm-up, then {seconds:.1f} s at {COMMAND_HZ:.0f} Hz")

        period_ns = round(1e9 / COMMAND_HZ)
        sent: list[tuple[int, int]] = []  # (publish mono_ns, Goal Current units)
        start_ns = time.monotonic_ns()
        window_start_ns = start_ns + round(WARMUP_S * 1e9)
        end_ns = window_start_ns + round(seconds * 1e9)
        rng = np.random.default_rng(0)
        k = 0
        driver_cpu_s: float | None = None
        while (now := time.monotonic_ns()) < end_ns:
            if driver_cpu_s is None and now >= window_start_ns:
                driver_cpu_s = -cpu_seconds(driver.pid)
            units = 1 + k % CYCLE
            torque = units * CURRENT_UNIT_A * kt
            message = commands.send(torque_nm=np.full(m.TENDON_COUNT, torque))
            if now >= window_start_ns:
                assert message.header.mono_ns is not None
                sent.append((message.header.mono_ns, units))
            k += 1
            # Dithered: a 50 Hz stream locked to the driver's 100 Hz loop would sample one
            # phase of its period only.
            next_ns = start_ns + k * period_ns + int(rng.integers(0, period_ns // 2))
            time.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))
        if driver_cpu_s is not None:
            driver_cpu_s += cpu_seconds(driver.pid)
        time.sleep(0.3)  # the last commands land
        last_health = health.get()
        estop_ns = _estop_latencies(launcher, watch)
        launcher.stop(SERVICE)

        landings = [(e.t_ns, e.goal_current) for e in list(watch.events) if e.servo_id == 1]
        latencies: list[int] = []
        j = 0
        for published_ns, units in sent:
            while j < len(landings) and landings[j][0] < published_ns:
                j += 1
            for t_ns, value in landings[j:]:
                if t_ns - published_ns > 500_000_000:
                    break
                if value == units:
                    latencies.append(t_ns - published_ns)
                    break
        with lock:
            in_window = [s for t, s in states if window_start_ns <= t < end_ns and s.connected]
        retries = in_window[-1].comm_retries - in_window[0].comm_retries if in_window else 0
    return {
        "state_rate_hz": len(in_window) / seconds,
        "cmd_latency_p50_ms": _percentile_ms(latencies, 50),
        "cmd_latency_p99_ms": _percentile_ms(latencies, 99),
        "cmd_latency_max_ms": max(latencies) / 1e6 if latencies else math.nan,
        "estop_latency_p50_ms": _percentile_ms(estop_ns, 50),
        "estop_latency_max_ms": max(estop_ns) / 1e6,
        "commands_sent": len(sent),
        "commands_landed": len(latencies),
        "comm_retries": retries,
        "loop_hz": config.loop_hz,
        "driver_loop_rate_hz": last_health.loop_rate_hz if last_health else math.nan,
        "driver_deadline_misses": last_health.deadline_misses if last_health else -1,
        # the driver process' CPU time over the command window, as a fraction of one core
        "driver_cpu_share": driver_cpu_s / seconds if driver_cpu_s is not None else math.nan,
        "command_hz": COMMAND_HZ,
        "seconds": seconds,
        "device": "emulated XM430-W210-T bus (4 servos) on a pty, in the bench process",
    }


def main(as_json: bool, seconds: float | None) -> int:
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    if seconds < MIN_SECONDS:
        print(f"bris bench drivers: --seconds must be at least {MIN_SECONDS:.0f}", file=sys.stderr)
        return 2
    result = run(seconds)
    if as_json:
        # Strict JSON: a figure that could not be measured is null, not NaN.
        clean = {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in result.items()
        }
        print(json.dumps(clean, allow_nan=False))
    else:
        print(
            f"tendon-driver over the emulated Dynamixel bus, {result['seconds']:.1f} s:\n"
            f"  state rate        {result['state_rate_hz']:8.1f} Hz "
            f"(loop {result['loop_hz']:.0f} Hz configured)\n"
            f"  command → servo   p50 {result['cmd_latency_p50_ms']:.2f} ms, "
            f"p99 {result['cmd_latency_p99_ms']:.2f} ms, max {result['cmd_latency_max_ms']:.2f} ms "
            f"({result['commands_landed']}/{result['commands_sent']} commands landed)\n"
            f"  e-stop → torque off  p50 {result['estop_latency_p50_ms']:.2f} ms, "
            f"max {result['estop_latency_max_ms']:.2f} ms ({ESTOP_TRIALS} trials)\n"
            f"  comm retries      {result['comm_retries']}"
        )
    return 0
