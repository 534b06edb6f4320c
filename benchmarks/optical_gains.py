"""The pyramid's modal optical gains around a running loop's residual, per scenario and sensor model.

    .venv/bin/python benchmarks/optical_gains.py --scenarios nominal papyrus-night3-alphacas \\
        [--models convolutional diffractive oopao] [--frames 4000] [--every 250] [--json X.json] [--figure og.png]

Each (scenario, model) runs a closed loop on the plant's integrator (control.gain, or --gain) with
`run_standalone` and probes the optical gains of every controlled KL mode every --every frames of the
last half (plant/optical_gains.py: noise-free push-pull around the loop's residual, over the mode's
calibration). Prints the median per mode group; --figure draws the median optical gain per KL mode,
one curve per scenario and model; --json keeps the per-mode medians (rewritten after each run).
Any model runs: the native 'convolutional', 'fast' and 'diffractive' pyramids and the OOPAO backend
('oopao'; slow: ~40 frames/s and ~30 ms per probed measurement on PAPYRUS).
"""

from __future__ import annotations

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from machine import cpu_name  # noqa: F401 - first: sets one BLAS/numba thread before numpy loads

from po4ao.common import config  # noqa: E402
from po4ao.common.metrics import MODE_GROUPS  # noqa: E402
from po4ao.plant.backends import build_system  # noqa: E402
from po4ao.plant.stepper import run_standalone  # noqa: E402


def measure(scenario: str, model: str, frames: int, every: int, gain: float | None, extra: list[str]) -> dict:
    """One closed loop's residual and the median optical gain of every controlled mode over its probes."""
    which = ['plant.backend="oopao"'] if model == "oopao" else [f'wfs.model="{model}"']
    sets = [*which, f"plant.optical_gain_every={every}", *extra]
    if gain is not None:
        sets.append(f"control.gain={gain!r}")
    cfg = config.load(scenario, sets)
    t0 = time.perf_counter()
    system = build_system(cfg)
    build_s = time.perf_counter() - t0
    s = run_standalone(cfg, frames, progress=False, stats_from=frames // 2, system=system)
    return {"scenario": scenario, "model": model, "gain": cfg.control.gain, "frames": frames, "every": every,
            "r0_m": cfg.atmosphere.r0_m, "residual_nm": s["residual_nm_rms"], "open_loop_nm": s["open_loop_nm_rms"],
            "probes": s["optical_gain_probes"], "optical_gain": s["optical_gain"], "groups": s["optical_gain_median"],
            "build_s": build_s, "wall_s": time.perf_counter() - t0}


def table(runs: list[dict]) -> str:
    names = list(MODE_GROUPS)
    lines = ["| scenario | model | r0 [m] | gain | residual [nm] | " + " | ".join(f"{n} (modes {MODE_GROUPS[n][0]}-"
             f"{'' if MODE_GROUPS[n][1] is None else MODE_GROUPS[n][1] - 1})" for n in names) + " | lowest (mode) |",
             "|---|---|---:|---:|---:|" + "---:|" * len(names) + "---:|"]
    for r in runs:
        g = np.asarray(r["optical_gain"])
        lines.append(f"| {r['scenario']} | {r['model']} | {r['r0_m']:.3f} | {r['gain']:.2f} | {r['residual_nm']:.1f} | "
                     + " | ".join(f"{r['groups'][n]:.2f}" for n in names) + f" | {g.min():.2f} ({int(g.argmin())}) |")
    return "\n".join(lines)


def figure(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for r in runs:
        g = np.asarray(r["optical_gain"])
        ax.plot(np.arange(len(g)), g, lw=1.2, label=f"{r['scenario']} ({r['model']}, {r['residual_nm']:.0f} nm)")
    ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("KL mode (0 = tip)")
    ax.set_ylabel("optical gain (median over probes)")
    ax.set_title("Pyramid optical gains around the closed loop's residual")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["nominal"], help="scenario presets")
    p.add_argument("--models", nargs="+", default=["convolutional"], help="convolutional, fast, diffractive, oopao")
    p.add_argument("--frames", type=int, default=4000, help="closed-loop frames per run; probes in the last half")
    p.add_argument("--every", type=int, default=250, help="frames between probes")
    p.add_argument("--gain", type=float, default=None, help="integrator gain (default: the scenario's control.gain)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--json", type=Path, default=None, help="write the records here")
    p.add_argument("--figure", type=Path, default=None, help="write the figure here (PNG)")
    p.add_argument("--from-json", type=Path, default=None, help="run nothing: read these records")
    args = p.parse_args(argv)
    if args.from_json:
        data = json.loads(args.from_json.read_text())
    else:
        data = {"meta": {"date": str(datetime.date.today()), "cpu": cpu_name(), "command": " ".join(sys.argv)}, "runs": []}
        for scenario in args.scenarios:
            for model in args.models:
                r = measure(scenario, model, args.frames, args.every, args.gain, args.set)
                data["runs"].append(r)
                print(f"{scenario} {model}: residual {r['residual_nm']:.1f} nm, optical gains "
                      + ", ".join(f"{k} {v:.2f}" for k, v in r["groups"].items()) + f" ({r['wall_s']:.0f} s)",
                      file=sys.stderr, flush=True)
                if args.json:
                    args.json.parent.mkdir(parents=True, exist_ok=True)
                    args.json.write_text(json.dumps(data, indent=1) + "\n")
    print(f"# {data['meta']['date']} {data['meta']['cpu']}: `{data['meta']['command']}`")
    print(table(data["runs"]))
    if args.figure:
        figure(data["runs"], args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
