"""Compare controllers that ran on the same turbulence: the summary numbers of an experiment.

Labels: "integrator" (the reference, gain 0.4), "integrator-gX.XX" (a gain scan), "modal-gains" and
"predictive" (the other linear controllers), "po4ao" (the candidate). Any subset may be present;
comparisons that need an absent label are None.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.common import metrics

from .telemetry_metrics import Telemetry, controller_metrics, load

log = logging.getLogger("po4ao.analysis")

TURBULENCE_SECTIONS = ("telescope", "atmosphere", "vibration", "loop", "dm", "wfs", "star")
"""Config sections that must be equal for runs to be compared (the plant's physics; `control`,
`plant` (except its seed), `science` and `po4ao` may differ)."""

OPEN_LOOP_RTOL = 1e-4
OPEN_LOOP_ATOL_NM = 1e-2
"""Tolerance on the open-loop series of two runs of the same turbulence [-], [nm] (float32 written)."""


LINEAR_CONTROLLERS = ("modal-gains", "predictive")
"""Labels of the linear controllers besides the integrator family, in table order."""


def is_integrator(label: str) -> bool:
    """A label of the integrator family ("integrator", "integrator-g0.60", ...)."""
    return label == "integrator" or label.startswith("integrator-")


def is_linear(label: str) -> bool:
    """A label of a linear controller: the integrator family, "modal-gains" or "predictive"."""
    return is_integrator(label) or label in LINEAR_CONTROLLERS


def _get(d: Mapping[str, Any] | None, key: str) -> Any:
    """d[key], or None without d."""
    return d[key] if d else None


def _squared(x: float | None) -> float | None:
    return None if x is None else x ** 2


def best_of(residual_nm: Mapping[str, float | None], which: Callable[[str], bool]) -> str | None:
    """The label with the lowest residual among those `which` accepts (None: no such label with a residual)."""
    found = {k: r for k, r in residual_nm.items() if which(k) and r is not None and math.isfinite(r)}
    return min(found, key=lambda k: found[k]) if found else None


def table_order(runs: dict[str, Telemetry], reference: str, candidate: str) -> dict[str, Telemetry]:
    """Candidate first, then the reference, then the scan, then the other linear controllers, then
    anything else (the paper's table order)."""
    def rank(k: str) -> tuple[int, int, str]:
        group = 0 if k == candidate else 1 if k == reference else 2 if is_integrator(k) else 3 if k in LINEAR_CONTROLLERS else 4
        return group, LINEAR_CONTROLLERS.index(k) if group == 3 else 0, k
    return {k: runs[k] for k in sorted(runs, key=rank)}


def load_all(telemetry: Mapping[str, str | Path | Telemetry]) -> dict[str, Telemetry]:
    """Load every path of {label: path or Telemetry} (already-loaded ones pass through)."""
    return {k: v if isinstance(v, Telemetry) else load(v) for k, v in telemetry.items()}


def check_same_turbulence(runs: Mapping[str, Telemetry]) -> None:
    """Raise ValueError unless every run has the same scenario, seed, physics config, frames,
    evaluation window and (within float tolerance) the same open-loop residual over that window."""
    items = list(runs.items())
    if len(items) < 2:
        return
    ref_label, ref = items[0]
    for label, t in items[1:]:
        pair = f"{label!r} ({t.path}) and {ref_label!r} ({ref.path})"
        problems = []
        if t.scenario != ref.scenario:
            problems.append(f"scenario {t.scenario!r} != {ref.scenario!r}")
        if t.seed != ref.seed:
            problems.append(f"plant.seed {t.seed} != {ref.seed}")
        for sec in TURBULENCE_SECTIONS:
            if t.config_dict.get(sec) != ref.config_dict.get(sec):
                problems.append(f"config section [{sec}] differs")
        if t.loop_hz != ref.loop_hz:
            problems.append(f"loop_hz {t.loop_hz} != {ref.loop_hz}")
        if t.stats_from != ref.stats_from:
            problems.append(f"stats_from {t.stats_from} != {ref.stats_from}")
        if t.frames != ref.frames:
            problems.append(f"frames {t.frames} != {ref.frames}")
        elif t.stats_from != ref.stats_from:
            pass  # reported above; the windows cannot be compared
        elif not np.array_equal(t.series["frame"], ref.series["frame"]):
            problems.append("frame numbers differ")
        elif not np.allclose(t.eval(t.series["open_loop_nm"]), ref.eval(ref.series["open_loop_nm"]),
                             rtol=OPEN_LOOP_RTOL, atol=OPEN_LOOP_ATOL_NM):
            d = np.max(np.abs(t.eval(t.series["open_loop_nm"]).astype(float) - ref.eval(ref.series["open_loop_nm"])))
            problems.append(f"open_loop_nm differs over the evaluation window (max |diff| {d:.3g} nm)")
        if problems:
            raise ValueError(f"telemetry of {pair} is not the same turbulence: " + "; ".join(problems))


def compare(telemetry: Mapping[str, str | Path | Telemetry], reference: str = "integrator",
            candidate: str = "po4ao") -> dict[str, Any]:
    """The experiment's summary numbers (JSON-serialisable; NaN as None).

    Parameters
    ----------
    telemetry : {label: telemetry file path or loaded Telemetry}
    reference, candidate : labels of the baseline integrator and of PO4AO

    Returns
    -------
    dict
        scenario, seed, loop_hz, delay_frames, frames, stats_from, eval_frames, reference, candidate;
        controllers: {label: controller_metrics(...) + relative_peak_intensity (its peak / the
        candidate's peak, paper table 3)}; oracle_nm_rms, open_loop_nm_rms [nm];
        strehl_ratio (candidate / reference Strehl), relative_peak_intensity (reference peak /
        candidate peak), variance_ratio (candidate / reference residual variance), gap_closed
        (share of the reference-to-oracle residual variance the candidate removes); best_integrator
        (lowest residual among integrator labels, only when a gain scan exists, else None) and
        gap_closed_vs_best; best_linear (lowest residual among the linear labels, `is_linear`, when
        any is there besides the reference, else None), variance_ratio_vs_best_linear and
        gap_closed_vs_best_linear. Comparisons whose labels are absent are None.
    """
    runs = load_all(telemetry)
    if not runs:
        raise ValueError("no telemetry to compare")
    check_same_turbulence(runs)
    per = {label: controller_metrics(t) for label, t in runs.items()}
    first = runs[reference] if reference in runs else next(iter(runs.values()))
    base = per[reference] if reference in per else next(iter(per.values()))
    oracle = base["oracle_nm_rms"]
    cand = per.get(candidate)
    ref = per.get(reference)
    for m in per.values():
        m["relative_peak_intensity"] = m["peak_intensity"] / cand["peak_intensity"] if cand and cand["peak_intensity"] > 0 else None

    def ratio(a: float | None, b: float | None) -> float | None:
        return a / b if a is not None and b is not None and b > 0 else None

    scan = [k for k in per if is_integrator(k) and k != reference]
    best = min((k for k in per if is_integrator(k)), key=lambda k: per[k]["residual_nm_rms"]) if scan else None
    residual = {k: m["residual_nm_rms"] for k, m in per.items()}
    linear = best_of(residual, is_linear) if any(is_linear(k) and k != reference for k in per) else None
    out: dict[str, Any] = {
        "scenario": first.scenario,
        "seed": first.seed,
        "loop_hz": first.loop_hz,
        "delay_frames": first.delay_frames,
        "frames": first.frames,
        "stats_from": first.stats_from,
        "eval_frames": base["eval_frames"],
        "reference": reference,
        "candidate": candidate,
        "controllers": per,
        "oracle_nm_rms": oracle,
        "open_loop_nm_rms": base["open_loop_nm_rms"],
        "strehl_ratio": ratio(_get(cand, "strehl_1450"), _get(ref, "strehl_1450")),
        "relative_peak_intensity": ratio(_get(ref, "peak_intensity"), _get(cand, "peak_intensity")),
        "variance_ratio": ratio(_squared(_get(cand, "residual_nm_rms")), _squared(_get(ref, "residual_nm_rms"))),
        "gap_closed": metrics.gap_closed(cand["residual_nm_rms"], ref["residual_nm_rms"], oracle) if cand and ref else None,
        "best_integrator": best,
        "gap_closed_vs_best": (metrics.gap_closed(cand["residual_nm_rms"], per[best]["residual_nm_rms"], oracle)
                               if cand and best else None),
        "best_linear": linear,
        "variance_ratio_vs_best_linear": (ratio(cand["residual_nm_rms"] ** 2, per[linear]["residual_nm_rms"] ** 2)
                                          if cand and linear else None),
        "gap_closed_vs_best_linear": (metrics.gap_closed(cand["residual_nm_rms"], per[linear]["residual_nm_rms"], oracle)
                                      if cand and linear else None),
    }
    return jsonable(out)


def jsonable(x: Any) -> Any:
    """Plain JSON types: numpy scalars and arrays to Python floats/ints/lists, NaN and inf to None."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x
