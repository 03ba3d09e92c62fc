"""The operator console end to end in headless Chromium (Debian's package, driven by
Playwright; no browser is downloaded).

Real processes on an embedded Zenoh: the ``synthetic`` publishers (FOB and mouthpiece
cameras, backbone), the ``arm-driver`` (simulated arm) and the ``console``. This process
plays perception (assessments and an overlay it draws) and the supervisor (phase and
safety state; it latches on the console's e-stop), so the test decides what the page must
show. Checked: a frame with the overlay, the zone following the FOB's advance, the e-stop
button stopping the arm and being confirmed, operator-only actions, bad and stopped streams,
a screenshot with content, and the replay page scrubbing a recording.

Set ``BRIS_UPDATE_SCREENSHOT=1`` to also write the screenshot to docs/images/console.png.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.services.console.auth import hash_password
from bris.services.console.screenshot import CHROMIUM, CHROMIUM_ARGS
from bris.services.synthetic.core import encode_jpeg, render_airway
from bris.shared import codec
from bris.shared.launch import Launcher, free_tcp_port
from tests.bus_wait import wait_until

pytestmark = pytest.mark.system

DOCS_SCREENSHOT = Path(__file__).resolve().parents[2] / "docs" / "images" / "console.png"
PASSWORD = "test-operator-password"
WAIT_MS = 15_000
FPS = 20.0
FORWARD = np.array([0.02, 0.0, 0.0])


def _browser_available() -> None:
    missing = []
    if not CHROMIUM.exists():
        missing.append(f"{CHROMIUM} (run scripts/setup-browser)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("the playwright package")
    if missing:
        why = "browser tests need " + " and ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)


def overlay_jpeg() -> bytes:
    """What perception's overlay looks like to the page: the frame with green marks."""
    bgr = np.ascontiguousarray(render_airway(0.3, 640, 480))
    cv2.circle(bgr, (320, 240), 12, (255, 255, 255), 3)
    cv2.arrowedLine(bgr, (320, 240), (420, 300), (60, 240, 40), 8, tipLength=0.25)
    cv2.rectangle(bgr, (0, 0), (639, 40), (60, 170, 30), -1)
    return encode_jpeg(bgr)


@dataclass
class FakeStack:
    """Perception and the supervisor, as this test wants them, published at 20 Hz."""

    launcher: Launcher
    zone: m.Zone = m.Zone.I
    distance_m: float | None = 0.06
    cue: m.Cue = m.Cue.ADVANCE
    perception: bool = True
    supervisor: bool = True
    latched: bool = False
    phase: m.Phase = m.Phase.NAVIGATION
    stop: threading.Event = field(default_factory=threading.Event)
    requests: list[m.PhaseRequest] = field(default_factory=list)

    def start(self) -> None:
        """Start publishing (once: a second call is a no-op, so a test may rely on it alone)."""
        if getattr(self, "_thread", None) is not None:
            return
        bus = self.launcher.bus
        self._assessment = bus.publisher(Topics.ASSESSMENT)
        self._overlay = bus.publisher(Topics.OVERLAY)
        self._phase = bus.publisher(Topics.PHASE)
        self._safety = bus.publisher(Topics.SAFETY_STATE)
        self._fault = bus.publisher(Topics.FAULT)
        self._estops = bus.queue(Topics.ESTOP, maxlen=64)
        self._phase_requests = bus.queue(Topics.PHASE_REQUEST, maxlen=64)
        self._jpeg = overlay_jpeg()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.wait(1.0 / FPS):
            for estop in self._estops.drain():
                self.latched = estop.engaged
            self.requests += self._phase_requests.drain()
            if self.perception:
                self._overlay.send(
                    camera=m.CameraId.FOB,
                    encoding=m.ImageEncoding.JPEG,
                    width_px=640,
                    height_px=480,
                    data=self._jpeg,
                )
                self._assessment.send(
                    frame_seq=seq,
                    frame_stamp_ns=time.time_ns(),
                    carina_distance_m=self.distance_m,
                    zone=self.zone,
                    cue=self.cue,
                    lumen_center_px=np.array([420.0, 300.0]),
                    misalignment_px=np.array([100.0, 60.0]),
                    confidence=0.87,
                    carina_detected=self.zone is not m.Zone.I,
                    backend="test-perception",
                )
            if self.supervisor:
                self._phase.send(
                    phase=self.phase,
                    entered_ns=0,
                    allowed_next=(m.Phase.TARGET_REACHED, m.Phase.ABORTED),
                    reason="operator driving under depth guidance",
                )
                self._safety.send(
                    level=m.SafetyLevel.ESTOP if self.latched else m.SafetyLevel.ARMED,
                    estop_latched=self.latched,
                )
            seq += 1

    def advance_to(self, zone: m.Zone, distance_m: float, cue: m.Cue) -> None:
        self.zone, self.distance_m, self.cue = zone, distance_m, cue

    def close(self) -> None:
        self.stop.set()
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(5.0)


@dataclass
class Live:
    launcher: Launcher
    stack: FakeStack
    url: str
    page: Any
    states: Any
    faults: Any


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _browser_available()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def live(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    logs = tmp_path_factory.mktemp("console-logs")
    port = free_tcp_port()
    operators = json.dumps({"alice": hash_password(PASSWORD, n=2**4, r=1, p=1)})
    with Launcher(log_dir=logs) as launcher:
        bus = launcher.bus
        states = bus.queue(Topics.ARM_STATE, maxlen=10_000)
        faults = bus.queue(Topics.FAULT, maxlen=10_000)
        launcher.start(
            "synthetic",
            ['streams=["camera/fob","camera/mouthpiece","sense/backbone"]'],
        )
        launcher.start("arm-driver", ["command_deadline_s=0.2", "fault_repeat_s=0.3"])
        launcher.start("console", [f"http_port={port}", f"operators={operators}", "log_level=INFO"])
        launcher.wait_alive(["synthetic", "arm-driver", "console"], timeout_s=60.0)
        stack = FakeStack(launcher)
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        url = f"http://127.0.0.1:{port}/"
        try:
            page.goto(url)
            yield Live(launcher, stack, url, page, states, faults)
        finally:
            page.close()
            stack.close()


def text_of(page: Any, selector: str) -> str:
    return str(page.locator(selector).text_content())


def wait_text(page: Any, selector: str, condition: Callable[[str], bool]) -> str:
    """Poll an element's text (the page's CSP rightly forbids eval, which
    ``wait_for_function`` with a string would need)."""
    found: list[str] = []

    def met() -> bool:
        found[:] = [text_of(page, selector)]
        return condition(found[0])

    wait_until(met, f"the text of {selector}", timeout_s=WAIT_MS / 1000, poll_s=0.05)
    return found[0]


def wait_attr(page: Any, selector: str, name: str, value: str) -> None:
    page.wait_for_selector(f'{selector}[{name}="{value}"]', timeout=WAIT_MS)


def screenshot_stats(png: bytes) -> dict[str, float]:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "the screenshot does not decode"
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    # Distinct colours at 5 bits a channel (bincount: np.unique over rows takes seconds).
    q = (image // 8).astype(np.int32)
    colours = np.count_nonzero(
        np.bincount(((q[..., 0] << 10) | (q[..., 1] << 5) | q[..., 2]).ravel())
    )
    b, g, r = (image[..., i].astype(int) for i in range(3))
    green = (g > 150) & (g > r + 60) & (g > b + 60)
    return {
        "mean": float(grey.mean()),
        "std": float(grey.std()),
        "colours": float(colours),
        "green_fraction": float(green.mean()),
        "height": float(image.shape[0]),
    }


def test_live_page_shows_frames_guidance_and_missing_streams(live: Live) -> None:
    page = live.page
    # Before perception and the supervisor run: their streams are missing, said so.
    wait_attr(page, "#fob-panel", "data-status", "live")
    assert text_of(page, "#fob-source") == "raw"
    wait_attr(page, "#guidance-panel", "data-status", "missing")
    assert "NO SIGNAL" in text_of(page, "#zone-banner")
    assert text_of(page, "#distance") == "—"
    wait_attr(page, "#estop-state", "data-state", "unknown")
    assert "not reporting" in text_of(page, "#estop-state")
    assert "NO SIGNAL" in text_of(page, "#phase-label")

    live.stack.start()
    wait_attr(page, "#fob-panel", "data-status", "live")
    wait_text(page, "#fob-source", lambda t: t == "overlay")
    wait_attr(page, "#guidance-panel", "data-status", "live")
    wait_attr(page, "#phase-panel", "data-status", "live")
    wait_attr(page, "#mouthpiece-panel", "data-status", "live")
    wait_attr(page, "#backbone-panel", "data-status", "live")

    # The FOB advances: the zone, cue and distance follow the assessment.
    seen = []
    for zone, distance, cue, text in (
        (m.Zone.I, 0.06, m.Cue.ADVANCE, "6.0 cm"),
        (m.Zone.II, 0.021, m.Cue.MAINTAIN, "2.1 cm"),
        (m.Zone.III, 0.006, m.Cue.WITHDRAW, "0.6 cm"),
    ):
        live.stack.advance_to(zone, distance, cue)
        wait_attr(page, "#zone-banner", "data-zone", zone.value)
        wait_attr(page, "#cue", "data-cue", cue.value)
        wait_text(page, "#distance", lambda t, want=text: t == want)
        seen.append(text_of(page, "#zone-banner"))
    assert [s.split(" ·")[0] for s in seen] == ["Zone I", "Zone II", "Zone III"]

    # Back to the placement window for the picture of a procedure in progress.
    live.stack.advance_to(m.Zone.II, 0.021, m.Cue.MAINTAIN)
    wait_attr(page, "#zone-banner", "data-zone", "II")
    assert text_of(page, "#cue") == "MAINTAIN POSITION"
    assert "Navigation" in text_of(page, "#phase-label")
    assert "Target reached" in text_of(page, "#phase-next")
    assert page.locator("#phase-next button").count() == 0  # a viewer cannot confirm
    rows = text_of(page, "#services")
    for service in ("synthetic", "arm-driver", "console"):
        assert service in rows
    page.wait_for_timeout(300)  # let the newest frames land
    png = page.screenshot(full_page=True)
    stats = screenshot_stats(png)
    assert stats["std"] > 20.0 and stats["colours"] > 500, stats
    assert stats["green_fraction"] > 0.002, stats  # the zone II banner and overlay marks
    fob = screenshot_stats(page.locator("#fob-frame").screenshot())
    assert fob["mean"] > 40.0 and fob["std"] > 15.0, fob  # a real picture, not black
    assert fob["green_fraction"] > 0.005, fob  # the overlay's arrow and banner are in it
    if os.environ.get("BRIS_UPDATE_SCREENSHOT"):
        DOCS_SCREENSHOT.write_bytes(png)


def test_bad_and_stopped_streams_show_as_such(live: Live) -> None:
    page = live.page
    # Undecodable samples on the mouthpiece key: the panel says bad data.
    key = Topics.CAMERA_MOUTHPIECE.key(live.launcher.rig)
    encoding = codec.encoding_for(m.ImageFrame)
    for _ in range(5):
        live.launcher.bus.put_raw(
            key, b"\x93not an image frame", encoding, Topics.CAMERA_MOUTHPIECE
        )
    wait_attr(page, "#mouthpiece-panel", "data-bad", "true")
    assert "BAD DATA" in text_of(page, "#mouthpiece-stale")

    # Perception stops: the overlay gives way to the raw frame, guidance goes stale (grey,
    # its age shown) and the arrow is not drawn.
    live.stack.perception = False
    wait_attr(page, "#guidance-panel", "data-status", "stale")
    assert "STALE" in text_of(page, "#zone-banner")
    wait_attr(page, "#zone-banner", "data-status", "stale")
    wait_text(page, "#fob-source", lambda t: t == "raw")
    wait_attr(page, "#cue", "data-cue", "none")
    assert page.locator("#fob-arrow.hidden").count() == 1

    # The cameras stop: the FOB view is stale and greyed, never shown as if live.
    live.launcher.stop("synthetic")
    wait_attr(page, "#fob-panel", "data-status", "stale")
    wait_text(page, "#fob-stale", lambda t: t.startswith("STALE"))
    grey = page.evaluate("getComputedStyle(document.getElementById('fob-img')).filter")
    assert "grayscale" in grey
    wait_attr(page, "#backbone-panel", "data-status", "stale")

    # A valid message whose picture does not decode: said so, not shown as a picture.
    live.launcher.bus.publisher(Topics.CAMERA_MOUTHPIECE).send(
        camera=m.CameraId.MOUTHPIECE,
        encoding=m.ImageEncoding.JPEG,
        width_px=640,
        height_px=480,
        data=b"\xff\xd8" + bytes(range(256)) * 4,
    )
    wait_text(page, "#mouthpiece-stale", lambda t: "UNDECODABLE FRAME" in t)


def test_estop_stops_the_arm_and_operator_actions_need_a_login(live: Live) -> None:
    page = live.page
    bus = live.launcher.bus
    live.stack.start()  # the fake supervisor's safety state (run alone, no test before did)
    velocity = bus.publisher(Topics.ARM_VELOCITY_APPROVED)
    wait_until(velocity.has_subscribers, "the arm driver's velocity subscription")
    wait_attr(page, "#estop-state", "data-state", "idle")
    states: list[m.ArmState] = []
    faults: list[m.Fault] = []

    def moving() -> bool:
        velocity.send(
            linear_velocity_m_s=np.array([0.02, 0.0, 0.0]), angular_velocity_rad_s=np.zeros(3)
        )
        states.extend(live.states.drain())
        return bool(states) and states[-1].mode is m.ArmMode.VELOCITY

    wait_until(moving, "the arm moving on approved velocities", timeout_s=10.0, poll_s=0.02)

    page.click("#estop-button")
    wait_attr(page, "#estop-state", "data-state", "latched")
    assert "confirmed by the supervisor" in text_of(page, "#estop-state")

    def latched() -> bool:
        faults.extend(live.faults.drain())
        return any(f.code == "estop_latched" and f.active for f in faults)

    wait_until(latched, "the arm driver's estop_latched fault", timeout_s=10.0)
    # Its safe state: commands are refused, the arm is idle and stays where it is.
    for _ in range(10):
        velocity.send(
            linear_velocity_m_s=np.array([0.02, 0.0, 0.0]), angular_velocity_rad_s=np.zeros(3)
        )
        time.sleep(0.02)

    def refused() -> bool:
        faults.extend(live.faults.drain())
        return any(f.code == "command_refused" and f.active for f in faults)

    wait_until(refused, "the arm driver refusing commands while latched", timeout_s=10.0)
    live.states.drain()
    wait_until(lambda: len(live.states) >= 5, "arm states after the e-stop")
    after = live.states.drain()
    assert all(s.mode is m.ArmMode.IDLE for s in after)
    assert all(not np.any(s.linear_velocity_m_s) for s in after)
    np.testing.assert_allclose(after[0].position_m, after[-1].position_m, atol=1e-9)

    # A viewer cannot reset or confirm phases, neither on the page nor by posting.
    assert page.locator("#estop-reset").is_hidden()
    refused = page.evaluate(
        """async () => (await fetch('/api/estop/reset', {method: 'POST',
            headers: {'Content-Type': 'application/json'}, body: '{}'})).status"""
    )
    assert refused == 403

    # An operator logs in: reset and phase confirmation become possible.
    page.fill("#login-operator", "alice")
    page.fill("#login-password", PASSWORD)
    page.click("#login-form button")
    wait_text(page, "#operator-name", lambda t: t == "operator: alice")
    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#estop-reset")
    wait_attr(page, "#estop-state", "data-state", "idle")
    wait_until(lambda: not live.stack.latched, "the fake supervisor's reset")

    def cleared() -> bool:
        faults.extend(live.faults.drain())
        return any(f.code == "estop_latched" and not f.active for f in faults)

    wait_until(cleared, "the arm driver's estop_latched cleared", timeout_s=10.0)

    page.click('#phase-next button[data-phase="target_reached"]')
    wait_until(lambda: live.stack.requests, "a PhaseRequest on the bus")
    request = live.stack.requests[0]
    assert request.target is m.Phase.TARGET_REACHED and request.operator == "alice"


@pytest.fixture
def replay_server(tmp_path: Path) -> Iterator[str]:
    from tests.unit.test_console_replay import write_trial

    trial = write_trial(tmp_path)
    port = free_tcp_port()
    log = (tmp_path / "replay.log").open("wb")
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bris.shared.cli",
            "console",
            "replay",
            str(trial),
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=log,
        stdin=subprocess.DEVNULL,
    )
    try:
        import urllib.request

        def up() -> bool:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/session", timeout=1):
                    return True
            except OSError:
                assert process.poll() is None, (tmp_path / "replay.log").read_text()
                return False

        wait_until(up, "the replay server", timeout_s=30.0, poll_s=0.1)
        yield f"http://127.0.0.1:{port}/"
    finally:
        process.terminate()
        assert process.wait(10) == 0
        log.close()


def test_replay_page_scrubs_a_recording(browser: Any, replay_server: str) -> None:
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    try:
        page.goto(replay_server)
        wait_text(page, "#mode-badge", lambda t: t == "REPLAY")
        assert page.locator("#timeline").is_visible()
        assert page.locator("#estop-button").is_disabled()
        assert page.locator("#login-form").is_hidden()
        zones = []
        for fraction, zone in ((0.5, "II"), (0.85, "III"), (0.15, "I")):
            page.evaluate(
                """(f) => { const s = document.getElementById('replay-slider');
                   s.value = String(Math.round(f * 1000));
                   s.dispatchEvent(new Event('input')); }""",
                fraction,
            )
            wait_attr(page, "#zone-banner", "data-zone", zone)
            zones.append(zone)
        assert zones == ["II", "III", "I"]
        wait_attr(page, "#fob-panel", "data-status", "live")
        # Past the recording's last FOB frame (1.9 s of 3 s) the view is stale.
        page.evaluate(
            """() => { const s = document.getElementById('replay-slider'); s.value = '990';
               s.dispatchEvent(new Event('input')); }"""
        )
        wait_attr(page, "#fob-panel", "data-status", "stale")
        # Play from the start: the playhead moves on its own.
        page.evaluate(
            """() => { const s = document.getElementById('replay-slider'); s.value = '0';
               s.dispatchEvent(new Event('input')); }"""
        )
        wait_text(page, "#replay-time", lambda t: t.startswith("0:00.0"))
        page.click("#replay-play")
        wait_text(page, "#replay-time", lambda t: not t.startswith("0:00.0"))
    finally:
        page.close()


def test_estop_through_the_real_supervisor(live: Live) -> None:
    """The same button with the real supervisor: its SafetyState confirms the latch, and it
    accepts the logged-in operator's reset from the console."""
    from bris.services.registry import SERVICES

    if "supervisor" not in SERVICES:
        pytest.skip("no supervisor service registered yet")
    page = live.page
    live.stack.supervisor = False
    safety = live.launcher.bus.latest(Topics.SAFETY_STATE)
    live.launcher.start("supervisor")
    live.launcher.wait_alive(["supervisor"], timeout_s=60.0)
    wait_until(
        lambda: (s := safety.get()) is not None and s.header.source == "supervisor",
        "the supervisor's safety state",
    )
    wait_attr(page, "#estop-state", "data-state", "idle")
    page.click("#estop-button")
    wait_attr(page, "#estop-state", "data-state", "latched")
    latched = safety.get()
    assert latched is not None and latched.estop_latched
    assert text_of(page, "#operator-name") == "operator: alice"  # logged in above
    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#estop-reset")
    wait_attr(page, "#estop-state", "data-state", "idle")
    cleared = safety.get()
    assert cleared is not None and not cleared.estop_latched
    assert live.launcher.stop("supervisor") == 0


def test_console_server_gone_freezes_the_page_as_not_live(live: Live) -> None:
    page = live.page
    assert page.locator("#connection-lost").is_hidden()
    assert live.launcher.stop("console") == 0
    page.wait_for_selector("#connection-lost", state="visible", timeout=WAIT_MS)
    assert "NOT LIVE" in text_of(page, "#connection-lost")
    assert "disconnected" in str(page.locator("body").get_attribute("class"))


def test_screenshot_command_saves_the_page_of_a_recording(browser: Any, tmp_path: Path) -> None:
    from bris.services.console.screenshot import main as screenshot
    from bris.services.console.screenshot import shoot_recording
    from tests.unit.test_console_replay import write_trial

    out = tmp_path / "shot.png"
    shoot_recording(browser, write_trial(tmp_path), out, at_fraction=0.5, settle_s=1.0)
    stats = screenshot_stats(out.read_bytes())
    assert stats["std"] > 10.0  # not a blank page
    assert screenshot(tmp_path / "missing.mcap", out, 0.5, 0.1) == 2
    assert screenshot(write_trial(tmp_path), out, 1.5, 0.1) == 2
