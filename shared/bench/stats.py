"""Percentiles and CPU time for benchmark figures."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    # The command name (field 2) may hold spaces; the fields after its ')' are fixed.
    fields = stat[stat.rindex(")") + 2 :].split()
    utime, stime = int(fields[11]), int(fields[12])
    return (utime + stime) / os.sysconf("SC_CLK_TCK")


def percentile_us(samples_ns: Sequence[int], q: float) -> float:
    if not samples_ns:
        raise ValueError("no samples")
    return float(np.percentile(np.asarray(samples_ns, dtype=np.float64), q)) / 1e3
