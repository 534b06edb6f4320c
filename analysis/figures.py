"""The report's PNG figures (matplotlib `Figure` objects on the Agg canvas: no pyplot global state,
safe in threads). Each function draws one figure from loaded telemetry and writes it to `path`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from .compare import is_integrator
from .telemetry_metrics import Telemetry, episode_residuals, running_rms, tilt_psd

log = logging.getLogger("po4ao.analysis")

DPI = 110


def colours(labels: Sequence[str]) -> dict[str, str]:
    """One stable colour per label: PO4AO red, the reference integrator blue, scan gains in greens."""
    out: dict[str, str] = {}
    scan = [k for k in labels if is_integrator(k) and k != "integrator"]
    greens = ["#2ca02c", "#8c564b", "#9467bd", "#bcbd22", "#17becf", "#7f7f7f", "#e377c2"]
    others = iter(["#ff7f0e", "#e377c2", "#7f7f7f"])
    for k in labels:
        if k == "po4ao":
            out[k] = "#d62728"
        elif k == "integrator":
            out[k] = "#1f77b4"
        elif k in scan:
            out[k] = greens[scan.index(k) % len(greens)]
        else:
            out[k] = next(others, "#000000")
    return out


def _positive(x: Sequence[float] | np.ndarray) -> np.ndarray:
    """Values for a log axis: non-positive ones as NaN (not drawn)."""
    x = np.asarray(x, dtype=float)
    return np.where(x > 0, x, np.nan)


def _log_y(ax: Any, *curves: np.ndarray) -> None:
    """Log y axis when any of `curves` has a positive value (an all-zero curve stays on a linear axis)."""
    if any(np.any(np.asarray(c, float) > 0) for c in curves):
        ax.set_yscale("log")


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def psf_figure(runs: Mapping[str, Telemetry], strehl: Mapping[str, float], path: Path) -> Path:
    """Long-exposure PSFs side by side with the diffraction-limited one, log scale, one colour scale;
    axes in lambda/D at the science wavelength."""
    items = [(f"{k}\nStrehl {100 * strehl[k]:.1f} %", t.long_exposure) for k, t in runs.items()]
    first = next(iter(runs.values()))
    items.append(("diffraction limited\nStrehl 100 %", first.diffraction_limited))
    vmax = max(float(img.max()) for _, img in items)
    norm = LogNorm(vmin=vmax * 1e-4, vmax=vmax)
    pad = first.config().science.padding
    n = first.long_exposure.shape[0]
    half = n / 2 / pad  # lambda/D per pixel = 1 / padding
    fig = Figure(figsize=(3.2 * len(items) + 1.0, 3.6), layout="constrained")
    axes = fig.subplots(1, len(items), squeeze=False)[0]
    im = None
    for ax, (title, img) in zip(axes, items):
        im = ax.imshow(np.clip(img, vmax * 1e-4, None), norm=norm, cmap="inferno", origin="lower",
                       extent=(-half, half, -half, half))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(r"x [$\lambda$/D]")
    axes[0].set_ylabel(r"y [$\lambda$/D]")
    fig.colorbar(im, ax=list(axes), label="fraction of total flux per pixel", shrink=0.9)
    wl = first.config().science.wavelength_nm
    fig.suptitle(f"Long-exposure PSFs at {wl:.0f} nm, evaluation window (frames >= {first.stats_from})")
    return _save(fig, path)


def modal_variance_figure(modal_variance: Mapping[str, Sequence[float]], path: Path, n_controlled: int | None = None,
                          reference: str = "integrator", candidate: str = "po4ao") -> Path:
    """Residual mean square per KL mode for each controller (log y), and candidate/reference below."""
    col = colours(list(modal_variance))
    has_ratio = reference in modal_variance and candidate in modal_variance
    fig = Figure(figsize=(8, 6.2 if has_ratio else 4.2), layout="constrained")
    axes = fig.subplots(2 if has_ratio else 1, 1, sharex=True, squeeze=False, height_ratios=[2, 1] if has_ratio else None)[:, 0]
    ax = axes[0]
    for k, v in modal_variance.items():
        ax.plot(np.arange(len(v)), _positive(v), color=col[k], lw=1.2, label=k)
    _log_y(ax, *modal_variance.values())
    if n_controlled:
        for a in axes:
            a.axvline(n_controlled - 0.5, color="k", ls=":", lw=1)
        ax.text(n_controlled - 0.5, 0.99, " not controlled", va="top", fontsize=8, transform=ax.get_xaxis_transform())
    ax.set_ylabel("residual mean square [nm$^2$]")
    ax.set_title("Residual per KL mode (mean square over the evaluation window)")
    ax.legend(fontsize=8)
    ax.grid(True, which="major", alpha=0.3)
    if has_ratio:
        num, den = np.asarray(modal_variance[candidate], float), np.asarray(modal_variance[reference], float)
        r = np.divide(num, den, out=np.full(den.shape, np.nan), where=den > 0)
        b = axes[1]
        b.plot(np.arange(len(r)), _positive(r), color=col[candidate], lw=1.2)
        _log_y(b, r)
        b.axhline(1.0, color="k", lw=0.8)
        b.set_ylabel(f"{candidate} / {reference}")
        b.grid(True, which="both", alpha=0.3)
    axes[-1].set_xlabel("KL mode index (0 = tip, 1 = tilt)")
    return _save(fig, path)


def tilt_psd_figure(runs: Mapping[str, Telemetry], path: Path) -> Path:
    """Temporal PSD (Welch, fs = loop rate) of the tip-tilt residual, KL modes 0 + 1 summed, log-log."""
    col = colours(list(runs))
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    psds = {k: tilt_psd(t) for k, t in runs.items()}
    for k, (f, p) in psds.items():
        ax.plot(f[1:], _positive(p[1:]), color=col[k], lw=1.1, label=k)
    ax.set_xscale("log")
    _log_y(ax, *(p[1:] for _, p in psds.values()))
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [nm$^2$/Hz]")
    ax.set_title("Tip-tilt residual PSD (KL modes 0 + 1 summed), evaluation window")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def residual_time_figure(runs: Mapping[str, Telemetry], path: Path, window: int = 100, max_points: int = 20_000) -> Path:
    """Residual rms vs time, running rms over `window` frames [frames], evaluation window shaded; oracle dashed."""
    col = colours(list(runs))
    fig = Figure(figsize=(9, 4.2), layout="constrained")
    ax = fig.subplots()
    first = next(iter(runs.values()))
    def curve(t: Telemetry, name: str) -> tuple[np.ndarray, np.ndarray]:
        y = running_rms(t.series[name], window)
        x = (np.arange(len(y)) + (min(window, t.frames) - 1) / 2) / t.loop_hz
        step = max(1, len(y) // max_points)  # long runs: thin the drawn points, not the smoothing
        return x[::step], y[::step]

    for k, t in runs.items():
        ax.plot(*curve(t, "residual_nm"), color=col[k], lw=1.0, label=k)
    ax.plot(*curve(first, "oracle_nm"), "k--", lw=0.8, label="oracle (fitting floor)")
    ax.axvspan(first.stats_from / first.loop_hz, first.frames / first.loop_hz, color="0.85", alpha=0.5, lw=0, label="evaluation window")
    ax.set_yscale("log")
    ax.set_xlabel("loop time [s]")
    ax.set_ylabel(f"residual [nm rms], running rms over {window} frames")
    ax.set_title("Residual wavefront error over time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def learning_curve_figure(candidate: Telemetry, path: Path, reference: Telemetry | None = None,
                          learner_history: Sequence[Mapping[str, Any]] | None = None,
                          episode_frames: int | None = None, candidate_label: str = "po4ao",
                          reference_label: str = "integrator") -> Path:
    """PO4AO's residual per episode vs loop time, marked by phase (integrator: warm-up or before the
    first policy; policy; mixed: the divergence guard handed the episode back to the integrator),
    with the reference integrator's per-episode residual; the learner's losses below when given."""
    e = int(episode_frames or candidate.config().po4ao.episode_frames)
    col = colours([candidate_label] + ([reference_label] if reference is not None else []))
    hist = [h for h in (learner_history or []) if "t_s" in h]
    fig = Figure(figsize=(9, 7 if hist else 4.2), layout="constrained")
    axes = fig.subplots(2 if hist else 1, 1, squeeze=False)[:, 0]
    ax = axes[0]
    ep = episode_residuals(candidate, e)
    ax.plot(ep["t_s"], ep["residual_nm_rms"], color=col[candidate_label], lw=0.8, alpha=0.6)
    phases = [("integrator (warm-up / no policy)", ep["policy_share"] == 0, "o", "none"),
              ("policy", ep["policy_share"] == 1, "o", col[candidate_label]),
              ("mixed (guard fell back)", (ep["policy_share"] > 0) & (ep["policy_share"] < 1), "x", col[candidate_label])]
    for name, sel, marker, face in phases:
        if np.any(sel):
            ax.scatter(ep["t_s"][sel], ep["residual_nm_rms"][sel], marker=marker, s=24,
                       facecolors=face, edgecolors=col[candidate_label], label=f"{candidate_label}: {name}")
    if reference is not None:
        er = episode_residuals(reference, e)
        ax.plot(er["t_s"], er["residual_nm_rms"], color=col[reference_label], lw=1.2, marker=".", label=reference_label)
    ax.axvline(candidate.stats_from / candidate.loop_hz, color="k", ls=":", lw=1, label="evaluation window starts")
    ax.set_yscale("log")
    ax.set_xlabel("loop time [s]")
    ax.set_ylabel(f"residual per episode [nm rms]\n({e} frames an episode)")
    ax.set_title("PO4AO learning curve")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    if hist:
        b = axes[1]
        t = np.array([float(h["t_s"]) for h in hist])
        for key, c, a in (("dynamics_loss", "#9467bd", b), ("policy_loss", "#ff7f0e", b.twinx())):
            y = np.array([np.nan if h.get(key) is None else float(h[key]) for h in hist])
            a.plot(t, y, color=c, lw=1.0, marker=".", ms=3)
            a.set_ylabel(key.replace("_", " ") + " [-]", color=c)
            if np.all(y[np.isfinite(y)] > 0) and np.any(np.isfinite(y)):
                a.set_yscale("log")
        pre = np.array([bool(h.get("pretraining", False)) for h in hist])
        if pre.any():
            b.axvspan(t[pre].min(), t[pre].max(), color="0.85", alpha=0.6, lw=0, label="pre-training")
            b.legend(fontsize=8, loc="upper right")
        b.set_xlabel("learner time [s, wall clock since the learner started]")
        b.set_title("Learner losses per training cycle")
        b.grid(True, which="both", alpha=0.3)
    return _save(fig, path)
