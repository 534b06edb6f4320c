"""What the CPU offers, read once from /proc/cpuinfo: the flags that decide the fast paths.

The actor's compiled inference and the learner's training pick bf16 only where the CPU runs it
natively (AMX-BF16 tiles or AVX512-BF16 dot products); elsewhere bf16 is emulated and slower than
fp32. Nothing here assumes a feature: a flag that is absent (or no /proc/cpuinfo) means "no".
"""

from __future__ import annotations

import functools
import platform

NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
"""/proc/cpuinfo flags that mean native bf16 arithmetic (either one), fastest first."""
FLAGS_THAT_MATTER = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8", "amx_tile")
"""The flags recorded with every benchmark result and named in the logs."""


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The first CPU's feature flags (empty where /proc/cpuinfo cannot be read)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@functools.cache
def cpu_model() -> str:
    """The CPU's model name ("unknown CPU" where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def native_bf16(flags: frozenset[str] | set[str] | None = None) -> str:
    """The native bf16 unit ("AMX-BF16", "AVX512-BF16"), or "" where the CPU has none."""
    flags = cpu_flags() if flags is None else flags
    return "AMX-BF16" if "amx_bf16" in flags else "AVX512-BF16" if "avx512_bf16" in flags else ""


def cpu_record() -> dict:
    """{'model': ..., 'flags': [the flags that matter, present]}: what a result file records."""
    flags = cpu_flags()
    return {"model": cpu_model(), "flags": [f for f in FLAGS_THAT_MATTER if f in flags]}
