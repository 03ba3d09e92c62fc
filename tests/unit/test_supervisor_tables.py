"""The supervisor's tables and commands: what docs/safety.md and ``bris safety`` print."""

from __future__ import annotations

import json

import pytest

from bris.schemas.messages import Phase
from bris.services.supervisor import tables
from bris.services.supervisor.service import SupervisorConfig
from bris.services.supervisor.standin import StandinConfig, command
from bris.shared.cli import build_parser
from bris.shared.config import ConfigError, load_config


def test_markdown_gate_table_has_a_row_per_phase() -> None:
    lines = tables.markdown().splitlines()
    assert len(lines) == 2 + len(Phase)
    assert all(line.count("|") == len(tables.COLUMNS) + 1 for line in lines)


def test_json_is_one_object(capsys: pytest.CaptureFixture[str]) -> None:
    assert tables.main(as_json=True) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["transitions"]) == {p.value for p in Phase}
    assert data["transitions"]["complete"] == ["idle"]
    assert {row["phase"] for row in data["gate"]} == {p.value for p in Phase}


def test_the_cli_knows_bench_loop_and_safety() -> None:
    parser = build_parser()
    assert parser.parse_args(["bench", "loop", "--json"]).handler is not None
    assert parser.parse_args(["safety"]).handler is not None


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match="state_hz"):
        load_config(SupervisorConfig, environ={}, assignments=["state_hz=100", "loop_hz=50"])
    with pytest.raises(ConfigError, match="allowed_sources"):
        load_config(
            SupervisorConfig, environ={}, assignments=['policy.allowed_sources={"x": ["a"]}']
        )
    config = load_config(
        SupervisorConfig, environ={}, assignments=['policy.expected_services=["teleop"]']
    )
    assert config.policy.expected_services == ("teleop",)


def test_standin_command_names_its_role() -> None:
    cmd = command("perception", ["zone=II"])
    assert "role=perception" in cmd and "instance=perception" in cmd and "zone=II" in cmd
    assert StandinConfig(role="perception").cue.value == "advance"
