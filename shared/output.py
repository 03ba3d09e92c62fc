"""What a command prints as its result (logs and progress go to stderr)."""

from __future__ import annotations

import json
from collections.abc import Mapping


def print_figures(figures: Mapping[str, object], as_json: bool) -> None:
    """With ``--json`` exactly one JSON object on stdout, else one aligned line per key."""
    if as_json:
        print(json.dumps(figures))
        return
    width = max((len(key) for key in figures), default=0)
    for key, value in figures.items():
        print(f"{key:{width}s} {value}")
