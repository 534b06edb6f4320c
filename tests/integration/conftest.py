"""The integration harness: real service processes (`po4ao.compose.children.Child`, the supervisor's
own) on free loopback ports with unique loop names, a bus client for assertions, the children's logs
printed when a test fails, and every child stopped at the end whatever happened."""

from __future__ import annotations

import uuid

import pytest

from po4ao.common.config import BusConfig
from po4ao.common.transport.bus import Bus, endpoint, free_port
from po4ao.compose.children import Child, console_script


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
    started: list[tuple[str, Child]] = []

    def start(name: str, argv: list[str]) -> Child:
        svc = Child(name, [console_script(argv[0]), *argv[1:]], tmp_path / f"{name}.log")
        started.append((name, svc))
        return svc

    yield start
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    for name, svc in started:
        svc.stop(timeout=10.0)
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
