"""``bris bench loop``: each backbone followed hop by hop through the stamps (no processes)."""

from __future__ import annotations

import numpy as np

from bris.schemas import messages as m
from bris.schemas.base import Header
from bris.services.supervisor.bench import Chain, _match
from bris.services.tendon_driver.service import TendonDriverConfig

MS = 1_000_000
KT = TendonDriverConfig().torque_constant_nm_per_a
GOAL = TendonDriverConfig().calibration().goal_units


def _header(source: str, seq: int, mono_ns: int) -> Header:
    return Header(source=source, seq=seq, stamp_ns=mono_ns, mono_ns=mono_ns)


def _tendon(source: str, seq: int, mono_ns: int, torque: float) -> m.TendonCommand:
    return m.TendonCommand(header=_header(source, seq, mono_ns), torque_nm=np.full(4, torque))


def _decision(seq: int, mono_ns: int, verdict: m.Verdict) -> m.CommandDecision:
    return m.CommandDecision(
        header=_header("supervisor", seq, mono_ns),
        request_key="bris/rig1/cmd/tendon/request",
        request_source="mpc",
        request_seq=seq,
        verdict=verdict,
        reason="test",
    )


def test_each_backbone_is_followed_to_the_write_that_carries_its_approval() -> None:
    sent = [(0, 1), (100 * MS, 2), (200 * MS, 3)]
    requests = [
        _tendon("mpc", 0, 3 * MS, 0.05),
        _tendon("mpc", 1, 103 * MS, 0.07),
        _tendon("mpc", 2, 203 * MS, 0.09),
    ]
    approved = [  # (received here, message): the second request was refused
        (5 * MS, _tendon("supervisor", 0, 4 * MS, 0.05)),
        (206 * MS, _tendon("supervisor", 1, 205 * MS, 0.09)),
    ]
    decisions = {
        ("mpc", 0): _decision(0, 4 * MS + 10, m.Verdict.APPROVED),
        ("mpc", 1): _decision(1, 104 * MS, m.Verdict.REFUSED),
        ("mpc", 2): _decision(2, 205 * MS + 10, m.Verdict.CLAMPED),
    }
    old, first, third = GOAL([0.01] * 4)[0], GOAL([0.05] * 4)[0], GOAL([0.09] * 4)[0]
    writes = [
        (4 * MS + 500, old),  # the driver's cycle, still the old value: not the landing
        (6 * MS, first),
        (207 * MS, third),
    ]
    out = _match(sent, Chain(requests, approved, writes, decisions), real_mpc=True, kt=KT)
    assert out.loop_ns == [6 * MS, 7 * MS]  # the refused one lands nowhere
    assert out.hops_ns == {
        "mpc": [3 * MS, 3 * MS],
        "supervisor": [1 * MS, 2 * MS],
        "driver": [2 * MS, 2 * MS],
    }
    assert out.rx_ns == [5 * MS, 6 * MS]


def test_with_the_standin_a_backbone_matches_only_the_request_carrying_its_value() -> None:
    from bris.services.tendon_driver.core import CURRENT_UNIT_A

    units = 7
    torque = units * CURRENT_UNIT_A * KT
    requests = [_tendon("mpc", 0, 1 * MS, 0.02), _tendon("mpc", 1, 2 * MS, torque)]
    approved = [(3 * MS, _tendon("supervisor", 0, 3 * MS, torque))]
    decisions = {("mpc", 1): _decision(1, 3 * MS + 10, m.Verdict.APPROVED)}
    writes = [(4 * MS, GOAL([torque] * 4)[0])]
    out = _match([(0, units)], Chain(requests, approved, writes, decisions), real_mpc=False, kt=KT)
    assert out.loop_ns == [4 * MS] and out.hops_ns["mpc"] == [2 * MS]
