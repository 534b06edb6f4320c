"""Service processes started and watched by the supervisor (`po4ao run`, `po4ao up`) and the tests.

Each child runs one console script in its own session (so a terminal's Ctrl-C reaches only the
supervisor, which then stops the children in order), with stdout and stderr in a log file whose
last lines are quoted when it fails. `Children` is a context manager: leaving it, normally or by
an exception, stops every child still running (SIGTERM, then SIGKILL after a grace period).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("po4ao.compose")


def console_script(name: str) -> str:
    """The path of one of our console scripts, next to this interpreter (the venv's bin/)."""
    return str(Path(sys.executable).with_name(name))


def describe_exit(code: int | None) -> str:
    """'exit code 1', 'killed by SIGKILL', or 'running'."""
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


STOP_TIMEOUT_S = 60.0
"""Default grace between SIGTERM and SIGKILL [s]: a learner stopping finishes its training cycle in
flight and then writes its checkpoint and summary; on a loaded machine, when a checkpoint held the
whole replay, that took longer than 20 s, and a service killed after it had written everything
still failed its run."""


class ChildFailed(RuntimeError):
    """A child exited when it should not have; the message names it, says how, and quotes its log."""

    def __init__(self, child: Child, when: str):
        self.child = child
        super().__init__(f"{child.name} (pid {child.pid}) {describe_exit(child.poll())} {when}; "
                         f"last lines of {child.log}:\n{child.tail()}")


class Child:
    """One service process; output to `log`."""

    def __init__(self, name: str, argv: list[str], log_path: Path, cpu: int | None = None, env: dict | None = None):
        self.name = name
        self.argv = list(argv)
        self.log = Path(log_path)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.log, "ab")
        # Pinning at fork time (before exec) covers every thread the child starts.
        pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
        self.proc = subprocess.Popen(self.argv, stdout=self._fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, preexec_fn=pin, env=env)
        self.pid = self.proc.pid
        log.debug("started %s (pid %d): %s", name, self.pid, " ".join(self.argv))

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float | None = None) -> int:
        return self.proc.wait(timeout)

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM and wait (the services flush telemetry and summaries on it); SIGKILL the whole
        process group after `timeout`."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) did not stop within %.0f s of SIGTERM: killing it", self.name, self.pid, timeout)
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(10)
        self._close_log()
        return self.proc.returncode

    def _close_log(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def output(self) -> str:
        if not self._fh.closed:
            self._fh.flush()
        return self.log.read_text(errors="replace")

    def tail(self, lines: int = 15) -> str:
        return "\n".join("    " + ln for ln in self.output().splitlines()[-lines:])


class Children:
    """The children of one supervisor; `check()` raises ChildFailed for the first that died.
    `stop_timeout_s`: how long each child has to exit after SIGTERM before it is killed."""

    def __init__(self, stop_timeout_s: float = STOP_TIMEOUT_S) -> None:
        self.running: list[Child] = []
        self.stop_timeout_s = stop_timeout_s

    def start(self, name: str, argv: list[str], log_path: Path, cpu: int | None = None) -> Child:
        child = Child(name, argv, log_path, cpu=cpu)
        self.running.append(child)
        return child

    def check(self, when: str = "unexpectedly", allow: tuple[Child, ...] = ()) -> None:
        """Raise ChildFailed for a child that has exited (except those in `allow`, when with code 0)."""
        for c in self.running:
            code = c.poll()
            if code is not None and not (c in allow and code == 0):
                raise ChildFailed(c, when)

    def stop(self, child: Child, timeout: float | None = None) -> int:
        code = child.stop(self.stop_timeout_s if timeout is None else timeout)
        if child in self.running:
            self.running.remove(child)
        return code

    def stop_all(self, timeout: float | None = None) -> dict[str, int]:
        """Stop every running child, newest first (the consumers before the plant they talk to)."""
        codes = {}
        for c in reversed(list(self.running)):
            codes[c.name] = self.stop(c, timeout)
        return codes

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


__all__ = ["STOP_TIMEOUT_S", "Child", "ChildFailed", "Children", "console_script", "describe_exit"]
