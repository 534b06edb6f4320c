"""Plant frames per second for each WFS model, on one core.

    .venv/bin/python benchmarks/plant_fps.py [--scenario papyrus-night2-vega] [--frames 5000] [--decimation 10]

Pins itself to one core and to one BLAS thread, warms up (compiled kernels, caches), then times the
closed loop (internal integrator, noise on) and prints a markdown table row per model.
"""

from __future__ import annotations

import argparse  # noqa: E402
import datetime  # noqa: E402
import os
import time  # noqa: E402

from machine import cpu_name  # noqa: F401 - first: sets one BLAS/numba thread before numpy loads

from po4ao.common import config  # noqa: E402
from po4ao.plant.sim.system import AOSystem  # noqa: E402
from po4ao.plant.stepper import SystemStepper  # noqa: E402


def measure(scenario: str, model: str, frames: int, decimation: int) -> tuple[float, float]:
    # No optical-gain probes: they are not the loop (a probe costs ~2 x n_controlled measurements).
    cfg = config.load(scenario, [f"wfs.model={model}", f"science.decimation={decimation}", "plant.optical_gain_every=0"])
    t0 = time.perf_counter()
    loop = SystemStepper(AOSystem(cfg), frames=frames)
    init_s = time.perf_counter() - t0
    loop.reset()
    for _ in range(200):  # warm-up
        loop.advance(loop.internal_command())
    t0 = time.perf_counter()
    for _ in range(frames):
        loop.advance(loop.internal_command())
    return frames / (time.perf_counter() - t0), init_s


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="papyrus-night2-vega")
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--decimation", type=int, default=10, help="science PSF every N frames")
    p.add_argument("--models", default="fast,diffractive")
    p.add_argument("--cpu", type=int, default=0)
    args = p.parse_args()
    os.sched_setaffinity(0, {args.cpu})
    print(f"# {datetime.date.today()} {cpu_name()}, 1 core (cpu {args.cpu}), scenario {args.scenario}, "
          f"science PSF every {args.decimation} frames")
    print("| WFS model | frames/s | calibration + set-up [s] |")
    print("|---|---|---|")
    for model in args.models.split(","):
        fps, init_s = measure(args.scenario, model, args.frames if model == "fast" else max(args.frames // 5, 500), args.decimation)
        print(f"| {model} | {fps:.0f} | {init_s:.1f} |")


if __name__ == "__main__":
    main()
