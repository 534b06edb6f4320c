"""What the benchmarks that run the services as processes share: their command lines (from either
checkout's venv), waiting on the children, and whether SCHED_FIFO is permitted."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from po4ao.compose.children import Children
from po4ao.compose.launch import service_argv


def fifo_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (tried on itself, then undone)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (PermissionError, AttributeError):
        return False


def wait_for(pred, timeout_s: float, children: Children, what: str) -> None:
    """Until pred() holds; a child that died, or the deadline, raises (naming `what`)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        children.check(what)
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not reached in {timeout_s:.0f} s")
        time.sleep(0.2)


def config_toml(python: Path, scenario: str, sets: list[str]) -> str:
    """The effective config as TOML, written by `python`'s checkout (`po4ao config`): a checkout of
    another commit reads only the sections its own schema has."""
    argv = [str(python.parent / "po4ao"), "config", "--scenario", scenario]
    for s in sets:
        argv += ["--set", s]
    return subprocess.run(argv, capture_output=True, text=True, check=True, timeout=120).stdout


def argv_for(python: Path, service: str, *args, **kwargs) -> list[str]:
    """`service_argv` with the console script of `python`'s venv (the checkout it runs)."""
    argv = service_argv(service, *args, **kwargs)
    argv[0] = str(python.parent / f"po4ao-{service}")
    return argv
