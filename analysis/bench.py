"""The controller benchmark's tables and figures: `bench.json`, `bench.md` and `figures/` of a bench folder.

A bench is one `po4ao run`-style run folder per scenario and plant seed, each with the same
controllers on identical turbulence (`po4ao.compose.bench`). Per scenario, each controller's row
holds, over the evaluation window (the last frames of every run), averaged over the seeds:

- residual [nm rms] and Strehl at the science wavelength, from the run's `summary.json`;
- the residual variance ratio to the best linear controller: the lowest residual of the integrator
  at the reference gain (0.4 by default), the best gain of the scan, modal gains and the predictor,
  picked per seed (same turbulence);
- the gap closed to the oracle, (r_ref^2 - r^2) / (r_ref^2 - r_oracle^2): the share of the reference's
  residual variance above the oracle's that the controller removes, against the reference integrator
  and against the best linear one;
- for PO4AO, the frames to beat the best linear controller: both ran on the same turbulence, so
  episode by episode (the same frames), the first frame of the earliest episode from which PO4AO's
  residual stays below the best linear controller's residual of that episode to the end of the run
  (None, "not within the run", where its last episode is not below; None with a reason, "-", where
  there is nothing to compare: no linear controller or no telemetry);
- the Strehl ratio to the reference integrator, and for PO4AO the paper's on-sky ratio beside it.

The paper: Nousiainen et al., "On-sky demonstration of reinforcement learning for adaptive optics
control" (PO4AO on PAPYRUS at OHP), table 3.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from po4ao.common import config as config_mod
from po4ao.common import metrics
from po4ao.common.metrics import MODE_GROUPS

from . import figures
from .compare import best_of, is_integrator, is_linear, jsonable
from .telemetry_metrics import episode_residuals, load

log = logging.getLogger("po4ao.analysis")

REFERENCE = "integrator"
CANDIDATE = "po4ao"
BEST_GAIN = "best-gain"
LINEAR_ROWS = (REFERENCE, BEST_GAIN, "modal-gains", "predictive")
"""The bench's linear controllers (rows), in table order."""
ROWS = (*LINEAR_ROWS, CANDIDATE)
"""Every row of a scenario's table, in order (the bench's controller names)."""
METRICS = ("residual_nm_rms", "strehl_1450", "variance_ratio_best_linear", "gap_closed_integrator",
           "gap_closed_best_linear", "strehl_ratio_integrator", "frames_to_beat")
"""A row's numbers, each averaged over the seeds."""
VARIANCE_AIM = 0.7
"""PO4AO's aimed residual variance ratio to the best linear controller [-]."""
GAP_AIM = 0.6
"""PO4AO's aimed gap closed to the oracle against the integrator at 0.4 [-]."""
FIGURES_DIR = "figures"


@dataclass(frozen=True)
class OnSky:
    """One on-sky comparison of the paper (table 3): long-exposure Strehl of PO4AO and of the
    integrator it ran against, and the integrator's relative peak intensity (its peak / PO4AO's)."""

    night: str
    target: str
    strehl_po4ao: float
    """[-]"""
    strehl_integrator: float
    """[-]"""
    relative_peak_intensity: float
    """[-]"""
    integrator: str
    """Which integrator it was."""

    @property
    def strehl_ratio(self) -> float:
        """PO4AO / integrator Strehl [-]."""
        return self.strehl_po4ao / self.strehl_integrator


ON_SKY = {
    "papyrus-night1-vega": OnSky("2025-06-18", "Vega", 0.121, 0.105, 0.77, "Python integrator, gain 0.4"),
    "papyrus-night2-vega": OnSky("2025-06-19", "Vega", 0.265, 0.182, 0.74, "Python integrator, gain 0.4"),
    "papyrus-night2-hd177809": OnSky("2025-06-19", "HD 177809", 0.2245, 0.1286, 0.68, "Python integrator, gain 0.4"),
    "papyrus-night2-cygni": OnSky("2025-06-19", "Cygni", 0.189, 0.099, 0.60, "Python integrator, gain 0.4"),
    "papyrus-night3-alphacas": OnSky("2025-09-11", "alpha Cas", 0.133, 0.080, 0.62, "DAO integrator, gain tuned by hand"),
}
"""The paper's on-sky results (table 3) by the scenario that models that night and target."""


@dataclass
class RunResult:
    """What the bench reads of one scenario x seed run folder."""

    scenario: str
    seed: int
    summary: dict[str, Any]
    """The run's summary.json (`po4ao.analysis.compare.compare` + the report's additions)."""
    gains: dict[str, float]
    """{label: control.gain it ran with} [-] (run.json's phases)."""
    episodes: dict[str, dict[str, list[float]]] | None = None
    """{label: its per-episode residual, start [frames] and residual_nm_rms [nm]} of PO4AO and the
    linear controllers whose telemetry was read (None: none)."""
    n_controlled: int | None = None
    """Controlled KL modes [-] (for the figure)."""
    run_dir: str = ""
    """The run folder, relative to the bench folder."""


def frames_to_beat(starts: Sequence[int] | Sequence[float], residuals: Sequence[float], threshold: float | Sequence[float]) -> int | None:
    """The first frame from which a per-episode residual stays below `threshold` to the end.

    Parameters
    ----------
    starts : first frame of each episode [frames], in order
    residuals : residual of each episode [nm rms]
    threshold : the residual to beat [nm rms]: one value, or one per episode (another controller's
        residual over the same frames)

    Returns
    -------
    starts[k] for the earliest episode k with every episode from k on below `threshold`; None when
    the last episode is not below (or there are none): not beaten within the run.
    """
    r = np.asarray(residuals, dtype=float)
    th = np.asarray(threshold, dtype=float)
    if th.ndim and th.shape != r.shape:
        raise ValueError(f"{th.size} thresholds for {r.size} episodes")
    below = r < th  # NaN (either side) is not below
    if r.size == 0 or not below[-1]:
        return None
    above = np.flatnonzero(~below)
    return int(starts[above[-1] + 1 if above.size else 0])


def row_labels(per: Mapping[str, Mapping[str, Any]], controllers: Sequence[str]) -> dict[str, str]:
    """{row: the run's label that fills it}: each requested controller present in `per`; best-gain
    is the integrator-family label with the lowest residual (the reference included)."""
    residual = {k: m.get("residual_nm_rms") for k, m in per.items()}
    out = {}
    for row in ROWS:
        if row not in controllers:
            continue
        label = best_of(residual, is_integrator) if row == BEST_GAIN else row if row in per else None
        if label is not None:
            out[row] = label
    return out


def best_linear(per: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str]) -> str | None:
    """The label of the best linear controller among the linear rows' labels (lowest residual)."""
    linear = {labels[r] for r in LINEAR_ROWS if r in labels}
    return best_of({k: per[k].get("residual_nm_rms") for k in linear}, lambda k: True)


def beat_best_linear(run: RunResult, best: str | None) -> tuple[int | None, str | None]:
    """(`frames_to_beat` of PO4AO's episodes against the best linear controller's episodes, the reason
    when there is nothing to compare (else None)): both ran on the same turbulence and frames, so
    each PO4AO episode is compared with the same frames of the best linear controller."""
    eps = run.episodes or {}
    if best is None:
        return None, "no linear controller to beat"
    cand, lin = eps.get(CANDIDATE), eps.get(best)
    if cand is None:
        return None, "no PO4AO telemetry"
    if lin is None:
        return None, f"no telemetry of {best}"
    if list(cand["start"]) != list(lin["start"]):
        return None, f"PO4AO's episodes are not those of {best}"
    return frames_to_beat(cand["start"], cand["residual_nm_rms"], lin["residual_nm_rms"]), None


def seed_rows(run: RunResult, controllers: Sequence[str] = ROWS) -> dict[str, Any]:
    """One seed's rows: {"rows": {row: {label, gain, METRICS..., modal_variance}}, "best_linear",
    "oracle_nm_rms", "open_loop_nm_rms", "relative_peak_intensity" (integrator peak / PO4AO peak),
    "reference_gain"}. PO4AO's row also has frames_to_beat_reason (None where it was judged).
    The reference integrator is read whether or not its row is asked for (best-gain runs it)."""
    s = run.summary
    per = s["controllers"]
    oracle = s.get("oracle_nm_rms")
    labels = row_labels(per, controllers)
    best = best_linear(per, labels)
    ref = per.get(REFERENCE)
    bl = per.get(best) if best else None

    def ratio(a: float | None, b: float | None) -> float | None:
        return a / b if a is not None and b is not None and b > 0 else None

    def gap(r: float, base: Mapping[str, Any] | None) -> float | None:
        if base is None or oracle is None:
            return None
        g = metrics.gap_closed(r, base["residual_nm_rms"], oracle)
        return g if math.isfinite(g) else None

    rows = {}
    for row, label in labels.items():
        m = per[label]
        r = m["residual_nm_rms"]
        out = {
            "label": label,
            "gain": run.gains.get(label),
            "residual_nm_rms": r,
            "strehl_1450": m.get("strehl_1450"),
            "variance_ratio_best_linear": ratio(r**2, bl and bl["residual_nm_rms"] ** 2),
            "gap_closed_integrator": gap(r, ref),
            "gap_closed_best_linear": gap(r, bl),
            "strehl_ratio_integrator": ratio(m.get("strehl_1450"), ref and ref.get("strehl_1450")),
            "frames_to_beat": None,
            "modal_variance": m.get("modal_variance"),
            "optical_gain_median": m.get("optical_gain_median"),
        }
        if row == CANDIDATE:
            out["frames_to_beat"], out["frames_to_beat_reason"] = beat_best_linear(run, best)
        rows[row] = out
    cand = per.get(labels.get(CANDIDATE, ""))
    peak = ratio(ref and ref.get("peak_intensity"), cand and cand.get("peak_intensity"))
    return {"rows": rows, "best_linear": best, "best_linear_rows": [r for r in LINEAR_ROWS if labels.get(r) == best and best],
            "oracle_nm_rms": oracle, "open_loop_nm_rms": s.get("open_loop_nm_rms"), "relative_peak_intensity": peak,
            "reference_gain": run.gains.get(REFERENCE) if ref is not None else None}


def aggregate(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean and spread over seeds: {mean, std (sample std, None for one value), n (values known),
    values (per seed, None where unknown)}."""
    known = [float(v) for v in values if v is not None and math.isfinite(v)]
    return {"mean": float(np.mean(known)) if known else None,
            "std": float(np.std(known, ddof=1)) if len(known) > 1 else None,
            "n": len(known), "values": [None if v is None else float(v) for v in values]}


def scenario_table(runs: Sequence[RunResult], controllers: Sequence[str] = ROWS) -> dict[str, Any]:
    """A scenario's table from its seeds' runs (same scenario, one run per seed)."""
    per_seed = [seed_rows(r, controllers) for r in runs]
    rows: dict[str, Any] = {}
    for row in ROWS:
        got = [p["rows"].get(row) for p in per_seed]
        if not any(got):
            continue
        entry: dict[str, Any] = {"label": [g and g["label"] for g in got], "gain": [g and g["gain"] for g in got]}
        for k in METRICS:
            entry[k] = aggregate([g and g[k] for g in got])
        groups = [g.get("optical_gain_median") or {} if g else {} for g in got]
        entry["optical_gain"] = {k: aggregate([gr.get(k) for gr in groups]) for k in MODE_GROUPS if any(k in gr for gr in groups)}
        mv = [np.asarray(g["modal_variance"], float) for g in got if g and g.get("modal_variance")]
        entry["modal_variance"] = np.mean(mv, axis=0).tolist() if mv and len({len(v) for v in mv}) == 1 else None
        if row == CANDIDATE:
            entry["frames_to_beat_reason"] = [g and g.get("frames_to_beat_reason") for g in got]
        rows[row] = entry
    name = runs[0].scenario if runs else ""
    sky = ON_SKY.get(name)
    return {
        "seeds": [r.seed for r in runs],
        "runs": {str(r.seed): r.run_dir for r in runs},
        "rows": rows,
        "best_linear": [p["best_linear"] for p in per_seed],
        "best_linear_rows": [p["best_linear_rows"] for p in per_seed],
        "oracle_nm_rms": aggregate([p["oracle_nm_rms"] for p in per_seed]),
        "open_loop_nm_rms": aggregate([p["open_loop_nm_rms"] for p in per_seed]),
        "relative_peak_intensity": aggregate([p["relative_peak_intensity"] for p in per_seed]),
        "reference_gain": next((p["reference_gain"] for p in per_seed if p["reference_gain"] is not None), None),
        "n_controlled": next((r.n_controlled for r in runs if r.n_controlled), None),
        "on_sky": None if sky is None else {"night": sky.night, "target": sky.target, "strehl_po4ao": sky.strehl_po4ao,
                                            "strehl_integrator": sky.strehl_integrator, "strehl_ratio": sky.strehl_ratio,
                                            "relative_peak_intensity": sky.relative_peak_intensity,
                                            "integrator": sky.integrator},
    }


# ---------------------------------------------------------------------------------------------
# Reading a run folder


def load_run(run_dir: str | Path, bench_dir: str | Path | None = None) -> RunResult:
    """A RunResult from a finished run folder: summary.json, run.json (gains, seed), config.toml
    (controlled modes) and the per-episode residual of PO4AO and of each linear controller from
    their telemetry (frames to beat compares them episode by episode)."""
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    record = json.loads((run_dir / "run.json").read_text())
    cfg = config_mod.from_toml((run_dir / "config.toml").read_text())
    episodes = {}
    for label in summary.get("controllers", {}):
        tel = run_dir / "telemetry" / f"{label}.h5"
        if (label == CANDIDATE or is_linear(label)) and tel.is_file():
            ep = episode_residuals(load(tel), cfg.po4ao.episode_frames)
            episodes[label] = {"start": ep["start"].tolist(), "residual_nm_rms": ep["residual_nm_rms"].tolist()}
    rel = str(run_dir.relative_to(bench_dir)) if bench_dir is not None and run_dir.is_relative_to(bench_dir) else str(run_dir)
    return RunResult(scenario=cfg.name, seed=int(cfg.plant.seed), summary=summary,
                     gains={k: float(v["gain"]) for k, v in record.get("phases", {}).items() if "gain" in v},
                     episodes=episodes or None, n_controlled=cfg.control.n_controlled_modes, run_dir=rel)


# ---------------------------------------------------------------------------------------------
# bench.json, bench.md, figures


def bench_tables(runs: Sequence[RunResult], controllers: Sequence[str] = ROWS) -> dict[str, dict[str, Any]]:
    """{scenario: `scenario_table`} in the order scenarios first appear in `runs`."""
    by: dict[str, list[RunResult]] = {}
    for r in runs:
        by.setdefault(r.scenario, []).append(r)
    return {name: scenario_table(sorted(rs, key=lambda r: r.seed), controllers) for name, rs in by.items()}


def write_bench(bench_dir: str | Path, runs: Sequence[RunResult], meta: Mapping[str, Any] | None = None,
                controllers: Sequence[str] = ROWS) -> dict[str, Any]:
    """Write bench.json, bench.md and the figures into `bench_dir`; return the bench.json content."""
    bench_dir = Path(bench_dir)
    tables = bench_tables(runs, controllers)
    written: dict[str, str] = {}
    failed: dict[str, str] = {}
    jobs: list[tuple[str, Callable[[Path], Any]]] = [
        (f"modes-{name}.png", functools.partial(modes_figure, t)) for name, t in tables.items()]
    jobs.append(("summary.png", functools.partial(summary_figure, tables)))
    for name, draw in jobs:
        try:
            draw(bench_dir / FIGURES_DIR / name)
            written[name] = f"{FIGURES_DIR}/{name}"
        except Exception as exc:  # a figure must not cost the tables of a long bench
            log.exception("figure %s failed", name)
            failed[name] = f"{type(exc).__name__}: {exc}"
    out = jsonable({"bench": dict(meta or {}), "controllers": list(controllers), "scenarios": tables,
                    "figures": written, **({"figures_failed": failed} if failed else {})})
    (bench_dir / "bench.json").write_text(json.dumps(out, indent=2, allow_nan=False) + "\n")
    (bench_dir / "bench.md").write_text(markdown(out))
    return out


def _num(a: Mapping[str, Any] | None, spec: str, scale: float = 1.0) -> str:
    """'mean ± std' of an aggregate ('-' where unknown; the mean alone for one seed)."""
    if not a or a.get("mean") is None:
        return "-"
    s = format(a["mean"] * scale, spec)
    return s if a.get("std") is None else f"{s} ± {format(a['std'] * scale, spec)}"


def _frames(a: Mapping[str, Any] | None, reasons: Sequence[str | None] | None = None) -> str:
    """The frames-to-beat cell: '-' where no seed had anything to compare (`reasons`, bench.json)."""
    if not a:
        return "-"
    judged = sum(r is None for r in reasons) if reasons is not None else len(a["values"])
    if judged == 0:
        return "-"
    if a["n"] == 0:
        return "not within the run"
    text = _num(a, ".0f")
    return text if a["n"] == judged else f"{text} ({judged - a['n']} of {judged} seeds: not within the run)"


def reference_name(gain: float | None) -> str:
    """The reference integrator as the tables name it: 'integrator <gain>'."""
    return "reference integrator" if gain is None else f"integrator {gain:g}"


def _controller_cell(row: str, entry: Mapping[str, Any]) -> str:
    if row != BEST_GAIN:
        return row
    gains = sorted({g for g in entry["gain"] if g is not None})
    return f"{row} (g = {', '.join(f'{g:.2f}' for g in gains)})" if gains else row


def table_head(reference_gain: float | None) -> str:
    """The table's header line, naming the reference integrator by its gain."""
    ref = reference_name(reference_gain)
    return ("| controller | residual [nm rms] | Strehl at 1450 nm [%] | variance ratio to best linear | "
            f"gap closed vs {ref} [%] | gap closed vs best linear [%] | frames to beat best linear | "
            f"Strehl ratio to {ref} | on sky (paper): PO4AO / integrator Strehl |")


def table_lines(t: Mapping[str, Any]) -> list[str]:
    """A scenario's markdown table: one row per controller and the oracle."""
    lines = [table_head(t.get("reference_gain")), "| --- |" + " ---: |" * 8]
    sky = t.get("on_sky")
    for row, e in t["rows"].items():
        paper = "-" if row != CANDIDATE else f"{sky['strehl_ratio']:.2f}" if sky else "no on-sky night"
        frames = _frames(e["frames_to_beat"], e.get("frames_to_beat_reason")) if row == CANDIDATE else "-"
        lines.append(f"| {_controller_cell(row, e)} | {_num(e['residual_nm_rms'], '.1f')} | {_num(e['strehl_1450'], '.1f', 100)} | "
                     f"{_num(e['variance_ratio_best_linear'], '.3f')} | {_num(e['gap_closed_integrator'], '.1f', 100)} | "
                     f"{_num(e['gap_closed_best_linear'], '.1f', 100)} | {frames} | {_num(e['strehl_ratio_integrator'], '.2f')} | {paper} |")
    lines.append(f"| oracle (fitting floor) | {_num(t['oracle_nm_rms'], '.1f')} | - | - | 100 | 100 | - | - | - |")
    return lines


def optical_gain_lines(t: Mapping[str, Any]) -> list[str]:
    """The sensor's median optical gain per KL mode group under each controller (the plant's probes over
    the evaluation window, `plant.optical_gain_every`); nothing where no run probed."""
    rows = {row: e["optical_gain"] for row, e in t["rows"].items() if e.get("optical_gain")}
    if not rows:
        return []
    groups = [k for k in MODE_GROUPS if any(k in g for g in rows.values())]
    def span(k: str) -> str:
        a, b = MODE_GROUPS[k]
        return f"{a}-{b - 1}" if b is not None else f"{a}-{(t.get('n_controlled') or 0) - 1}" if t.get("n_controlled") else f"{a}-"
    lines = ["", "Median optical gain of the sensor per KL mode group (0-based modes), under each controller:", "",
             "| controller | " + " | ".join(f"{k} ({span(k)})" for k in groups) + " |", "| --- |" + " ---: |" * len(groups)]
    for row, g in rows.items():
        lines.append(f"| {row} | " + " | ".join(_num(g.get(k), ".2f") for k in groups) + " |")
    return lines


def markdown(bench: Mapping[str, Any]) -> str:
    """bench.md: the protocol, then per scenario its table, the best linear pick, PO4AO against the
    reference integrator beside the paper's on-sky numbers, and its figure; the summary figure last."""
    meta = bench.get("bench", {})
    gains = [t.get("reference_gain") for t in bench["scenarios"].values()]
    ref = reference_name(meta.get("reference_gain", next((g for g in gains if g is not None), None)))
    lines = ["# Controller benchmark", ""]
    lines.append(
        "Each scenario x plant seed is one run folder: every controller on identical turbulence (same config, seed and "
        "frames), judged over the same evaluation window (the last frames of every run). Numbers are the mean ± sample "
        f"standard deviation over the seeds. Best linear: the lowest residual of the {ref}, the best gain of "
        "the scan, modal gains and the predictor, per seed. Gap closed: the share of the reference's residual variance "
        "above the oracle's that a controller removes. Frames to beat: episode by episode over the same frames (the "
        "same turbulence), the first frame from which PO4AO's residual stays below the best linear controller's "
        "residual of that episode to the end of the run (\"-\": nothing to compare, the reason in bench.json). On sky: "
        "the paper's table 3 (Nousiainen et al., PO4AO on PAPYRUS); night 3's integrator was DAO's, its gain tuned by hand.")
    if meta:
        lines += [""] + [f"- {k}: `{v}`" if k == "command" else f"- {k}: {v}" for k, v in meta.items()]
    for name, t in bench["scenarios"].items():
        lines += ["", f"## `{name}` ({len(t['seeds'])} seed{'s' if len(t['seeds']) != 1 else ''}: "
                  f"plant.seed {', '.join(map(str, t['seeds']))})", ""]
        lines += table_lines(t)
        picks: dict[str, list[str]] = {}
        for seed, label in zip(t["seeds"], t["best_linear"]):
            picks.setdefault(str(label), []).append(str(seed))
        lines += ["", "Best linear controller: " + "; ".join(f"`{k}` (seed {', '.join(v)})" for k, v in picks.items())
                  + f". Open loop {_num(t['open_loop_nm_rms'], '.1f')} nm rms."]
        lines += optical_gain_lines(t)
        cand = t["rows"].get(CANDIDATE)
        if cand is not None and cand["strehl_ratio_integrator"]["n"]:
            sky = t.get("on_sky")
            text = (f"PO4AO / {reference_name(t.get('reference_gain'))}: Strehl ratio {_num(cand['strehl_ratio_integrator'], '.2f')}, integrator's "
                    f"relative peak intensity {_num(t['relative_peak_intensity'], '.2f')}")
            text += (f"; on sky ({sky['night']}, {sky['target']}, {sky['integrator']}): Strehl {100 * sky['strehl_po4ao']:.1f} % "
                     f"vs {100 * sky['strehl_integrator']:.1f} %, ratio {sky['strehl_ratio']:.2f}, relative peak intensity "
                     f"{sky['relative_peak_intensity']:.2f}." if sky else "; no on-sky night for this scenario.")
            lines.append(text)
        fig = bench.get("figures", {}).get(f"modes-{name}.png")
        if fig:
            lines += ["", f"![residual per KL mode, {name}]({fig})", "",
                      "*Residual mean square per KL mode over the evaluation window (mean over seeds), every controller; "
                      "below, po4ao / integrator.*"]
    fig = bench.get("figures", {}).get("summary.png")
    if fig:
        lines += ["", "## Across scenarios", "", f"![summary]({fig})", "",
                  f"*Residual variance ratio to the best linear controller (dashed: PO4AO's aim {VARIANCE_AIM}) and gap "
                  f"closed to the oracle against the {ref} (dashed: aim {100 * GAP_AIM:.0f} %), mean over seeds "
                  "with the spread as error bars.*"]
    for name, err in bench.get("figures_failed", {}).items():
        lines += ["", f"Figure {name} failed: {err}"]
    return "\n".join(lines).rstrip() + "\n"


def modes_figure(table: Mapping[str, Any], path: Path) -> Path:
    """Residual mean square per KL mode (mean over seeds) of every controller of one scenario."""
    mv = {row: e["modal_variance"] for row, e in table["rows"].items() if e.get("modal_variance")}
    if not mv:
        raise ValueError("no modal variance in the table")
    return figures.modal_variance_figure(mv, path, table.get("n_controlled"), REFERENCE, CANDIDATE)


def summary_figure(tables: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """Grouped bars per scenario: variance ratio to the best linear controller (top) and gap closed
    against the reference integrator (bottom), each controller a colour, the seeds' spread as error bars."""
    names = list(tables)
    ref = reference_name(next((t["reference_gain"] for t in tables.values() if t.get("reference_gain") is not None), None))
    rows = [r for r in ROWS if any(r in t["rows"] for t in tables.values())]
    col = figures.colours(rows)
    fig = Figure(figsize=(max(7.0, 1.6 * len(names) + 3), 7), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    width = 0.8 / max(len(rows), 1)
    x = np.arange(len(names))
    for ax, key, scale, aim, ylabel in ((axes[0], "variance_ratio_best_linear", 1.0, VARIANCE_AIM, "variance ratio to best linear"),
                                        (axes[1], "gap_closed_integrator", 100.0, 100 * GAP_AIM, f"gap closed vs {ref} [%]")):
        for i, row in enumerate(rows):
            agg = [tables[n]["rows"].get(row, {}).get(key) or {} for n in names]
            mean = np.array([np.nan if a.get("mean") is None else a["mean"] * scale for a in agg])
            err = np.array([0.0 if a.get("std") is None else a["std"] * scale for a in agg])
            ax.bar(x + (i - (len(rows) - 1) / 2) * width, mean, width, yerr=err, color=col[row], label=row, capsize=2)
        ax.axhline(aim, color="k", ls="--", lw=0.9)
        ax.axhline(1.0 * scale if key.startswith("variance") else 0.0, color="k", lw=0.6)
        ax.set_ylabel(ylabel)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8, ncol=len(rows))
    axes[0].set_title("Controller benchmark: every scenario, evaluation window, mean over seeds")
    axes[1].set_xticks(x, names, rotation=20, ha="right", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=figures.DPI)
    return path


__all__ = ["LINEAR_ROWS", "ON_SKY", "OnSky", "ROWS", "RunResult", "aggregate", "beat_best_linear", "bench_tables", "best_linear",
           "frames_to_beat", "load_run", "markdown", "reference_name", "row_labels", "scenario_table", "seed_rows", "write_bench"]
