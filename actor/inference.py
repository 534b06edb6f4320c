"""Which inference path the actor's policy runs, and why (the start-up log's "inference: ..." line).

Paths, fastest first: "compiled" (po4ao.actor.compiled: the C++ kernel, two calls per frame),
"python" (po4ao.actor.fastpolicy: the same split in torch ops), "reference" (Policy.forward on the
whole state; tests). --device cuda: "cuda" (po4ao.actor.cuda_graph: captured CUDA graphs, fp32)
where torch sees a CUDA device, else the CPU path (and the log says why).
Precision: "fp32", or "bf16" (layer 2 and the history part) where the CPU has it natively.
"""

from __future__ import annotations

from dataclasses import dataclass

from po4ao.common.service.cpu import native_bf16

from . import kernels

# Imported by the actor's options (their --help and check), so this module does not import torch:
# the CUDA path's module is imported when a CUDA device is asked for.
INFERENCE = ("auto", "compiled", "python", "reference")
"""Values of --inference."""
PRECISIONS = ("auto", "fp32", "bf16")
"""Values of --precision."""
DEVICES = ("cpu", "cuda")
"""Values of --device."""


@dataclass(frozen=True)
class InferencePath:
    """The chosen path (what PO4AOController builds) and the reason, for the log and the status."""

    kind: str
    """compiled | python | reference | cuda."""
    precision: str
    """fp32 | bf16."""
    why: str
    """Why this path (and not a faster one)."""

    def describe(self, modal: str = "") -> str:
        """E.g. "compiled C++ (bf16 on AMX-BF16), modal filter dense 241x241"."""
        names = {"compiled": "compiled C++", "python": "python fast path", "reference": "reference (Policy.forward)",
                 "cuda": "CUDA graph"}
        out = f"{names[self.kind]} ({self.precision}{', ' + self.why if self.why else ''})"
        return out + (f", {modal}" if modal else "")


def choose(inference: str = "auto", precision: str = "auto", device: str = "cpu") -> InferencePath:
    """The path for these options; ValueError for a request the host cannot serve (bf16 without
    native bf16, compiled without the built kernel, bf16 off the compiled path)."""
    if inference not in INFERENCE or precision not in PRECISIONS or device not in DEVICES:
        raise ValueError(f"unknown inference {inference!r} / precision {precision!r} / device {device!r}")
    cpu_why = ""
    if device == "cuda":
        from .cuda_graph import cuda_device_name

        gpu = cuda_device_name()
        if not gpu:
            cpu_why = "no CUDA device visible to torch: the CPU path"
        elif inference != "auto":
            cpu_why = f"--inference {inference} runs on the CPU: the CPU path"
        elif precision == "bf16":
            raise ValueError("--device cuda runs fp32 only (--precision bf16 is for the CPU's compiled path)")
        else:
            return InferencePath("cuda", "fp32", f"on {gpu}")
    unit = native_bf16()
    if precision == "bf16" and not unit:
        raise ValueError("--precision bf16: this CPU has no native bf16 (no amx_bf16 or avx512_bf16 in /proc/cpuinfo)")
    if inference == "reference":
        if precision == "bf16":
            raise ValueError("--precision bf16 runs on the compiled path only")
        return InferencePath("reference", "fp32", _join(cpu_why, "asked for"))
    if inference in ("auto", "compiled"):
        module, why = kernels.load()
        if module is not None:
            gemm = getattr(module, "gemm_backend", lambda: "")()
            if unit and not getattr(module, "bf16_gemm", lambda: True)():  # torch without MKL's bf16 GEMM
                if precision == "bf16":
                    raise ValueError(f"--precision bf16: the kernel found no bf16 GEMM ({gemm})")
                unit = ""
            bf16 = precision == "bf16" or (precision == "auto" and bool(unit))
            how = f"on {unit}" if bf16 else ("native bf16 not asked for" if unit else "no native bf16 on this CPU")
            return InferencePath("compiled", "bf16" if bf16 else "fp32", _join(cpu_why, how, gemm))
        if inference == "compiled":
            raise ValueError(f"--inference compiled: {why}")
        if precision == "bf16":
            raise ValueError(f"--precision bf16 needs the compiled kernel: {why}")
        return InferencePath("python", "fp32", _join(cpu_why, why))
    if precision == "bf16":
        raise ValueError("--precision bf16 runs on the compiled path only")
    return InferencePath("python", "fp32", _join(cpu_why, "asked for"))


def _join(*parts: str) -> str:
    return "; ".join(p for p in parts if p)
