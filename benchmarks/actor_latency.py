"""PO4AO inference latency in the actor, naive vs optimised, on one pinned core, for history x filters on the 17x17 DM.

    .venv/bin/python benchmarks/actor_latency.py [--frames 3000] [--history 32 64] [--filters 32 64] [--cpu N] [--winograd]

Random-weight policies built with `po4ao.common.control.networks` (no Trainer): timing does not depend on
the weights' values. The DM is PAPYRUS's (17x17 grid, 241 actuators, 209 controlled modes; the
modal basis is a random orthonormal one of the same size, which costs the same). Each figure is the
distribution (p50 / p99 / max) over `--frames` frames after 300 warm-up frames; the naive and the
optimised variants run interleaved, frame by frame, so that they share the machine's drifts:

- `forward`: naive = `Policy.forward` on a prepared state (torch, inference mode); optimised =
  `FastPolicy.act()` (po4ao.actor.fastpolicy) with the history part prepared between frames: the
  critical path from a pushed o_t to a_t;
- `prepare_next`: the optimised path's between-frames work (the first layer's history part), off
  the critical path;
- `runner`: EpisodeRunner.step(Obs_t) in the policy phase, o_t -> v_t: history push, policy, the
  leaky command v_t = clip(leak v_(t-1) + a_t), the episode recording: the actor's whole compute
  per frame (the service adds decode + encode + publish, ~50-100 us, see its status). Naive: the
  controller's reference path (`set_fast(False)`); optimised: the fast path, with
  `runner.prepare_next()` called after each step (untimed here: it is the `prepare_next` column).
- `layer 2 GEMM`: the layer-2 product alone, (F x 9F) @ (9F x n^2) on preallocated tensors, timed
  interleaved too, with its GFLOP/s: the floor of any exact float32 path on this core (layer 2 is
  the one layer on the critical path that no between-frames work can shrink);
- `--compile`: the naive forward pass also as TorchScript (traced, frozen) and through
  `torch.compile` (inductor), timed interleaved with the others (compiling takes a minute);
- `--winograd`: one more row per configuration with the optional NNPACK Winograd layer 2 (not the
  same function to float32 rounding: ~1e-5 relative; off by default in the actor).

Pins itself to one core, asks for SCHED_FIFO where permitted, one torch thread (the actor's own
settings, `po4ao.actor.placement.place_actor`). Prints a markdown table.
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

from po4ao.actor.episodes import EpisodeRunner  # noqa: E402
from po4ao.common.transport.messages import Obs  # noqa: E402
from po4ao.actor.fastpolicy import FastPolicy  # noqa: E402
from po4ao.actor.placement import place_actor  # noqa: E402
from po4ao.common.service.affinity import available_cpus  # noqa: E402
from po4ao.common import config  # noqa: E402
from po4ao.common.geometry import DMGeometry  # noqa: E402
from po4ao.common.control.networks import Policy, make_arch, modal_projection, policy_tensors  # noqa: E402

N_ACROSS, N_VALID, N_CONTROLLED = 17, 241, 209
EPISODE = 100
"""Episode length [frames]: the runner's timings include its episode boundaries (record copies)."""


def percentiles(ns: np.ndarray) -> tuple[float, float, float]:
    us = ns / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.max())


def measure(history: int, filters: int, frames: int, rng: np.random.Generator,
            winograd: bool = False, compiled: bool = False) -> dict[str, tuple[float, float, float]]:
    mask = DMGeometry(N_ACROSS, N_VALID).mask
    q, _ = np.linalg.qr(rng.standard_normal((N_VALID, N_VALID - 1)))
    basis = q.astype(np.float32)
    cfg = config.load("nominal", [f"po4ao.history={history}", f"po4ao.filters={filters}", "po4ao.warmup_episodes=1",
                                  f"po4ao.episode_frames={EPISODE}", "po4ao.guard_factor=1e30"])
    hp = cfg.po4ao
    arch = make_arch(mask, hp.history, hp.filters, hp.action_clip)
    policy = Policy(arch, modal_projection(basis, N_CONTROLLED))
    policy.obs_scale.fill_(0.01)
    policy.act_scale.fill_(0.004)
    policy.eval()
    tensors = policy_tensors(policy)
    obs = (0.01 * rng.standard_normal((frames + 300, N_VALID))).astype(np.float32)
    clock = time.perf_counter_ns
    names = ("forward", "act", "prepare_next", "runner_naive", "runner_fast", "gemm2", "traced", "compiled")
    t = {name: np.empty(frames, np.int64) for name in names}

    # forward pass alone vs the fast critical path (o_t pushed, history part prepared)
    state = torch.randn(1, 2 * history, N_ACROSS, N_ACROSS)
    fast = FastPolicy(arch, policy, winograd=winograd)
    w2 = torch.randn(filters, 9 * filters)
    cols2 = torch.randn(9 * filters, N_ACROSS * N_ACROSS)
    z2 = torch.empty(filters, N_ACROSS * N_ACROSS)
    variants = {}
    if compiled:
        with torch.inference_mode():
            variants["traced"] = torch.jit.freeze(torch.jit.trace(policy, state))
        variants["compiled"] = torch.compile(policy)
    with torch.inference_mode():
        for i in range(300 + frames):
            o = obs[i]
            for name, fn in variants.items():
                t0 = clock()
                fn(state)
                if i >= 300:
                    t[name][i - 300] = clock() - t0
            t0 = clock()
            torch.mm(w2, cols2, out=z2)
            t1 = clock()
            if i >= 300:
                t["gemm2"][i - 300] = t1 - t0
            t0 = clock()
            policy(state)
            t1 = clock()
            fast.push_obs(o)
            t2 = clock()
            a = fast.act()
            t3 = clock()
            fast.push_action(a)
            t4 = clock()
            fast.prepare_next()
            t5 = clock()
            if i >= 300:
                j = i - 300
                t["forward"][j] = t1 - t0
                t["act"][j] = t3 - t2
                t["prepare_next"][j] = t5 - t4

    # the runner's whole step, policy phase: reference path vs fast path (+ prepare_next between frames)
    runners, dms = [], []
    for fast_path in (False, True):
        runner = EpisodeRunner(cfg, mask, basis, N_CONTROLLED)
        runner.po4ao.set_fast(fast_path)
        if fast_path and winograd:
            runner.po4ao.winograd = True
            runner.po4ao.set_fast(False)
            runner.po4ao.set_fast(True)
        assert runner.offer_weights(arch, tensors, 1)  # before the first Obs: resumes on it, no warm-up
        dm = _DM(runner.n_act)
        for i in range(EPISODE):  # the history refill (integrator), then the policy
            dm.take(runner.step(dm.obs(obs[i])))
        assert runner.controller == "po4ao", runner.controller
        runners.append(runner)
        dms.append(dm)
    (naive, opt), (dm_naive, dm_opt) = runners, dms
    for i in range(300 + frames):
        o_naive, o_opt = dm_naive.obs(obs[i]), dm_opt.obs(obs[i])  # the Obs as decoded (untimed)
        t0 = clock()
        v = naive.step(o_naive)
        t1 = clock()
        dm_naive.take(v)
        naive.take_finished()
        t2 = clock()
        v = opt.step(o_opt)
        t3 = clock()
        dm_opt.take(v)
        opt.prepare_next()
        opt.take_finished()
        if i >= 300:
            t["runner_naive"][i - 300] = t1 - t0
            t["runner_fast"][i - 300] = t3 - t2
    return {name: percentiles(v) for name, v in t.items() if name in variants or name not in ("traced", "compiled")}


class _DM:
    """The plant's Obs for a runner driven directly: the DM takes every command, the next Obs says so."""

    def __init__(self, n_act: int):
        self.frame, self.c = 0, np.zeros(n_act, np.float32)

    def obs(self, o: np.ndarray) -> Obs:
        return Obs(loop="bench", session="b", frame=self.frame, obs=np.asarray(o, np.float32), residual_nm=0.0,
                   safe_mode=False, applied_command=self.c, applied_source="actor" if self.frame else "none",
                   applied_frame=self.frame - 1)

    def take(self, v: np.ndarray) -> None:
        self.c = v.astype(np.float32)
        self.frame += 1


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--history", type=int, nargs="+", default=[32, 64])
    p.add_argument("--filters", type=int, nargs="+", default=[32, 64])
    p.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last available)")
    p.add_argument("--winograd", action="store_true", help="also time the optional NNPACK Winograd layer 2")
    p.add_argument("--compile", action="store_true", help="also time the naive forward pass traced (TorchScript) and torch.compile'd")
    args = p.parse_args()
    cpu = args.cpu if args.cpu is not None else available_cpus()[-1]
    placed = place_actor(cpu)
    rng = np.random.default_rng(0)
    print(f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} vCPU), Python {platform.python_version()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} torch thread, pinned to core {cpu}, "
          f"SCHED_FIFO {'on' if placed['realtime'] else 'off'}, {args.frames} frames per figure, "
          f"17x17 DM ({N_VALID} actuators, {N_CONTROLLED} modes)")
    print()
    extra = " forward TorchScript p50 / p99 [us] | forward torch.compile p50 / p99 [us] |" if args.compile else ""
    print("| history k | filters F | layer 2 | forward naive p50 / p99 / max [us] | act (fast) p50 / p99 / max [us] "
          "| prepare_next (between frames) p50 / p99 [us] | runner.step naive p50 / p99 / max [us] "
          "| runner.step fast p50 / p99 / max [us] | runner speed-up (p50) | layer-2 GEMM alone p50 [us] (GFLOP/s) |" + extra)
    print("|---|---|---|---|---|---|---|---|---|---|" + ("---|---|" if args.compile else ""))
    fmt = lambda x: f"{x[0]:.0f} / {x[1]:.0f} / {x[2]:.0f}"  # noqa: E731
    for k in args.history:
        for f in args.filters:
            for wino in ((False, True) if args.winograd else (False,)):
                r = measure(k, f, args.frames, rng, winograd=wino, compiled=args.compile and not wino)
                gflops = 2 * f * 9 * f * N_ACROSS**2 / (r["gemm2"][0] * 1e3)
                more = "".join(f" {r[v][0]:.0f} / {r[v][1]:.0f} |" if v in r else " - |" for v in ("traced", "compiled")) if args.compile else ""
                print(f"| {k} | {f} | {'Winograd (option)' if wino else 'GEMM (exact)'} | {fmt(r['forward'])} | {fmt(r['act'])} "
                      f"| {r['prepare_next'][0]:.0f} / {r['prepare_next'][1]:.0f} | {fmt(r['runner_naive'])} "
                      f"| {fmt(r['runner_fast'])} | {r['runner_naive'][0] / r['runner_fast'][0]:.1f}x "
                      f"| {r['gemm2'][0]:.0f} ({gflops:.0f}) |{more}", flush=True)


if __name__ == "__main__":
    main()
