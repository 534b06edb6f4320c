"""PO4AO's learning against the share of dropped commands: the learning test's experiment
(tests/integration/learning.py) at several drop shares.

    .venv/bin/python benchmarks/drop_learning.py [--drops 0 0.05 0.2] [--out DIR]

For each share, one fresh set of processes (plant, actor, learner) on `tiny` with strong wind and a
tip/tilt vibration, 60 000 lockstep frames, the plant discarding that share of the actor's commands
in bursts of 1-3 frames; then (once) the plant's internal integrator on the same seed and frames, no
drops, a scan of gains. Prints a markdown table for docs/benchmarks.md: drop share, injected drops,
PO4AO's residual variance over the last 5000 frames, the best integrator's, their ratio, and the
training windows the learner rejected against those the plant's telemetry says it should have.
Writes drop_learning.json into the output folder.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

from machine import cpu_name

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "integration"))

from learning import FRAMES, expected_windows, integrator_scan, run_po4ao  # noqa: E402

from po4ao.common import config  # noqa: E402
from po4ao.compose.children import Child, console_script  # noqa: E402
from po4ao.compose.launch import new_loop_name, plant_endpoint  # noqa: E402


def one_share(share: float, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    started: list[Child] = []

    def start(name: str, argv: list[str]) -> Child:
        child = Child(name, [console_script(argv[0]), *argv[1:]], out / f"{name}.log")
        started.append(child)
        return child

    t0 = time.monotonic()
    try:
        run = run_po4ao(start, new_loop_name("drops"), plant_endpoint(), out, share)
    finally:
        for c in reversed(started):
            c.stop(timeout=30)
    window = config.load("tiny").po4ao.history + 2
    expected = expected_windows(run["command_source"], run["learner"]["episodes"], window)
    lr = run["learner"]
    return {"drop_share": share, "injected_drops": run["plant"]["injected_drops"], "frames": FRAMES,
            "po4ao_nm2": run["po4ao"], "policy_version": run["actor"].get("policy_version"),
            "guard_events": run["actor"].get("guard_events"), "windows_valid": lr["windows_valid"],
            "windows_rejected": lr["windows_rejected"],
            "windows_rejected_expected": sum(e["held"] + e["safe"] + e["missing"] + e["other"] for e in expected),
            "wall_s": time.monotonic() - t0}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drops", type=float, nargs="+", default=[0.0, 0.05, 0.2], help="drop shares [-]")
    p.add_argument("--out", type=Path, default=Path("runs") / f"drop-learning-{time.strftime('%Y%m%d-%H%M%S')}")
    args = p.parse_args()
    out = args.out.resolve()
    result = {"date": str(datetime.date.today()), "machine": cpu_name(), "cores": len(os.sched_getaffinity(0)),
              "python": platform.python_version(), "command": " ".join(sys.argv), "rows": []}
    rows = [one_share(s, out / f"drop-{s:g}") for s in args.drops]
    scan = integrator_scan(result["cores"])  # after the services: not competing with the learner
    gain = min(scan, key=scan.get)
    result.update(rows=rows, scan_nm2={str(g): v for g, v in scan.items()}, best_gain=gain)
    out.mkdir(parents=True, exist_ok=True)
    (out / "drop_learning.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"{result['date']}, {result['machine']} ({result['cores']} cores), Python {result['python']}; "
          f"best integrator gain {gain} of {sorted(scan)}\n")
    print("| drop share | injected drops | PO4AO variance [nm^2] | best integrator [nm^2] | ratio | policy version "
          "| windows rejected / expected | windows valid |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {100 * r['drop_share']:g} % | {r['injected_drops']} / {r['frames']} | {r['po4ao_nm2']:.0f} "
              f"| {scan[gain]:.0f} | {r['po4ao_nm2'] / scan[gain]:.3f} | {r['policy_version']} "
              f"| {r['windows_rejected']} / {r['windows_rejected_expected']} | {r['windows_valid']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
