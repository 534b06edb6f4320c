"""The plant's physics held against OOPAO: closed-loop integrator residuals of the native plant's fast
and diffractive models and of the OOPAO backend on one PAPYRUS-like configuration, their interaction
matrices' singular values, and (`--fps`) each model's frames per second.

    .venv/bin/python benchmarks/oopao_crosscheck.py [--seeds 1,2,3] [--frames 800] [--discard 200]
        [--points 0.10:0.2,0.10:0.4,0.10:0.6,0.05:0.4] [--models fast,diffractive,oopao]
        [--json PATH] [--figure PATH] [--fps] [--from-json A.json,B.json] [--set section.key=value ...]

1. One config for all three models: `nominal` with the `CROSSCHECK` overrides (OOPAO's PAPYRUS-like
   model: D = 1.52 m, 64-sample pupil, 16x16 pyramid, modulation 5 lambda/D on 16 points, 17x17 DM
   over 16 pitches, coupling 0.36, 209 KL modes, noise off, 2-frame delay, no leak, PAPYRUS's
   5-layer profile, L0 = 30 m), plus `wfs.model` or `plant.backend = "oopao"`, r0 and gain per point.
2. Each model is built once per r0 by `po4ao.plant.backends.build_system` (its own KL basis and
   push-pull calibration); each (gain, seed) is a `run_standalone` closed loop on the plant's internal
   integrator, `--frames` frames from `reset(plant.seed)`, the residual taken over frames
   `--discard` .. `--frames`. Seeds are the same for every model, but each model draws its own phase
   screens from a seed (OOPAO's generator is not ours): hence several seeds and the rms over them.
3. After each run, the sensor's optical gain on that run's last residual: push-pull of a few KL modes
   (at the calibration amplitude) around the residual, reconstructed, over the same push-pull on a flat
   wavefront (1 by construction of the calibration): the pyramid's sensitivity loss in closed loop.
4. The calibration's interaction matrix (slopes per nm of each controlled mode) of each model: its
   singular values (spectra normalised by the largest: a figure), condition number and median.

Prints markdown tables (residuals, optical gains, singular values, and frames/s with `--fps`);
`--json` is rewritten after every run, so a cut-short run keeps what it did; `--from-json` merges
the records of several runs (e.g. native and OOPAO run in parallel) and prints their tables.
"""

from __future__ import annotations

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from machine import cpu_name  # noqa: F401 - first: sets one BLAS/numba thread before numpy loads

from po4ao.common import config as config_mod  # noqa: E402
from po4ao.common.config import ARCSEC  # noqa: E402
from po4ao.common.service.options import add_options, options_from_args  # noqa: E402
from po4ao.plant.backends import build_system  # noqa: E402
from po4ao.plant.optical_gains import optical_gains  # noqa: E402
from po4ao.plant.stepper import SystemStepper, run_standalone  # noqa: E402

log = logging.getLogger("oopao_crosscheck")

SCENARIO = "nominal"
CROSSCHECK = (
    "telescope.diameter_m=1.52", "telescope.central_obstruction=0.0", "telescope.n_pupil_px=64",
    "wfs.n_sub=16", "wfs.modulation_lambda_over_d=5.0", "wfs.n_modulation_points=32", "wfs.noise=false",
    "dm.n_act_across=17", "dm.n_valid=241", "dm.pupil_pitches=16.0", "dm.coupling=0.36",
    "control.n_controlled_modes=209", "control.leak=1.0", "loop.delay_frames=2", "loop.loop_hz=500.0",
    "atmosphere.L0_m=30.0", "atmosphere.cn2_fractions=[0.45, 0.1, 0.1, 0.25, 0.1]",
    "atmosphere.wind_speed_m_s=[5.0, 4.0, 8.0, 10.0, 2.0]",
    "atmosphere.wind_direction_deg=[0.0, 72.0, 144.0, 216.0, 288.0]",
    "science.decimation=100",
)
"""OOPAO's PAPYRUS-like model as `--set` overrides on `nominal` (no vibrations there)."""

MODELS = ("convolutional", "fast", "diffractive", "oopao")
PROBE_MODES = (0, 1, 4, 19, 49, 99, 149, 199)
"""KL modes (0-based) whose optical gain is probed after each run."""


@dataclass
class CrosscheckOptions:
    """What to run."""

    seeds: str = "1,2,3"
    """plant.seed values, the same for every model (comma-separated; with --from-json: the seeds kept)."""
    frames: int = 800
    """Closed-loop frames per run (0: no cross-check, e.g. --fps alone) [frames]."""
    discard: int = 200
    """First frames of each run left out of its residual (the loop's convergence) [frames]."""
    points: str = "0.10:0.2,0.10:0.4,0.10:0.6,0.05:0.4"
    """Points r0:gain (r0 at 500 nm [m], integrator gain [-]), comma-separated."""
    models: str = ",".join(MODELS)
    """Models: fast and diffractive (native plant), oopao (OOPAO backend), comma-separated."""
    json: Path | None = None
    """Write the records here, rewritten after every run [path]."""
    figure: Path | None = None
    """Write the normalised singular-value spectra here (PNG) [path]."""
    fps: bool = False
    """Then time each model's closed loop on one core, one model after the other, first point's config."""
    fps_seconds: float = 20.0
    """Timed closed loop per model with --fps, after 20 warm-up frames [s]."""
    cpu: int = 0
    """The core --fps pins itself to."""
    from_json: str = ""
    """Run nothing: merge these records (comma-separated JSON paths) and print their tables."""
    progress: bool = True
    """Show a progress bar (frames of all runs)."""
    overrides: list[str] = field(default_factory=list, metadata={"flag": "set", "metavar": "KEY=VALUE"})
    """A config override after the cross-check's own (section.key=value)."""


def seeing_of(r0_m: float) -> float:
    """The config's seeing [arcsec] for r0 at 500 nm [m] (r0 = 0.98 lambda / seeing)."""
    return 0.98 * 500e-9 / r0_m / ARCSEC


def config_of(model: str, r0_m: float, gain: float, seed: int, extra: list[str] = ()) -> config_mod.Config:
    """The cross-check's config for one model and point."""
    which = ['plant.backend="oopao"'] if model == "oopao" else ['plant.backend="native"', f'wfs.model="{model}"']
    return config_mod.load(SCENARIO, [*CROSSCHECK, *which, f"atmosphere.seeing_arcsec={seeing_of(r0_m)!r}",
                                      f"control.gain={gain!r}", f"plant.seed={seed}", *extra])


def spectrum(system: Any) -> dict[str, Any]:
    """Singular values of the calibration's interaction matrix [slopes per nm], and its column norms."""
    D = system.calibration.interaction_matrix
    sv = np.linalg.svd(D, compute_uv=False)
    return {"sv": sv.tolist(), "column_norm": np.linalg.norm(D, axis=0).tolist(), "n_slopes": int(D.shape[0])}


def theory(system: Any) -> dict[str, float]:
    """Von Karman theory on the native plant's pupil: the open loop's piston-free rms and the fitting
    error of the controlled modes (the oracle's expectation) [nm]."""
    from po4ao.plant.sim.atmosphere import R0_WAVELENGTH_M
    from po4ao.plant.sim.modal_basis import pupil_phase_covariance

    a, mask = system.cfg.atmosphere, system.pupil.mask
    C = pupil_phase_covariance(mask, system.pupil.pixel_m, a.r0_m, a.L0_m) * (R0_WAVELENGTH_M / (2 * math.pi) * 1e9) ** 2
    n = C.shape[0]
    modes = system.dm.influence_matrix() @ system.calibration.controlled_basis  # (n_pupil, n_ctrl) [m per nm]
    q, _ = np.linalg.qr(np.column_stack([np.ones(n), modes]))  # piston + the controlled modes
    open_var = np.trace(C) / n - C.sum() / n**2
    fit_var = (np.trace(C) - np.sum(q * (C @ q))) / n
    return {"open_loop_nm": float(np.sqrt(open_var)), "fitting_nm": float(np.sqrt(max(fit_var, 0.0)))}


def parse_points(text: str) -> list[tuple[float, float]]:
    pts = []
    for item in text.split(","):
        r0, _, g = item.partition(":")
        pts.append((float(r0), float(g)))
    return pts


class Records:
    """The runs so far, written to JSON after each."""

    def __init__(self, path: Path | None, meta: dict[str, Any]):
        self.path = path
        self.data: dict[str, Any] = {"meta": meta, "runs": [], "calibration": {}, "fps": {}}

    def save(self) -> None:
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.data, indent=1) + "\n")
            tmp.replace(self.path)


def crosscheck(opts: CrosscheckOptions, rec: Records) -> None:
    seeds = [int(s) for s in opts.seeds.split(",")]
    points = parse_points(opts.points)
    models = opts.models.split(",")
    by_r0: dict[float, list[float]] = {}
    for r0, g in points:
        by_r0.setdefault(r0, []).append(g)
    total = len(models) * len(points) * len(seeds) * opts.frames
    from tqdm import tqdm

    with tqdm(total=total, unit="frame", disable=not opts.progress, mininterval=2.0, file=sys.stderr) as bar:
        for model in models:
            for r0, gains in by_r0.items():
                bar.set_description(f"{model} r0={r0:.2f} building")
                t0 = time.perf_counter()
                system = build_system(config_of(model, r0, gains[0], seeds[0], opts.overrides))
                build_s = time.perf_counter() - t0
                log.info("%s r0=%.2f: built in %.1f s", model, r0, build_s)
                if model not in rec.data["calibration"]:
                    rec.data["calibration"][model] = {"r0_m": r0, "build_s": build_s, **spectrum(system)}
                if model != "oopao" and f"{r0:.3f}" not in rec.data.setdefault("theory", {}):
                    rec.data["theory"][f"{r0:.3f}"] = theory(system)
                n_ctrl = system.calibration.n_controlled
                modes = [k for k in PROBE_MODES if k < n_ctrl]
                for seed in seeds:  # seeds outermost: a run cut short still has every point
                    for g in gains:
                        bar.set_description(f"{model} r0={r0:.2f} g={g} seed {seed}")
                        system.cfg.control.gain, system.cfg.plant.seed = g, seed  # the stepper reads both
                        s = run_standalone(system.cfg, opts.frames, progress=False, stats_from=opts.discard, system=system)
                        og = optical_gains(system, system.last_residual.copy(), modes).tolist()
                        run = {"model": model, "r0_m": r0, "gain": g, "seed": seed, "frames": opts.frames,
                               "discard": opts.discard, "residual_nm": s["residual_nm_rms"],
                               "open_loop_nm": s["open_loop_nm_rms"], "oracle_nm": s["oracle_nm_rms"],
                               "strehl_1450": s["strehl_1450"], "frames_per_s": s["frames_per_s"],
                               "saturation_fraction": s["saturation_fraction"], "probe_modes": modes, "optical_gain": og}
                        rec.data["runs"].append(run)
                        rec.save()
                        log.info("%s r0=%.2f g=%.2f seed %d: residual %.1f nm, open loop %.1f nm, oracle %.1f nm, "
                                 "optical gain (median) %.2f, %.1f frames/s", model, r0, g, seed, run["residual_nm"],
                                 run["open_loop_nm"], run["oracle_nm"], float(np.median(og)), run["frames_per_s"])
                        bar.update(opts.frames)
                del system


def time_fps(opts: CrosscheckOptions, rec: Records) -> None:
    """Each model's closed loop (internal integrator), one model after the other on one pinned core."""
    os.sched_setaffinity(0, {opts.cpu})
    r0, g = parse_points(opts.points)[0]
    seed = int(opts.seeds.split(",")[0])
    for model in opts.models.split(","):
        t0 = time.perf_counter()
        system = build_system(config_of(model, r0, g, seed, opts.overrides))
        build_s = time.perf_counter() - t0
        loop = SystemStepper(system)
        loop.reset()
        for _ in range(20):  # warm-up (compiled kernels, caches) and out of the first frames' transient
            loop.advance(loop.internal_command())
        n, t0 = 0, time.perf_counter()
        while n < 20 or time.perf_counter() - t0 < opts.fps_seconds:
            loop.advance(loop.internal_command())
            n += 1
        fps = n / (time.perf_counter() - t0)
        rec.data["fps"][model] = {"frames_per_s": fps, "frames": n, "build_s": build_s, "r0_m": r0, "gain": g}
        rec.save()
        log.info("%s: %.1f frames/s (%d frames), built in %.1f s", model, fps, n, build_s)
        del system, loop


# -- tables ------------------------------------------------------------------------------------------------

NAMES = {"convolutional": "convolutional", "fast": "fast", "diffractive": "diffractive", "oopao": "OOPAO"}


def _rms(x: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def point_table(data: dict[str, Any]) -> str:
    """Residual per model and point (rms over seeds, seeds' range), ratios to OOPAO, open loop, oracle."""
    runs = data["runs"]
    models = [m for m in MODELS if any(r["model"] == m for r in runs)]
    points = sorted({(r["r0_m"], r["gain"]) for r in runs}, key=lambda p: (-p[0], p[1]))
    head = ["r0 [m]", "gain"] + [f"{NAMES[m]} [nm]" for m in models]
    others = [m for m in models if m != "oopao"] if "oopao" in models else []
    head += [f"{NAMES[m]} / OOPAO" for m in others]
    head += ["open loop " + " / ".join(NAMES[m] for m in models) + " [nm]", "oracle " + " / ".join(NAMES[m] for m in models) + " [nm]",
             "theory: open loop / fitting [nm]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r0, g in points:
        sel = {m: [r for r in runs if r["model"] == m and r["r0_m"] == r0 and r["gain"] == g] for m in models}
        res = {m: _rms([r["residual_nm"] for r in sel[m]]) if sel[m] else math.nan for m in models}
        cells = [f"{r0:.2f}", f"{g:.3g}"]
        for m in models:
            v = [r["residual_nm"] for r in sel[m]]
            cells.append(f"{res[m]:.1f} ({min(v):.0f}-{max(v):.0f})" if v else "-")
        for m in others:
            cells.append(f"{res[m] / res['oopao']:.2f}" if sel[m] and sel["oopao"] else "-")
        cells.append(" / ".join(f"{_rms([r['open_loop_nm'] for r in sel[m]]):.0f}" if sel[m] else "-" for m in models))
        cells.append(" / ".join(f"{_rms([r['oracle_nm'] for r in sel[m]]):.1f}" if sel[m] else "-" for m in models))
        th = data.get("theory", {}).get(f"{r0:.3f}")
        cells.append(f"{th['open_loop_nm']:.0f} / {th['fitting_nm']:.1f}" if th else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gain_table(data: dict[str, Any]) -> str:
    """The optical gain per probed mode, model and point (mean over seeds)."""
    runs = data["runs"]
    if not runs:
        return ""
    modes = runs[0]["probe_modes"]
    models = [m for m in MODELS if any(r["model"] == m for r in runs)]
    points = sorted({(r["r0_m"], r["gain"]) for r in runs}, key=lambda p: (-p[0], p[1]))
    head = ["r0 [m]", "gain", "model"] + [f"mode {k + 1}" for k in modes]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r0, g in points:
        for m in models:
            sel = [r["optical_gain"] for r in runs if r["model"] == m and r["r0_m"] == r0 and r["gain"] == g]
            if sel:
                mean = np.mean(sel, axis=0)
                lines.append("| " + " | ".join([f"{r0:.2f}", f"{g:.3g}", NAMES[m]] + [f"{x:.2f}" for x in mean]) + " |")
    return "\n".join(lines)


def sv_table(data: dict[str, Any]) -> str:
    """Condition numbers and median singular values (raw and normalised), ratios to OOPAO's."""
    cal = data["calibration"]
    models = [m for m in MODELS if m in cal]
    ref = cal.get("oopao")
    head = ["model", "slopes", "s_max [1/nm]", "median s [1/nm]", "condition s_max/s_min", "median s / s_max",
            "cond. / OOPAO's", "median (s / s_max) / OOPAO's", "median column norm / OOPAO's"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in models:
        sv = np.asarray(cal[m]["sv"])
        cond, med = sv[0] / sv[-1], float(np.median(sv))
        cells = [NAMES[m], str(cal[m]["n_slopes"]), f"{sv[0]:.3g}", f"{med:.3g}", f"{cond:.1f}", f"{med / sv[0]:.3f}"]
        if ref is not None:
            rs = np.asarray(ref["sv"])
            cells += [f"{cond / (rs[0] / rs[-1]):.2f}", f"{(med / sv[0]) / (np.median(rs) / rs[0]):.2f}",
                      f"{np.median(np.asarray(cal[m]['column_norm']) / np.asarray(ref['column_norm'])):.2f}"]
        else:
            cells += ["-", "-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fps_table(data: dict[str, Any]) -> str:
    fps = data["fps"]
    if not fps:
        return ""
    lines = ["| model | frames/s | timed frames | set-up (KL basis + calibration) [s] |", "|---|---|---|---|"]
    for m in MODELS:
        if m in fps:
            f = fps[m]
            lines.append(f"| {NAMES[m]} | {f['frames_per_s']:.1f} | {f['frames']} | {f['build_s']:.1f} |")
    return "\n".join(lines)


def figure(data: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in MODELS:
        if m in data["calibration"]:
            sv = np.asarray(data["calibration"][m]["sv"])
            ax.semilogy(np.arange(1, len(sv) + 1), sv / sv[0], label=NAMES[m])
    ax.set_xlabel("singular value index")
    ax.set_ylabel("s / s_max")
    ax.set_title("Interaction matrices: normalised singular values (cross-check config)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def merge(paths: list[Path]) -> dict[str, Any]:
    out: dict[str, Any] = {"meta": [], "runs": [], "calibration": {}, "fps": {}}
    for p in paths:
        d = json.loads(p.read_text())
        out["meta"].append(d["meta"])
        out["runs"] += d["runs"]
        out["calibration"].update(d["calibration"])
        out["fps"].update(d["fps"])
        out.setdefault("theory", {}).update(d.get("theory", {}))
    return out


def report(data: dict[str, Any], opts: CrosscheckOptions) -> None:
    runs = data["runs"]
    if runs:
        n_seeds = len({r["seed"] for r in runs})
        print(f"\nClosed-loop residual [nm rms, over frames {runs[0]['discard']}..{runs[0]['frames']} of each run], "
              f"rms over {n_seeds} seeds (their range in brackets):\n")
        print(point_table(data))
        print("\nOptical gain (push-pull around the last residual of each run / calibration), mean over seeds:\n")
        print(gain_table(data))
    if data["calibration"]:
        print("\nInteraction matrices [slopes per nm of each KL mode]:\n")
        print(sv_table(data))
    if data["fps"]:
        print("\nFrames/s, one core, one model after the other:\n")
        print(fps_table(data))
    if opts.figure is not None and data["calibration"]:
        figure(data, opts.figure)
        print(f"\nfigure: {opts.figure}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[2:]))
    add_options(p, CrosscheckOptions, title="cross-check")
    opts = options_from_args(p.parse_args(argv), CrosscheckOptions)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    for name in ("po4ao", "numba"):
        logging.getLogger(name).setLevel(logging.WARNING)
    if opts.from_json:
        data = merge([Path(x) for x in opts.from_json.split(",")])
        keep = {int(x) for x in opts.seeds.split(",")}
        data["runs"] = [r for r in data["runs"] if r["seed"] in keep]
        report(data, opts)
        return 0
    unknown = set(opts.models.split(",")) - set(MODELS)
    if unknown:
        p.error(f"--models: unknown {sorted(unknown)}; choose from {', '.join(MODELS)}")
    meta = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "cpu": cpu_name(),
            "command": " ".join(sys.argv), "scenario": SCENARIO, "overrides": [*CROSSCHECK, *opts.overrides],
            "seeds": opts.seeds, "frames": opts.frames, "discard": opts.discard, "points": opts.points}
    rec = Records(opts.json, meta)
    print(f"# {meta['date']} {meta['cpu']}: scenario {SCENARIO} --set {' '.join(meta['overrides'])}; "
          f"seeds {opts.seeds}, {opts.frames} frames per run, first {opts.discard} discarded", flush=True)
    if opts.frames > 0:
        crosscheck(opts, rec)
    if opts.fps:
        time_fps(opts, rec)
    report(rec.data, opts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
