"""The ``bris`` command line, run as a user runs it: a separate process.

Help must explain (a description, not just a usage line) and exit 0; mistakes must exit 2
with a message that says what to do. The help commands run concurrently to keep this fast.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

from bris.services.registry import SERVICES
from bris.shared.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]
BRIS = [sys.executable, "-m", "bris.shared.cli"]
#: No stray configuration from the environment of whoever runs the tests.
ENV = {k: v for k, v in os.environ.items() if not k.startswith("BRIS__")}


@dataclass(frozen=True)
class Result:
    returncode: int
    stdout: str
    stderr: str


def _subcommands(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> Iterator[tuple[str, ...]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield (*prefix, name)
                yield from _subcommands(child, (*prefix, name))


SUBCOMMANDS = list(_subcommands(build_parser()))
HELP_COMMANDS = [(), *SUBCOMMANDS]


def run_all(commands: Sequence[Sequence[str]], timeout_s: float = 60.0) -> list[Result]:
    """Run commands concurrently; results in the same order."""
    processes = [
        subprocess.Popen(
            [*BRIS, *c],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=ENV,
        )
        for c in commands
    ]
    results = []
    for process in processes:
        try:
            stdout, stderr = process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            stdout, stderr = process.communicate()
        results.append(Result(process.returncode, stdout, stderr))
    return results


def run(*args: str) -> Result:
    return run_all([args])[0]


@pytest.fixture(scope="module")
def helps() -> dict[tuple[str, ...], Result]:
    commands = [(*c, "--help") for c in HELP_COMMANDS]
    return dict(zip(HELP_COMMANDS, run_all(commands), strict=True))


def _description(help_text: str) -> str:
    """The prose between the usage block and the first argument section."""
    prose = []
    started = False
    for line in help_text.splitlines():
        if line.startswith("usage:"):
            started = True
            continue
        if line.endswith(":") and not line.startswith(" "):
            break  # "options:", "positional arguments:"
        if started and line and not line.startswith(" " * 6):  # not a wrapped usage line
            prose.append(line.strip())
    return " ".join(prose)


def test_the_subcommands_are_found() -> None:
    assert {("run",), ("mcap", "verify"), ("bench", "bus"), ("schemas",)} <= set(SUBCOMMANDS)


@pytest.mark.parametrize("command", HELP_COMMANDS, ids=lambda c: " ".join(("bris", *c)))
def test_help_exits_zero_and_explains(
    helps: dict[tuple[str, ...], Result], command: tuple[str, ...]
) -> None:
    result = helps[command]
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"usage: {' '.join(('bris', *command))}")
    assert len(_description(result.stdout)) >= 20, f"no description:\n{result.stdout}"
    assert result.stderr == ""


def test_top_level_help_lists_every_command_and_examples(
    helps: dict[tuple[str, ...], Result],
) -> None:
    text = helps[()].stdout
    for (name,) in [c for c in SUBCOMMANDS if len(c) == 1]:
        # a long name has its help on the next line
        assert re.search(rf"^    {re.escape(name)}(\s|$)", text, re.MULTILINE), name
    assert "examples:" in text
    assert "bris demo" in text


def test_run_help_says_where_services_are_listed(helps: dict[tuple[str, ...], Result]) -> None:
    assert "bris services" in helps[("run",)].stdout


def test_no_command_is_a_usage_error() -> None:
    result = run()
    assert result.returncode == 2
    assert "usage: bris" in result.stderr
    assert "required" in result.stderr


def test_unknown_command_is_a_usage_error() -> None:
    result = run("nosuch")
    assert result.returncode == 2
    assert "invalid choice" in result.stderr and "run" in result.stderr


def test_run_unknown_service_lists_the_services() -> None:
    result = run("run", "nosuch")
    assert result.returncode == 2
    assert "no service 'nosuch'" in result.stderr
    for name in SERVICES:
        assert name in result.stderr
    assert "Traceback" not in result.stderr


def test_services_lists_every_service() -> None:
    [plain, as_json] = run_all([("services",), ("services", "--json")])
    assert plain.returncode == 0 and as_json.returncode == 0
    listed = json.loads(as_json.stdout)
    assert set(listed) == set(SERVICES)
    assert all(summary for summary in listed.values())
    for name in SERVICES:
        assert name in plain.stdout


def test_schemas_check_passes() -> None:
    result = run("schemas", "check")
    assert result.returncode == 0, result.stderr
    assert "match" in result.stderr


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_run_service_with_malformed_set_says_what_to_do(service: str) -> None:
    assert _importable(SERVICES[service]), f"registered service {service} does not import"
    [malformed, invalid, helped] = run_all(
        [
            ("run", service, "--set", "nonsense"),
            ("run", service, "--set", "rig=Not A Rig"),
            ("run", service, "--help"),
        ]
    )
    assert malformed.returncode == 2
    assert "write --set FIELD=VALUE" in malformed.stderr
    assert "Traceback" not in malformed.stderr
    assert invalid.returncode == 2
    assert "rig" in invalid.stderr and "'Not A Rig'" in invalid.stderr
    assert "Traceback" not in invalid.stderr
    assert helped.returncode == 0
    assert "--set FIELD=VALUE" in helped.stdout and "--config" in helped.stdout


def test_a_service_definition_run_by_run_service_says_what_to_do() -> None:
    """The same shell code path as ``bris run``, with the test probe service."""
    result = subprocess.run(
        [sys.executable, "-m", "tests.shell_probe_service", "--set", "nonsense"],
        check=False,
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert result.returncode == 2
    assert "bris run shell-probe: --set 'nonsense': write --set FIELD=VALUE" in result.stderr


def test_missing_config_file_is_exit_2_with_the_path(tmp_path: Path) -> None:
    service = sorted(SERVICES)[0]
    missing = tmp_path / "nope.toml"
    result = run("run", service, "--config", str(missing))
    assert result.returncode == 2
    assert f"config file {missing} does not exist" in result.stderr
