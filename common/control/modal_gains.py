"""Optimised modal gains: one integrator gain per KL mode from the closed-loop telemetry (Gendron &
Lena 1994, A&A 291, 337, "Astronomical adaptive optics. I. Modal control optimization").

The loop, per mode, at the loop rate f_s, with a delay of d frames (a command from frame t shapes the
measurement of frame t + d) and the integrator's leak a:

    v_t = a v_(t-1) - g o_t,        o_t = w_t + v_(t-d) + n_t

(w: the turbulence, n: the measurement noise, both in the mode's coefficient units). In z,

    O = E (W + N),   r = w + v_(t-d) = E W + N_n N,
    E(z)   = (1 - a z^-1) / (1 - a z^-1 + g z^-d)       rejection transfer function,
    N_n(z) = -g z^-d / (1 - a z^-1 + g z^-d) = E - 1    noise transfer function (to the true residual r),

evaluated on the unit circle, z = exp(2 pi i f / f_s). The loop is stable while every root of
z^d - a z^(d-1) + g lies inside the unit circle.

The estimator: the closed-loop PSD of the measured residual, P_cl(f) (Welch), at the gains g_cur that
ran, gives the open-loop PSD P_ol = P_cl / |E(f; g_cur)|^2 = P_turb + P_noise; the noise is white, so
its level is P_ol's plateau near the Nyquist frequency, and P_turb = max(P_ol - P_noise, 0). The gain
of each mode minimises the predicted residual variance over a grid of stable gains:

    sigma^2(g) = sum_f (|E(f; g)|^2 P_turb(f) + |N_n(f; g)|^2 P_noise) df.

Pure numpy/scipy; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal


def _z_inverse(freqs_hz: np.ndarray, loop_hz: float) -> np.ndarray:
    """z^-1 = exp(-2 pi i f / f_s) at each frequency [-]."""
    return np.exp(-2j * np.pi * np.asarray(freqs_hz, dtype=float) / float(loop_hz))


def rejection_transfer(freqs_hz: np.ndarray, gain: np.ndarray | float, delay: int, leak: float,
                       loop_hz: float) -> np.ndarray:
    """E(f; g) = (1 - a z^-1) / (1 - a z^-1 + g z^-d): turbulence -> residual (and noise -> measured
    residual), complex; `gain` and `freqs_hz` broadcast (e.g. gains (G, 1) against freqs (F,)) [-]."""
    zi = _z_inverse(freqs_hz, loop_hz)
    num = 1.0 - leak * zi
    return num / (num + np.asarray(gain, dtype=float) * zi ** int(delay))


def noise_transfer(freqs_hz: np.ndarray, gain: np.ndarray | float, delay: int, leak: float,
                   loop_hz: float) -> np.ndarray:
    """N(f; g) = -g z^-d / (1 - a z^-1 + g z^-d) = E - 1: measurement noise -> true residual
    w_t + v_(t-d), complex; broadcasts as `rejection_transfer` [-]."""
    zi = _z_inverse(freqs_hz, loop_hz)
    gz = np.asarray(gain, dtype=float) * zi ** int(delay)
    return -gz / (1.0 - leak * zi + gz)


def is_stable(gain: float, delay: int, leak: float) -> bool:
    """True when every root of z^d - a z^(d-1) + g (the closed loop's poles) is inside the unit circle."""
    coeffs = np.zeros(int(delay) + 1)
    coeffs[0], coeffs[1] = 1.0, -leak
    coeffs[-1] += gain  # d = 1: z - a + g
    return bool(np.max(np.abs(np.roots(coeffs))) < 1.0)


def stability_limit(delay: int, leak: float, tol: float = 1e-9) -> float:
    """The largest stable gain g for the delay d [frames] and leak a (bisection on `is_stable`; the loop
    is stable on [0, limit)). For a = 1 it is 2 sin(pi / (2 (2d - 1))): 2, 1, 0.618 for d = 1, 2, 3 [-]."""
    lo, hi = 0.0, 1.0 + abs(leak)  # z - a + g = 0 is the widest: |a - g| < 1
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if is_stable(mid, delay, leak) else (lo, mid)
    return lo


def gain_grid(delay: int, leak: float, gain_min: float, gain_max: float, steps: int,
              gain_margin: float) -> np.ndarray:
    """`steps` evenly spaced gains from gain_min to min(gain_max, stability limit / gain_margin) [-]."""
    top = min(float(gain_max), stability_limit(delay, leak) / float(gain_margin))
    if top <= gain_min:
        raise ValueError(f"no stable gain above gain_min={gain_min} (the top of the grid is {top:.3g})")
    return np.linspace(float(gain_min), top, int(steps))


def modal_psd(coeffs: np.ndarray, loop_hz: float, segment: int) -> tuple[np.ndarray, np.ndarray]:
    """Welch one-sided PSDs of each column of `coeffs` (T frames, m modes): (freqs (F,) [Hz],
    PSDs (F, m) [coefficient units^2 / Hz]); Hann segments of `segment` frames, half overlap, mean removed."""
    x = np.asarray(coeffs, dtype=float)
    seg = min(int(segment), x.shape[0])
    f, p = signal.welch(x, fs=float(loop_hz), window="hann", nperseg=seg, noverlap=seg // 2,
                        detrend="constant", scaling="density", axis=0)
    return f, p


def noise_plateau(p_ol: np.ndarray, freqs_hz: np.ndarray, band: float) -> np.ndarray:
    """Each mode's white-noise level: the mean open-loop PSD over the top `band` fraction of the
    frequencies up to Nyquist (at least one bin) [coefficient units^2 / Hz] (m,)."""
    f = np.asarray(freqs_hz)
    top = f >= (1.0 - float(band)) * f[-1]
    top[-1] = True
    return p_ol[top].mean(axis=0)


def predicted_variance(freqs_hz: np.ndarray, p_turb: np.ndarray, p_noise: np.ndarray, gains: np.ndarray,
                       delay: int, leak: float, loop_hz: float) -> np.ndarray:
    """sum_f (|E(f; g)|^2 P_turb(f) + |N(f; g)|^2 P_noise) df for each gain of `gains` (G,) and each
    mode of p_turb (F, m) / p_noise (m,): (G, m) [coefficient units^2]."""
    f = np.asarray(freqs_hz, dtype=float)
    g = np.asarray(gains, dtype=float)[:, None]
    e2 = np.abs(rejection_transfer(f, g, delay, leak, loop_hz)) ** 2  # (G, F)
    n2 = np.abs(noise_transfer(f, g, delay, leak, loop_hz)) ** 2
    df = f[1] - f[0]
    return (e2 @ p_turb + n2.sum(axis=1, keepdims=True) * p_noise[None, :]) * df


@dataclass(frozen=True)
class ModalTuning:
    """One tuning's result, per mode (m,)."""

    gains: np.ndarray
    """The optimised gain of each mode [-]."""
    predicted: np.ndarray
    """Predicted residual variance at those gains [coefficient units^2]."""
    predicted_current: np.ndarray
    """Predicted residual variance at the gains that produced the data [coefficient units^2]."""
    noise_psd: np.ndarray
    """Estimated white-noise PSD [coefficient units^2 / Hz]."""
    turbulence_var: np.ndarray
    """Estimated open-loop turbulence variance, noise removed [coefficient units^2]."""


E2_FLOOR = 1e-12
"""|E(f; g_cur)|^2 below which a PSD bin is left out of the open-loop estimate [-]."""


def tune_gains(coeffs: np.ndarray, current_gains: np.ndarray, grid: np.ndarray, delay: int, leak: float,
               loop_hz: float, segment: int, noise_band: float) -> ModalTuning:
    """The optimal gain of each mode, from its measured closed-loop residual coefficients `coeffs`
    (T frames, m modes) taken under `current_gains` (m,) (or one gain for all): Welch PSD ->
    open-loop PSD (P_cl / |E(g_cur)|^2) -> noise plateau -> argmin over `grid` of the predicted
    residual variance. Cost: O(T m log segment) for the PSDs and O(G F m) for the search."""
    f, p_cl = modal_psd(coeffs, loop_hz, segment)
    m = p_cl.shape[1]
    g_cur = np.broadcast_to(np.asarray(current_gains, dtype=float), (m,))
    e2_cur = np.abs(rejection_transfer(f[:, None], g_cur[None, :], delay, leak, loop_hz)) ** 2  # (F, m)
    # Where the loop rejected everything (E = 0: the DC bin of a leak-free integrator) the data say
    # nothing of the open-loop PSD: those bins are left out rather than divided by zero.
    seen = e2_cur > E2_FLOOR
    p_ol = np.where(seen, p_cl / np.where(seen, e2_cur, 1.0), 0.0)
    p_noise = noise_plateau(p_ol, f, noise_band)
    p_turb = np.maximum(p_ol - p_noise[None, :], 0.0)
    cost = predicted_variance(f, p_turb, p_noise, grid, delay, leak, loop_hz)  # (G, m)
    best = np.argmin(cost, axis=0)
    cols = np.arange(m)
    # the predicted variance at the gains that ran, by the same model (for the status / report)
    n2_cur = np.abs(noise_transfer(f[:, None], g_cur[None, :], delay, leak, loop_hz)) ** 2
    df = f[1] - f[0]
    current = ((e2_cur * p_turb).sum(axis=0) + n2_cur.sum(axis=0) * p_noise) * df
    return ModalTuning(gains=np.asarray(grid, dtype=float)[best], predicted=cost[best, cols],
                       predicted_current=current, noise_psd=p_noise, turbulence_var=p_turb.sum(axis=0) * df)


__all__ = ["ModalTuning", "gain_grid", "is_stable", "modal_psd", "noise_plateau", "noise_transfer",
           "predicted_variance", "rejection_transfer", "stability_limit", "tune_gains"]
