"""The options for the actor's critical path, timed interleaved: the compiled C++ kernel (fp32, bf16 where
native), the Python fast path, OpenVINO (fp32 and bf16), AOTInductor and ONNX Runtime, at history x filters on the 17x17 DM.

    .venv/bin/python benchmarks/inference_options.py [--configs 16x32 64x64] [--frames 2000] [--cpu N] [--json PATH]

Every option computes the same critical path, o_t and the history part H (F x n^2, prepared between
frames) -> a_t: z1 = H + W1_now * o_t, leaky ReLU, layers 2 and 3, tanh, the modal filter. The C++
kernel and the Python fast path are timed through their actor interface (`step` / `push_obs` + `act`:
o_t also enters their history; their `prepare_next` runs untimed between frames; their error is
that of the first frame, from the reference's state). OpenVINO,
AOTInductor and ONNX Runtime get the critical path as one torch module (inputs o_t and H, the convs
as convs), exported and compiled, then one call per frame from Python on preallocated inputs
(OpenVINO: latency hint, 1 stream, 1 inference thread; ONNX Runtime: 1 intra-op thread, I/O bound
once). Each output is checked against the reference (`Policy.forward` on the whole state: max
relative error). Random weights; one pinned core, one torch thread; options run round-robin, 50
frames at a time, so that they share the machine's drifts. A package that is missing is a row saying
so, not an error. OpenVINO and ONNX Runtime are not project dependencies: install them into a
folder of your own (`pip install --target DIR openvino onnxruntime onnx`) and pass `--extra-path DIR`
(appended to sys.path, last, so that the venv's numpy and torch win). Prints a markdown table.
"""

from __future__ import annotations

import argparse  # noqa: E402
import datetime  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from machine import cpu_record  # noqa: F401 - first: sets one BLAS/numba thread before numpy loads

from po4ao.actor import kernels  # noqa: E402
from po4ao.actor.compiled import CompiledPolicy  # noqa: E402
from po4ao.actor.fastpolicy import FastPolicy, PackedPolicy  # noqa: E402
from po4ao.common.control.networks import Policy, make_arch, modal_projection  # noqa: E402
from po4ao.common.geometry import DMGeometry  # noqa: E402
from po4ao.common.service.cpu import native_bf16  # noqa: E402


def optional(name: str) -> tuple[Any, str]:
    """(module, "") or (None, why not)."""
    try:
        return importlib.import_module(name), ""
    except ImportError as e:
        return None, f"not installed ({e})"


class CriticalPath(torch.nn.Module):
    """o_t (n_act,), H (F, n^2) -> a_t (n_act,) [command units]: FastPolicy's critical path as one module."""

    def __init__(self, p: PackedPolicy, src: torch.Tensor, n: int):
        super().__init__()
        f = p.w_now.shape[0]
        self.n, self.f = n, f
        self.register_buffer("src", src.clone())  # (9 n^2,) -> actuator, n_act: a zero
        self.register_buffer("w_now", p.w_now.clone())
        self.register_buffer("w2", p.w2_4d.clone())
        self.register_buffer("b2", p.b2.clone())
        self.register_buffer("w3", p.w3.T.reshape(1, f, 3, 3).contiguous())  # rows (ky, kx) back to a kernel
        self.register_buffer("b3", torch.tensor([p.b3]))
        self.register_buffer("index", torch.as_tensor(p.arch["mask_index"], dtype=torch.long))
        self.thin = p.thin
        if p.thin:
            self.register_buffer("qt", p.qt.clone())
            self.register_buffer("q", p.q_scaled.clone())
        else:
            self.register_buffer("m", p.out_mv.clone())

    def forward(self, o: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        n, f = self.n, self.f
        cols = torch.cat([o, o.new_zeros(1)])[self.src].view(9, n * n)
        z1 = F.leaky_relu(h + self.w_now @ cols, 0.01).view(1, f, n, n)
        z2 = F.leaky_relu(F.conv2d(z1, self.w2, self.b2, padding=1), 0.01)
        y = torch.tanh(F.conv2d(z2, self.w3, self.b3, padding=1).view(n * n)[self.index])
        return self.q @ (self.qt @ y) if self.thin else self.m @ y


@dataclass
class Option:
    """One row: a per-frame call (timed), the between-frames work (untimed), the output it gives."""

    name: str
    call: Callable[[], None] | None = None
    between: Callable[[], None] = lambda: None
    output: Callable[[], np.ndarray] | None = None
    compile_s: float = 0.0
    notes: str = ""
    times: list[int] = field(default_factory=list)
    err: float = float("nan")


def pct(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def timed(build: Callable[[], Option], name: str) -> Option:
    t0 = time.perf_counter()
    try:
        opt = build()
    except Exception as e:  # a toolchain that fails here is a row saying so
        return Option(name, notes=f"failed: {type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}")
    opt.compile_s = opt.compile_s or time.perf_counter() - t0
    return opt


def options_for(k: int, f: int, seed: int, which: set[str], workdir: Path) -> tuple[list[Option], np.ndarray]:
    """The options at k/F (each fed the same o_t every frame) and the reference a_t."""
    arch = make_arch(DMGeometry(17, 241).mask, k, f, 0.08)
    n_act, n = arch["n_act"], arch["n_across"]
    rng = np.random.default_rng(seed)
    qb, _ = np.linalg.qr(rng.standard_normal((n_act, n_act)))
    torch.manual_seed(seed)
    pol = Policy(arch, modal_projection(qb, 209)).eval()
    with torch.no_grad():
        pol.net[0].bias.normal_(0.0, 0.1)
        pol.net[2].bias.normal_(0.0, 0.1)
    pol.obs_scale.fill_(0.02)
    pol.act_scale.fill_(0.005)
    packed = PackedPolicy(pol)
    obs_hist = (rng.standard_normal((k, n_act)) * 0.05).astype(np.float32)
    act_hist = (rng.standard_normal((k, n_act)) * 0.002).astype(np.float32)
    o = (rng.standard_normal(n_act) * 0.05).astype(np.float32)

    # the reference: Policy.forward on the state [o_t, o_(t-1) .., a_(t-1) ..]
    state = torch.zeros(1, 2 * k, n * n)
    idx = torch.as_tensor(arch["mask_index"])
    state[0, 0, idx] = torch.from_numpy(o) / float(pol.obs_scale)
    for r in range(k - 1):
        state[0, 1 + r, idx] = torch.from_numpy(obs_hist[r]) / float(pol.obs_scale)
    for r in range(k):
        state[0, k + r, idx] = torch.from_numpy(act_hist[r]) / float(pol.act_scale)
    with torch.inference_mode():
        ref = pol(state.view(1, 2 * k, n, n))[0].numpy() * float(pol.act_scale)

    def fed(p: Any) -> Any:  # history as the reference's state (oldest first), prepared
        for r in reversed(range(k)):
            if r < k - 1:
                p.push_obs(obs_hist[r])
            p.push_action(act_hist[r])
        p.prepare_next()
        return p

    opts: list[Option] = []
    fast = fed(FastPolicy(arch, packed))
    H = fast._H.clone()  # the history part for o_t (prepared: what every exported module is given)
    h_np = H.numpy().copy()

    for bf16 in (False, True):
        name = f"compiled C++ {'bf16' if bf16 else 'fp32'} (po4ao.actor.compiled)"
        if ("compiled-bf16" if bf16 else "compiled") not in which:
            continue
        if bf16 and not native_bf16():
            opts.append(Option(name, notes="no native bf16 on this CPU"))
            continue
        def build_compiled(bf16: bool = bf16, name: str = name) -> Option:
            mod, why = kernels.load()
            if mod is None:
                return Option(name, notes=f"not built: {why}")
            cp = fed(CompiledPolicy(arch, packed, bf16=bf16))
            c, v, e = np.zeros(n_act, np.float32), np.zeros(n_act, np.float32), np.zeros(n_act, np.float32)
            return Option(name, lambda: cp.step(o, c, 1.0, v, e), cp.prepare_next, cp.last_action,
                          notes="step(): o_t in -> v_t out, history push included")
        opts.append(timed(build_compiled, name))

    if "python" in which:
        def build_python() -> Option:
            fp = fed(FastPolicy(arch, packed))
            out: list[np.ndarray] = [np.zeros(n_act, np.float32)]
            def call() -> None:
                fp.push_obs(o)
                out[0] = fp.act()
            return Option("python fast path (po4ao.actor.fastpolicy)", call, fp.prepare_next, lambda: out[0],
                          notes="push_obs() + act(), torch ops")
        opts.append(timed(build_python, "python fast path"))

    module = CriticalPath(packed, fast._src, n).eval()
    o_t, h_t = torch.from_numpy(o.copy()), H.clone()
    with torch.inference_mode():
        eager_err = float(np.max(np.abs(module(o_t, h_t).numpy() - ref)) / np.max(np.abs(ref)))
    assert eager_err < 1e-5, f"the exported module is not the critical path: {eager_err}"

    ov, ov_why = optional("openvino") if which & {"openvino", "openvino-bf16"} else (None, "")
    for prec in ("f32", "bf16"):
        name = f"OpenVINO {ov.__version__.split('-')[0] if ov else ''} {prec}".replace("  ", " ")
        if ("openvino" if prec == "f32" else "openvino-bf16") not in which:
            continue
        if ov is None:
            opts.append(Option(name, notes=ov_why))
            continue
        def build_ov(prec: str = prec, name: str = name) -> Option:
            model = ov.convert_model(module, example_input=(o_t, h_t))
            core = ov.Core()
            cfg = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": "1", "INFERENCE_NUM_THREADS": "1",
                   "INFERENCE_PRECISION_HINT": prec}
            cm = core.compile_model(model, "CPU", cfg)
            req = cm.create_infer_request()
            o_in, h_in = o.copy(), h_np.copy()
            req.set_input_tensor(0, ov.Tensor(o_in, shared_memory=True))
            req.set_input_tensor(1, ov.Tensor(h_in, shared_memory=True))
            got = cm.get_property("INFERENCE_PRECISION_HINT")
            got = got.get_type_name() if hasattr(got, "get_type_name") else str(got)
            keep = (o_in, h_in)  # the shared input memory lives as long as the request
            return Option(name, req.infer, output=lambda: (keep, req.get_output_tensor(0).data.copy())[1],
                          notes=f"latency hint, 1 stream, 1 thread; runs {got}")
        opts.append(timed(build_ov, name))

    if "aoti" in which:
        def build_aoti() -> Option:
            with torch.no_grad():
                ep = torch.export.export(module, (o_t, h_t))
                path = torch._inductor.aoti_compile_and_package(ep, package_path=str(workdir / f"crit_{k}x{f}.pt2"))
            runner = torch._inductor.aoti_load_package(path)
            out: list[Any] = [None]
            def call() -> None:
                out[0] = runner(o_t, h_t)
            def output() -> np.ndarray:
                r = out[0]
                return (r[0] if isinstance(r, (list, tuple)) else r).numpy()
            return Option(f"AOTInductor (torch {torch.__version__.split('+')[0]})", call, output=output,
                          notes="torch.export + aoti_compile_and_package; outputs allocated per call")
        opts.append(timed(build_aoti, "AOTInductor"))

    if "onnxruntime" in which:
        ort, ort_why = optional("onnxruntime")
        if ort is None:
            opts.append(Option("ONNX Runtime", notes=ort_why))
        else:
            def build_ort() -> Option:
                path = workdir / f"crit_{k}x{f}.onnx"
                with warnings.catch_warnings():  # the TorchScript exporter: no onnxscript needed
                    warnings.simplefilter("ignore")
                    torch.onnx.export(module, (o_t, h_t), str(path), input_names=["o", "h"], output_names=["a"],
                                      dynamo=False)
                so = ort.SessionOptions()
                so.intra_op_num_threads = so.inter_op_num_threads = 1
                so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
                so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
                sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
                a_out = np.zeros(n_act, np.float32)
                bind = sess.io_binding()
                o_in, h_in = o.copy(), h_np.copy()
                bind.bind_cpu_input("o", o_in)
                bind.bind_cpu_input("h", h_in)
                bind.bind_output("a", "cpu", 0, np.float32, [n_act], a_out.ctypes.data)
                keep = (o_in, h_in)  # the bound input memory
                return Option(f"ONNX Runtime {ort.__version__}", lambda: sess.run_with_iobinding(bind),
                              output=lambda: (keep, a_out.copy())[1], notes="1 intra-op thread, I/O bound once")
            opts.append(timed(build_ort, "ONNX Runtime"))
    return opts, ref


def run(k: int, f: int, frames: int, which: set[str], workdir: Path) -> list[dict]:
    opts, ref = options_for(k, f, seed=k * 1000 + f, which=which, workdir=workdir)
    live = [op for op in opts if op.call is not None]
    for op in live:  # the check against the reference (the first frame: the reference's state), warm-up
        op.call()
        op.err = float(np.max(np.abs(op.output() - ref)) / np.max(np.abs(ref)))
        for _ in range(30):
            op.between()
            op.call()
        op.between()
    clock = time.perf_counter_ns
    for _ in range(max(frames // 50, 1)):
        for op in live:
            call, between, ts = op.call, op.between, op.times
            for _ in range(50):
                t0 = clock()
                call()
                ts.append(clock() - t0)
                between()
    return [{"option": op.name, "history": k, "filters": f, "act_us": pct(op.times) if op.times else None,
             "max_rel_err": op.err, "compile_s": op.compile_s, "notes": op.notes} for op in opts]


ALL = ("compiled", "compiled-bf16", "python", "openvino", "openvino-bf16", "aoti", "onnxruntime")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--configs", nargs="+", default=["16x32", "64x64"], help="history x filters, e.g. 16x32 64x64")
    p.add_argument("--frames", type=int, default=2000, help="timed frames per option and configuration")
    p.add_argument("--only", nargs="+", default=list(ALL), choices=ALL, help="the options to run")
    p.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last available)")
    p.add_argument("--json", type=Path, default=None, help="write the records (and the CPU) as JSON to this file")
    p.add_argument("--extra-path", action="append", default=[], metavar="DIR",
                   help="a folder of packages outside the venv (pip --target), appended to sys.path; repeatable")
    args = p.parse_args()
    sys.path.extend(d for d in args.extra_path if d not in sys.path)  # last: the venv's numpy and torch win
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    torch.set_num_threads(1)
    records: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="po4ao-options-") as tmp:
        for spec in args.configs:
            k, f = (int(x) for x in spec.lower().split("x"))
            records += run(k, f, args.frames, set(args.only), Path(tmp))
    machine = cpu_record()
    print(f"\n{datetime.date.today()}, {machine['model']}, flags {' '.join(machine['flags'])}, core {cpu}, "
          f"one torch thread, 17x17 DM (241 actuators), {args.frames} frames per option\n")
    configs = [tuple(int(x) for x in s.lower().split("x")) for s in args.configs]
    head = "| option | " + " | ".join(f"{k}/{f} p50 / p99 [us]" for k, f in configs) + \
        " | max rel err | compile [s] | notes |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name in dict.fromkeys(r["option"] for r in records):
        rows = {(r["history"], r["filters"]): r for r in records if r["option"] == name}
        cells = []
        for kf in configs:
            r = rows.get(kf)
            cells.append(f"{r['act_us']['p50']:.0f} / {r['act_us']['p99']:.0f}" if r and r["act_us"] else "-")
        errs = [r["max_rel_err"] for r in rows.values() if r["act_us"]]
        err = f"{max(errs):.1e}" if errs else "-"
        comp = " / ".join(f"{r['compile_s']:.1f}" for r in rows.values() if r["act_us"]) or "-"
        notes = "; ".join(dict.fromkeys(r["notes"] for r in rows.values() if r["notes"]))
        print(f"| {name} | " + " | ".join(cells) + f" | {err} | {comp} | {notes} |")
    if args.json:
        args.json.write_text(json.dumps({"date": str(datetime.date.today()), "cpu": machine, "core": cpu,
                                         "frames": args.frames, "records": records}, indent=1))


if __name__ == "__main__":
    main()
