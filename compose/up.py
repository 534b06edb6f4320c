"""`po4ao up`: plant, actor and learner as processes for live use (a viewer, a test client, an
operator watching the status), until Ctrl-C or SIGTERM stops them all, in order.

It prints the loop name and the plant's endpoint, which is what a client needs (`--connect
ENDPOINT --loop NAME`). A dying child stops everything and makes it exit 1, naming the child and
quoting its log.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from po4ao.actor.options import CONTROLLERS, ActorOptions
from po4ao.common import config as config_mod
from po4ao.common.rerun_log import Fleet, parse_target
from po4ao.common.service import cli
from po4ao.common.service.options import add_options, options_from_args
from po4ao.common.transport.bus_types import DEFAULT_ENDPOINT
from po4ao.console.options import DEFAULT_PORT as CONSOLE_PORT
from po4ao.learner.options import LearnerOptions
from po4ao.plant.options import PlantOptions

from .children import STOP_TIMEOUT_S, ChildFailed, Children, console_script
from .launch import Watch, core_plan, start_services

log = logging.getLogger("po4ao.compose")


@dataclass
class UpOptions:
    """`po4ao up`: the three services on loopback, until stopped."""

    controller: str = field(default="po4ao", metadata={"choices": CONTROLLERS})
    """Controller in the loop: po4ao (warm-up, then the learned policy, with a learner); integrator, modal-gains or predictive (no learner)."""
    loop: str = "papyrus"
    """Loop name (keys under po4ao/<loop>/)."""
    listen: str = DEFAULT_ENDPOINT
    """Endpoint the plant listens on; clients connect there."""
    connect: list[str] = field(default_factory=list)
    """Extra Zenoh endpoints every service connects to (e.g. a router)."""
    telemetry: bool = False
    """Write the plant's telemetry into the output folder (grows without bound: for bounded sessions)."""
    learner_device: str = "auto"
    """Where the learner trains: auto (CUDA if present), cpu or cuda."""
    start_timeout_s: float = 180.0
    """Longest wait for the services' liveliness tokens [s]."""
    stop_timeout_s: float = STOP_TIMEOUT_S
    """Longest wait for a service to exit after SIGTERM (a learner finishes its cycle, then writes its checkpoint and summary) before it is killed [s]."""
    console: bool = False
    """Serve the operator console too (`po4ao console`, on 127.0.0.1) and print its URL."""
    console_port: int = CONSOLE_PORT
    """HTTP port of the operator console (with --console)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="po4ao up",
        description="Start po4ao-plant, po4ao-actor and po4ao-learner on loopback for live use; "
        "Ctrl-C stops them all cleanly.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=cli.config_epilog(),
    )
    cli.add_config_args(p)
    add_options(p, UpOptions)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="logs, summaries (and telemetry) (default: runs/up-<date>-<time>)")
    p.add_argument("--rerun", nargs="+", default=["off"], metavar="MODE",
                   help="the services' rerun recording: off (default), spawn (a viewer), serve (gRPC from this process), "
                        "connect URL, save PATH.rrd (merged at Ctrl-C)")
    cli.add_log_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[2:] if argv is None else argv
    parsed = cli.service_config(build_parser(), argv, "up")
    if isinstance(parsed, int):
        return parsed
    args, cfg = parsed
    opts: UpOptions = options_from_args(args, UpOptions)
    if cfg.plant.mode == "lockstep" and not any(o.startswith("plant.paced") for o in args.overrides):
        cfg.plant.paced = True  # live use: lockstep at loop_hz unless the config says otherwise
    try:
        rerun = parse_target(args.rerun, opts.loop)
    except ValueError as exc:
        print(f"po4ao up: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"up-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(config_mod.to_toml(cfg))
    (out / "up.json").write_text(json.dumps({"options": dataclasses.asdict(opts), "command": ["po4ao", "up", *argv]}, indent=2) + "\n")
    fleet = Fleet(rerun)
    if fleet.url:
        print(f"po4ao up: rerun recording {rerun.recording_id} at {fleet.url}", flush=True)
    with cli.stop_on_signals() as stop, Children(opts.stop_timeout_s) as children:
        try:
            with Watch(opts.loop, [opts.listen, *opts.connect]) as watch:
                wait = opts.start_timeout_s
                wanted = start_services(
                    children, config_path=out / "config.toml", loop=opts.loop, endpoint=opts.listen, connect=opts.connect,
                    logs=out, label="up", cores=core_plan(),
                    plant=PlantOptions(wait_actor=wait, summary_json=out / "plant.json",
                                       telemetry=out / "telemetry.h5" if opts.telemetry else None),
                    actor=ActorOptions(controller=opts.controller, wait_plant=wait, summary_json=out / "actor.json",
                                       wait_learner=wait if opts.controller == "po4ao" else 0.0),
                    learner=LearnerOptions(device=opts.learner_device, wait_plant=wait, summary_json=out / "learner.json",
                                           checkpoint=out / "learner.ckpt") if opts.controller == "po4ao" else None,
                    rerun=lambda service: fleet.argv(service, ""))
                if not watch.wait_alive(wanted, children, stop, opts.start_timeout_s):
                    print("po4ao up: interrupted while starting", file=sys.stderr)
                    return 130
                print(f"po4ao up: {', '.join(wanted)} running on loop {opts.loop!r}, plant at {opts.listen} "
                      f"(clients: --connect {opts.listen} --loop {opts.loop}); logs in {out}; Ctrl-C stops", flush=True)
                if opts.console:
                    if not start_console(children, opts, out, fleet.url, stop):
                        return 130
                last = 0.0
                while not stop.wait(0.25):
                    children.check("while up")
                    if time.monotonic() - last > 30:
                        last = time.monotonic()
                        log.info("plant frame %d, %.0f nm; actor %s, policy v%d; learner %s",
                                 watch.counter("plant", "frames"), watch.counter("plant", "residual_nm"),
                                 getattr(watch.latest("actor"), "state", "-"), watch.counter("actor", "policy_version"),
                                 getattr(watch.latest("learner"), "state", "-"))
        except ChildFailed as exc:
            print(f"po4ao up: {exc}", file=sys.stderr)
            return 1
        except TimeoutError as exc:
            print(f"po4ao up: {exc}", file=sys.stderr)
            return 1
        codes = children.stop_all()
    recording = fleet.finish()
    fleet.close()
    if recording is not None:
        print(f"po4ao up: rerun recording saved to {recording}", file=sys.stderr)
    bad = {n: c for n, c in codes.items() if c != 0}
    print(f"po4ao up: stopped ({', '.join(f'{n} {c}' for n, c in codes.items())})", file=sys.stderr)
    return 1 if bad else 0


def start_console(children: Children, opts: UpOptions, out: Path, rerun_url: str | None, stop, timeout_s: float = 60.0) -> bool:
    """Start `po4ao console` on the loop and print its URL once its port answers (False: stopped
    meanwhile). Raises ChildFailed if it dies, TimeoutError after `timeout_s` [s]."""
    from po4ao.console.server import url

    argv = [console_script("po4ao"), "console", "--loop", opts.loop, "--connect", opts.listen,
            "--port", str(opts.console_port)]
    for ep in opts.connect:
        argv += ["--connect", ep]
    if rerun_url:
        argv += ["--rerun-url", rerun_url]
    children.start("console", argv, out / "console.log")
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", opts.console_port), timeout=0.5).close()
            break
        except OSError:
            pass
        if stop.wait(0.2):
            return False
        children.check("while the console starts")
        if time.monotonic() > deadline:
            raise TimeoutError(f"the console did not answer on port {opts.console_port} within {timeout_s:.0f} s")
    print(f"po4ao up: operator console at {url('127.0.0.1', opts.console_port)}", flush=True)
    return True


__all__ = ["UpOptions", "build_parser", "main", "start_console"]
