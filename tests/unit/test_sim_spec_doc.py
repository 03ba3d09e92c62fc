"""docs/sim.md holds the airway spec's tables exactly as the models generate them."""

from __future__ import annotations

from pathlib import Path

from bris.services.sim.airway import AirwayMesh, AirwaySpec
from bris.services.sim.spec_doc import replace_in, tables

DOC = Path(__file__).resolve().parents[2] / "docs" / "sim.md"


def test_the_spec_tables_in_the_docs_are_current() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert replace_in(text) == text, "run: python -m bris.services.sim.spec_doc --write docs/sim.md"


def test_every_field_is_in_the_tables_with_a_description() -> None:
    generated = tables()
    for model in (AirwaySpec, AirwayMesh):
        for name, info in model.model_fields.items():
            assert f"| `{name}` |" in generated
            assert info.description, f"{model.__name__}.{name} has no description"
