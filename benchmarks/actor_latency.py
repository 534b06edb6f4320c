"""PO4AO inference latency in the actor, on one pinned core, for history x filters on the 17x17 DM.

    .venv/bin/python benchmarks/actor_latency.py [--frames 3000] [--history 32 64] [--filters 32 64] [--cpu N]

Random-weight policies built with `po4ao.common.networks` (no Trainer): timing does not depend on
the weights' values. The DM is PAPYRUS's (17x17 grid, 241 actuators, 209 controlled modes; the
modal basis is a random orthonormal one of the same size, which costs the same). Three figures per
configuration, each the distribution over `--frames` frames after 300 warm-up frames:

- `forward`: the policy's forward pass alone on a prepared state (torch, inference mode);
- `controller`: what PO4AOController does per frame: push o_t into the history, scale the state,
  run the policy, return a_t as numpy, push the applied action;
- `runner`: EpisodeRunner.step(o_t) in the policy phase: the controller plus the leaky command
  v_t = clip(leak v_(t-1) + a_t) and the episode recording: the actor's whole compute per frame
  (what the service adds on top is decode + encode + publish, ~50-100 us, see its status).

Pins itself to one core, asks for SCHED_FIFO where permitted, one torch thread (the actor's own
settings, `po4ao.actor.pinning.place_actor`). Prints a markdown table.
"""

from __future__ import annotations

import os

from machine import cpu_name  # noqa: F401 - first: sets one BLAS/numba thread before numpy loads

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from po4ao.actor.controllers import PO4AOController  # noqa: E402
from po4ao.actor.episodes import EpisodeRunner  # noqa: E402
from po4ao.actor.pinning import available_cpus, place_actor  # noqa: E402
from po4ao.common import config  # noqa: E402
from po4ao.common.geometry import DMGeometry  # noqa: E402
from po4ao.common.networks import Policy, make_arch, modal_filter, policy_tensors  # noqa: E402

N_ACROSS, N_VALID, N_CONTROLLED = 17, 241, 209


def percentiles(ns: np.ndarray) -> tuple[float, float, float]:
    us = ns / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.mean())


def measure(history: int, filters: int, frames: int, rng: np.random.Generator) -> dict[str, tuple[float, float, float]]:
    mask = DMGeometry(N_ACROSS, N_VALID).mask
    q, _ = np.linalg.qr(rng.standard_normal((N_VALID, N_VALID - 1)))
    basis = q.astype(np.float32)
    cfg = config.load("nominal", [f"po4ao.history={history}", f"po4ao.filters={filters}", "po4ao.warmup_episodes=0",
                                  "po4ao.episode_frames=10", "po4ao.guard_factor=1e30"])
    hp = cfg.po4ao
    arch = make_arch(mask, hp.history, hp.filters, hp.action_clip)
    policy = Policy(arch, modal_filter(basis, N_CONTROLLED))
    policy.obs_scale.fill_(0.01)
    policy.act_scale.fill_(0.004)
    tensors = policy_tensors(policy)
    obs = (0.01 * rng.standard_normal((frames + 300, N_VALID))).astype(np.float32)
    clock = time.perf_counter_ns
    out = {}

    # forward pass alone
    state = torch.randn(1, 2 * history, N_ACROSS, N_ACROSS)
    policy.eval()
    t = np.empty(frames, np.int64)
    with torch.inference_mode():
        for i in range(300 + frames):
            t0 = clock()
            policy(state)
            if i >= 300:
                t[i - 300] = clock() - t0
    out["forward"] = percentiles(t)

    # the controller's per-frame work
    ctl = PO4AOController(arch)
    assert ctl.load(arch, tensors, 1)
    for i in range(300 + frames):
        o = obs[i]
        t0 = clock()
        ctl.push_obs(o)
        a = ctl.step(o)
        ctl.push_action(a)
        if i >= 300:
            t[i - 300] = clock() - t0
    out["controller"] = percentiles(t)

    # the runner's whole step, policy phase
    runner = EpisodeRunner(cfg, mask, basis, N_CONTROLLED)
    assert runner.offer_weights(arch, tensors, 1)
    for i in range(10):  # episode 0 (no weights at its start): integrator; the policy from episode 1
        runner.step(obs[i])
    assert runner.controller == "po4ao", runner.controller
    for i in range(300 + frames):
        o = obs[i]
        t0 = clock()
        runner.step(o)
        if i >= 300:
            t[i - 300] = clock() - t0
        runner.take_finished()
    out["runner"] = percentiles(t)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--history", type=int, nargs="+", default=[32, 64])
    p.add_argument("--filters", type=int, nargs="+", default=[32, 64])
    p.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last available)")
    args = p.parse_args()
    cpu = args.cpu if args.cpu is not None else available_cpus()[-1]
    placed = place_actor(cpu)
    rng = np.random.default_rng(0)
    print(f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} vCPU), Python {platform.python_version()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} torch thread, pinned to core {cpu}, "
          f"SCHED_FIFO {'on' if placed['realtime'] else 'off'}, {args.frames} frames per figure, "
          f"17x17 DM ({N_VALID} actuators, {N_CONTROLLED} modes)")
    print()
    print("| history k | filters F | forward p50 / p99 [us] | controller p50 / p99 [us] | runner.step p50 / p99 / mean [us] |")
    print("|---|---|---|---|---|")
    for k in args.history:
        for f in args.filters:
            r = measure(k, f, args.frames, rng)
            fw, ct, ru = r["forward"], r["controller"], r["runner"]
            print(f"| {k} | {f} | {fw[0]:.0f} / {fw[1]:.0f} | {ct[0]:.0f} / {ct[1]:.0f} | {ru[0]:.0f} / {ru[1]:.0f} / {ru[2]:.0f} |", flush=True)


if __name__ == "__main__":
    main()
