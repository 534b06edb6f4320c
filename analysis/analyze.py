"""`po4ao analyze`: the paper's telemetry analyses of a run folder, as PNG figures and JSON numbers.

Input (RUN): a run folder written by `po4ao run` (its `telemetry/<label>.h5`, and the learner's
history from `services/learner-po4ao.json` when present), a folder of telemetry .h5 files, or one
telemetry file. Labels are the file names without `.h5` ("integrator", "integrator-g0.60", "po4ao").

Output (default `RUN/analysis/`; for a folder of files `FOLDER/analysis/`; for one file
`FILE_DIR/analysis-<label>/`; `--out` to choose):

- analysis.json       all the numbers (keys: see `po4ao.analysis.analyze.analyze`)
- analysis.md         the Strehl table and the control-law numbers, with the figures
- strehl_table.md     Strehl and relative peak intensity in the paper's table 3 layout
- control_law.npz     C^ of each controller (C_<label>, and C<K>_<label> for the lag-weights fit),
                      the fitted actuators (actuators) and the DM mask (mask)
- modal_variance.png  residual mean square per KL mode and the ratio to the reference
- psd_tip_tilt.png    temporal PSD of tip-tilt (KL modes 0 + 1), all controllers
- psd_mode_<k>.png    temporal PSD of KL mode k, for each --psd-modes k
- mse.png             wavefront mean-squared error per frame (paper appendix)
- control_matrix.png  C^ maps (n x lags n), --lags lags
- lag_weights.png     W(k) / W(0), --weight-lags lags
- eigenvalues.png     eigenvalues of the lag-0 block of C^
- contributions.png   rows of C^ of --actuator for lags 0 and 1, on the DM grid
- learning_curve.png  PO4AO's residual per episode (when a "po4ao" telemetry is present)

All figures of merit are over each file's evaluation window (frames >= its `stats_from`).
The control-law estimate is documented in `po4ao.analysis.control_law`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.common import metrics

from . import control_law as cl
from . import figures
from .compare import check_same_turbulence, is_integrator, jsonable, table_order
from .telemetry_metrics import Telemetry, controller_metrics, load, modal_psd

log = logging.getLogger("po4ao.analysis")

TIP_TILT = (0, 1)
DEFAULT_WEIGHT_LAGS = cl.MAX_LAGS
DEFAULT_PSD_FMIN_HZ = 1.0


class UsageError(ValueError):
    """A problem with the command line or the input paths (exit code 2)."""


def find_telemetry(path: str | Path) -> tuple[dict[str, Path], Path, Path | None]:
    """The telemetry files of RUN: ({label: path}, default output folder, run folder or None)."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix != ".h5":
            raise UsageError(f"{p}: not a telemetry file (.h5)")
        return {p.stem: p}, p.parent / f"analysis-{p.stem}", None
    run_dir = p if (p / "telemetry").is_dir() else None
    folder = p / "telemetry" if run_dir is not None else p
    files = {f.stem: f for f in sorted(folder.glob("*.h5"))}
    if not files:
        raise UsageError(f"{p}: no telemetry files (*.h5) in {folder}")
    return files, p / "analysis", run_dir


def learner_history(run_dir: Path | None, candidate: str = "po4ao") -> list[dict[str, Any]] | None:
    """The learner's per-cycle history from RUN/services/learner-<candidate>.json, if any."""
    if run_dir is None:
        return None
    f = run_dir / "services" / f"learner-{candidate}.json"
    try:
        h = json.loads(f.read_text()).get("history")
    except (OSError, ValueError, AttributeError):
        return None
    return h if isinstance(h, list) else None


def pick_reference(labels: Sequence[str], reference: str) -> str:
    """`reference` if present, else the first integrator-family label, else the first label."""
    if reference in labels:
        return reference
    return next((k for k in labels if is_integrator(k)), labels[0])


def psd_entry(t: Telemetry, modes: tuple[int, ...], fmin_hz: float) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Welch PSD (`modal_psd`) of the sum of `modes` over the evaluation window, and its peak above fmin (f > 0)."""
    f, p = modal_psd(t.eval(t.residual_modes_nm), t.loop_hz, modes)
    sel = np.flatnonzero((f > 0) & (f >= fmin_hz))
    i = int(sel[np.argmax(p[sel])]) if sel.size else None
    return f, p, {"f_hz": f, "psd_nm2_per_hz": p, "peak_hz": None if i is None else float(f[i]),
                  "peak_psd_nm2_per_hz": None if i is None else float(p[i]),
                  "variance_nm2": float(np.sum(p) * (f[1] - f[0])) if len(f) > 1 else None}


def mse_stats(t: Telemetry) -> dict[str, Any]:
    """Wavefront MSE per frame (residual_nm^2) over the evaluation window: mean, median, p95, max [nm^2]."""
    y = t.eval(t.series["residual_nm"]).astype(float) ** 2
    if not y.size:
        return {"frames": 0}
    return {"frames": int(y.size), "mean_nm2": float(np.mean(y)), "median_nm2": float(np.median(y)),
            "p95_nm2": float(np.percentile(y, 95)), "max_nm2": float(np.max(y)),
            "rms_nm": metrics.rms_over_time(t.eval(t.series["residual_nm"]))}


def strehl_table(runs: Mapping[str, Telemetry], per: Mapping[str, Mapping[str, Any]], relative_to: str) -> dict[str, Any]:
    """Paper table 3: target (scenario), method (label), Strehl (max long exposure / max diffraction
    limited), relative peak intensity (the method's peak / `relative_to`'s peak; "-" for that one)."""
    ref_peak = per[relative_to]["peak_intensity"]
    rows = []
    for k, t in runs.items():
        m = per[k]
        rows.append({"target": t.scenario, "method": k, "strehl": m["strehl_1450"], "strehl_percent": 100 * m["strehl_1450"],
                     "peak_intensity": m["peak_intensity"],
                     "relative_peak_intensity": None if k == relative_to or not ref_peak else m["peak_intensity"] / ref_peak})
    wl = next(iter(runs.values())).config().science.wavelength_nm
    md = [f"Strehl values (at {wl:g} nm) and relative peak intensities (relative to {relative_to})", "",
          "| Target | Method | Strehl | relative peak intensity |", "| --- | --- | ---: | ---: |"]
    for r in rows:
        rel = "-" if r["relative_peak_intensity"] is None else f"{r['relative_peak_intensity']:.2f}"
        md.append(f"| {r['target']} | {r['method']} | {r['strehl_percent']:.1f}% | {rel} |")
    return {"relative_to": relative_to, "wavelength_nm": wl, "rows": rows, "markdown": "\n".join(md) + "\n"}


def analyze(telemetry: Mapping[str, str | Path | Telemetry], out_dir: str | Path, *, lags: int = cl.DEFAULT_LAGS,
            weight_lags: int | None = DEFAULT_WEIGHT_LAGS, samples: int | None = cl.DEFAULT_SAMPLES,
            psd_modes: Sequence[int] = (), psd_fmin_hz: float = DEFAULT_PSD_FMIN_HZ, actuator: int | None = None,
            interior_depth: int = 1, rcond: float = cl.DEFAULT_RCOND, solver: str = "auto",
            reference: str = "integrator", candidate: str = "po4ao",
            history: Sequence[Mapping[str, Any]] | None = None, make_figures: bool = True) -> dict[str, Any]:
    """Run every analysis, write analysis.json, analysis.md, strehl_table.md, control_law.npz and the
    PNGs into `out_dir`; return the JSON dict.

    JSON keys
    ---------
    inputs {label: path}, output_dir, options, scenario, loop_hz, labels, reference, candidate,
    same_turbulence (bool) and same_turbulence_problem; controllers {label: controller_metrics};
    modal_variance {n_controlled, reference, per_controller {label: [nm^2 per KL mode]},
    ratio_to_reference {label: reference variance / label variance per mode (the paper's gain)}};
    psd {fmin_hz, series {"tip_tilt" (modes 0+1), "mode_<k>": {modes, controllers {label: f_hz,
    psd_nm2_per_hz, peak_hz, peak_psd_nm2_per_hz, variance_nm2}}}};
    mse {label: frames, mean_nm2, median_nm2, p95_nm2, max_nm2, rms_nm};
    strehl_table {relative_to, wavelength_nm, rows [target, method, strehl, strehl_percent,
    peak_intensity, relative_peak_intensity], markdown};
    control_law_setup {rule, interior_depth, n_actuators, n_fully_illuminated, actuators, actuator,
    lags, weight_lags, samples_requested, rcond, solver}; control_law {label: ControlLaw.stats()
    (lag0_diag_mean, lag0_diag_std, lag0_offdiag_rms, lag_block_rms, lag_ge1_rms, lag_weights,
    eigenvalues {real, imag}, samples, rows, rank, condition_number, ...) + lag_weights_fit};
    control_law_skipped {label: why}; figures {name: file name}; figures_failed; runtime_s.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = {k: v if isinstance(v, Telemetry) else load(v) for k, v in telemetry.items()}
    if not runs:
        raise UsageError("no telemetry to analyze")
    runs = table_order(runs, reference, candidate)
    labels = list(runs)
    ref = pick_reference(labels, reference)
    rel_to = candidate if candidate in runs else ref
    first = runs[ref]
    n_modes = min(t.residual_modes_nm.shape[1] for t in runs.values())
    bad = [m for m in psd_modes if not 0 <= m < n_modes]
    if bad:
        raise UsageError(f"--psd-modes {bad}: KL modes are 0 .. {n_modes - 1}")
    try:
        check_same_turbulence(runs)
        same, problem = True, None
    except ValueError as exc:
        same, problem = False, str(exc)
        log.warning("%s", exc)

    per = {k: controller_metrics(t) for k, t in runs.items()}
    mv = {k: np.asarray(per[k]["modal_variance"], float) for k in labels}
    ratio = {}
    for k in labels:
        if k != ref and mv[k].shape == mv[ref].shape:
            ratio[k] = np.divide(mv[ref], mv[k], out=np.full(mv[k].shape, np.nan), where=mv[k] > 0)

    series = {"tip_tilt": TIP_TILT, **{f"mode_{m}": (int(m),) for m in psd_modes}}
    psd: dict[str, Any] = {}
    curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for name, modes in series.items():
        entries = {}
        curves[name] = {}
        for k, t in runs.items():
            f, p, e = psd_entry(t, modes, psd_fmin_hz)
            entries[k] = e
            curves[name][k] = (f, p)
        psd[name] = {"modes": list(modes), "controllers": entries}

    laws, wlaws, skipped = cl.fit_all(runs, lags=lags, weight_lags=weight_lags, samples=samples,
                                      interior_depth=interior_depth, rcond=rcond, solver=solver)
    setup: dict[str, Any] = {"rule": f"valid actuators whose grid neighbours within {interior_depth} step(s) "
                             "(8-neighbourhood, Chebyshev distance) are all valid",
                             "interior_depth": interior_depth, "lags": lags,
                             "weight_lags": lags if weight_lags is None else weight_lags,
                             "samples_requested": samples, "rcond": rcond, "solver": solver}
    if laws:
        law0 = next(iter(laws.values()))
        if actuator is None:
            actuator = cl.central_actuator(law0.mask, law0.actuators) if law0.n else None
        elif actuator not in set(law0.actuators.tolist()):
            raise UsageError(f"--actuator {actuator} is not a fully illuminated actuator (they are "
                             f"{law0.actuators.tolist()})")
        setup.update(n_actuators=int(law0.mask.sum()), n_fully_illuminated=law0.n,
                     actuators=law0.actuators.tolist(), actuator=actuator)
    control = {k: cl.summary(laws[k], wlaws.get(k)) for k in laws}
    np.savez_compressed(out / "control_law.npz",  # numpy's stubs type **kwds as allow_pickle's bool:
                        **{f"C_{k}": law.C for k, law in laws.items()},  # type: ignore[arg-type]
                        **{f"C{w.lags}_{k}": w.C for k, w in wlaws.items() if w is not laws.get(k)},  # type: ignore[arg-type]
                        actuators=next(iter(laws.values())).actuators if laws else np.zeros(0, int),
                        mask=next(iter(laws.values())).mask if laws else np.zeros((0, 0), bool))

    table = strehl_table(runs, per, rel_to)
    (out / "strehl_table.md").write_text(table["markdown"])

    result: dict[str, Any] = {
        "inputs": {k: str(t.path) for k, t in runs.items()},
        "output_dir": str(out),
        "options": {"lags": lags, "weight_lags": weight_lags, "samples": samples, "psd_modes": list(psd_modes),
                    "psd_fmin_hz": psd_fmin_hz, "actuator": actuator, "interior_depth": interior_depth,
                    "rcond": rcond, "solver": solver, "reference": reference, "candidate": candidate},
        "scenario": first.scenario, "loop_hz": first.loop_hz, "labels": labels, "reference": ref,
        "candidate": candidate if candidate in runs else None,
        "same_turbulence": same, "same_turbulence_problem": problem,
        "controllers": per,
        "modal_variance": {"n_controlled": first.n_controlled, "reference": ref,
                           "per_controller": mv, "ratio_to_reference": ratio},
        "psd": {"fmin_hz": psd_fmin_hz, "series": psd},
        "mse": {k: mse_stats(t) for k, t in runs.items()},
        "strehl_table": table,
        "control_law_setup": setup,
        "control_law": control,
        "control_law_skipped": skipped,
    }

    written: dict[str, str] = {}
    failed: dict[str, str] = {}
    if make_figures:
        cmp_label = rel_to if rel_to != ref else next((k for k in labels if k != ref), ref)
        jobs: list[tuple[str, Any]] = [
            ("modal_variance.png", lambda p: figures.modal_variance_figure(
                {k: mv[k] for k in labels}, p, first.n_controlled, ref, cmp_label)),
            ("psd_tip_tilt.png", lambda p: figures.psd_figure(
                curves["tip_tilt"], p, "Tip-tilt residual PSD (KL modes 0 + 1 summed), evaluation window",
                {k: e["peak_hz"] for k, e in psd["tip_tilt"]["controllers"].items()})),
        ]
        for m in psd_modes:
            name = f"mode_{m}"
            jobs.append((f"psd_{name}.png", lambda p, name=name, m=m: figures.psd_figure(
                curves[name], p, f"Residual PSD of KL mode {m}, evaluation window",
                {k: e["peak_hz"] for k, e in psd[name]["controllers"].items()})))
        jobs.append(("mse.png", lambda p: figures.mse_figure(runs, p)))
        if laws:
            jobs += [("control_matrix.png", lambda p: figures.control_matrix_figure(laws, p)),
                     ("lag_weights.png", lambda p: figures.lag_weights_figure(wlaws, p)),
                     ("eigenvalues.png", lambda p: figures.eigenvalues_figure(laws, p))]
            if actuator is not None:
                jobs.append(("contributions.png", lambda p: figures.contributions_figure(laws, actuator, p)))
        if candidate in runs:
            jobs.append(("learning_curve.png", lambda p: figures.learning_curve_figure(
                runs[candidate], p, runs.get(ref), history, candidate_label=candidate, reference_label=ref)))
        for name, draw in jobs:
            try:
                draw(out / name)
                written[name] = name
            except Exception as exc:  # one figure must not cost the numbers
                log.exception("figure %s failed", name)
                failed[name] = f"{type(exc).__name__}: {exc}"
    result["figures"] = written
    if failed:
        result["figures_failed"] = failed
    result["runtime_s"] = time.perf_counter() - t_start
    result = jsonable(result)
    (out / "analysis.json").write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
    (out / "analysis.md").write_text(_markdown(result))
    return result


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _markdown(r: Mapping[str, Any]) -> str:
    lines = [f"# Telemetry analysis: scenario `{r['scenario']}`", "",
             f"Controllers: {', '.join(f'`{k}`' for k in r['labels'])} (reference `{r['reference']}`). "
             + ("Same turbulence: checked." if r["same_turbulence"] else
                f"NOT the same turbulence: {r['same_turbulence_problem']}"), "",
             "## Strehl and relative peak intensity", "", r["strehl_table"]["markdown"], "## Wavefront MSE per frame", "",
             "| method | mean [nm^2] | median [nm^2] | p95 [nm^2] | tip-tilt PSD peak [Hz] |", "| --- | ---: | ---: | ---: | ---: |"]
    tt = r["psd"]["series"]["tip_tilt"]["controllers"]
    for k, m in r["mse"].items():
        lines.append(f"| {k} | {_fmt(m.get('mean_nm2'), '.4g')} | {_fmt(m.get('median_nm2'), '.4g')} | "
                     f"{_fmt(m.get('p95_nm2'), '.4g')} | {_fmt(tt[k]['peak_hz'], '.2f')} |")
    s = r["control_law_setup"]
    lines += ["", "## Linear control law C^ = H^s H^+ (paper section 5)", "",
              f"Fully illuminated actuators ({s['rule']}): {s.get('n_fully_illuminated', '-')} of "
              f"{s.get('n_actuators', '-')}; {s['lags']} lags, lag weights from a {s['weight_lags']}-lag fit; "
              f"rcond {s['rcond']:g}.", "",
              "| method | samples | lag-0 diagonal mean | lag-0 diagonal std | lag-0 off-diagonal rms | lag>=1 rms "
              "| W(1) | rank / columns | condition | fit residual |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for k, c in r["control_law"].items():
        w = c.get("lag_weights_fit", c)["lag_weights"]
        lines.append(f"| {k} | {c['samples']} | {_fmt(c['lag0_diag_mean'], '.4f')} | {_fmt(c['lag0_diag_std'], '.2e')} | "
                     f"{_fmt(c['lag0_offdiag_rms'], '.2e')} | {_fmt(c['lag_ge1_rms'], '.2e')} | "
                     f"{_fmt(w[1] if len(w) > 1 else None, '.2e')} | {_fmt(c['rank'], '.1f')} / {c['columns']} | "
                     f"{_fmt(c['condition_number'], '.3g')} | {_fmt(c['relative_residual'], '.2e')} |")
    for k, why in r.get("control_law_skipped", {}).items():
        lines.append(f"\n`{k}`: no estimate ({why})")
    lines += ["", "## Figures", ""]
    lines += [f"![{n}]({f})\n" for n, f in r["figures"].items()]
    for n, err in r.get("figures_failed", {}).items():
        lines.append(f"Figure {n} failed: {err}\n")
    return "\n".join(lines).rstrip() + "\n"


def _lags(text: str) -> int:
    v = int(text)
    if not 1 <= v <= cl.MAX_LAGS:
        raise argparse.ArgumentTypeError(f"must be in 1 .. {cl.MAX_LAGS}, got {v}")
    return v


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _epilog() -> str:
    """The output part of the module doc, and the exit codes."""
    doc = __doc__ or ""
    start, end = doc.find("Output ("), doc.find("All figures of merit")
    files = doc[start:end] if 0 <= start < end else ""
    return files + "Exit codes: 0 done, 1 a telemetry file could not be analysed, 2 bad arguments or no telemetry.\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="po4ao analyze", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The paper's telemetry analyses of a run (modal variance, temporal PSDs, wavefront MSE per "
                    "frame, Strehl / relative peak intensity table, and the linear control-law estimate "
                    "C^ = H^s H^+ of section 5), as PNG figures and JSON numbers.",
        epilog=_epilog())
    p.add_argument("run", metavar="RUN", help="run folder (with telemetry/<label>.h5), folder of .h5 files, or one .h5 file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: RUN/analysis; see below)")
    p.add_argument("--lags", type=_lags, default=cl.DEFAULT_LAGS,
                   help=f"lags L of the control-law estimate, 1..{cl.MAX_LAGS}: C^ maps, eigenvalues, contribution maps "
                        f"and the block statistics (default {cl.DEFAULT_LAGS}: o_t and o_(t-1), the paper's case)")
    p.add_argument("--weight-lags", type=int, default=DEFAULT_WEIGHT_LAGS, metavar="K",
                   help=f"lags of the second fit that gives the lag weights W(k) (1..{cl.MAX_LAGS}; 0: use the --lags "
                        f"fit; default {DEFAULT_WEIGHT_LAGS}, the paper's)")
    p.add_argument("--samples", type=_positive_int, default=cl.DEFAULT_SAMPLES,
                   help=f"timesteps l of the fit: the last l usable frames of the evaluation window (default "
                        f"{cl.DEFAULT_SAMPLES}, or all if fewer); frames with safe_mode, a missing frame in the "
                        "window or a clamped command are excluded")
    p.add_argument("--actuator", type=int, default=None,
                   help="actuator (index in the actuator vector, row-major over the DM mask) of the contribution maps; "
                        "must be fully illuminated (default: the one nearest the centre)")
    p.add_argument("--interior-depth", type=int, default=1, metavar="D",
                   help="fully illuminated = every grid cell within D steps (8-neighbourhood) is a valid actuator "
                        "(default 1: the 8 neighbours; PAPYRUS: 1 -> 177, 2 -> 121 actuators, paper 124)")
    p.add_argument("--rcond", type=float, default=cl.DEFAULT_RCOND,
                   help=f"relative cut on the singular values of the column-normalised design matrix (default "
                        f"{cl.DEFAULT_RCOND:g})")
    p.add_argument("--solver", choices=("auto", "lstsq", "normal"), default="auto",
                   help="lstsq: numpy.linalg.lstsq (SVD: truncated pseudo-inverse, exact rank); normal: Cholesky normal "
                        "equations with a ridge rcond^2 sigma_max^2 (fast, mostly GEMM); auto: normal (default)")
    p.add_argument("--psd-modes", type=int, nargs="*", default=[], metavar="K",
                   help="KL modes (0 and 1: the tip-tilt pair, in an arbitrary orientation) whose temporal PSD to draw and report besides tip-tilt, "
                        "e.g. --psd-modes 0 1 5")
    p.add_argument("--psd-fmin", type=float, default=DEFAULT_PSD_FMIN_HZ, metavar="HZ",
                   help=f"lowest frequency of the PSD peak search [Hz] (default {DEFAULT_PSD_FMIN_HZ:g}; the DC bin is "
                        "never a peak)")
    p.add_argument("--reference", default="integrator",
                   help="reference label: the modal-variance ratio is reference / controller (default integrator; "
                        "if absent, the first integrator)")
    p.add_argument("--candidate", default="po4ao",
                   help="candidate label: relative peak intensities are relative to it, as in the paper (default "
                        "po4ao; if absent, relative to the reference)")
    p.add_argument("--no-figures", action="store_true", help="numbers only (analysis.json, analysis.md, strehl_table.md)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not (args.weight_lags == 0 or 1 <= args.weight_lags <= cl.MAX_LAGS):
        parser.error(f"--weight-lags must be 0 or in 1 .. {cl.MAX_LAGS}")
    if args.interior_depth < 0:
        parser.error("--interior-depth must be >= 0")
    try:
        files, default_out, run_dir = find_telemetry(args.run)
        out = Path(args.out) if args.out else default_out
        try:
            r = analyze(files, out, lags=args.lags, weight_lags=args.weight_lags or None, samples=args.samples,
                        psd_modes=args.psd_modes, psd_fmin_hz=args.psd_fmin, actuator=args.actuator,
                        interior_depth=args.interior_depth, rcond=args.rcond, solver=args.solver,
                        reference=args.reference, candidate=args.candidate,
                        history=learner_history(run_dir, args.candidate), make_figures=not args.no_figures)
        except UsageError:
            raise
        except (OSError, ValueError, KeyError) as exc:
            print(f"po4ao analyze: error: {exc}", file=sys.stderr)
            return 1
    except UsageError as exc:
        print(f"po4ao analyze: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(_console(r, out))
    return 0


def _console(r: Mapping[str, Any], out: Path) -> str:
    lines = [r["strehl_table"]["markdown"]]
    s = r["control_law_setup"]
    lines.append(f"control law: {s.get('n_fully_illuminated', '-')} fully illuminated actuators of "
                 f"{s.get('n_actuators', '-')}, {s['lags']} lags")
    for k, c in r["control_law"].items():
        lines.append(f"  {k:18s} samples {c['samples']:6d}  lag-0 diagonal {c['lag0_diag_mean']:+.4f} "
                     f"(std {c['lag0_diag_std']:.2e})  off-diagonal rms {c['lag0_offdiag_rms']:.2e}  "
                     f"lag>=1 rms {_fmt(c['lag_ge1_rms'], '.2e')}")
    tt = r["psd"]["series"]["tip_tilt"]["controllers"]
    lines.append("tip-tilt PSD peak: " + ", ".join(f"{k} {_fmt(e['peak_hz'], '.2f')} Hz" for k, e in tt.items()))
    lines.append(f"analysis: {out / 'analysis.json'} ({len(r['figures'])} figures, {r['runtime_s']:.1f} s)")
    return "\n".join(lines)
