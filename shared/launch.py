"""Start services as separate processes on one machine, joined by an embedded Zenoh.

The launcher holds its own Zenoh peer session, listening on a loopback port; every child
connects to it (and, by Zenoh's gossip, to each other). The launcher watches liveliness,
so callers wait for services to be up instead of sleeping. Used by ``bris demo``, the
benchmarks and the service-level tests.

``new_process_group``: each child gets a process group of its own, so a Ctrl-C at the
terminal (SIGINT to the foreground group) reaches only the launching process, which then
stops the children itself, in its own order (``bris demo``: publishers before the recorder).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType

from bris.schemas.topics import liveliness_pattern, service_from_liveliness_key
from bris.shared.bus import Bus, ZenohSettings, ZenohTransport

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        port: int = sock.getsockname()[1]
        return port


def service_command(service: str, assignments: Iterable[str] = ()) -> list[str]:
    command = [sys.executable, "-m", "bris.shared.cli", "run", service]
    for item in assignments:
        command += ["--set", item]
    return command


class Launcher:
    def __init__(
        self,
        *,
        rig: str = "rig1",
        port: int | None = None,
        log_dir: Path | None = None,
        source: str = "launcher",
        new_process_group: bool = False,
    ) -> None:
        self.rig = rig
        self.new_process_group = new_process_group
        self.port = port or free_tcp_port()
        self.endpoint = f"tcp/{LOOPBACK}:{self.port}"
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self._alive: set[str] = set()
        self._alive_changed = threading.Condition()
        settings = ZenohSettings(listen=(self.endpoint,))
        self.bus = Bus(ZenohTransport(settings), rig=rig, source=source)
        self._role_buses: list[Bus] = []
        self.bus.watch_liveliness(liveliness_pattern(rig), self._on_liveliness)

    def role_bus(self, source: str) -> Bus:
        """Another session on this launcher's Zenoh, publishing as ``source`` (a test playing
        the console, say); closed with the launcher."""
        bus = Bus(
            ZenohTransport(ZenohSettings(connect=(self.endpoint,))), rig=self.rig, source=source
        )
        self._role_buses.append(bus)
        return bus

    @property
    def child_zenoh(self) -> list[str]:
        """``--set`` assignments that put a child on this launcher's Zenoh."""
        return [f"rig={self.rig}", f"zenoh.connect={json.dumps([self.endpoint])}"]

    def _on_liveliness(self, key: str, alive: bool) -> None:
        name = service_from_liveliness_key(key)
        with self._alive_changed:
            (self._alive.add if alive else self._alive.discard)(name)
            self._alive_changed.notify_all()

    def alive(self) -> set[str]:
        with self._alive_changed:
            return set(self._alive)

    def start(
        self,
        service: str,
        assignments: Iterable[str] = (),
        *,
        instance: str | None = None,
        env: Mapping[str, str] | None = None,
    ) -> subprocess.Popen[bytes]:
        name = instance or service
        if name in self.processes and self.processes[name].poll() is None:
            raise RuntimeError(f"{name} is already running")
        named = [f"instance={instance}"] if instance else []
        command = service_command(service, [*self.child_zenoh, *named, *assignments])
        stderr: int | object = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            stderr = (self.log_dir / f"{name}.log").open("ab")
        process = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=stderr,  # type: ignore[arg-type]
            env={**os.environ, **(env or {})},
            process_group=self._process_group,
        )
        self.processes[name] = process
        log.info("started %s (pid %d)", name, process.pid)
        return process

    def start_device(
        self, name: str, module: str, arguments: Iterable[str] = (), timeout_s: float = 20.0
    ) -> str:
        """Start an emulated device (a pty server module) and return its port path.

        Such a server prints the port on its first stdout line and runs until its stdin
        closes, so it dies with the launcher even if nobody signals it.
        """
        stderr: int | object = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            stderr = (self.log_dir / f"{name}.log").open("ab")
        process = subprocess.Popen(
            [sys.executable, "-m", module, *arguments],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=stderr,  # type: ignore[arg-type]
            process_group=self._process_group,
        )
        self.processes[name] = process
        assert process.stdout is not None
        ready = threading.Event()
        lines: list[bytes] = []

        def read_port() -> None:
            assert process.stdout is not None
            lines.append(process.stdout.readline())
            ready.set()

        threading.Thread(target=read_port, daemon=True).start()
        if not ready.wait(timeout_s) or not lines[0].strip():
            self.stop(name)
            raise RuntimeError(f"emulated device {name} did not report its port")
        port = lines[0].decode().strip()
        log.info("device %s on %s (pid %d)", name, port, process.pid)
        return port

    @property
    def _process_group(self) -> int | None:
        return 0 if self.new_process_group else None

    def wait_alive(
        self,
        services: Iterable[str],
        timeout_s: float = 20.0,
        poll: Callable[[], None] | None = None,
    ) -> None:
        """Until every one of ``services`` is alive. ``poll`` is called every 0.2 s while
        waiting and may raise to give up (``bris demo``: an interrupt)."""
        wanted = set(services)
        deadline = time.monotonic() + timeout_s
        with self._alive_changed:
            while not wanted <= self._alive:
                if poll is not None:
                    poll()
                self._raise_if_exited(wanted - self._alive)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    missing = ", ".join(sorted(wanted - self._alive))
                    raise TimeoutError(f"not alive after {timeout_s:.0f} s: {missing}")
                self._alive_changed.wait(min(remaining, 0.2))

    def wait_gone(self, service: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self._alive_changed:
            while service in self._alive:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"{service} still alive after {timeout_s:.0f} s")
                self._alive_changed.wait(min(remaining, 0.2))

    def _raise_if_exited(self, names: set[str]) -> None:
        for name in names:
            process = self.processes.get(name)
            if process is not None and process.poll() is not None:
                hint = f"; see {self.log_dir / (name + '.log')}" if self.log_dir else ""
                raise RuntimeError(f"{name} exited with code {process.returncode}{hint}")

    def stop(self, name: str, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL if it does not exit in time. Returns the exit code."""
        process = self.processes[name]
        if process.stdin is not None and not process.stdin.closed:
            process.stdin.close()  # an emulated device's cue to finish
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s ignored SIGTERM for %.0f s: killing", name, timeout_s)
                process.kill()
                process.wait()
        return process.returncode

    def kill(self, name: str) -> None:
        process = self.processes[name]
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
            process.wait()

    def stop_all(self, timeout_s: float = 10.0) -> dict[str, int]:
        return {name: self.stop(name, timeout_s) for name in list(self.processes)}

    def close(self) -> None:
        self.stop_all()
        for bus in self._role_buses:
            bus.close()
        self.bus.close()

    def __enter__(self) -> Launcher:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
