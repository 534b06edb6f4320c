"""Soak: the three services for a long lockstep run at the highest rate, with training.

    .venv/bin/python benchmarks/soak.py [--minutes 30] [--scenario nominal] [--settle-minutes 10] [--out DIR]

Starts po4ao-plant (lockstep, unpaced: as fast as the processes go), po4ao-actor (PO4AO) and
po4ao-learner (training throughout) with the supervisor's own launcher (`po4ao.compose.launch`), and
samples every child's resident memory (VmRSS from /proc) every 10 s. Memory may grow while the
learner's replay fills (up to `po4ao.replay_episodes` policy episodes); the growth is judged from
`--settle-minutes` to the end. At the end SIGTERM stops the services (newest first) and the script
reports, from the services' own summaries and logs:
- resident memory growth per service over the judged span [%] (target < 5 %);
- lost replay chunks: chunks the actor shipped minus chunks the learner received, and the ones the
  learner gave up looking for (target 0); also its sequence gaps (chunks found missing on the way)
  and how many of those it recovered from the actor's resend queryable or got late;
- exceptions: tracebacks or ERROR lines in any log (target none);
- frames, frame rate, policy versions, safe-mode frames.
Prints a markdown block for docs/benchmarks.md and writes soak.json into the output folder.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import re
import sys
import threading
import time
from pathlib import Path

from machine import cpu_name

from po4ao.actor.options import ActorOptions  # noqa: E402
from po4ao.common import config
from po4ao.compose.children import Children
from po4ao.compose.launch import Watch, core_plan, new_loop_name, plant_endpoint, start_services
from po4ao.learner.options import LearnerOptions  # noqa: E402
from po4ao.plant.options import PlantOptions  # noqa: E402


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--settle-minutes", type=float, default=10.0, help="memory growth is judged from here to the end")
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--out", type=Path, default=Path("runs") / f"soak-{time.strftime('%Y%m%d-%H%M%S')}")
    args = p.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    cfg = config.load(args.scenario, ["plant.paced=false"])
    (out / "config.toml").write_text(config.to_toml(cfg))
    loop, ep = new_loop_name("soak"), plant_endpoint()
    samples: list[dict] = []
    t0 = time.monotonic()
    with Children() as children, Watch(loop, [ep]) as watch:
        start_services(children, config_path=out / "config.toml", loop=loop, endpoint=ep, connect=[],
                       logs=out, label="soak", cores=core_plan(),
                       plant=PlantOptions(wait_actor=180, summary_json=out / "plant.json"),
                       actor=ActorOptions(wait_plant=180, wait_learner=180, summary_json=out / "actor.json"),
                       learner=LearnerOptions(device="cpu", wait_plant=180, summary_json=out / "learner.json"))
        watch.wait_alive(("plant", "actor", "learner"), children, threading.Event(), 180)
        t0 = time.monotonic()
        while (elapsed := time.monotonic() - t0) < args.minutes * 60:
            children.check("during the soak")
            samples.append({"t_s": elapsed, **{c.name: rss_kib(c.pid) for c in children.running},
                            "frames": watch.counter("plant", "frames"), "version": watch.counter("actor", "policy_version")})
            print(f"{elapsed / 60:5.1f} min  frames {samples[-1]['frames']:.0f}  policy v{samples[-1]['version']:.0f}  "
                  + "  ".join(f"{c.name} {samples[-1][c.name] / 1024:.0f} MiB" for c in children.running), file=sys.stderr, flush=True)
            time.sleep(10)
        exits = children.stop_all(timeout=60)
    plant, actor, learner = (json.loads((out / f"{s}.json").read_text()) for s in ("plant", "actor", "learner"))
    judged = [s for s in samples if s["t_s"] >= args.settle_minutes * 60] or samples
    growth = {s: 100.0 * (judged[-1][s] - judged[0][s]) / judged[0][s] for s in ("plant", "actor", "learner")}
    errors = {}
    for log in out.glob("*.log"):
        bad = [ln for ln in log.read_text(errors="replace").splitlines() if re.search(r"Traceback| ERROR |Exception", ln)]
        if bad:
            errors[log.name] = bad[:5]
    result = {
        "date": str(datetime.date.today()), "machine": cpu_name(), "python": platform.python_version(),
        "scenario": args.scenario, "minutes": args.minutes, "settle_minutes": args.settle_minutes, "exits": exits,
        "frames": plant["frames"], "frames_per_s": plant["frames"] / (args.minutes * 60),
        "safe_mode_frames": plant["safe_mode_frames"], "policy_versions": learner["versions_published"],
        "rss_growth_pct": growth, "rss_mib_judged_start": {s: judged[0][s] / 1024 for s in growth},
        "rss_mib_end": {s: judged[-1][s] / 1024 for s in growth},
        "replay_chunks_shipped": actor["replay_chunks"], "replay_chunks_received": learner["replay_chunks"],
        "seq_gaps": learner["seq_gaps"], "chunks_recovered": learner["chunks_recovered"],
        "chunks_late": learner["chunks_late"], "chunks_abandoned": learner["chunks_abandoned"],
        "errors": errors, "samples": samples,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    lost = actor["replay_chunks"] - learner["replay_chunks"]
    print(f"{result['date']}, {result['machine']}, Python {result['python']}, scenario {args.scenario}, "
          f"{args.minutes:.0f} min, memory judged from minute {args.settle_minutes:.0f}\n")
    print("| service | RSS at judged start [MiB] | RSS at end [MiB] | growth [%] |")
    print("|---|---|---|---|")
    for s in growth:
        print(f"| {s} | {result['rss_mib_judged_start'][s]:.0f} | {result['rss_mib_end'][s]:.0f} | {growth[s]:+.2f} |")
    print(f"\nframes {plant['frames']} ({result['frames_per_s']:.0f}/s), safe-mode frames {plant['safe_mode_frames']}, "
          f"policy versions {learner['versions_published']}, replay chunks shipped {actor['replay_chunks']} / received "
          f"{learner['replay_chunks']} (lost {lost}), sequence gaps {learner['seq_gaps']} (recovered "
          f"{learner['chunks_recovered']}, late {learner['chunks_late']}, abandoned {learner['chunks_abandoned']}), exits {exits}, "
          f"log errors {sum(len(v) for v in errors.values())}")
    ok = all(g < 5 for g in growth.values()) and lost == 0 and learner["chunks_abandoned"] == 0 and not errors
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
