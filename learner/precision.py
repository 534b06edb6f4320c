"""The learner's arithmetic precision: fp32, or bf16 autocast where the hardware runs bf16 natively.

bf16 is on by default ("auto") only where it is native: a CPU with AMX-BF16 or AVX512-BF16 (the
/proc/cpuinfo flags `amx_bf16`, `avx512_bf16`), or a CUDA device torch reports bf16 support for.
Elsewhere bf16 is emulated and slower than fp32, so "auto" keeps fp32. The master weights, the
optimiser state and the losses stay fp32 in either mode.
"""

from __future__ import annotations

from po4ao.common.service.cpu import NATIVE_BF16_FLAGS, cpu_flags

PRECISIONS = ("auto", "fp32", "bf16")
"""Values of --precision."""
def resolve_precision(choice: str, device: str, flags: set[str] | None = None) -> tuple[str, str]:
    """(precision "fp32" | "bf16", why) for --precision `choice` on `device` ("cpu" | "cuda")."""
    if choice not in PRECISIONS:
        raise ValueError(f"precision {choice!r} is not one of {', '.join(PRECISIONS)}")
    if device.startswith("cuda"):
        import torch

        native = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        where = "the CUDA device " + ("supports bf16" if native else "lacks native bf16")
    else:
        found = sorted(set(NATIVE_BF16_FLAGS) & (cpu_flags() if flags is None else flags))
        native = bool(found)
        where = f"the CPU has {', '.join(found)}" if found else f"the CPU has none of {', '.join(NATIVE_BF16_FLAGS)}"
    if choice == "auto":
        return ("bf16" if native else "fp32"), f"auto: {where}"
    return choice, f"asked for{'' if native or choice == 'fp32' else ' (emulated, slow)'}; {where}"
