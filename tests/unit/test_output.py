"""A command's result on stdout: one JSON object with --json, else aligned lines."""

from __future__ import annotations

import json

import pytest

from bris.shared.output import print_figures


def test_json_is_exactly_one_object_and_text_is_aligned(capsys: pytest.CaptureFixture[str]) -> None:
    figures = {"p99_ms": 1.5, "a_longer_key": [1, 2]}
    print_figures(figures, as_json=True)
    out = capsys.readouterr().out
    assert json.loads(out) == figures and out.count("\n") == 1
    print_figures(figures, as_json=False)
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["p99_ms       1.5", "a_longer_key [1, 2]"]
