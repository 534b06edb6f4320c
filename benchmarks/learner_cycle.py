"""One PO4AO training cycle's duration (and the learner's peak memory) for history x filters x
ensemble x precision x DM size, against the episode length (the cycle must keep up with the data:
one cycle per episode or better).

    .venv/bin/python benchmarks/learner_cycle.py [--history 16 64] [--filters 32 64] [--ensemble 1 5]
        [--precision fp32 bf16] [--n-across 17 40 64 128] [--cycles 3] [--cpu 1] [--json out.json]

A `Trainer` (the learner's own) on a circular-pupil DM of `--n-across` cells across (17: PAPYRUS,
241 actuators, 209 controlled modes; other sizes: the cells within (n/2 + 0.1) pitches of the
centre, `common.geometry.DMGeometry`, and ~0.87 n_act modes) with a random orthonormal modal basis,
the default hyperparameters (batch 32, 20 dynamics + 10 policy gradient steps, horizon 4), a
replay of 3 synthetic warm-up episodes of `po4ao.episode_frames` frames. The first cycle (scales,
one pre-training cycle) is not timed; then `--cycles` cycles are, and the table gives their median
and the ratio to the episode length (episode_frames / loop_hz: 2 s at 1000 frames and 500 Hz; the
paper: 0.73 s a cycle on a GPU for a 2 s episode).

Each configuration runs in its own process (so its peak RSS is its own), pinned to `--cpu` (default:
the first `--threads` available cores) with `--threads` torch threads. One that outgrows the
memory (`--max-mem-frac` of what was available at its start) or `--max-seconds` is stopped and
listed as skipped, with why. `--precision bf16` where the CPU lacks native bf16 is emulated (slow).
"""

from __future__ import annotations

import os
import sys

_threads = "1"
if "--threads" in sys.argv:
    _threads = sys.argv[sys.argv.index("--threads") + 1]
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, _threads)

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from machine import cpu_record, dm_size  # noqa: E402 - after the thread settings above (it sets only unset ones)


def cpu_info() -> dict:
    return {**cpu_record(), "vcpus": os.cpu_count()}


def measure(job: dict) -> dict:
    """One configuration, in this process: the record (cycle times [s], peak RSS [MiB], losses)."""
    import numpy as np
    import torch

    from po4ao.common import config
    from po4ao.common.geometry import DMGeometry
    from po4ao.learner.training import Trainer

    n_across, k, f, e = job["n_across"], job["history"], job["filters"], job["ensemble"]
    n_valid, n_controlled = dm_size(n_across)
    rng = np.random.default_rng(0)
    mask = DMGeometry(n_across, n_valid).mask
    q, _ = np.linalg.qr(rng.standard_normal((n_valid, n_controlled + 1)))  # orthonormal modes
    over = [f"po4ao.history={k}", f"po4ao.filters={f}", "po4ao.warmup_episodes=3", "po4ao.pretrain_cycles=1"]
    if e is not None:
        over.append(f"po4ao.ensemble={e}")
    cfg = config.load("nominal", over + list(job.get("set", [])))
    hp = cfg.po4ao
    trainer = Trainer(hp, mask, q.astype(np.float32), n_controlled, cfg.control.leak, device=job["device"], seed=0,
                      precision=job["precision"])
    for _ in range(hp.warmup_episodes):
        obs = (0.01 * rng.standard_normal((hp.episode_frames, n_valid))).astype(np.float32)
        act = (0.004 * rng.standard_normal((hp.episode_frames, n_valid))).astype(np.float32)
        trainer.add_episode(obs, act, warmup=True)
    trainer.train_cycle()  # scales + one pre-training cycle: not timed
    times, d_loss, p_loss = [], [], []
    for _ in range(job["cycles"]):
        t0 = time.perf_counter()
        stats = trainer.train_cycle()
        if job["device"] == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        d_loss.append(stats["dynamics_loss"])
        p_loss.append(stats["policy_loss"])
    episode_s = hp.episode_frames / cfg.loop.loop_hz
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return {"history": k, "filters": f, "ensemble": hp.ensemble, "precision": trainer.precision,
            "precision_why": trainer.precision_why, "device": job["device"], "n_across": n_across, "n_act": n_valid,
            "n_modes": n_controlled, "threads": torch.get_num_threads(), "cycles": len(times),
            "cycle_s_median": float(np.median(times)), "cycle_s_min": min(times), "cycle_s_max": max(times),
            "episode_s": episode_s, "peak_rss_mib": round(peak, 1),
            "dynamics_loss": float(np.mean(d_loss)), "policy_loss": float(np.mean(p_loss)),
            "batch": hp.batch_size, "dynamics_steps": hp.dynamics_steps, "policy_steps": hp.policy_steps,
            "horizon": hp.horizon, "episode_frames": hp.episode_frames, "set": list(job.get("set", []))}


def _rss_mib(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _available_mib() -> float:
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("inf")


def run_one(job: dict, args: argparse.Namespace) -> dict:
    """`measure(job)` in a child process, stopped when it outgrows the memory or the time allowed."""
    limit_mib = args.max_mem_frac * _available_mib()
    cmd = [sys.executable, __file__, "--worker", json.dumps(job), "--threads", str(args.threads)]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    t0, why = time.monotonic(), None
    while child.poll() is None:
        if _rss_mib(child.pid) > limit_mib:
            why = f"needs more than {limit_mib / 1024:.1f} GiB (--max-mem-frac of the memory available)"
        elif time.monotonic() - t0 > args.max_seconds:
            why = f"longer than --max-seconds {args.max_seconds:.0f} s"
        if why:
            child.kill()
            child.wait()
            return {**job, "skipped": why}
        time.sleep(0.2)
    out = child.stdout.read() if child.stdout else ""
    if child.returncode != 0 or not out.strip():
        return {**job, "skipped": f"worker exited {child.returncode}"}
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--history", type=int, nargs="+", default=[16, 64], help="history k values [frames]")
    p.add_argument("--filters", type=int, nargs="+", default=[32, 64], help="filter counts F")
    p.add_argument("--ensemble", type=int, nargs="+", default=None, help="ensemble sizes E (default: the config's)")
    p.add_argument("--precision", nargs="+", default=["fp32", "auto"], choices=("auto", "fp32", "bf16"),
                   help="training precisions (auto: bf16 where native; a repeat of one resolved already is left out)")
    p.add_argument("--n-across", type=int, nargs="+", default=[17], help="DM sizes, cells across (17, 40, 64, 128)")
    p.add_argument("--cycles", type=int, default=3, help="timed cycles per configuration")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--cpu", default=None, help="cores to pin to: 1, 0-3, 0,2,5 (default: the first --threads available; -1: none)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--max-seconds", type=float, default=900.0, help="longest run of one configuration [s]")
    p.add_argument("--max-mem-frac", type=float, default=0.8, help="largest RSS of one configuration, a share of the memory available [-]")
    p.add_argument("--json", type=Path, default=None, help="write the records (and the CPU) as JSON to this file")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="one more config override for every configuration (repeatable), e.g. po4ao.modal_branch=true")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    from po4ao.common.service.affinity import available_cpus, pin_to_cpus
    from po4ao.learner.precision import resolve_precision

    if args.cpu != "-1":
        pin_to_cpus(args.cpu if args.cpu is not None else ",".join(map(str, available_cpus()[: args.threads])))
    if args.worker is not None:
        import torch

        torch.set_num_threads(args.threads)
        print(json.dumps(measure(json.loads(args.worker))), flush=True)
        return

    import numpy as np

    precisions = []
    for choice in args.precision:  # auto resolves to fp32 or bf16: measure each once
        resolved = resolve_precision(choice, args.device)[0]
        if resolved not in precisions:
            precisions.append(resolved)
    info = cpu_info()
    import torch

    gpu = f", {torch.cuda.get_device_name()}" if args.device == "cuda" and torch.cuda.is_available() else ""
    print(f"{datetime.date.today()}, {info['model']} ({info['vcpus']} vCPU; {' '.join(info['flags'])}){gpu}, "
          f"Python {platform.python_version()}, torch {torch.__version__}, {args.device}, {args.threads} torch thread(s) "
          f"on cores {args.cpu or available_cpus()[: args.threads]}; batch 32, 20 dynamics + 10 policy steps, horizon 4 "
          f"(the config's); {args.cycles} timed cycles each")
    print()
    print("| DM | n_act | history k | filters F | ensemble | precision | cycle median [s] | min / max [s] | cycle / episode | peak RSS [MiB] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    records = []
    for n in args.n_across:
        for k in args.history:
            for f in args.filters:
                for e in args.ensemble or [None]:
                    for prec in precisions:
                        job = {"n_across": n, "history": k, "filters": f, "ensemble": e, "precision": prec,
                               "device": args.device, "cycles": args.cycles, "set": args.set}
                        r = run_one(job, args)
                        records.append(r)
                        if "skipped" in r:
                            print(f"| {n}x{n} | {dm_size(n)[0]} | {k} | {f} | {e or 'config'} | {prec} | skipped: {r['skipped']} | | | |",
                                  flush=True)
                            continue
                        med = r["cycle_s_median"]
                        print(f"| {n}x{n} | {r['n_act']} | {k} | {f} | {r['ensemble']} | {r['precision']} | {med:.2f} | "
                              f"{r['cycle_s_min']:.2f} / {r['cycle_s_max']:.2f} | {med / r['episode_s']:.2f} | "
                              f"{r['peak_rss_mib']:.0f} |", flush=True)
    done = [r for r in records if "skipped" not in r]
    sizes = sorted({r["n_act"] for r in done})
    if len(sizes) >= 2:  # cost vs DM size: the exponent of cycle time in n_act, per configuration
        print()
        by: dict = {}
        for r in done:
            by.setdefault((r["history"], r["filters"], r["ensemble"], r["precision"]), []).append(r)
        for key, rs in by.items():
            if len(rs) >= 2:
                x = np.log([r["n_act"] for r in rs])
                y = np.log([r["cycle_s_median"] for r in rs])
                print(f"- k {key[0]}, F {key[1]}, E {key[2]}, {key[3]}: cycle ~ n_act^{np.polyfit(x, y, 1)[0]:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps({"cpu": info, "date": str(datetime.date.today()), "torch": torch.__version__,
                                         "python": platform.python_version(), "threads": args.threads,
                                         "records": records}, indent=1))
        print(f"\nwritten: {args.json}")


if __name__ == "__main__":
    main()
