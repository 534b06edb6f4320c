"""An experiment's report: summary numbers, PNG figures in `figures/` and `report.md` in the run folder."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from . import control_law as cl
from . import figures
from .compare import compare, jsonable, load_all, table_order
from .telemetry_metrics import Telemetry

log = logging.getLogger("po4ao.analysis")

FIGURES_DIR = "figures"
REPORT_LAGS = 2
"""Lags of the report's control-law estimate (the paper's [o_t; o_(t-1)]): C^ maps, eigenvalues, contributions."""
REPORT_WEIGHT_LAGS = 10
"""Lags of the report's second fit, for the lag weights W(k) (`po4ao analyze` goes to 18 by default;
10 keeps the report of a PAPYRUS run to a few seconds per controller)."""
WINDOW_REASONS = ("held", "safe", "missing", "gap")
"""Why the learner rejects a training window (its `windows_rejected_<reason>` counters), in the report's order."""


def learner_windows(summary: Mapping[str, Any] | None) -> dict[str, int | None]:
    """The learner's rejected training windows from its summary: `windows_rejected` and
    `windows_rejected_<reason>` (WINDOW_REASONS first, then any other reason it reports); None
    for each where the summary lacks it (no learner, or one that does not count them)."""
    summary = summary or {}
    keys = ["windows_rejected", *(f"windows_rejected_{r}" for r in WINDOW_REASONS)]
    keys += sorted(k for k in summary if k.startswith("windows_rejected_") and k not in keys)
    return {k: int(summary[k]) if isinstance(summary.get(k), (int, float)) else None for k in keys}


def write_report(run_dir: str | Path, telemetry: Mapping[str, str | Path | Telemetry],
                 learner_history: Sequence[Mapping[str, Any]] | None = None, meta: Mapping[str, Any] | None = None,
                 reference: str = "integrator", candidate: str = "po4ao",
                 learner_summaries: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Compare the controllers, draw the figures, write `run_dir/report.md`; return the summary.

    Parameters
    ----------
    run_dir : the run folder (figures go to run_dir/figures/)
    telemetry : {label: telemetry.h5 path} ("integrator", "integrator-gX.XX", "po4ao")
    learner_history : the learner's per-cycle records (cycle, version, t_s [s], dynamics_loss,
        policy_loss, cycle_s [s], replay_frames, pretraining), for the learning curve
    meta : free-form protocol facts printed in the report (frames, eval_from, loop, command, ...)
    learner_summaries : {label: that controller's learner summary (services/learner-<label>.json)},
        for its rejected training windows (`learner_windows`); labels without one get None

    Returns
    -------
    The `compare` summary (JSON-serialisable), each controller with its frame accounting
    (answered_frames, held_frames, safe_mode_frames, dropped_frames, injected_drops) and the
    learner's windows_rejected[_<reason>] (None without a learner), plus "figures": {name: path relative to run_dir} and
    "control_law": {label: `control_law.summary` of the 2-lag estimate C^ = H^s H^+ on the fully
    illuminated actuators, with the 10-lag weights under "lag_weights_fit"} (labels without obs /
    command telemetry are left out; see `po4ao.analysis.control_law`).
    Raises ValueError if the runs did not see the same turbulence.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    runs = table_order(load_all(telemetry), reference, candidate)
    summary = compare(runs, reference, candidate)
    fig_dir = run_dir / FIGURES_DIR
    per = summary["controllers"]
    for label, m in per.items():
        m.update(learner_windows((learner_summaries or {}).get(label)))
    first = next(iter(runs.values()))
    try:
        laws, wlaws, skipped = cl.fit_all(runs, lags=REPORT_LAGS, weight_lags=REPORT_WEIGHT_LAGS)
    except Exception:  # the analysis must not cost the summary of a long run
        log.exception("control-law estimate failed")
        laws, wlaws, skipped = {}, {}, {}
    summary["control_law"] = jsonable({k: cl.summary(laws[k], wlaws.get(k)) for k in laws})
    if skipped:
        summary["control_law_skipped"] = skipped
    law0 = next(iter(laws.values()), None)
    actuator = cl.central_actuator(law0.mask, law0.actuators) if law0 is not None and law0.n else None
    jobs: list[tuple[str, str, Callable[[Path], Path]]] = [
        ("psf.png", "Long-exposure PSFs at the science wavelength over the evaluation window (log scale, one colour "
         "scale), with the diffraction-limited PSF; titles give the Strehl ratio.",
         lambda p: figures.psf_figure(runs, {k: per[k]["strehl_1450"] or 0.0 for k in runs}, p)),
        ("modal_variance.png", "Residual mean square per KL mode over the evaluation window (the true residual "
         "projected on the modes)" + (f"; below, {candidate} / {reference}." if reference in runs and candidate in runs else "."),
         lambda p: figures.modal_variance_figure({k: per[k]["modal_variance"] for k in runs}, p, first.n_controlled,
                                                 reference, candidate)),
        ("tilt_psd.png", "Temporal PSD (Welch, fs = loop rate) of the tip-tilt residual, KL modes 0 and 1 summed "
         "(its integral is the tip-tilt variance), evaluation window.",
         lambda p: figures.tilt_psd_figure(runs, p)),
        ("residual_time.png", "Residual rms over the whole run (running rms over 100 frames); the evaluation window "
         "is shaded, the oracle (zero-delay noise-free fit) dashed.",
         lambda p: figures.residual_time_figure(runs, p)),
    ]
    jobs.append(("mse.png", "Wavefront mean-squared error (residual over the pupil, squared) at each frame of the "
                 "evaluation window; dashed: the mean of each controller (paper appendix).",
                 lambda p: figures.mse_figure(runs, p)))
    if laws:
        n_fi = law0.n if law0 is not None else 0
        jobs += [
            ("control_matrix.png", f"Linear control-law estimates C^ = H^s H^+ ({REPORT_LAGS} lags: columns of o_t, "
             f"then of o_(t-1)) on the {n_fi} fully illuminated actuators (8 grid neighbours valid), from the last "
             f"{cl.DEFAULT_SAMPLES} usable frames of the evaluation window (paper section 5).",
             lambda p: figures.control_matrix_figure(laws, p)),
            ("lag_weights.png", f"Lag weights W(k) = sum of C^(i, k n + j)^2 over i, j, normalised by W(0), from a "
             f"{REPORT_WEIGHT_LAGS}-lag estimate.", lambda p: figures.lag_weights_figure(wlaws, p)),
            ("eigenvalues.png", "Eigenvalues of the lag-0 block of C^ (an integrator: -gain on every mode).",
             lambda p: figures.eigenvalues_figure(laws, p)),
        ]
        if actuator is not None:
            jobs.append(("contributions.png", f"Row of C^ of actuator {actuator} (nearest the centre) for lags 0 and 1, "
                         "on the DM grid: the weight of each actuator's measurement in its command.",
                         lambda p: figures.contributions_figure(laws, actuator, p)))
    if candidate in runs:
        jobs.append(("learning_curve.png", f"{candidate} residual per episode vs loop time, by phase (integrator "
                     "warm-up, policy, or guard fallback), with the reference integrator's"
                     + ("; below, the learner's losses vs its wall-clock time." if learner_history else "."),
                     lambda p: figures.learning_curve_figure(runs[candidate], p, runs.get(reference), learner_history,
                                                             candidate_label=candidate, reference_label=reference)))
    written: dict[str, str] = {}
    failed: dict[str, str] = {}
    for name, _caption, draw in jobs:
        try:
            draw(fig_dir / name)
            written[name] = f"{FIGURES_DIR}/{name}"
        except Exception as exc:  # a figure must not cost the summary of a long run
            log.exception("figure %s failed", name)
            failed[name] = f"{type(exc).__name__}: {exc}"
    summary["figures"] = written
    if failed:
        summary["figures_failed"] = failed
    captions = {name: caption for name, caption, _ in jobs}
    (run_dir / "report.md").write_text(_markdown(summary, first, meta or {}, captions, reference, candidate))
    log.info("report written to %s (%d figures)", run_dir / "report.md", len(written))
    return summary


def _fmt(x: Any, spec: str, scale: float = 1.0) -> str:
    return "-" if x is None else format(x * scale, spec)


def _markdown(s: dict[str, Any], first: Telemetry, meta: Mapping[str, Any], captions: Mapping[str, str],
              reference: str, candidate: str) -> str:
    per = s["controllers"]
    eval_s = s["eval_frames"] / s["loop_hz"] if s["loop_hz"] else float("nan")
    lines = [f"# PO4AO experiment: scenario `{s['scenario']}`", "", "## Protocol", ""]
    lines.append(
        f"Every controller ran on the same turbulence (scenario `{s['scenario']}`, plant seed {s['seed']}, "
        f"checked: same config, frames and open-loop residual): {s['frames']} frames at {s['loop_hz']:g} Hz, "
        f"loop delay {s['delay_frames']} frames. Figures of merit are taken over the evaluation window, frames "
        f">= {s['stats_from']} ({s['eval_frames']} frames, {eval_s:.1f} s of loop time); Strehl and peak "
        f"intensity from the long-exposure PSF at {first.config().science.wavelength_nm:g} nm over that window. "
        f"Controllers: {', '.join(f'`{k}`' for k in per)}.")
    if meta:
        lines += [""] + [f"- {k}: `{v}`" if "command" in str(k).lower() or "cmd" in str(k).lower() else f"- {k}: {v}"
                         for k, v in meta.items()]
    lines += ["", "## Results", "",
              "| method | Strehl at 1450 nm [%] | peak intensity [fraction of flux] | relative peak intensity "
              f"(to {candidate}) | residual [nm rms] | tip-tilt [nm rms] | safe-mode frames |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for k, m in per.items():
        rel = "-" if k == candidate else _fmt(m.get("relative_peak_intensity"), ".2f")
        lines.append(f"| {k} | {_fmt(m['strehl_1450'], '.1f', 100)} | {_fmt(m['peak_intensity'], '.4f')} | {rel} | "
                     f"{_fmt(m['residual_nm_rms'], '.1f')} | {_fmt(m['tip_tilt_nm_rms'], '.1f')} | {m['safe_mode_frames_eval']} |")
    lines.append(f"| oracle (fitting floor) | - | - | - | {_fmt(s['oracle_nm_rms'], '.1f')} | - | - |")
    lines += ["", f"Open loop: {_fmt(s['open_loop_nm_rms'], '.1f')} nm rms."]
    if s["gap_closed"] is not None or s["strehl_ratio"] is not None:
        lines.append(
            f"{candidate} vs {reference}: Strehl ratio {_fmt(s['strehl_ratio'], '.2f')}, residual variance ratio "
            f"{_fmt(s['variance_ratio'], '.3f')}, gap closed {_fmt(s['gap_closed'], '.1f', 100)} % of the "
            f"{reference}-to-oracle residual variance.")
    if s.get("best_integrator"):
        lines.append(f"Best integrator of the gain scan: `{s['best_integrator']}` "
                     f"({_fmt(per[s['best_integrator']]['residual_nm_rms'], '.1f')} nm rms); {candidate} closes "
                     f"{_fmt(s['gap_closed_vs_best'], '.1f', 100)} % of its gap to the oracle.")
    lines += ["", "What drove the DM over the whole run (the plant's telemetry: answered, the controller's command "
              "for the frame, the actor's or, in an in-plant run, the plant's own integrator's; "
              "an earlier one held after a missed tick or a dropped command, the plant's integrator in safe mode; "
              "dropped: ticks a live actor missed and commands fault injection discarded, injected: those "
              "discarded) and the training windows the learner rejected (a frame in it held, safe, missing, or "
              "a gap in its frames):", "",
              "| method | answered | held | safe mode | dropped | injected | windows rejected | "
              + " | ".join(f"rejected: {r}" for r in WINDOW_REASONS) + " |",
              "| --- |" + " ---: |" * (6 + len(WINDOW_REASONS))]
    for k, m in per.items():
        cells = [m.get(c) for c in ("answered_frames", "held_frames", "safe_mode_frames", "dropped_frames", "injected_drops",
                                     "windows_rejected", *(f"windows_rejected_{r}" for r in WINDOW_REASONS))]
        lines.append(f"| {k} | " + " | ".join("-" if c is None else str(c) for c in cells) + " |")
    lat = [(k, m) for k, m in per.items() if "latency_us_p50" in m or m.get("dropped_frames") is not None]
    if lat:
        lines += ["", "Loop timing as the plant measured it (obs published -> command taken), over the whole run "
                  "and over the evaluation window:", "",
                  "| method | latency p50 [us] | latency p99 [us] | dropped frames | window p50 / p99 / max [us] "
                  "| window dropped / frames |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
        lines += [f"| {k} | {_fmt(m.get('latency_us_p50'), '.0f')} | {_fmt(m.get('latency_us_p99'), '.0f')} | "
                  f"{m.get('dropped_frames', '-')} | {_fmt(m.get('window_latency_us_p50'), '.0f')} / "
                  f"{_fmt(m.get('window_latency_us_p99'), '.0f')} / {_fmt(m.get('window_latency_us_max'), '.0f')} | "
                  f"{m.get('window_dropped_frames', '-')} / {m.get('window_frames', '-')} |" for k, m in lat]
    law = s.get("control_law") or {}
    if law:
        c0 = next(iter(law.values()))
        lines += ["", "## Linear control law", "",
                  f"C^ = H^s H^+ with a_t = v_t - leak v_(t-1) and [o_t; o_(t-1)], on the {c0['n_fully_illuminated']} "
                  f"fully illuminated actuators of {c0['n_actuators']} (paper section 5; `po4ao analyze` for more lags).", "",
                  "| method | samples | lag-0 diagonal mean | lag-0 diagonal std | lag-0 off-diagonal rms | lag-1 rms | "
                  "W(1) | condition |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for k, c in law.items():
            w = c.get("lag_weights_fit", c)["lag_weights"]
            lines.append(f"| {k} | {c['samples']} | {_fmt(c['lag0_diag_mean'], '.4f')} | {_fmt(c['lag0_diag_std'], '.2e')} | "
                         f"{_fmt(c['lag0_offdiag_rms'], '.2e')} | {_fmt(c['lag_ge1_rms'], '.2e')} | "
                         f"{_fmt(w[1] if len(w) > 1 else None, '.2e')} | {_fmt(c['condition_number'], '.3g')} |")
    lines += ["", "## Figures", ""]
    for name, rel in s["figures"].items():
        lines += [f"![{name}]({rel})", "", f"*{captions[name]}*", ""]
    for name, err in s.get("figures_failed", {}).items():
        lines += [f"Figure {name} failed: {err}", ""]
    return "\n".join(lines).rstrip() + "\n"
