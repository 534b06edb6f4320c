"""PO4AO inference latency in the actor, per inference path and precision, on one pinned core.

    .venv/bin/python benchmarks/actor_latency.py [--frames 2000] [--history 16 64] [--filters 32 64]
        [--n-across 17] [--cpu N] [--json PATH]

Random-weight policies (`po4ao.common.control.networks`; timing does not depend on the weights'
values) on a circular pupil of `--n-across` actuators across (17: PAPYRUS, 241 actuators, 209
modes; other sizes: the cells within n/2 + 0.1 pitches of the centre, 0.87 n_act modes), with a
random orthonormal modal basis (QR of a random matrix; above 4000 actuators a random signed
permutation, which is orthonormal too and costs the same in a dense product). Per configuration
the paths run interleaved, frame by frame, so that they share the machine's drifts:

- reference (`Policy.forward` on the whole state), python (`po4ao.actor.fastpolicy`), compiled
  fp32 and, where the CPU has native bf16, compiled bf16 (`po4ao.actor.compiled`); all fed the
  same o_t and the same applied actions, so `max_rel_err` is each path's output against the
  reference's, max |a - a_ref| / max |a_ref| over the timed frames;
- `act_us`: o_t pushed -> a_t; `prepare_next_us`: the between-frames history part;
- `runner_step_us`: EpisodeRunner.step(Obs_t) in the policy phase (o_t -> v_t, the episode
  recording; the compiled path's one call), with `runner.prepare_next()` between frames (untimed);
- `layer2_us`: the layer-2 product alone in that path's precision, torch.mm (F x 9F) @ (9F x n^2)
  on preallocated tensors (bf16 in, bf16 out for bf16), timed in the same frames;
  `layer2_kernel_us` (compiled): the kernel's own layer-2 GEMMs alone on its buffers, after
  prepare_next; `layer2_slot_us` (compiled): the same GEMMs in act's own place in the frame (after
  the same work as act, so with the same cache misses), on every other timed frame, whose act is
  then not timed (it would find the layer-2 data in cache): act / layer2_slot is the overhead
  around the arithmetic with the cache state the same for both;
  `act_stages_us` (compiled): act's stages (`profile_act()`: layer 1, layer 2, bias + ReLU, layer 3
  + tanh, modal filter) p50, re-run right after the timed act, i.e. with its data in cache, and
  `act_warm_us` their sum: act without the cache misses the other paths' work between frames causes.
- at n_across >= 100 the reference and python paths are skipped (records say why).

Each figure is {"p50", "p99", "max"} [us] over `--frames` frames after 300 warm-up frames. Pins
itself to one core, SCHED_FIFO where permitted, one torch thread (the actor's own settings). Prints
a markdown table; `--json` writes {"cpu", "date", "torch", "records": [...]}.
"""

from __future__ import annotations

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import os
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from machine import cpu_name, cpu_record, dm_size  # noqa: F401 - first: sets one BLAS/numba thread before numpy loads

from po4ao.actor import kernels  # noqa: E402
from po4ao.actor.controllers import PO4AOController  # noqa: E402
from po4ao.actor.episodes import EpisodeRunner  # noqa: E402
from po4ao.actor.inference import choose  # noqa: E402
from po4ao.actor.placement import place_actor  # noqa: E402
from po4ao.common import config  # noqa: E402
from po4ao.common.control.networks import Policy, make_arch, modal_projection, policy_tensors  # noqa: E402
from po4ao.common.geometry import DMGeometry  # noqa: E402
from po4ao.common.service.affinity import available_cpus  # noqa: E402
from po4ao.common.service.cpu import native_bf16  # noqa: E402
from po4ao.common.transport.messages import Obs  # noqa: E402

EPISODE = 100
"""Episode length [frames]: the runner's timings include its episode boundaries (record copies)."""
WARMUP = 300
"""Untimed frames before the timed ones."""
SKIP_SLOW_AT = 100
"""n_across from which the reference and python paths are not run (minutes per frame batch)."""
QR_MAX_ACT = 4000
"""Above this many actuators the modal basis is a random signed permutation (a QR would take minutes)."""


def orthonormal_basis(n_act: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """(n_act, m) with orthonormal columns."""
    if n_act <= QR_MAX_ACT:
        return np.linalg.qr(rng.standard_normal((n_act, m)))[0]
    q = np.zeros((n_act, m))
    q[rng.permutation(n_act)[:m], np.arange(m)] = rng.choice([-1.0, 1.0], m)
    return q


def stats(ns: list[int]) -> dict[str, float]:
    us = np.asarray(ns, dtype=float) / 1e3
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


class _DM:
    """The plant's Obs for a runner driven directly: the DM takes every command, the next Obs says so."""

    def __init__(self, n_act: int):
        self.frame, self.c = 0, np.zeros(n_act, np.float32)

    def obs(self, o: np.ndarray) -> Obs:
        return Obs(loop="bench", session="b", frame=self.frame, obs=np.asarray(o, np.float32), residual_nm=0.0,
                   safe_mode=False, applied_command=self.c, applied_source="actor" if self.frame else "none",
                   applied_frame=self.frame - 1)

    def take(self, v: np.ndarray) -> None:
        self.c = np.asarray(v, np.float32)
        self.frame += 1


PATHS = ("reference", "python", "compiled")


def variants(n_across: int, paths: tuple[str, ...] = PATHS, precisions: tuple[str, ...] = ("fp32", "bf16")
             ) -> list[tuple[str, str, str]]:
    """(path, precision, why skipped or "") in table order, for the paths and precisions asked."""
    slow = f"skipped: n_across >= {SKIP_SLOW_AT}" if n_across >= SKIP_SLOW_AT else ""
    out = [("reference", "fp32", slow), ("python", "fp32", slow)]
    built, why = kernels.load()
    out.append(("compiled", "fp32", "" if built else f"skipped: {why}"))
    if native_bf16():
        out.append(("compiled", "bf16", "" if built else f"skipped: {why}"))
    return [v for v in out if v[0] in paths and v[1] in precisions]


def measure(history: int, filters: int, n_across: int, frames: int, rng: np.random.Generator,
            paths: tuple[str, ...] = PATHS, precisions: tuple[str, ...] = ("fp32", "bf16")) -> list[dict]:
    n_valid, n_controlled = dm_size(n_across)
    mask = DMGeometry(n_across, n_valid).mask
    basis = orthonormal_basis(n_valid, n_controlled, rng).astype(np.float32)
    cfg = config.load("nominal", [f"po4ao.history={history}", f"po4ao.filters={filters}", "po4ao.warmup_episodes=1",
                                  f"po4ao.episode_frames={EPISODE}", "po4ao.guard_factor=1e30"])
    arch = make_arch(mask, history, filters, cfg.po4ao.action_clip)
    policy = Policy(arch, modal_projection(basis, n_controlled))
    policy.obs_scale.fill_(0.01)
    policy.act_scale.fill_(0.004)
    tensors = policy_tensors(policy.eval())
    base = {"history": history, "filters": filters, "n_across": n_across, "n_act": n_valid, "n_modes": n_controlled}
    runs = []
    for path, precision, skipped in variants(n_across, paths, precisions):
        rec = dict(base, path=path, precision=precision)
        if skipped:
            runs.append((rec | {"skipped": skipped}, None, None, None))
            continue
        inf = choose(path if path != "python" else "python", precision)
        ctl = PO4AOController(arch, path=inf)
        assert ctl.load(arch, tensors, 1)
        runner = EpisodeRunner(cfg, mask, basis, n_controlled, path=inf)
        assert runner.offer_weights(arch, tensors, 1)  # before the first Obs: resumes on it, no warm-up
        runs.append((rec, ctl, runner, _DM(n_valid)))
    live = [r for r in runs if r[1] is not None]
    P = n_across * n_across
    w2 = {"fp32": torch.randn(filters, 9 * filters)}
    cols = {"fp32": torch.randn(9 * filters, P)}
    z2 = {"fp32": torch.empty(filters, P)}
    for d in ("bf16",):
        w2[d], cols[d], z2[d] = w2["fp32"].bfloat16(), cols["fp32"].bfloat16(), z2["fp32"].bfloat16()
    clock = time.perf_counter_ns
    t = [{k: [] for k in ("act", "prepare_next", "runner", "layer2", "layer2_kernel", "layer2_slot")} for _ in live]
    stages: list[dict[str, list[int]]] = [{} for _ in live]
    err = [0.0 for _ in live]
    obs = (0.01 * rng.standard_normal((WARMUP + frames, n_valid))).astype(np.float32)
    for _, _, runner, dm in live:  # the history refill (integrator), then the policy
        for i in range(EPISODE):
            dm.take(runner.step(dm.obs(obs[i])))
        assert runner.controller == "po4ao", runner.controller
    with torch.inference_mode():
        for i in range(WARMUP + frames):
            o, timed = obs[i], i >= WARMUP
            a_ref = None
            for j, (rec, ctl, runner, dm) in enumerate(live):
                d = rec["precision"]
                t0 = clock()
                torch.mm(w2[d], cols[d], out=z2[d])
                t1 = clock()
                ctl.push_obs(o)
                in_slot = timed and rec["path"] == "compiled" and i % 2 == 1
                if in_slot:  # layer 2 alone where act runs, then act (not timed: layer 2's data now in cache)
                    ts = clock()
                    ctl._fast._kernel.layer2_only()
                    t[j]["layer2_slot"].append(clock() - ts)
                t2 = clock()
                a = ctl.reference_step() if rec["path"] == "reference" else ctl._fast.act()
                t3 = clock()
                if timed and rec["path"] == "compiled":
                    for name, ns in ctl._fast._kernel.profile_act().items():
                        stages[j].setdefault(name, []).append(ns)
                if a_ref is None:
                    a_ref = np.array(a, np.float32)  # the first live path (the reference where it runs)
                elif timed:
                    err[j] = max(err[j], float(np.max(np.abs(a - a_ref)) / max(np.max(np.abs(a_ref)), 1e-30)))
                applied = np.clip(a_ref, -0.05, 0.05).astype(np.float32)  # every path takes the same action
                ctl.push_action(applied)
                t4 = clock()
                ctl.prepare_next()
                t5 = clock()
                if rec["path"] == "compiled":
                    ctl._fast._kernel.layer2_only()
                t6 = clock()
                ob = dm.obs(o)
                t7 = clock()
                v = runner.step(ob)
                t8 = clock()
                dm.take(v)
                runner.prepare_next()
                runner.take_finished()
                if timed:
                    t[j]["layer2"].append(t1 - t0)
                    if not in_slot:
                        t[j]["act"].append(t3 - t2)
                    t[j]["prepare_next"].append(t5 - t4)
                    t[j]["runner"].append(t8 - t7)
                    if rec["path"] == "compiled":
                        t[j]["layer2_kernel"].append(t6 - t5)
    out = []
    live_ids = {id(r[0]): j for j, r in enumerate(live)}
    has_ref = bool(live) and live[0][0]["path"] == "reference"
    for rec, ctl, *_ in runs:
        if ctl is not None:
            j = live_ids[id(rec)]
            rec.update(act_us=stats(t[j]["act"]), prepare_next_us=stats(t[j]["prepare_next"]),
                       runner_step_us=stats(t[j]["runner"]), layer2_us=stats(t[j]["layer2"]),
                       describe=ctl.describe())
            if t[j]["layer2_kernel"]:
                rec["layer2_kernel_us"] = stats(t[j]["layer2_kernel"])
                rec["layer2_slot_us"] = stats(t[j]["layer2_slot"])
                rec["act_stages_us"] = {name: float(np.median(ns)) / 1e3 for name, ns in stages[j].items()
                                        if name != "history"}
                rec["act_warm_us"] = sum(rec["act_stages_us"].values())
            rec["max_rel_err"] = err[j] if has_ref else None  # None: no reference ran to compare with
        out.append(rec)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=2000, help="timed frames per configuration")
    p.add_argument("--history", type=int, nargs="+", default=[16, 64], help="policy history k [frames]")
    p.add_argument("--filters", type=int, nargs="+", default=[32, 64], help="policy filters F")
    p.add_argument("--n-across", type=int, default=17, help="DM actuators across (17 PAPYRUS, 40 SPHERE-like, 64, 128)")
    p.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last available)")
    p.add_argument("--json", type=Path, default=None, help="write the records here")
    p.add_argument("--paths", nargs="+", choices=PATHS, default=list(PATHS),
                   help="the paths to run, interleaved (without the reference: no max rel err; the reference and "
                        "python paths' work between frames evicts the compiled path's data from the caches)")
    p.add_argument("--precisions", nargs="+", choices=("fp32", "bf16"), default=["fp32", "bf16"],
                   help="the precisions to run (one alone: act and its layer-2 product interleaved with nothing else)")
    args = p.parse_args()
    cpu = args.cpu if args.cpu is not None else available_cpus()[-1]
    placed = place_actor(cpu)
    rng = np.random.default_rng(0)
    module, why = kernels.load()
    backend = module.gemm_backend() if module is not None else why
    n_act, n_modes = dm_size(args.n_across)
    print(f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} vCPU; {', '.join(cpu_record()['flags'])}), "
          f"Python {platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} torch thread, "
          f"pinned to core {cpu}, SCHED_FIFO {'on' if placed['realtime'] else 'off'}, {args.frames} frames per "
          f"figure, {args.n_across}x{args.n_across} DM ({n_act} actuators, {n_modes} modes), kernel: {backend}")
    print()
    print("| k | F | path | precision | act p50 / p99 / max [us] | prepare_next p50 / p99 [us] "
          "| runner.step p50 / p99 / max [us] | layer 2 torch.mm p50 [us] | layer 2 in kernel p50 [us] "
          "| act / layer 2 (torch.mm) | act / layer 2 in kernel | layer 2 in act's slot p50 [us] (act / it) "
          "| act warm p50 [us] (/ its layer-2 stage) | max rel err |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    fmt = lambda x: f"{x['p50']:.0f} / {x['p99']:.0f} / {x['max']:.0f}"  # noqa: E731
    records = []
    for k in args.history:
        for f in args.filters:
            for r in measure(k, f, args.n_across, args.frames, rng, tuple(args.paths), tuple(args.precisions)):
                records.append(r)
                if "skipped" in r:
                    print(f"| {k} | {f} | {r['path']} | {r['precision']} | {r['skipped']} | | | | | | | | | |", flush=True)
                    continue
                l2k = f"{r['layer2_kernel_us']['p50']:.0f}" if "layer2_kernel_us" in r else "-"
                rk = f"{r['act_us']['p50'] / r['layer2_kernel_us']['p50']:.2f}" if "layer2_kernel_us" in r else "-"
                ls = (f"{r['layer2_slot_us']['p50']:.0f} ({r['act_us']['p50'] / r['layer2_slot_us']['p50']:.2f})"
                      if "layer2_slot_us" in r else "-")
                aw = (f"{r['act_warm_us']:.0f} ({r['act_warm_us'] / r['act_stages_us']['layer2']:.2f})"
                      if "act_warm_us" in r else "-")
                e = "-" if r["max_rel_err"] is None else ("ref" if r["path"] == "reference" else f"{r['max_rel_err']:.1e}")
                print(f"| {k} | {f} | {r['path']} | {r['precision']} | {fmt(r['act_us'])} "
                      f"| {r['prepare_next_us']['p50']:.0f} / {r['prepare_next_us']['p99']:.0f} | {fmt(r['runner_step_us'])} "
                      f"| {r['layer2_us']['p50']:.0f} | {l2k} | {r['act_us']['p50'] / r['layer2_us']['p50']:.2f} "
                      f"| {rk} | {ls} | {aw} | {e} |",
                      flush=True)
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu_record(), "date": str(datetime.date.today()), "torch": torch.__version__,
                                         "kernel": backend, "records": records}, indent=1))


if __name__ == "__main__":
    main()
