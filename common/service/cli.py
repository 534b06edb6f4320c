"""Command-line helpers shared by every service.

Bus arguments (`add_bus_args`, `bus_config_from_args`): how a service joins the Zenoh network.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Iterator

from po4ao.common.config import BusConfig, field_docs
from po4ao.common.transport.bus_types import DEFAULT_ENDPOINT
from po4ao.common.transport.keys import check_loop

# ---------------------------------------------------------------------------------------------
# Bus arguments

BUS_MODES = ("peer", "client")
"""Zenoh modes a service may take from the command line."""


def _loop_name(value: str) -> str:
    try:
        return check_loop(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _endpoint(value: str) -> str:
    proto, sep, addr = value.partition("/")
    if not sep or not proto or not addr:
        raise argparse.ArgumentTypeError(f"expected a Zenoh endpoint like tcp/127.0.0.1:7448, got {value!r}")
    return value


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    """Add --loop, --mode, --connect (repeatable), --listen (repeatable), --zenoh-config to `parser`,
    in a "bus" argument group whose help texts are BusConfig's field docstrings."""
    docs = field_docs(BusConfig)
    d = BusConfig()
    g = parser.add_argument_group("bus", BusConfig.__doc__)
    g.add_argument("--loop", type=_loop_name, default=d.loop, metavar="NAME",
                   help=f"{docs['loop']} (default: {d.loop})")
    g.add_argument("--mode", choices=BUS_MODES, default=d.mode,
                   help=docs["mode"])
    g.add_argument("--connect", type=_endpoint, action="append", default=None, metavar="ENDPOINT",
                   help=f"{docs['connect']} Repeatable. With neither --connect nor --listen (nor "
                        f"endpoints in --zenoh-config) the plant listens on {DEFAULT_ENDPOINT} and the "
                        "other services connect there.")
    g.add_argument("--listen", type=_endpoint, action="append", default=None, metavar="ENDPOINT",
                   help=f"{docs['listen']} Repeatable.")
    g.add_argument("--zenoh-config", default=d.zenoh_config, metavar="FILE", help=docs["zenoh_config"])


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The BusConfig the parsed bus arguments describe."""
    return BusConfig(
        loop=args.loop,
        mode=args.mode,
        connect=list(args.connect or []),
        listen=list(args.listen or []),
        zenoh_config=args.zenoh_config or None,
    )


# ---------------------------------------------------------------------------------------------
# Config arguments: --scenario, --set, --print-config (the --set keys and their docs are the epilog)


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """Add --scenario NAME|PATH, repeatable --set section.key=value and --print-config."""
    from po4ao.common import config

    g = parser.add_argument_group("configuration")
    g.add_argument("--scenario", default="nominal", metavar="NAME|PATH",
                   help=f"scenario preset ({', '.join(config.scenario_names())}) or a TOML file (default: nominal)")
    g.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value (repeatable; TOML syntax for the value, e.g. "
                        "--set atmosphere.seeing_arcsec=2.2 --set vibration.frequencies_hz=[80.0]); keys below")
    g.add_argument("--print-config", action="store_true", help="print the effective config as TOML and exit")


def config_from_args(args: argparse.Namespace):
    """The effective Config: the scenario, then the --set overrides (raises ConfigError)."""
    from po4ao.common import config

    return config.load(args.scenario, args.overrides)


def config_epilog() -> str:
    """Every --set key with its type, default and docstring (the dataclasses' field docs)."""
    from po4ao.common import config

    lines = ["config keys for --set (defaults are PAPYRUS; scenarios override some):"]
    for key, type_name, value, doc in config.describe():
        lines.append(f"  {key} ({type_name}, default {value!r})")
        lines.append(f"      {doc}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Logging


def add_log_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="logging threshold (default INFO)")


def setup_logging(level: str, service: str) -> None:
    """stdlib logging to stderr, one line per record with time and service."""
    import logging

    logging.basicConfig(level=getattr(logging, level), stream=sys.stderr,
                        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s")


# ---------------------------------------------------------------------------------------------
# Service start-up shared by po4ao-plant, po4ao-actor and po4ao-learner


def service_config(parser: argparse.ArgumentParser, argv: list[str] | None, service: str):
    """Parse, set up logging and load the config: (args, cfg), or an exit code (2 on a config error,
    0 after --print-config)."""
    from po4ao.common import config

    args = parser.parse_args(argv)
    setup_logging(args.log_level, service)
    try:
        cfg = config_from_args(args)
    except config.ConfigError as exc:
        print(f"{parser.prog}: {exc}", file=sys.stderr)
        return 2
    if args.print_config:
        print(config.to_toml(cfg), end="")
        return 0
    return args, cfg


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An Event set by SIGINT or SIGTERM while the block runs (the previous handlers come back after)."""
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
