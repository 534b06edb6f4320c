"""Fixtures that run real service processes on free loopback ports with unique loop names."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from po4ao.common.bus import Bus, endpoint, free_port
from po4ao.common.config import BusConfig


class Service:
    """A service started as a real process; its output goes to a log file shown when a test fails."""

    def __init__(self, args: list[str], log: Path):
        self.args = args
        self.log = log
        self._fh = open(log, "wb")
        self.proc = subprocess.Popen(args, stdout=self._fh, stderr=subprocess.STDOUT, start_new_session=True)

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self._fh.close()
        return self.proc.returncode

    def output(self) -> str:
        if not self._fh.closed:
            self._fh.flush()
        return self.log.read_text(errors="replace")


@pytest.fixture
def loop_name() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def plant_endpoint() -> str:
    return endpoint(free_port())


@pytest.fixture
def services(request, tmp_path):
    """Start services with `start(name, [console script args...])`; all are stopped at the end, and
    their logs printed when the test failed."""
    started: list[tuple[str, Service]] = []

    def start(name: str, argv: list[str]) -> Service:
        exe = Path(sys.executable).with_name(argv[0])
        svc = Service([str(exe), *argv[1:]], tmp_path / f"{name}.log")
        started.append((name, svc))
        return svc

    yield start
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    for name, svc in started:
        svc.stop()
        if failed:
            print(f"----- {name} log -----\n{svc.output()[-6000:]}")


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


@pytest.fixture
def client_bus(loop_name, plant_endpoint):
    """A bus session of the test itself (role 'actor' by default), connected to the plant's endpoint."""
    opened = []

    def make(role: str = "actor") -> Bus:
        bus = Bus(BusConfig(loop=loop_name, connect=[plant_endpoint]), role=role)
        opened.append(bus)
        return bus

    yield make
    for b in opened:
        b.close()
