"""The sim as a service among services: ``bris run sim`` with the real tendon and linear
drivers as processes on its ptys, driven and observed only through the bus.

This process publishes approved commands like the supervisor would; it checks that the
driver's TendonState shows the commanded servo winding in at about the commanded current,
that the shape sensor's backbone bends toward that tendon's side, that the FOB axis homes
and advances under velocity commands (LinearAxesState), and that the ground truth's
tip-to-carina distance shrinks as it does. Every wait is on a condition with a deadline.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.sim.airway import load_spec
from bris.services.sim.wire.xm430 import CURRENT_UNIT_A
from bris.services.sim.world import SimWorld
from bris.services.tendon_driver.service import TendonDriverConfig
from bris.shared.bus import Publisher, QueueReader
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until as _wait_until

pytestmark = [pytest.mark.service, pytest.mark.timeout(240)]
#: Startup of the three processes (imports, Zenoh, the sim's model and renderer) under load.
STARTUP_S = 120.0

FOB = m.AxisId.FOB_INSERTION
PULL_NM = 0.10  # on tendon 0 ("up"): 0.077 A, 28 Goal Current units
SPEED_M_S = 0.02


def wait_until(condition: Callable[[], object], what: str, timeout_s: float = 10.0) -> None:
    _wait_until(condition, what, timeout_s, poll_s=0.02)


def figure(name: str, value: float) -> None:
    print(f"\nsim {name}: {value:.3f}")


class Repeater:
    """Publishes the latest fields at a fixed period from a thread (as a supervisor would)."""

    def __init__(self, publisher: Publisher[Any], period_s: float) -> None:
        self._publisher = publisher
        self._period_s = period_s
        self._fields: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def play(self, **fields: Any) -> None:
        with self._lock:
            self._fields = fields

    def pause(self) -> None:
        with self._lock:
            self._fields = None

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            with self._lock:
                fields = self._fields
            if fields is not None:
                self._publisher.send(**fields)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


class Latest:
    def __init__(self, queue: QueueReader[Any]) -> None:
        self.queue = queue
        self.items: list[Any] = []

    def all(self) -> list[Any]:
        self.items += self.queue.drain()
        return self.items

    def last(self) -> Any:
        """The newest message, or None before the first."""
        items = self.all()
        return items[-1] if items else None


@pytest.fixture
def stack(launcher: Launcher, tmp_path: Path) -> Iterator[Launcher]:
    """The sim and both drivers, started together.

    Under load each process takes seconds to import and open Zenoh (the sim also builds and
    compiles its model and warms up its renderer), so they start at once rather than one
    after another; the drivers find the sim's ports whenever they appear (they retry with
    back-off, as they would a device plugged in late). Every wait is on a condition, with a
    deadline far beyond a loaded machine's startup."""
    dxl, stepper = tmp_path / "dev" / "dxl", tmp_path / "dev" / "stepper"
    launcher.start(
        "sim",
        [
            f"dynamixel_link={dxl}",
            f"stepper_link={stepper}",
            "fob_camera_hz=5",
            "mouthpiece_camera_hz=2",
            "stats_period_s=2",
        ],
    )
    launcher.start(
        "tendon-driver",
        [
            f"port={dxl}",
            "command_deadline_s=0.5",
            "watchdog_ms=500",
            "latency_timer_ms=40",
            "reconnect_max_s=0.4",
        ],
    )
    launcher.start(
        "linear-driver",
        [
            f"port={stepper}",
            "fob_insertion.homing_speed_m_s=0.01",
            "et_advance.homing_speed_m_s=0.01",
            "reconnect_max_s=0.4",
        ],
    )
    launcher.wait_alive(["sim", "tendon-driver", "linear-driver"], timeout_s=STARTUP_S)
    assert dxl.is_symlink() and stepper.is_symlink()
    yield launcher
    for name in ("tendon-driver", "linear-driver", "sim"):
        assert launcher.stop(name) == 0, f"{name} did not stop cleanly"
    assert not dxl.exists() and not stepper.exists(), "the sim left its links behind"


def test_drivers_run_the_simulated_rig_over_the_wire(stack: Launcher, tmp_path: Path) -> None:
    bus = stack.bus
    tendon = Latest(bus.queue(Topics.TENDON_STATE, maxlen=100_000))
    linear = Latest(bus.queue(Topics.LINEAR_STATE, maxlen=100_000))
    backbone = Latest(bus.queue(Topics.BACKBONE, maxlen=100_000))
    truth = Latest(bus.queue(Topics.SIM_TRUTH, maxlen=100_000))
    frames = Latest(bus.queue(Topics.CAMERA_FOB, maxlen=1000))
    contacts = Latest(bus.queue(Topics.SIM_CONTACTS, maxlen=100_000))
    tendon_cmd = Repeater(bus.publisher(Topics.TENDON_APPROVED), 0.02)
    linear_cmd = Repeater(bus.publisher(Topics.LINEAR_APPROVED), 0.05)
    # The FOB's straight start pose: which way is "up" (tendon 0) at the tip.
    with SimWorld(load_spec("standard"), seed=0) as world:
        start = world.tip_state()
    try:
        wait_until(
            lambda: (s := tendon.last()) is not None and s.connected and s.torque_enabled,
            "the tendon driver connected to the sim's bus, torque on",
            60.0,
        )
        wait_until(
            lambda: (s := linear.last()) is not None and s.connected,
            "the linear driver connected to the sim's board",
            60.0,
        )
        wait_until(lambda: len(backbone.all()) >= 5 and truth.last() is not None, "sensors")
        wait_until(lambda: frames.last() is not None, "an FOB camera frame")
        frame = frames.last()
        assert frame.data.startswith(b"\xff\xd8") and frame.width_px == 256
        # rendered off the loop, stamped with the instant it shows: not after it arrived
        assert frame.header.mono_ns is not None and frame.header.mono_ns <= time.monotonic_ns()
        wait_until(lambda: contacts.last() is not None, "the FOB's and ET tube's contacts")
        # the tube waits 2 cm behind the FOB tip, outside the mouth: no wall touches it
        assert contacts.last().et_count == 0

        # --- tendon 0 pulled: the servo winds in at the commanded current, the tip bends up
        base_points = np.mean([b.points_m for b in backbone.all()[-5:]], axis=0)
        base_position = tendon.last().position_rad[0]
        tendon_cmd.play(torque_nm=np.array([PULL_NM, 0.0, 0.0, 0.0]))
        units = TendonDriverConfig().calibration().goal_units((PULL_NM, 0, 0, 0))[0]
        expected_a = units * CURRENT_UNIT_A

        def bent_up() -> bool:
            recent = backbone.all()[-5:]
            tip = np.mean([b.points_m[-1] for b in recent], axis=0) - base_points[-1]
            return float(tip @ start.image_up) > 0.004

        wait_until(bent_up, "the backbone's tip bent toward tendon 0's side", 15.0)
        wait_until(
            lambda: abs(tendon.last().current_a[0] - expected_a) < 0.01,
            f"tendon 0 current near {expected_a:.4f} A",
        )
        state = tendon.last()
        assert state.position_rad[0] - base_position > 0.05, "servo 0 wound in"
        assert all(abs(c) < 1e-6 for c in state.current_a[1:])
        tip = np.mean([b.points_m[-1] for b in backbone.all()[-5:]], axis=0) - base_points[-1]
        up, right = float(tip @ start.image_up), float(tip @ start.image_right)
        figure("tip_up_mm", up * 1e3)
        figure("tip_right_mm", right * 1e3)
        assert abs(right) < 0.5 * up
        tendon_cmd.play(torque_nm=np.zeros(4))

        # --- the FOB axis: HOME, then a velocity renewed every 50 ms; the tip nears the carina
        linear_cmd.play(axis=FOB, mode=m.AxisMode.HOME)
        wait_until(
            lambda: (s := linear.last()).fob_insertion.homed and not s.fob_insertion.moving,
            "the FOB axis homed",
            15.0,
        )
        linear_cmd.pause()
        home_m = linear.last().fob_insertion.position_m
        carina_start = truth.last().tip_carina_distance_m
        began = time.monotonic()
        linear_cmd.play(axis=FOB, mode=m.AxisMode.VELOCITY, velocity_m_s=SPEED_M_S)
        wait_until(
            lambda: linear.last().fob_insertion.position_m - home_m > 0.03,
            "the FOB axis advanced 3 cm",
            15.0,
        )
        elapsed = time.monotonic() - began
        wait_until(
            lambda: carina_start - truth.last().tip_carina_distance_m > 0.025,
            "the tip 2.5 cm nearer the carina",
        )
        linear_cmd.play(axis=FOB, mode=m.AxisMode.STOP)
        figure("insertion_speed_mm_s", 30.0 / elapsed)
        figure("carina_distance_drop_mm", (carina_start - truth.last().tip_carina_distance_m) * 1e3)
        sims = [s for s in truth.all() if s.header.mono_ns is not None]
        if len(sims) >= 2:
            span_s = (sims[-1].header.mono_ns - sims[0].header.mono_ns) / 1e9
            figure("truth_rate_hz", (len(sims) - 1) / span_s)
        bones = backbone.all()
        span_s = (bones[-1].header.mono_ns - bones[0].header.mono_ns) / 1e9
        rate = (len(bones) - 1) / span_s
        figure("backbone_rate_hz", rate)  # a figure: the loop's rate is `bris bench sim`'s
        assert len(bones) > 20 and rate > 0.0  # the shape sensor streamed all along
    finally:
        tendon_cmd.close()
        linear_cmd.close()
    log = (tmp_path / "logs" / "sim.log").read_text()
    for line in log.splitlines():
        if "real-time factor" in line:
            print(line)
