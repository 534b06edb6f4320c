"""One PO4AO training cycle's duration on the CPU, for history x filters on the 17x17 DM, against
the episode length (the cycle must keep up with the data: one cycle per episode or better).

    .venv/bin/python benchmarks/learner_cycle.py [--history 32 64] [--filters 32 64] [--threads 1] [--cycles 3]

A `Trainer` (the learner's own) on PAPYRUS's geometry (17x17 grid, 241 actuators, 209 controlled
modes; random orthonormal modal basis of that size), the default hyperparameters (batch 32,
20 dynamics + 10 policy gradient steps, horizon 4, ensemble `--ensemble`, default the CPU preset's),
a replay of 3 synthetic warm-up episodes of `po4ao.episode_frames` frames. The first cycle (scales,
one pre-training cycle) is not timed; then `--cycles` cycles are, and the table gives their median
and the ratio to the episode length in seconds (episode_frames / loop_hz: 2 s at 1000 frames and
500 Hz; the paper: 0.73 s a cycle on a GPU for a 2 s episode).

Pins itself to one core (`--cpu`, default the first available) with `--threads` torch threads.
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
import platform  # noqa: E402

from machine import cpu_name  # noqa: E402 - after the thread settings above (it sets only unset ones)
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from po4ao.common import config  # noqa: E402
from po4ao.common.service.affinity import available_cpus, pin_to_cpu  # noqa: E402
from po4ao.common.geometry import DMGeometry  # noqa: E402
from po4ao.learner.training import Trainer  # noqa: E402

N_ACROSS, N_VALID, N_CONTROLLED = 17, 241, 209


def measure(history: int, filters: int, ensemble: int | None, cycles: int, device: str) -> tuple[list[float], float, dict]:
    rng = np.random.default_rng(0)
    mask = DMGeometry(N_ACROSS, N_VALID).mask
    q, _ = np.linalg.qr(rng.standard_normal((N_VALID, N_VALID - 1)))
    over = [f"po4ao.history={history}", f"po4ao.filters={filters}", "po4ao.warmup_episodes=3", "po4ao.pretrain_cycles=1"]
    if ensemble is not None:
        over.append(f"po4ao.ensemble={ensemble}")
    cfg = config.load("nominal", over)
    hp = cfg.po4ao
    trainer = Trainer(hp, mask, q.astype(np.float32), N_CONTROLLED, cfg.control.leak, device=device, seed=0)
    for _ in range(hp.warmup_episodes):
        obs = (0.01 * rng.standard_normal((hp.episode_frames, N_VALID))).astype(np.float32)
        act = (0.004 * rng.standard_normal((hp.episode_frames, N_VALID))).astype(np.float32)
        trainer.add_episode(obs, act, warmup=True)
    assert trainer.warmup_done
    trainer.train_cycle()  # scales + one pre-training cycle: not timed
    times = []
    for _ in range(cycles):
        t0 = time.perf_counter()
        trainer.train_cycle()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    episode_s = hp.episode_frames / cfg.loop.loop_hz
    return times, episode_s, {"ensemble": hp.ensemble, "batch": hp.batch_size, "dyn": hp.dynamics_steps,
                              "pol": hp.policy_steps, "horizon": hp.horizon, "frames": hp.episode_frames}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--history", type=int, nargs="+", default=[32, 64])
    p.add_argument("--filters", type=int, nargs="+", default=[32, 64])
    p.add_argument("--ensemble", type=int, default=None, help="ensemble members (default: the config's)")
    p.add_argument("--cycles", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the first available; -1: no pinning)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    args = p.parse_args()
    if args.cpu != -1 and args.threads == 1:
        pin_to_cpu(args.cpu if args.cpu is not None else available_cpus()[0])
    torch.set_num_threads(args.threads)
    where = args.device if args.device == "cuda" else f"CPU, {args.threads} torch thread(s)"
    first = True
    for k in args.history:
        for f in args.filters:
            times, episode_s, hp = measure(k, f, args.ensemble, args.cycles, args.device)
            if first:
                gpu = f", {torch.cuda.get_device_name()}" if args.device == "cuda" else ""
                print(f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} vCPU){gpu}, Python {platform.python_version()}, "
                      f"torch {torch.__version__}, {where}; ensemble {hp['ensemble']}, batch {hp['batch']}, "
                      f"{hp['dyn']} dynamics + {hp['pol']} policy steps, horizon {hp['horizon']}, "
                      f"episode {hp['frames']} frames = {episode_s:.1f} s; {args.cycles} timed cycles each")
                print()
                print("| history k | filters F | cycle median [s] | min / max [s] | cycle / episode |")
                print("|---|---|---|---|---|")
                first = False
            med = float(np.median(times))
            print(f"| {k} | {f} | {med:.2f} | {min(times):.2f} / {max(times):.2f} | {med / episode_s:.2f} |", flush=True)


if __name__ == "__main__":
    main()
