"""The actor's obs -> cmd latency with rerun on and off, interleaved, in one run.

    .venv/bin/python benchmarks/rerun_overhead.py [--scenario nominal] [--episodes 20] [--repeats 3]

Each trial is a real `po4ao run --skip-po4ao` (plant + actor processes over Zenoh on loopback, the
actor pinned and on SCHED_FIFO where permitted, the integrator in the loop, lockstep) with
`--rerun off` or `--rerun save` (every service logging into a recording: the plant's columns and
images, the actor's per-frame buffer sent from its rerun thread between episodes). The trials
alternate off/on so that drifts of a shared machine fall on both. The figure is the actor's own
latency from its summary (obs received -> cmd published, over every frame). Prints a markdown table
and, per pair, the on/off ratio of p50 and p99; the spread of the off trials is the noise.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from machine import cpu_name


def trial(scenario: str, episodes: int, rerun: str, out: Path) -> dict:
    argv = [str(Path(sys.executable).with_name("po4ao")), "run", "--scenario", scenario, "--skip-po4ao",
            "--set", "po4ao.warmup_episodes=1", "--train-episodes", "0", "--eval-episodes", str(episodes - 1),
            "--no-progress", "--out", str(out), "--rerun", *rerun.split()]
    subprocess.run(argv, check=True, capture_output=True, text=True)
    return json.loads((out / "services" / "actor-integrator.json").read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--episodes", type=int, default=20, help="episodes (1000 frames on PAPYRUS) per trial")
    p.add_argument("--repeats", type=int, default=3, help="off/on pairs")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for mode in ("off", "save"):
                out = Path(tmp) / f"{mode}-{r}"
                rerun = "off" if mode == "off" else f"save {out / 'recording.rrd'}"
                s = trial(args.scenario, args.episodes, rerun, out)
                rows.append((r, mode, s["frames"], s["latency_us_p50"], s["latency_us_p99"], s["latency_us_max"]))
                print(f"pair {r} rerun {mode:4s}: {s['frames']} frames, p50 {s['latency_us_p50']:.0f} us, "
                      f"p99 {s['latency_us_p99']:.0f} us, max {s['latency_us_max']:.0f} us", file=sys.stderr)
    print(f"{datetime.date.today()}, {cpu_name()}, Python {platform.python_version()}, scenario {args.scenario}, "
          f"{args.episodes} episodes a trial\n")
    print("| pair | rerun | frames | p50 [us] | p99 [us] | max [us] |")
    print("|---|---|---|---|---|---|")
    for r, mode, n, p50, p99, mx in rows:
        print(f"| {r} | {mode} | {n} | {p50:.0f} | {p99:.0f} | {mx:.0f} |")
    print()
    for r in range(args.repeats):
        off = next(x for x in rows if x[0] == r and x[1] == "off")
        on = next(x for x in rows if x[0] == r and x[1] == "save")
        print(f"pair {r}: on/off p50 {on[3] / off[3]:.3f}, p99 {on[4] / off[4]:.3f}")
    offs = [x[4] for x in rows if x[1] == "off"]
    print(f"\nnoise: p99 of the off trials spans {min(offs):.0f}-{max(offs):.0f} us "
          f"({max(offs) / min(offs):.3f} max/min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
