"""``bris`` subcommands that belong to the dynamics package (see :mod:`bris.shared.cli`).

Only argparse at import time: ``bris --help`` imports every commands module.
"""

from __future__ import annotations

import argparse


def add_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    bench_sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Add this package's subcommands to ``bris`` (``sub``) and ``bris bench`` (``bench_sub``)."""
