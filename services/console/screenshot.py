"""``bris console screenshot``: the console page at one instant of a recording, as a PNG.

For reports and debriefs: it serves the recording as ``bris console replay`` does (a child
process on a free loopback port), opens the page in headless Chromium (Debian's, through
Playwright: nothing is downloaded), moves the timeline to ``at_fraction`` of the recording
and saves the page.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

#: Debian's Chromium (scripts/setup-browser installs it); Playwright drives it as it is.
CHROMIUM = Path("/usr/bin/chromium")
#: Headless as root on a closed network: no sandbox, no GPU, and no background services
#: (they would time out on every start).
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
WIDTH_PX, HEIGHT_PX = 1600, 1000


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _wait_up(url: str, process: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the replay server exited with {process.returncode}")
        try:
            with urllib.request.urlopen(f"{url}api/session", timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"the replay server did not answer within {timeout_s:.0f} s")


def shoot_recording(
    browser: Any, path: Path, out: Path, at_fraction: float, settle_s: float
) -> None:
    """Serve ``path`` in a replay child process and save its page at ``at_fraction``."""
    port = _free_port()
    command = [sys.executable, "-m", "bris.shared.cli", "console", "replay", str(path)]
    server = subprocess.Popen([*command, "--port", str(port)], stdin=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    try:
        _wait_up(url, server, timeout_s=60.0)
        page = browser.new_page(viewport={"width": WIDTH_PX, "height": HEIGHT_PX})
        try:
            page.goto(url)
            page.wait_for_selector("#replay-slider")
            page.evaluate(
                """(f) => { const s = document.getElementById('replay-slider');
                   s.value = String(Math.round(f * 1000));
                   s.dispatchEvent(new Event('input')); }""",
                at_fraction,
            )
            time.sleep(settle_s)  # the page redraws at the camera rate
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), full_page=True)
        finally:
            page.close()
    finally:
        server.terminate()
        server.wait(10)


def main(path: Path, out: Path, at_fraction: float, settle_s: float) -> int:
    if not 0.0 <= at_fraction <= 1.0:
        print("bris console screenshot: --at must lie in [0, 1]", file=sys.stderr)
        return 2
    if not path.is_file():
        print(f"bris console screenshot: {path}: no such file", file=sys.stderr)
        return 2
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("bris console screenshot: needs the playwright package (dev extra)", file=sys.stderr)
        return 2
    if not CHROMIUM.exists():
        print(f"bris console screenshot: needs {CHROMIUM} (scripts/setup-browser)", file=sys.stderr)
        return 2
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            shoot_recording(browser, path, out, at_fraction, settle_s)
        finally:
            browser.close()
    print(f"bris console screenshot: {out}", file=sys.stderr)
    return 0
