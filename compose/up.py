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
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from po4ao.common.service import cli
from po4ao.common import config as config_mod
from po4ao.common.transport.bus_types import DEFAULT_ENDPOINT
from po4ao.common.rerun_log import Fleet, parse_target

from .children import ChildFailed, Children
from .launch import Watch, core_plan, start_services
from .run import add_options, options_from_args

log = logging.getLogger("po4ao.compose")


@dataclass
class UpOptions:
    """`po4ao up`: the three services on loopback, until stopped."""

    controller: str = "po4ao"
    """Controller in the loop: po4ao (warm-up, then the learned policy) or integrator (no learner)."""
    loop: str = "papyrus"
    """Loop name (keys under po4ao/<loop>/)."""
    listen: str = DEFAULT_ENDPOINT
    """Endpoint the plant listens on; clients connect there."""
    connect: list[str] = field(default_factory=list)
    """Extra Zenoh endpoints every service connects to (e.g. a router)."""
    realtime: bool = False
    """Plant ticks on the wall clock (drops frames a late actor misses); default: lockstep paced to loop_hz."""
    telemetry: bool = False
    """Write the plant's telemetry into the output folder (grows without bound: for bounded sessions)."""
    learner_device: str = "auto"
    """Where the learner trains: auto (CUDA if present), cpu or cuda."""
    start_timeout_s: float = 180.0
    """Longest wait for the services' liveliness tokens [s]."""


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
    if opts.controller not in ("po4ao", "integrator"):
        print(f"po4ao up: --controller must be po4ao or integrator, not {opts.controller!r}", file=sys.stderr)
        return 2
    cfg.plant.mode = "realtime" if opts.realtime else "lockstep"
    cfg.plant.paced = not opts.realtime
    try:
        rerun = parse_target(args.rerun, opts.loop)
    except ValueError as exc:
        print(f"po4ao up: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"up-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(config_mod.to_toml(cfg))
    (out / "up.json").write_text(json.dumps({"options": dataclasses.asdict(opts), "command": ["po4ao", "up", *argv]}, indent=2) + "\n")
    plant_extra = ["--summary-json", str(out / "plant.json")]
    if opts.telemetry:
        plant_extra += ["--telemetry", str(out / "telemetry.h5")]
    fleet = Fleet(rerun)
    if fleet.url:
        print(f"po4ao up: rerun recording {rerun.recording_id} at {fleet.url}", flush=True)
    with cli.stop_on_signals() as stop, Children() as children:
        try:
            with Watch(opts.loop, [opts.listen, *opts.connect]) as watch:
                wanted = start_services(
                    children, controller=opts.controller, config_path=out / "config.toml", loop=opts.loop,
                    endpoint=opts.listen, connect=opts.connect, logs=out, label="up", cores=core_plan(),
                    wait_s=opts.start_timeout_s, plant=plant_extra, actor=["--summary-json", str(out / "actor.json")],
                    learner=["--device", opts.learner_device, "--summary-json", str(out / "learner.json"),
                             "--checkpoint", str(out / "learner.ckpt")],
                    rerun=lambda service: fleet.argv(service, ""))
                if not watch.wait_alive(wanted, children, stop, opts.start_timeout_s):
                    print("po4ao up: interrupted while starting", file=sys.stderr)
                    return 130
                print(f"po4ao up: {', '.join(wanted)} running on loop {opts.loop!r}, plant at {opts.listen} "
                      f"(clients: --connect {opts.listen} --loop {opts.loop}); logs in {out}; Ctrl-C stops", flush=True)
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


__all__ = ["UpOptions", "build_parser", "main"]
