"""`python -m po4ao.actor.kernels --build`: compile the actor's policy kernel (see the package docstring)."""

from __future__ import annotations

import argparse
import sys
import time

from . import build, load


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split(":")[0])
    p.add_argument("--build", action="store_true", help="compile the kernel into its build directory")
    p.add_argument("--verbose", action="store_true", help="show the compiler's output")
    args = p.parse_args()
    if args.build:
        t0 = time.perf_counter()
        out = build(verbose=args.verbose)
        print(f"built {out} in {time.perf_counter() - t0:.0f} s")
    module, why = load()
    print("kernel: " + ("loads" if module is not None else why))
    return 0 if module is not None else 1


if __name__ == "__main__":
    sys.exit(main())
