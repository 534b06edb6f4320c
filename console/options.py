"""`po4ao console`'s options (the bus flags --loop / --connect / ... are the services' own)."""

from __future__ import annotations

from dataclasses import dataclass, field

from po4ao.common.service.options import OptionError

DEFAULT_PORT = 8470
"""The console's default HTTP port."""


@dataclass
class ConsoleOptions:
    """The web page: where it is served and how much it keeps."""

    host: str = field(default="127.0.0.1", metadata={"metavar": "HOST"})
    """Address the page is served on (127.0.0.1: this machine only; 0.0.0.0 exposes the controls to the network)."""
    port: int = DEFAULT_PORT
    """HTTP port of the page."""
    rerun_url: str = field(default="", metadata={"metavar": "URL"})
    """URL of the loop's rerun recording (e.g. what `po4ao up --rerun serve` prints): the page links to it."""
    period_s: float = 0.25
    """Sampling period of the time series: the server keeps at most one point per period [s]."""
    history_s: float = 600.0
    """Length of the time series kept and shown [s]."""
    control_timeout_s: float = 2.0
    """Longest wait for a service's answer to a control request [s]."""
    state_period_s: float = 5.0
    """How often the console asks each service for its control state (each reply to a request also brings it; a query costs the actor ~40 us at p99 on a shared core when asked every 1 s) [s]."""

    def check(self) -> None:
        if not 0 <= self.port <= 65535:
            raise OptionError(f"--port {self.port}: not a TCP port")
        for name in ("period_s", "history_s", "control_timeout_s", "state_period_s"):
            if not getattr(self, name) > 0:
                raise OptionError(f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)}")
        if self.history_s < self.period_s:
            raise OptionError("--history-s must be at least --period-s")


__all__ = ["DEFAULT_PORT", "ConsoleOptions"]
