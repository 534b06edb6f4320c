"""Frames per second of the unpaced lockstep loop (what every `po4ao run` waits on), before/after.

    .venv/bin/python benchmarks/lockstep_fps.py [--controllers integrator po4ao] [--trials 2] [--seconds 10]
        [--before-python OTHER_CHECKOUT/.venv/bin/python] [--json PATH]

Each trial is one fresh set of processes on loopback, placed as `po4ao run` places them
(`po4ao.compose.launch.core_plan`: on 2 cores the actor and the plant share the first, the learner
has the second): po4ao-plant (lockstep, `plant.paced=false`) and po4ao-actor, plus po4ao-learner for
`po4ao` (short warm-up, no pre-training, guard off: the policy answers every frame of the window).
The window opens `--lead-s` after the first frame (integrator) or after the policy first reaches
the loop (po4ao) and lasts `--seconds`; frames/s = plant frames over the window, from the plant's
Status (its frame counter and its own send time).

Trials alternate between the interpreters given (`--python`, this checkout's by default, and
`--before-python`, whose venv runs the other checkout's services), so both see the same machine.
Per frame, from the services' own counters (1/frames/s = the three parts):
- plant: the frame period minus its obs published -> cmd taken (simulating, Obs encode + publish, Cmd decode);
  with the plant's lockstep prefetch (its default) the next frame is simulated inside obs -> cmd, so
  this part is then what the simulation adds beyond the actor's answer, not the simulation's time;
- hops: obs published -> cmd taken minus the actor's obs received -> cmd published (two loopback hops);
- actor: obs received -> cmd published (decode, `runner.step`, encode + publish), of which `step`.
Prints a markdown table; `--json PATH` writes the records (one per trial).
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
from pathlib import Path

from machine import cpu_name
from services import argv_for, wait_for

from po4ao.actor.options import ActorOptions
from po4ao.common import config
from po4ao.compose.children import Children
from po4ao.compose.launch import Watch, core_plan, new_loop_name, plant_endpoint
from po4ao.learner.options import LearnerOptions
from po4ao.plant.options import PlantOptions


def fresh_status(watch: Watch, service: str, after_ns: int, timeout_s: float = 10.0):
    """The first Status of `service` sent after `after_ns` [wall ns] (status comes ~1 Hz)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = watch.latest(service)
        if st is not None and st.t_ns > after_ns:
            return st
        time.sleep(0.02)
    raise TimeoutError(f"no fresh status from the {service}")


def trial(args, label: str, python: Path, controller: str, out: Path) -> dict:
    sets = ["plant.paced=false", "plant.mode=lockstep"]
    if controller == "po4ao":
        sets += [f"po4ao.warmup_episodes={args.warmup_episodes}", "po4ao.pretrain_cycles=0", "po4ao.guard_factor=1e30"]
    cfg = config.load(args.scenario, sets)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.toml"
    cfg_path.write_text(config.to_toml(cfg))
    cores = dict(core_plan())
    if args.plant_core == "own" and controller != "po4ao" and cores["learner"] not in (None, cores["plant"]):
        cores["plant"] = cores["learner"]  # no learner: its core is free, so the plant simulates beside the actor
    loop, ep = new_loop_name("fps"), plant_endpoint()
    services = ("plant", "actor", "learner") if controller == "po4ao" else ("plant", "actor")
    with Children() as children, Watch(loop, [ep]) as watch:
        children.start("plant", argv_for(python, "plant", cfg_path, loop, ep, [], PlantOptions(
            progress=False, summary_json=out / "plant.json")), out / "plant.log", cpu=cores["plant"])
        if controller == "po4ao":
            children.start("learner", argv_for(python, "learner", cfg_path, loop, None, [ep], LearnerOptions(
                device="cpu", cpu=cores["learner"], summary_json=out / "learner.json")), out / "learner.log")
        children.start("actor", argv_for(python, "actor", cfg_path, loop, None, [ep], ActorOptions(
            controller=controller, cpu=cores["actor"], realtime=cores["actor_realtime"],
            wait_learner=120 if controller == "po4ao" else 0, summary_json=out / "actor.json")), out / "actor.log")
        watch.wait_alive(services, children, threading.Event(), 180)

        def ready() -> bool:
            st = watch.latest("actor")
            if st is None or st.counters.get("frames", 0) < args.lead_frames:
                return False  # past the first frames (compiled kernels, caches)
            return controller != "po4ao" or ("po4ao in the loop" in st.message and st.counters.get("policy_version", 0) >= 1)

        wait_for(ready, args.max_settle_s, children, f"{label} {controller}: the loop running")
        time.sleep(args.lead_s)
        p0 = fresh_status(watch, "plant", time.time_ns())
        time.sleep(args.seconds)
        p1 = fresh_status(watch, "plant", time.time_ns())
        a1 = fresh_status(watch, "actor", time.time_ns())
        children.stop_all(timeout=60)
    frames = p1.counters["frames"] - p0.counters["frames"]
    fps = frames / ((p1.t_ns - p0.t_ns) / 1e9)
    period_us = 1e6 / fps if fps else float("nan")
    e2e = p1.counters.get("latency_us_p50", float("nan"))
    actor = a1.counters.get("latency_us_p50", float("nan"))
    return {
        "label": label, "python": str(python), "controller": controller, "window_s": (p1.t_ns - p0.t_ns) / 1e9,
        "window_frames": frames, "fps": fps, "period_us": period_us,
        "safe_mode_frames": p1.counters["safe_mode_frames"] - p0.counters["safe_mode_frames"],
        "policy_phase": bool(a1.counters.get("policy_phase", 0)),
        "cores": cores,
        # the frame's parts (p50s, so only roughly adding up to the mean period)
        "plant_us": period_us - e2e, "hops_us": e2e - actor, "actor_us": actor,
        "actor_step_us": a1.counters.get("step_us_p50", float("nan")), "e2e_us_p50": e2e,
        "e2e_us_p99": p1.counters.get("latency_us_p99", float("nan")),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", nargs="+", default=["integrator", "po4ao"], choices=["integrator", "po4ao"])
    p.add_argument("--trials", type=int, default=2, help="trials per interpreter and controller (alternated)")
    p.add_argument("--seconds", type=float, default=10.0, help="measurement window [s]")
    p.add_argument("--lead-s", type=float, default=2.0, help="wait after the loop runs before the window [s]")
    p.add_argument("--lead-frames", type=int, default=300, help="frames the actor answers before the loop counts as running")
    p.add_argument("--plant-core", choices=["plan", "own"], default="plan",
                   help="plan: the cores `po4ao run` gives (core_plan); own: without a learner, the plant on the learner's free core")
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--warmup-episodes", type=int, default=2, help="po4ao: warm-up episodes before the policy")
    p.add_argument("--max-settle-s", type=float, default=600.0, help="give up when the loop is not ready by then [s]")
    p.add_argument("--python", type=Path, default=Path(sys.executable), help="interpreter of the 'after' checkout's venv")
    p.add_argument("--before-python", type=Path, default=None, help="interpreter of the 'before' checkout's venv (none: after only)")
    p.add_argument("--out", type=Path, default=Path("runs") / f"lockstep-fps-{time.strftime('%Y%m%d-%H%M%S')}")
    p.add_argument("--json", type=Path, default=None, help="write the records as JSON here")
    args = p.parse_args()
    pythons = [("after", args.python)] + ([("before", args.before_python)] if args.before_python else [])
    out = args.out.resolve()
    result = {"date": str(datetime.date.today()), "machine": cpu_name(), "cpus": len(os.sched_getaffinity(0)),
              "python": platform.python_version(), "scenario": args.scenario, "command": " ".join(sys.argv), "records": []}
    print(f"{result['date']}, {result['machine']}, {result['cpus']} CPUs, scenario {args.scenario}, unpaced lockstep, "
          f"{args.seconds:.0f} s windows\n", flush=True)
    print("| code | controller | trial | frames/s | plant [us] | hops [us] | actor obs->cmd [us] (step) | e2e p50 / p99 [us] |")
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for controller in args.controllers:
        for i in range(args.trials):
            for label, py in (pythons if i % 2 == 0 else pythons[::-1]):
                r = trial(args, label, py, controller, out / f"{controller}-{label}-{i}")
                r["trial"] = i
                result["records"].append(r)
                print(f"| {label} | {controller} | {i} | {r['fps']:.0f} | {r['plant_us']:.0f} | {r['hops_us']:.0f} "
                      f"| {r['actor_us']:.0f} ({r['actor_step_us']:.0f}) | {r['e2e_us_p50']:.0f} / {r['e2e_us_p99']:.0f} |",
                      flush=True)
                if args.json:
                    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print("\n| code | controller | frames/s (median of trials) |\n|---|---|---|")
    for controller in args.controllers:
        for label, _ in pythons:
            fps = [r["fps"] for r in result["records"] if r["label"] == label and r["controller"] == controller]
            print(f"| {label} | {controller} | {statistics.median(fps):.0f} |")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
