"""The report's PNG figures (matplotlib `Figure` objects on the Agg canvas: no pyplot global state,
safe in threads). Each function draws one figure from loaded telemetry and writes it to `path`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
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


def _log_y(ax: Any, *curves: Sequence[float] | np.ndarray) -> None:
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
    im: Any = None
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


def modal_variance_figure(modal_variance: Mapping[str, Sequence[float] | np.ndarray], path: Path, n_controlled: int | None = None,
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
    axes[-1].set_xlabel("KL mode index (0-1: tip-tilt pair)")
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


def psd_figure(psds: Mapping[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str,
               peaks: Mapping[str, float | None] | None = None) -> Path:
    """Temporal PSDs {label: (f [Hz], psd [nm^2/Hz])} on one log-log plot (the DC bin is not drawn);
    `peaks` {label: frequency [Hz]} marks each curve's peak."""
    col = colours(list(psds))
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    for k, (f, p) in psds.items():
        ax.plot(f[1:], _positive(p[1:]), color=col[k], lw=1.1, label=k)
        fp = (peaks or {}).get(k)
        if fp is not None and fp > 0:
            ax.axvline(fp, color=col[k], ls=":", lw=0.8)
    ax.set_xscale("log")
    _log_y(ax, *(p[1:] for _, p in psds.values()))
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [nm$^2$/Hz]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def mse_figure(runs: Mapping[str, Telemetry], path: Path, max_points: int = 20_000) -> Path:
    """Wavefront mean-squared error (residual_nm^2, the true residual over the pupil) at each frame of
    the evaluation window, one line per controller (paper appendix), log y; the mean of each dashed."""
    col = colours(list(runs))
    fig = Figure(figsize=(9, 4.2), layout="constrained")
    ax = fig.subplots()
    curves = []
    for k, t in runs.items():
        y = t.eval(t.series["residual_nm"]).astype(float) ** 2
        x = (np.arange(len(y)) + t.stats_from) / t.loop_hz
        step = max(1, len(y) // max_points)
        ax.plot(x[::step], _positive(y[::step]), color=col[k], lw=0.6, label=f"{k} (mean {np.mean(y):.3g} nm$^2$)")
        if y.size:
            ax.axhline(float(np.mean(y)), color=col[k], ls="--", lw=0.9)
        curves.append(y)
    _log_y(ax, *curves)
    ax.set_xlabel("loop time [s]")
    ax.set_ylabel("wavefront MSE [nm$^2$]")
    ax.set_title("Residual wavefront mean-squared error per frame, evaluation window")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def control_matrix_figure(laws: Mapping[str, Any], path: Path) -> Path:
    """The control-law estimates C^ (n x lags n, `control_law.ControlLaw`), one panel per controller,
    symmetric colour scale per panel; dotted lines separate the lag blocks (lag 0 on the left)."""
    lags = max(law.lags for law in laws.values())
    fig = Figure(figsize=(min(2.5 + 2.6 * lags, 16), 3.3 * len(laws)), layout="constrained")
    axes = fig.subplots(len(laws), 1, squeeze=False)[:, 0]
    for ax, (k, law) in zip(axes, laws.items()):
        C = law.C
        vmax = float(np.nanmax(np.abs(C))) if C.size else 1.0
        vmax = vmax if vmax > 0 else 1.0
        im = ax.imshow(C, cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="nearest", aspect="auto")
        for b in range(1, law.lags):
            ax.axvline(b * law.n - 0.5, color="k", ls=":", lw=0.8)
        ax.set_title(f"{k}: C^ ({law.n} fully illuminated actuators, {law.lags} lags, {law.rows.get('used', 0)} samples)",
                     fontsize=10)
        ax.set_ylabel("actuator i (command)")
        ax.set_xlabel("column k n + j (lag k, measured actuator j)")
        fig.colorbar(im, ax=ax, shrink=0.85)
    return _save(fig, path)


def lag_weights_figure(laws: Mapping[str, Any], path: Path) -> Path:
    """Normalised lag weights W(k) / W(0) of each controller's estimate, log y."""
    col = colours(list(laws))
    fig = Figure(figsize=(7, 4.2), layout="constrained")
    ax = fig.subplots()
    ws = {k: law.lag_weights() for k, law in laws.items()}
    for k, w in ws.items():
        ax.plot(np.arange(len(w)), _positive(w), color=col[k], marker="o", ms=4, lw=1.1,
                label=f"{k} ({laws[k].lags} lags)")
    _log_y(ax, *ws.values())
    ax.set_xlabel("lag k [frames]")
    ax.set_ylabel("W(k) / W(0)")
    ax.set_title(r"Lag weights $W(k) = \sum_{ij} \hat C(i, k n + j)^2$, normalised")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def eigenvalues_figure(laws: Mapping[str, Any], path: Path) -> Path:
    """Eigenvalues of the lag-0 block of each estimate: complex plane (left), real parts sorted (right)."""
    col = colours(list(laws))
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    a, b = fig.subplots(1, 2)
    for k, law in laws.items():
        e = law.eigenvalues()
        a.scatter(e.real, e.imag, s=10, color=col[k], alpha=0.7, label=k)
        b.plot(np.arange(len(e)), np.sort(e.real), color=col[k], lw=1.2, marker=".", ms=3, label=k)
    a.axhline(0, color="k", lw=0.5)
    a.axvline(0, color="k", lw=0.5)
    a.set_xlabel("real part")
    a.set_ylabel("imaginary part")
    a.set_title("Eigenvalues of the lag-0 block")
    b.set_xlabel("eigenvalue rank (sorted by real part)")
    b.set_ylabel("real part")
    b.set_title("Real parts, sorted")
    for ax in (a, b):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def contributions_figure(laws: Mapping[str, Any], actuator: int, path: Path) -> Path:
    """For `actuator` (index in the actuator vector), its row of C^ for lag 0 and lag 1 painted on
    the DM grid, one row of panels per controller (grey: not fitted; the star marks the actuator)."""
    nl = min(2, max(law.lags for law in laws.values()))
    fig = Figure(figsize=(3.6 * nl + 0.8, 3.3 * len(laws)), layout="constrained")
    axes = fig.subplots(len(laws), nl, squeeze=False)
    for row, (k, law) in zip(axes, laws.items()):
        maps = [law.contribution(actuator, lag) if lag < law.lags else None for lag in range(nl)]
        vmax = max((float(np.nanmax(np.abs(m))) for m in maps if m is not None and np.any(np.isfinite(m))), default=1.0)
        vmax = vmax if vmax > 0 else 1.0
        r, c = np.nonzero(law.mask)
        ar, ac = r[actuator], c[actuator]
        for lag, (ax, m) in enumerate(zip(row, maps)):
            if m is None:
                ax.set_axis_off()
                continue
            cmap = colormaps["RdBu_r"].with_extremes(bad="0.8")
            im = ax.imshow(np.ma.masked_invalid(m), cmap=cmap, vmin=-vmax, vmax=vmax, origin="lower", interpolation="nearest")
            ax.plot(ac, ar, marker="*", color="k", ms=7, mfc="none")
            ax.set_title(f"{k}: lag {lag} ({'t' if lag == 0 else f't-{lag}'})", fontsize=10)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=list(row), shrink=0.85)
    fig.suptitle(f"Contributions of each actuator's measurement to the command of actuator {actuator}")
    return _save(fig, path)
