"""The actor's CUDA-graph inference on a GPU: step() latency at history x filters on the 17x17 DM.

    python3 benchmarks/gpu_check.py [--configs 16x32 64x64] [--frames 3000] [--device cuda|cpu] [--json PATH]

For each configuration, a random-weight policy in po4ao.actor.cuda_graph.CudaGraphPolicy, with the
graphs captured and (for comparison) the same ops eagerly, interleaved in blocks of 50 frames: the
per-frame `step` (o_t into a pinned buffer, one H2D copy, the critical path's graph, one D2H copy,
synchronise: o_t in -> v_t out, as the actor calls it) and `prepare_next` (between frames, with a
synchronise so that its cost is seen), p50 / p99 / max in microseconds after 200 warm-up frames;
`layer2_us`: the layer-2 product alone on the device (torch.mm with out= and a synchronise), timed
interleaved. The output is checked against the CPU's fast path (max relative error, fp32; TF32 off).
Records as actor_latency.py's (`path` "cuda" / "cuda-eager"); prints a markdown table.
Run by benchmarks/gpu_check.sh on a lent device.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import numpy as np
import torch

from po4ao.actor.cuda_graph import CudaGraphPolicy
from po4ao.actor.fastpolicy import FastPolicy
from po4ao.common.control.networks import Policy, make_arch, modal_projection
from po4ao.common.geometry import DMGeometry


def name_of(device: str) -> str:
    return torch.cuda.get_device_name(0) if device == "cuda" else "CPU (eager, a dry run)"


def pct(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def measure(k: int, f: int, frames: int, device: str) -> list[dict]:
    arch = make_arch(DMGeometry(17, 241).mask, k, f, 0.08)
    n_act = arch["n_act"]
    rng = np.random.default_rng(k * 1000 + f)
    q, _ = np.linalg.qr(rng.standard_normal((n_act, n_act)))
    torch.manual_seed(k + f)
    pol = Policy(arch, modal_projection(q, 209)).eval()
    pol.obs_scale.fill_(0.02)
    pol.act_scale.fill_(0.005)
    t0 = time.perf_counter()
    graphs = CudaGraphPolicy(arch, pol, device=device)
    capture_s = time.perf_counter() - t0
    eager = CudaGraphPolicy(arch, pol, device=device, capture=False)
    fast = FastPolicy(arch, pol)
    obs = (rng.standard_normal((256, n_act)) * 0.05).astype(np.float32)
    c, v, e = np.zeros(n_act, np.float32), np.zeros(n_act, np.float32), np.zeros(n_act, np.float32)
    err = 0.0
    for t in range(2 * k + 10):  # the check: the captured graphs against the CPU's fast path
        assert graphs.step(obs[t % 256], c, 1.0, v, e)
        fast.push_obs(obs[t % 256])
        a = fast.act()
        err = max(err, float(np.max(np.abs(graphs.last_action() - a)) / np.max(np.abs(a))))
        fast.push_action(e)
        graphs.prepare_next()
        fast.prepare_next()
    w2 = torch.randn(f, 9 * f, device=device)
    cols = torch.randn(9 * f, 289, device=device)
    out = torch.empty(f, 289, device=device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def layer2() -> None:
        torch.mm(w2, cols, out=out)
        sync()

    times: dict[str, list[int]] = {key: [] for key in ("cuda", "cuda-eager", "prep:cuda", "prep:cuda-eager", "layer2")}
    clock = time.perf_counter_ns
    for block in range(-4, max(frames // 50, 1)):  # 4 blocks of warm-up
        for name, p in (("cuda", graphs), ("cuda-eager", eager)):
            st, pt = times[name], times["prep:" + name]
            for t in range(50):
                o = obs[t % 256]
                t1 = clock()
                p.step(o, c, 1.0, v, e)
                t2 = clock()
                p.prepare_next()
                p._sync()
                t3 = clock()
                if block >= 0:
                    st.append(t2 - t1)
                    pt.append(t3 - t2)
        for _ in range(50):
            t1 = clock()
            layer2()
            if block >= 0:
                times["layer2"].append(clock() - t1)
    return [{"history": k, "filters": f, "precision": "fp32", "path": name, "device": name_of(device),
             "step_us": pct(times[name]), "prepare_next_us": pct(times["prep:" + name]), "runner_step_us": None,
             "layer2_us": pct(times["layer2"]), "max_rel_err": err, "capture_s": capture_s if name == "cuda" else None}
            for name in ("cuda", "cuda-eager")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--configs", nargs="+", default=["16x32", "64x64"], help="history x filters, e.g. 16x32 64x64")
    p.add_argument("--frames", type=int, default=3000, help="timed frames per path and configuration")
    p.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="cpu: a dry run of the script (the ops eagerly)")
    p.add_argument("--json", type=Path, default=None, help="write the records as JSON to this file")
    args = p.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA device visible to torch")
    torch.backends.cuda.matmul.allow_tf32 = False  # fp32 as the reference computes it
    torch.set_num_threads(1)
    records = []
    for spec in args.configs:
        k, f = (int(x) for x in spec.lower().split("x"))
        records += measure(k, f, args.frames, args.device)
    print(f"\n{datetime.date.today()}, {name_of(args.device)}, torch {torch.__version__}\n")
    print("| history/filters | path | step p50 / p99 / max [us] | prepare_next p50 [us] | layer 2 alone p50 [us] | max rel err | capture [s] |")
    print("|---|---|---|---|---|---|---|")
    for r in records:
        a = r["step_us"]
        cap = f"{r['capture_s']:.2f}" if r["capture_s"] is not None else "-"
        print(f"| {r['history']}/{r['filters']} | {r['path']} | {a['p50']:.0f} / {a['p99']:.0f} / {a['max']:.0f} | "
              f"{r['prepare_next_us']['p50']:.0f} | {r['layer2_us']['p50']:.0f} | {r['max_rel_err']:.1e} | {cap} |")
    if args.json:
        args.json.write_text(json.dumps({"date": str(datetime.date.today()), "device": name_of(args.device),
                                         "torch": torch.__version__, "records": records}, indent=1))


if __name__ == "__main__":
    main()
