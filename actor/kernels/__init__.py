"""The actor's compiled policy kernel (policy_kernel.cpp): built ahead of time, loaded at start-up.

`./scripts/setup` builds it (`python -m po4ao.actor.kernels --build`, g++ and ninja, about a minute)
into `<sys.prefix>/var/po4ao-kernels/` (the venv; `PO4AO_KERNEL_DIR` overrides it). `load()` imports
the built module, or says why it cannot (not built, built from other sources or another torch, no
compiler at build time): the actor then runs the Python fast path. The build is not -march=native:
the GEMMs are MKL's, looked up in the process at run time (`gemm_backend()` names them; MKL picks
AMX / AVX-512 / AVX2), the other loops are built for AVX-512, AVX2 and baseline x86-64 and chosen
when loaded, so one build runs on any x86-64 host.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

NAME = "po4ao_policy_kernel"
SOURCES = (Path(__file__).with_name("policy_kernel.cpp"),)

_loaded: tuple[ModuleType | None, str] | None = None


def build_dir() -> Path:
    """Where the built module lives (per torch version)."""
    import torch

    root = os.environ.get("PO4AO_KERNEL_DIR")
    base = Path(root) if root else Path(sys.prefix) / "var" / "po4ao-kernels"
    return base / f"torch-{torch.__version__}"


def source_hash() -> str:
    """sha256 of the sources and the torch version: what a built module must carry to be loaded."""
    import torch

    h = hashlib.sha256(torch.__version__.encode())
    for src in SOURCES:
        h.update(src.read_bytes())
    return "h" + h.hexdigest()[:16]


def build(verbose: bool = False) -> Path:
    """Compile the kernel (raises on failure) and return its directory."""
    from torch.utils import cpp_extension

    out = build_dir()
    out.mkdir(parents=True, exist_ok=True)
    cpp_extension.load(NAME, [str(s) for s in SOURCES], build_directory=str(out), verbose=verbose,
                       extra_cflags=["-O3", f"-DPO4AO_SOURCE_HASH={source_hash()}"], with_cuda=False)
    return out


def load() -> tuple[ModuleType | None, str]:
    """(the module, "") or (None, why not); imported once per process."""
    global _loaded
    if _loaded is None:
        _loaded = _load()
    return _loaded


def _load() -> tuple[ModuleType | None, str]:
    import torch  # noqa: F401 - its libraries first: the module links against them

    so = build_dir() / f"{NAME}{importlib.machinery.EXTENSION_SUFFIXES[-1]}"
    so = so if so.exists() else build_dir() / f"{NAME}.so"
    if not so.exists():
        return None, f"extension not built ({build_dir()} has none: run ./scripts/setup)"
    try:
        spec = importlib.util.spec_from_file_location(NAME, so)
        if spec is None or spec.loader is None:
            raise ImportError(f"no loader for {so}")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except Exception as exc:  # an ABI or a loader error: the Python path still runs
        return None, f"extension failed to load ({type(exc).__name__}: {exc})"
    if getattr(module, "SOURCE_HASH", None) != source_hash():
        return None, "extension built from other sources or another torch (run ./scripts/setup)"
    return module, ""
