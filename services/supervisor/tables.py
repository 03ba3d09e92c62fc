"""``bris safety``: the procedure's transitions and the gate table, as docs print them."""

from __future__ import annotations

import json

from bris.services.supervisor.core import PERMITS, allowed_next, permit_rows

COLUMNS = (
    "phase",
    "arm velocity",
    "waypoints",
    "tendons",
    "FOB advance",
    "FOB withdraw",
    "ET advance",
    "ET retract",
    "home axes",
)


def markdown() -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(row) + " |" for row in permit_rows()]
    return "\n".join(lines)


def main(as_json: bool) -> int:
    transitions = {p.value: [n.value for n in allowed_next(p)] for p in PERMITS}
    if as_json:
        rows = [dict(zip(COLUMNS, row, strict=True)) for row in permit_rows()]
        print(json.dumps({"transitions": transitions, "gate": rows}))
    else:
        for phase, nxt in transitions.items():
            print(f"{phase:>15} → {', '.join(nxt)}")
        print()
        print(markdown())
    return 0
