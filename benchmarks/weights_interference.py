"""How much a policy builder beside the frame loop, on the actor's one core, delays the frames.

    .venv/bin/python benchmarks/weights_interference.py [--seconds 6] [--rounds 2] [--configs 16x32 64x64]
        [--cpu 1] [--hz 500] [--json PATH]

The actor's situation without the bus: one process pinned to `--cpu`, its frame thread at SCHED_FIFO
10 waking every period (sleep until 300 us before the frame is due, then poll, as `--spin-wait`
does), answering with the compiled policy (`PO4AOController.step`, `push_action`, `prepare_next`),
and a builder thread that, every 0.2 s, decodes a PolicyWeights message of that size and builds it
(`PO4AOController.prepare`, what `PolicyClient` does per version). Variants, each in its own
process, run alternately for `--rounds` rounds:

- `no builder` (switch 100 us): the frame thread alone;
- `builder at FIFO, switch 5 ms`: the builder inherits the loop's priority and Python's default GIL
  switch interval (the actor before its background threads lowered themselves);
- `builder below, switch 100 us`: the builder moves itself to normal scheduling
  (`po4ao.common.service.affinity.background_thread`) and the actor's GIL_SWITCH_S (the actor now);
- `builder below, switch 5 ms`: lowered, default switch interval (the preempted builder holds the
  GIL: the loop waits up to 5 ms for it).

Reported per variant: frames missed (a whole period passed before the answer), answers later than
1.5 ms after the frame was due, and done-after-due p50 / p99 / max [us]. Needs SCHED_FIFO (exits 2
where it is not permitted). Prints a markdown table; `--json` writes the records.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

VARIANTS = {
    "no builder": ("none", 100e-6),
    "builder at FIFO, switch 5 ms": ("fifo", 5e-3),
    "builder below, switch 100 us": ("below", 100e-6),
    "builder below, switch 5 ms": ("below", 5e-3),
}
LATE_US = 1500.0
"""An answer this long after its frame was due counts as late [us]."""
SPIN_LEAD_NS = 300_000
BUILD_EVERY_S = 0.2


def child(args) -> dict:
    """One variant, in this process: returns its record."""
    sys.path.insert(0, str(Path(__file__).parent))
    import numpy as np
    import torch
    from machine import dm_size

    torch.set_num_threads(1)
    os.sched_setaffinity(0, {args.cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    builder_mode, switch = VARIANTS[args.variant]
    sys.setswitchinterval(switch)
    from po4ao.actor.controllers import PO4AOController
    from po4ao.actor.inference import choose
    from po4ao.common.control.networks import Policy, make_arch, modal_projection, policy_tensors
    from po4ao.common.geometry import DMGeometry
    from po4ao.common.service.affinity import background_thread
    from po4ao.common.transport.messages import PolicyWeights, decode, encode

    history, filters = (int(x) for x in args.config.split("x"))
    n_valid, n_c = dm_size(17)
    mask = DMGeometry(17, n_valid).mask
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.standard_normal((n_valid, n_c)))[0].astype(np.float32)
    arch = make_arch(mask, history, filters, 0.1)
    tensors = policy_tensors(Policy(arch, modal_projection(basis, n_c)).eval())
    payload = encode(PolicyWeights(loop="bench", policy_version=2, trained_on_episode=1, arch=arch,
                                   tensors={k: np.asarray(v) for k, v in tensors.items()}))
    path = choose("auto", "auto")
    ctl, spare = PO4AOController(arch, path=path), PO4AOController(arch, path=path)
    ctl.load(arch, tensors, 1)
    stop, builds = threading.Event(), [0]

    def build() -> None:
        if builder_mode == "below":
            background_thread()
        while not stop.wait(BUILD_EVERY_S):
            w = decode(payload, PolicyWeights, loop="bench")
            spare.prepare(w.arch, w.tensors)
            builds[0] += 1

    if builder_mode != "none":
        threading.Thread(target=build, daemon=True).start()
    period = int(1e9 / args.hz)
    o = (rng.standard_normal(n_valid) * 0.01).astype(np.float32)
    late, missed = [], 0
    due = time.perf_counter_ns() + period
    end = due + int(args.seconds * 1e9)
    while due < end:
        if (gap := (due - SPIN_LEAD_NS - time.perf_counter_ns()) / 1e9) > 0:
            time.sleep(gap)
        while time.perf_counter_ns() < due:
            pass
        ctl.step(o)
        ctl.push_action(o)
        ctl.prepare_next()
        now = time.perf_counter_ns()
        late.append((now - due) / 1e3)
        due += period
        while due <= now:  # a whole period passed: that frame was never answered in time
            missed += 1
            due += period
    stop.set()
    us = np.asarray(late)
    return {"variant": args.variant, "config": args.config, "builds": builds[0], "frames": len(late) + missed,
            "missed": missed, "late": int((us > LATE_US).sum()), "inference": path.describe() if hasattr(path, "describe") else str(path),
            "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--seconds", type=float, default=6.0, help="per variant and round [s]")
    p.add_argument("--rounds", type=int, default=2, help="alternations of all variants")
    p.add_argument("--configs", nargs="+", default=["16x32", "64x64"], help="policy sizes, history x filters")
    p.add_argument("--cpu", type=int, default=1, help="the actor's core")
    p.add_argument("--hz", type=float, default=500.0, help="frame rate [Hz]")
    p.add_argument("--json", type=Path, default=None, help="also write the records here")
    p.add_argument("--variant", choices=list(VARIANTS), help=argparse.SUPPRESS)
    p.add_argument("--config", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.variant:
        print(json.dumps(child(args)))
        return 0
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        print(f"weights_interference: needs SCHED_FIFO ({exc})", file=sys.stderr)
        return 2
    sys.path.insert(0, str(Path(__file__).parent))
    from machine import cpu_name, cpu_record

    totals: dict[tuple[str, str], dict] = {}
    for config in args.configs:
        for _ in range(args.rounds):
            for variant in VARIANTS:
                out = subprocess.run([sys.executable, __file__, "--variant", variant, "--config", config,
                                      "--seconds", str(args.seconds), "--cpu", str(args.cpu), "--hz", str(args.hz)],
                                     capture_output=True, text=True, check=True)
                rec = json.loads(out.stdout.strip().splitlines()[-1])
                t = totals.setdefault((config, variant), {"config": config, "variant": variant, "rounds": []})
                t["rounds"].append(rec)
    print(f"{datetime.date.today()}, {cpu_name()}, Python {platform.python_version()}, {args.hz:.0f} Hz, "
          f"{args.seconds:.0f} s x {args.rounds} rounds per variant, core {args.cpu}\n")
    print("| policy | variant | versions built | frames missed | answers > 1.5 ms | done after due p50 / p99 / max [us] |")
    print("|---|---|---|---|---|---|")
    for t in totals.values():
        r = t["rounds"]
        frames = sum(x["frames"] for x in r)
        print(f"| {t['config']} | {t['variant']} | {sum(x['builds'] for x in r)} | {sum(x['missed'] for x in r)} / {frames} "
              f"| {sum(x['late'] for x in r)} | {max(x['p50_us'] for x in r):.0f} / {max(x['p99_us'] for x in r):.0f} / "
              f"{max(x['max_us'] for x in r):.0f} |")
    if args.json:
        args.json.write_text(json.dumps({"date": str(datetime.date.today()), "machine": cpu_name(), "cpu": cpu_record(),
                                         "hz": args.hz, "records": list(totals.values())}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
