"""The supervisor's children: the grace a stopping service gets between SIGTERM and SIGKILL."""

from __future__ import annotations

import signal
import sys
import textwrap
import time

import pytest

from po4ao.compose.bench import BenchOptions, run_options
from po4ao.compose.children import STOP_TIMEOUT_S, Children
from po4ao.compose.run import RunOptions

# A service that takes `SLOW` seconds to exit after SIGTERM (like a learner finishing its cycle and
# writing its checkpoint), after writing "ready" so the test knows its handler is installed.
SLOW = 1.5
SERVICE = textwrap.dedent(f"""
    import signal, sys, time
    def leave(*_):
        time.sleep({SLOW})
        sys.exit(0)
    signal.signal(signal.SIGTERM, leave)
    print("ready", flush=True)
    while True:
        time.sleep(0.05)
""")


def _start(children: Children, tmp_path, name: str):
    child = children.start(name, [sys.executable, "-c", SERVICE], tmp_path / f"{name}.log")
    end = time.monotonic() + 30
    while "ready" not in child.output():
        assert child.poll() is None and time.monotonic() < end, child.output()
        time.sleep(0.02)
    return child


def test_a_slow_stopping_service_exits_cleanly_within_the_grace(tmp_path):
    with Children(stop_timeout_s=SLOW + 10) as children:
        _start(children, tmp_path, "learner")
        t0 = time.monotonic()
        codes = children.stop_all()
    assert codes == {"learner": 0}
    assert time.monotonic() - t0 >= SLOW - 0.1  # it was waited for, not killed


def test_a_service_slower_than_the_grace_is_killed(tmp_path):
    with Children(stop_timeout_s=0.3) as children:
        _start(children, tmp_path, "learner")
        codes = children.stop_all()
    assert codes == {"learner": -signal.SIGKILL}


def test_an_explicit_timeout_overrides_the_supervisors_grace(tmp_path):
    with Children(stop_timeout_s=SLOW + 10) as children:
        child = _start(children, tmp_path, "learner")
        assert children.stop(child, timeout=0.3) == -signal.SIGKILL
        assert children.running == []


@pytest.mark.parametrize("grace", [5.0, 90.0])
def test_the_bench_passes_its_stop_grace_to_every_run(grace):
    assert run_options(BenchOptions(stop_timeout_s=grace)).stop_timeout_s == grace
    assert RunOptions().stop_timeout_s == BenchOptions().stop_timeout_s == STOP_TIMEOUT_S >= 60.0
