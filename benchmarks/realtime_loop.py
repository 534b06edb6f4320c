"""The realtime loop at 1 kHz with the learner training beside it.

    .venv/bin/python benchmarks/realtime_loop.py [--hz 1000] [--seconds 60] [--configs 16x32 64x64] [--out DIR]
        [--before-python OTHER_CHECKOUT/.venv/bin/python] [--json PATH] [--spin-wait on off]

`--before-python` runs each size a second time with that interpreter's venv (the other checkout's
services), right after this checkout's (`--python`), so that before/after share the host and the hour.

For each policy size (history x filters), one fresh set of processes on the `--scenario` (PAPYRUS's
17x17 DM by default) with `loop.loop_hz = --hz` and the plant in realtime mode (it ticks on the
wall clock; a command that misses its tick is a dropped frame, the last one held):
- po4ao-actor alone on the first core, SCHED_FIFO (its own placement, `--cpu`);
- po4ao-plant on the second core with `--rt-priority 20` (SCHED_FIFO 20 for its loop, 21 for its
  Zenoh threads; it stands for the WFS camera and the DM, which are hardware on a telescope: its
  ticks must keep time whatever else runs there);
- po4ao-learner on the second core too at normal priority (a third core when there is one),
  training throughout on the episodes the actor streams, publishing a version per cycle.
Warm-up is shortened (`--warmup-episodes`, `--pretrain-cycles`) so that the policy reaches the loop
sooner, and the divergence guard is off by default (`--guard-factor`) so that the policy answers
every frame of the window: neither changes what the policy costs per frame, which is what is timed. The measurement window opens
`--lead-s` after the actor first reports the policy in the loop and lasts `--seconds`; then SIGTERM
stops everything. Reported, per size:
- dropped frames in the window (plant counters at its start and end, read from the same Status);
- end-to-end latency, obs published -> command taken by the plant, p50 / p99 / max over the plant's
  newest 65 536 frames (its latency ring, inside the window plus the lead);
- the actor's own per-frame compute (`step_us`) and obs-received -> cmd-published latency
  (`latency_us`) over its newest 5000 frames (its status at the window's end), and guard events in the window (a guarded episode runs the
  integrator, so the policy did not answer those frames);
- learner cycles and policy versions published during the run.
Prints a markdown table for docs/benchmarks.md and writes realtime.json into the output folder
(and to `--json PATH`): one row per size and code.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

from machine import cpu_name, cpu_record
from services import argv_for, config_toml, fifo_permitted, wait_for

from po4ao.actor.options import ActorOptions
from po4ao.common import config
from po4ao.compose.children import Children
from po4ao.compose.launch import Watch, new_loop_name, plant_endpoint
from po4ao.learner.options import LearnerOptions
from po4ao.plant.options import PlantOptions


def one_size(args, history: int, filters: int, out: Path, python: Path, spin_wait: str | None = None) -> dict:
    sets = [f"loop.loop_hz={args.hz}", "plant.mode=realtime", f"po4ao.history={history}", f"po4ao.filters={filters}",
            f"po4ao.warmup_episodes={args.warmup_episodes}", f"po4ao.pretrain_cycles={args.pretrain_cycles}",
            f"po4ao.guard_factor={args.guard_factor}"]
    config.load(args.scenario, sets)  # a bad --set fails here, before any process starts
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.toml"
    cfg_path.write_text(config_toml(python, args.scenario, sets))  # by the checkout that runs it: its own schema
    cpus = sorted(os.sched_getaffinity(0))
    actor_cpu, plant_cpu = cpus[0], cpus[min(1, len(cpus) - 1)]
    learner_cpu = cpus[2] if len(cpus) >= 3 else plant_cpu
    rt = 20 if fifo_permitted() else None
    loop, ep = new_loop_name("rt"), plant_endpoint()
    with Children() as children, Watch(loop, [ep]) as watch:
        children.start("plant", argv_for(python, "plant", cfg_path, loop, ep, [], PlantOptions(
            progress=False, summary_json=out / "plant.json", rt_priority=rt)), out / "plant.log", cpu=plant_cpu)
        children.start("learner", argv_for(python, "learner", cfg_path, loop, None, [ep], LearnerOptions(
            device="cpu", cpu=learner_cpu, summary_json=out / "learner.json")), out / "learner.log")
        children.start("actor", argv_for(python, "actor", cfg_path, loop, None, [ep], ActorOptions(
            cpu=actor_cpu, wait_learner=120, summary_json=out / "actor.json",
            **({"spin_wait": spin_wait} if spin_wait else {}))), out / "actor.log")
        watch.wait_alive(("plant", "actor", "learner"), children, threading.Event(), 180)

        def policy_in_loop() -> bool:
            st = watch.latest("actor")
            return st is not None and "po4ao in the loop" in st.message and st.counters.get("policy_version", 0) >= 1

        t_start = time.monotonic()
        wait_for(policy_in_loop, args.max_settle_s, children, f"{history}x{filters}: the first policy in the loop")
        settle_s = time.monotonic() - t_start
        print(f"{history}x{filters}: policy in the loop after {settle_s:.0f} s; window opens in {args.lead_s:.0f} s",
              file=sys.stderr, flush=True)
        time.sleep(args.lead_s)
        start = (watch.latest("plant"), watch.latest("actor"))
        time.sleep(args.seconds)
        end = (watch.latest("plant"), watch.latest("actor"))
        exits = children.stop_all(timeout=60)
    plant, actor, learner = (json.loads((out / f"{s}.json").read_text()) for s in ("plant", "actor", "learner"))
    frames = end[0].counters["frames"] - start[0].counters["frames"]
    dropped = end[0].counters["dropped_frames"] - start[0].counters["dropped_frames"]
    return {
        "history": history, "filters": filters, "hz": args.hz, "window_s": args.seconds, "settle_s": settle_s,
        "cpus": {"actor": actor_cpu, "plant": plant_cpu, "learner": learner_cpu}, "plant_fifo": bool(rt),
        "actor_fifo": actor.get("realtime_priority"), "exits": exits,
        "window_frames": frames, "window_dropped": dropped, "dropped_pct": 100.0 * dropped / frames if frames else float("nan"),
        "window_guard_events": end[1].counters.get("guard_events", 0) - start[1].counters.get("guard_events", 0),
        "window_safe_mode_frames": end[0].counters["safe_mode_frames"] - start[0].counters["safe_mode_frames"],
        "e2e_latency_us": {q: plant.get(f"latency_us_{q}") for q in ("p50", "p99", "max")},
        # the actor's own figures over its newest 5000 frames (its status at the window's end: the policy's)
        "actor_step_us": {q: end[1].counters.get(f"step_us_{q}") for q in ("p50", "p99", "max")},
        "actor_latency_us": {q: end[1].counters.get(f"latency_us_{q}") for q in ("p50", "p99", "max")},
        "actor_late_frames": actor.get("late_frames"), "actor_skipped_obs": actor.get("skipped_obs"),
        "learner_cycles": learner.get("cycles"), "policy_versions": learner.get("versions_published"),
        "learner_cycle_s_mean": learner.get("cycle_s_mean"),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hz", type=float, default=1000.0, help="loop rate [Hz] (default 1000)")
    p.add_argument("--seconds", type=float, default=60.0, help="measurement window [s] (default 60)")
    p.add_argument("--configs", nargs="+", default=["16x32", "64x64"], help="policy sizes, history x filters")
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--warmup-episodes", type=int, default=3)
    p.add_argument("--pretrain-cycles", type=int, default=0)
    p.add_argument("--guard-factor", type=float, default=1e30,
                   help="po4ao.guard_factor (default 1e30: off). A learner starved beside the simulated plant makes poor "
                        "first policies; the guard would hand their frames to the integrator, and its timing would be measured")
    p.add_argument("--lead-s", type=float, default=6.0, help="wait after the policy enters the loop before the window [s]")
    p.add_argument("--max-settle-s", type=float, default=1200.0, help="give up when no policy reaches the loop by then [s]")
    p.add_argument("--out", type=Path, default=Path("runs") / f"realtime-{time.strftime('%Y%m%d-%H%M%S')}")
    p.add_argument("--python", type=Path, default=Path(sys.executable), help="interpreter of the 'after' checkout's venv")
    p.add_argument("--before-python", type=Path, default=None,
                   help="interpreter of the 'before' checkout's venv: each size runs with it too (default: after only)")
    p.add_argument("--json", type=Path, default=None, help="also write the result (realtime.json) here")
    p.add_argument("--spin-wait", nargs="+", default=None, choices=["auto", "on", "off"],
                   help="the after-code actor's --spin-wait; several: one row each, alternated (default: its own default)")
    args = p.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    afters = [(f"after (spin {w})", args.python, w) for w in args.spin_wait] if args.spin_wait else [("after", args.python, None)]
    pythons = afters + ([("before", args.before_python, None)] if args.before_python else [])
    result = {"date": str(datetime.date.today()), "machine": cpu_name(), "cpu": cpu_record(), "python": platform.python_version(),
              "scenario": args.scenario, "command": " ".join(sys.argv), "rows": []}
    print(f"{result['date']}, {result['machine']}, Python {result['python']}, scenario {args.scenario}, "
          f"{args.hz:.0f} Hz, {args.seconds:.0f} s window\n")
    print("| code | history | filters | dropped in window | safe-mode frames | end-to-end p50 / p99 / max [us] "
          "| actor step p50 / p99 / max [us] | actor obs->cmd p50 / p99 [us] | guard events | learner cycles (mean s) |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for c, (label, python, spin) in ((c, lp) for c in args.configs for lp in pythons):  # each row as soon as it is measured
        k, f = (int(x) for x in c.lower().split("x"))
        r = {"code": label, "python_bin": str(python), "spin_wait": spin,
             **one_size(args, k, f, out / f"{c}-{label.replace(' (', '-').replace(' ', '-').rstrip(')')}", python, spin)}
        result["rows"].append(r)
        for path in (out / "realtime.json", args.json):
            if path is not None:
                path.write_text(json.dumps(result, indent=2) + "\n")
        e, s, a = r["e2e_latency_us"], r["actor_step_us"], r["actor_latency_us"]
        print(f"| {label} | {r['history']} | {r['filters']} | {r['window_dropped']} / {r['window_frames']} ({r['dropped_pct']:.3f} %) "
              f"| {r['window_safe_mode_frames']} "
              f"| {e['p50']:.0f} / {e['p99']:.0f} / {e['max']:.0f} | {s['p50']:.0f} / {s['p99']:.0f} / {s['max']:.0f} "
              f"| {a['p50']:.0f} / {a['p99']:.0f} | {r['window_guard_events']} | {r['learner_cycles']} ({r['learner_cycle_s_mean'] or 0:.1f}) |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
