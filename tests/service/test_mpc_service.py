"""The mpc service as a real process: synthetic backbone and tip in, a reference from here,
tendon and insertion requests and diagnostics out; and its fallback without an artifact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bris.schemas import messages as m
from bris.schemas.topics import Topics
from bris.shared.launch import Launcher
from tests.bus_wait import wait_until

pytestmark = pytest.mark.service

SENSORS = '["sense/backbone", "sense/tip"]'


def _collect_with_reference(launcher: Launcher, want: int, status: m.MpcStatus) -> dict[str, list]:
    bus = launcher.bus
    diagnostics = bus.queue(Topics.MPC_DIAGNOSTICS, maxlen=2000)
    tendons = bus.queue(Topics.TENDON_REQUEST, maxlen=2000)
    linear = bus.queue(Topics.LINEAR_REQUEST, maxlen=2000)
    approved = bus.queue(Topics.TENDON_APPROVED, maxlen=10)
    reference = bus.publisher(Topics.TIP_REFERENCE)
    seen: dict[str, list] = {"diag": [], "tendon": [], "linear": [], "approved": []}

    def enough() -> bool:
        # the operator holds the hat up: a velocity reference in the camera frame
        reference.send(mode="velocity", velocity_m_s=[0.0, -0.005, 0.0], frame_id="fob_camera")
        seen["diag"] += diagnostics.drain()
        seen["tendon"] += tendons.drain()
        seen["linear"] += linear.drain()
        seen["approved"] += approved.drain()
        matching = [d for d in seen["diag"] if d.status is status]
        return len(matching) >= want and len(seen["tendon"]) >= want

    wait_until(
        enough, f"{want} diagnostics with status {status.value}", timeout_s=30.0, poll_s=0.02
    )
    return seen


def test_requests_and_diagnostics_from_a_reference(launcher: Launcher) -> None:
    launcher.start("synthetic", [f"streams={SENSORS}"])
    launcher.start("mpc", ["artifact=random:0"])
    launcher.wait_alive(["synthetic", "mpc"])
    seen = _collect_with_reference(launcher, 20, m.MpcStatus.OK)
    ok = [d for d in seen["diag"] if d.status is m.MpcStatus.OK]
    assert all(d.horizon == 10 and d.iterations >= 0 for d in ok)
    assert all(0.0 < d.solve_time_s < 1.0 for d in ok)
    for request in seen["tendon"]:
        assert isinstance(request, m.TendonCommand)
        assert np.all(request.torque_nm >= 0.0) and np.all(request.torque_nm <= 0.25 + 1e-9)
    insertion = [c for c in seen["linear"] if isinstance(c, m.LinearAxisCommand)]
    assert insertion and all(c.axis is m.AxisId.FOB_INSERTION for c in insertion)
    assert all(
        c.mode is m.AxisMode.VELOCITY and abs(c.velocity_m_s or 0.0) <= 0.01 + 1e-9
        for c in insertion
    )
    assert not seen["approved"], "the mpc publishes requests only"


def test_fallback_when_the_artifact_is_missing(launcher: Launcher, tmp_path: Path) -> None:
    launcher.start("synthetic", [f"streams={SENSORS}"])
    launcher.start("mpc", [f"artifact={tmp_path / 'missing.npz'}"])
    launcher.wait_alive(["synthetic", "mpc"])
    seen = _collect_with_reference(launcher, 10, m.MpcStatus.FALLBACK)
    assert not any(d.status is m.MpcStatus.OK for d in seen["diag"])
    # with nothing sent before, the fallback holds the rest input: pretension, no insertion
    for request in seen["tendon"]:
        np.testing.assert_allclose(request.torque_nm, [0.02] * 4)
    assert all(c.velocity_m_s == 0.0 for c in seen["linear"] if c.mode is m.AxisMode.VELOCITY)
    assert launcher.log_dir is not None
    assert "running in fallback" in (launcher.log_dir / "mpc.log").read_text()
