"""The loop's latency with the operator console connected vs not, in interleaved trials.

    .venv/bin/python benchmarks/console_latency.py [--scenario tiny] [--hz 500] [--seconds 12] [--trials 4]
        [--settle-s 3] [--out DIR] [--json PATH]

One set of processes for the whole run, so that every trial shares them: po4ao-plant in realtime
mode (it ticks on the wall clock: a command that misses its tick is a dropped frame) on the second
core, po4ao-actor (`--controller`, the integrator by default: no learner to vary between trials) on
the first at SCHED_FIFO where permitted. Then `--trials` times: a window of `--seconds` without a
console, and one with `po4ao console` running (unpinned, normal priority, as an operator would start
it) and a page's worth of clients polling it (GET /api/state at 3 Hz, the three images at 1 Hz); the
console is started `--settle-s` before its window opens and stopped after it (a window without
the console also waits `--settle-s`); odd trials run the two windows in the other order. Per window:
- the actor's obs received -> cmd published latency p50 / p99 [us] over its newest 5000 frames
  (its Status at the window's end: at 500 Hz and >= 10 s, only the window's frames);
- the plant's dropped frames and frames in the window (its Status counters at start and end).
Prints a markdown table and the with - without differences of the means with the spread of the
trials; `--json` writes the records with the CPU model and flags.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import threading
import time
import urllib.request
from pathlib import Path

from machine import cpu_name, cpu_record
from services import argv_for, config_toml, fifo_permitted, wait_for

from po4ao.actor.options import ActorOptions
from po4ao.common import config
from po4ao.common.transport.bus import free_port
from po4ao.compose.children import Children
from po4ao.compose.launch import Watch, new_loop_name, plant_endpoint
from po4ao.plant.options import PlantOptions


def page(port: int, stop: threading.Event) -> None:
    """What an open page asks of the console: its state at 3 Hz, the images at 1 Hz."""
    base, n = f"http://127.0.0.1:{port}", 0
    while not stop.wait(1 / 3):
        paths = ["/api/state"] + (["/api/image/residual.png", "/api/image/command.png", "/api/image/psf.png"] if n % 3 == 0 else [])
        n += 1
        for p in paths:
            try:
                urllib.request.urlopen(base + p, timeout=2).read()
            except OSError:
                pass  # not up yet, or no image yet


def window(watch: Watch, seconds: float) -> dict:
    start = (watch.latest("plant"), watch.latest("actor"))
    time.sleep(seconds)
    end = (watch.latest("plant"), watch.latest("actor"))
    frames = end[0].counters["frames"] - start[0].counters["frames"]
    dropped = end[0].counters.get("dropped_frames", 0) - start[0].counters.get("dropped_frames", 0)
    return {"frames": frames, "dropped": dropped,
            "actor_latency_us_p50": end[1].counters.get("latency_us_p50"),
            "actor_latency_us_p99": end[1].counters.get("latency_us_p99"),
            "actor_late_frames": end[1].counters.get("late_frames", 0) - start[1].counters.get("late_frames", 0)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="tiny")
    p.add_argument("--hz", type=float, default=500.0, help="loop rate [Hz] (default 500)")
    p.add_argument("--controller", default="integrator", help="the actor's --controller (default integrator)")
    p.add_argument("--seconds", type=float, default=12.0, help="each window [s] (default 12: > 5000 frames at 500 Hz)")
    p.add_argument("--trials", type=int, default=4, help="[without, with] pairs (default 4)")
    p.add_argument("--settle-s", type=float, default=3.0, help="the console runs this long before its window opens [s]")
    p.add_argument("--out", type=Path, default=Path("runs") / f"console-latency-{time.strftime('%Y%m%d-%H%M%S')}")
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    p.add_argument("--console-args", default="", help="extra arguments for po4ao console, e.g. '--state-period-s 5'")
    args = p.parse_args()
    python = Path(sys.executable)
    sets = [f"loop.loop_hz={args.hz}", "plant.mode=realtime"]
    config.load(args.scenario, sets)  # a bad --set fails here
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.toml"
    cfg_path.write_text(config_toml(python, args.scenario, sets))
    cpus = sorted(os.sched_getaffinity(0))
    actor_cpu, plant_cpu = cpus[0], cpus[min(1, len(cpus) - 1)]
    rt = 20 if fifo_permitted() else None
    loop, ep = new_loop_name("console"), plant_endpoint()
    result = {"date": str(datetime.date.today()), "machine": cpu_name(), "cpu": cpu_record(), "python": platform.python_version(),
              "scenario": args.scenario, "hz": args.hz, "controller": args.controller, "window_s": args.seconds,
              "plant_fifo": bool(rt), "console_args": args.console_args, "command": " ".join(sys.argv), "trials": []}
    print(f"{result['date']}, {result['machine']}, Python {result['python']}, {args.scenario} at {args.hz:.0f} Hz, "
          f"{args.controller}, {args.trials} x [without, with] windows of {args.seconds:.0f} s\n")
    print("| trial | console | frames | dropped | actor obs->cmd p50 / p99 [us] | late frames |")
    print("|---|---|---|---|---|---|", flush=True)
    with Children() as children, Watch(loop, [ep]) as watch:
        children.start("plant", argv_for(python, "plant", cfg_path, loop, ep, [], PlantOptions(
            progress=False, summary_json=out / "plant.json", rt_priority=rt)), out / "plant.log", cpu=plant_cpu)
        children.start("actor", argv_for(python, "actor", cfg_path, loop, None, [ep], ActorOptions(
            controller=args.controller, cpu=actor_cpu, summary_json=out / "actor.json")), out / "actor.log")
        watch.wait_alive(("plant", "actor"), children, threading.Event(), 180)
        wait_for(lambda: watch.counter("actor", "frames") > 5 * args.hz, 120, children, "the actor in the loop")
        for trial in range(args.trials):
            for with_console in ((False, True) if trial % 2 == 0 else (True, False)):  # ABBA: no drift favours one side
                stop, poller, console = threading.Event(), None, None
                if with_console:
                    port = free_port()
                    console = children.start("console", [str(python.parent / "po4ao"), "console", "--loop", loop,
                                                         "--connect", ep, "--port", str(port), *args.console_args.split()],
                                             out / f"console-{trial}.log")
                    poller = threading.Thread(target=page, args=(port, stop), daemon=True)
                    poller.start()
                time.sleep(args.settle_s)  # both sides: the console starting, or the one just stopped gone
                children.check("while the console starts")
                row = {"trial": trial, "console": with_console, **window(watch, args.seconds)}
                if console is not None:
                    stop.set()
                    poller.join(timeout=5)
                    row["console_exit"] = children.stop(console)
                children.check("during the trials")
                result["trials"].append(row)
                print(f"| {trial} | {'with' if with_console else 'without'} | {row['frames']} | {row['dropped']} "
                      f"| {row['actor_latency_us_p50']:.0f} / {row['actor_latency_us_p99']:.0f} | {row['actor_late_frames']} |",
                      flush=True)
        result["exits"] = children.stop_all(timeout=60)
    summary = {}
    for key in ("actor_latency_us_p50", "actor_latency_us_p99", "dropped"):
        without = [r[key] for r in result["trials"] if not r["console"]]
        with_ = [r[key] for r in result["trials"] if r["console"]]
        diffs = [w - o for o, w in zip(without, with_)]  # paired: trial by trial
        summary[key] = {"without_mean": statistics.fmean(without), "with_mean": statistics.fmean(with_),
                        "diff_mean": statistics.fmean(diffs),
                        "diff_sd": statistics.stdev(diffs) if len(diffs) > 1 else 0.0,
                        "without_sd": statistics.stdev(without) if len(without) > 1 else 0.0}
    result["summary"] = summary
    print()
    for key, s in summary.items():
        print(f"{key}: without {s['without_mean']:.1f} (sd {s['without_sd']:.1f}), with {s['with_mean']:.1f}; "
              f"paired difference {s['diff_mean']:+.1f} (sd {s['diff_sd']:.1f})")
    for path in (out / "console_latency.json", args.json):
        if path is not None:
            path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
