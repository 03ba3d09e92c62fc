"""One BLAS thread for the controller, even when numpy is already loaded.

The RTI's products are small; a multi-threaded OpenBLAS spends more on waking and
spinning its threads than on the work, and on a busy machine a solve then takes 10× longer
(measured: 9 ms CPU / 90 ms wall per period against < 2 ms with one thread). The
``*_NUM_THREADS`` variables work only before numpy loads, which ``bris run`` has already
done, so this also asks the loaded OpenBLAS itself (``openblas_set_num_threads``).
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)


def single_thread_blas() -> bool:
    """Set every loaded OpenBLAS to one thread; True if one was found and set."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"  # for anything loaded later, and child processes
    maps = Path("/proc/self/maps")
    if not maps.exists():
        return False
    libraries = {
        line.split()[-1]
        for line in maps.read_text().splitlines()
        if "openblas" in line.lower() and line.split()[-1].startswith("/")
    }
    done = False
    for library in sorted(libraries):
        try:
            lib = ctypes.CDLL(library)
        except OSError:
            continue
        for setter in _SETTERS:
            function = getattr(lib, setter, None)
            if function is not None:
                function.argtypes = [ctypes.c_int]
                function(1)
                done = True
                break
    return done
