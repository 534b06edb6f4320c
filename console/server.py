"""`po4ao console --loop NAME [--connect ENDPOINT] [--port N] [--host H] [--rerun-url URL]`: the
operator console of a running loop, a web page served with uvicorn, until Ctrl-C.

One bus session (role 'client') holds the console token (the services obey its requests), feeds the
page (`Feed`), asks each live service for its control state every `state_period_s` and fetches the
plant's calibration once (the DM map's actuator mask).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

import uvicorn

from po4ao.actor.options import CONTROLLERS
from po4ao.common.config import BusConfig
from po4ao.common.service import cli
from po4ao.common.service.affinity import background_thread
from po4ao.common.service.options import OptionError, add_options, options_from_args
from po4ao.common.transport.bus_types import BusLike
from po4ao.common.transport.calibration_link import fetch_calibration
from po4ao.common.transport.control_link import ControlClient
from po4ao.common.transport.keys import SERVICES, Keys

from .app import make_app, reply_dict
from .feed import Feed
from .images import Images
from .options import ConsoleOptions

log = logging.getLogger("po4ao.console")


class Console:
    """The console's bus side: the feed, the control client, the images, and the threads that tick
    the feed, poll the services' control state and fetch the calibration. A context manager."""

    def __init__(self, bus: BusLike, keys: Keys, opts: ConsoleOptions):
        self.bus, self.keys, self.opts = bus, keys, opts
        self.feed = Feed(bus, keys, period_s=opts.period_s, history_s=opts.history_s).start()
        self.control = ControlClient(bus, keys).start()
        self.images = Images(self._image_source, min_period_s=opts.period_s)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, name=f"console-{n}", daemon=True)
                         for n, f in (("tick", self._tick), ("state", self._poll_state), ("calibration", self._calibrate))]
        for t in self._threads:
            t.start()

    def _image_source(self) -> tuple[Any, int, Any]:
        cal = self.feed.calibration
        return self.feed.science, self.feed.science_seq, None if cal is None else cal.mask

    def _tick(self) -> None:
        background_thread()
        while not self._stop.wait(self.opts.period_s / 2):  # twice per series bucket: none skipped
            self.feed.tick()

    def _poll_state(self) -> None:
        background_thread()
        while not self._stop.wait(self.opts.state_period_s):
            snap = self.feed.snapshot()["services"]
            for s in SERVICES:
                if not snap[s]["alive"] or self._stop.is_set():
                    continue
                reply = self.control.request(s, "state", timeout_s=min(self.opts.control_timeout_s, 1.0))
                if reply is not None and reply.accepted:
                    self.feed.set_reply(s, reply_dict(reply), answer=False)

    def _calibrate(self) -> None:
        background_thread()
        cal = None
        while cal is None and not self._stop.is_set():  # a plant started later is waited for (said every minute)
            cal = fetch_calibration(self.bus, self.keys, timeout_s=60.0, stop=self._stop, logger=log)
        if cal is not None:
            self.feed.set_calibration(cal)
            log.info("calibration: %d actuators, %.0f Hz, delay %d frames", int(cal.mask.sum()), cal.loop_hz,
                     cal.delay_frames)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=3)
        self.control.close()

    def __enter__(self) -> Console:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class HTTPServer(uvicorn.Server):
    """uvicorn's server, ended by SIGINT / SIGTERM without re-raising the signal afterwards (uvicorn
    does, and the console would then exit 'killed by SIGTERM' instead of 0 after a clean stop)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def _on_signal(self, sig: int, frame: Any) -> None:
        if self.should_exit and sig == signal.SIGINT:
            self.force_exit = True  # a second Ctrl-C: do not wait for open connections
        self.should_exit = True


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="po4ao console",
                                description="The operator console of a running loop: a web page with the loop's "
                                            "live state and its controls (controller, gain, safe mode, learning). "
                                            "Ctrl-C stops it.")
    cli.add_bus_args(p)
    add_options(p, ConsoleOptions, title="console")
    cli.add_log_args(p)
    return p


def url(host: str, port: int) -> str:
    """The page's URL."""
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
    return f"http://[{shown}]:{port}/" if ":" in shown else f"http://{shown}:{port}/"


def main(argv: list[str] | None = None) -> int:
    from po4ao.common.transport.bus import Bus

    args = build_parser().parse_args(sys.argv[2:] if argv is None else argv)
    cli.setup_logging(args.log_level, "console")
    opts: ConsoleOptions = options_from_args(args, ConsoleOptions)
    try:
        opts.check()
    except OptionError as exc:
        print(f"po4ao console: {exc}", file=sys.stderr)
        return 2
    bus_cfg: BusConfig = cli.bus_config_from_args(args)
    keys = Keys(bus_cfg.loop)
    with Bus(bus_cfg, role="client") as bus, Console(bus, keys, opts) as console:
        app = make_app(console.feed, console.images, console.control, controllers=CONTROLLERS,
                       rerun_url=opts.rerun_url, timeout_s=opts.control_timeout_s)
        server = HTTPServer(uvicorn.Config(app, host=opts.host, port=opts.port, log_level="warning",
                                               access_log=False, lifespan="off"))
        announce = threading.Thread(target=_announce, args=(server, opts, bus_cfg.loop), daemon=True)
        announce.start()
        server.run()  # until SIGINT / SIGTERM
        if not server.started:
            print(f"po4ao console: could not serve on {opts.host}:{opts.port} (see the log above)", file=sys.stderr)
            return 1
    log.info("console stopped")
    return 0


def _announce(server: Any, opts: ConsoleOptions, loop: str) -> None:
    """Say the URL once the server listens."""
    while not server.started and not server.should_exit:
        threading.Event().wait(0.05)
    if server.started:
        log.info("console of loop %r at %s (Ctrl-C stops it)", loop, url(opts.host, opts.port))
        print(f"po4ao console: {url(opts.host, opts.port)} (loop {loop!r})", flush=True)


__all__ = ["Console", "HTTPServer", "build_parser", "main", "url"]
