"""The learner checkpoint's save time: the whole replay in one file (format 3, inline) against the
replay's episodes written once each beside it (format 4, `po4ao.learner.checkpoint`).

    .venv/bin/python benchmarks/checkpoint_save.py [--warmup 20] [--policy 50] [--repeats 3] [--dir DIR] [--json out.json]

A real `Trainer` on the `nominal` config (PAPYRUS: 241 actuators, the default networks and
optimisers) holding `--warmup` warm-up and `--policy` policy episodes of 1000 frames, as the
learner does at the end of a 70 000-frame bench run. Timed, each `--repeats` times, in `--dir`
(default: a temporary folder under runs/, on the disk the runs use):
- inline: `torch.save` of the whole state, fsynced (what a checkpoint was);
- first: `checkpoint.save` into an empty folder (every episode written);
- periodic: `checkpoint.save` after one new policy episode (what the learner's periodic save does);
- load: `checkpoint.load` of the result.
Prints a markdown table with the CPU and the file sizes.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_record


def _trainer(warmup: int, policy: int):
    import numpy as np
    from machine import dm_size

    from po4ao.common import config
    from po4ao.common.geometry import DMGeometry
    from po4ao.learner.training import Trainer

    n_valid, n_controlled = dm_size(17)
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((n_valid, n_controlled + 1)))
    cfg = config.load("nominal")
    t = Trainer(cfg.po4ao, DMGeometry(17, n_valid).mask, q.astype(np.float32), n_controlled, cfg.control.leak, seed=0)
    T = cfg.po4ao.episode_frames

    def add(e: int, is_warmup: bool) -> None:
        t.add_episode((0.01 * rng.standard_normal((T, n_valid))).astype(np.float32),
                      (0.004 * rng.standard_normal((T, n_valid))).astype(np.float32), warmup=is_warmup,
                      frames=np.arange(e * T, (e + 1) * T), episode=e)

    for e in range(warmup + policy):
        add(e, e < warmup)
    return t, add


def _inline(path: Path, state: dict) -> None:
    import torch

    with open(path, "wb") as fh:
        torch.save({"format": 3, "meta": {}, "state": state}, fh)
        fh.flush()
        os.fsync(fh.fileno())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--warmup", type=int, default=20, help="warm-up episodes in the replay")
    p.add_argument("--policy", type=int, default=50, help="policy episodes in the replay")
    p.add_argument("--repeats", type=int, default=3, help="timings of each kind")
    p.add_argument("--dir", type=Path, default=None, help="folder to write in (default: a temporary one under runs/)")
    p.add_argument("--json", type=Path, default=None, help="write the record here too")
    args = p.parse_args(argv)

    from po4ao.learner import checkpoint as ckpt

    base = args.dir or Path("runs")
    base.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="checkpoint-bench-", dir=base))
    try:
        t, add = _trainer(args.warmup, args.policy)
        times: dict[str, list[float]] = {"inline": [], "first": [], "periodic": [], "load": []}
        sizes: dict[str, int] = {}
        episode = args.warmup + args.policy
        for i in range(args.repeats):
            f = work / f"inline-{i}.ckpt"
            t0 = time.perf_counter()
            _inline(f, t.state_dict())
            times["inline"].append(time.perf_counter() - t0)
            sizes["inline"] = f.stat().st_size
            f.unlink()
            path = work / f"l-{i}.ckpt"
            t0 = time.perf_counter()
            ckpt.save(path, t.state_dict())
            times["first"].append(time.perf_counter() - t0)
            add(episode, False)
            episode += 1
            t0 = time.perf_counter()
            ckpt.save(path, t.state_dict())
            times["periodic"].append(time.perf_counter() - t0)
            sizes["file"] = path.stat().st_size
            sizes["episodes"] = sum(q.stat().st_size for q in ckpt.episode_dir(path).iterdir())
            t0 = time.perf_counter()
            ckpt.load(path)
            times["load"].append(time.perf_counter() - t0)
            shutil.rmtree(ckpt.episode_dir(path))
            path.unlink()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    rec = {"date": datetime.date.today().isoformat(), "cpu": cpu_record(), "command": " ".join(["benchmarks/checkpoint_save.py", *(argv or sys.argv[1:])]),
           "warmup": args.warmup, "policy": args.policy, "times_s": times, "median_s": med, "bytes": sizes}
    print(f"CPU: {rec['cpu'].get('model')}; replay {args.warmup} + {args.policy} episodes of 1000 frames")
    print("| save | median [s] | all [s] |\n| --- | ---: | --- |")
    for k in ("inline", "first", "periodic", "load"):
        print(f"| {k} | {med[k]:.3f} | {', '.join(f'{x:.3f}' for x in times[k])} |")
    print(f"inline file {sizes['inline'] / 2**20:.1f} MiB; format 4 file {sizes['file'] / 2**20:.1f} MiB + episodes "
          f"{sizes['episodes'] / 2**20:.1f} MiB; periodic / inline = {med['periodic'] / med['inline']:.3f}")
    if args.json:
        args.json.write_text(json.dumps(rec, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
