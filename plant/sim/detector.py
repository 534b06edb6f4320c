"""Photometry and the WFS detector: photon noise, EMCCD multiplication (excess noise), read noise."""

from __future__ import annotations

import math

import numba
import numpy as np


def photons_per_frame(
    magnitude: float,
    zero_point_ph_s_m2_nm: float,
    band_nm: tuple[float, float] | list[float],
    diameter_m: float,
    central_obstruction: float,
    throughput: float,
    frame_s: float,
) -> float:
    """Detected photons per frame from a star of V magnitude `magnitude` [photons]."""
    area = math.pi / 4 * diameter_m**2 * (1 - central_obstruction**2)
    bandwidth = band_nm[1] - band_nm[0]
    return zero_point_ph_s_m2_nm * 10 ** (-0.4 * magnitude) * bandwidth * area * throughput * frame_s


class EMCCD:
    """Electron-multiplying CCD read out in units of input photo-electrons (gain divided out).

    Photo-electrons are Poisson; multiplication of n electrons is Gamma(n, 1) (mean n, variance n),
    which doubles the photon-noise variance (excess noise factor sqrt(2)); read noise is Gaussian.
    """

    def __init__(self, read_noise_e: float, excess_noise: bool):
        self.read_noise_e = read_noise_e
        """Read noise after gain [e- rms]."""
        self.excess_noise = excess_noise

    GAUSSIAN_ABOVE_E = 100.0
    """Pixels expecting at least this many photo-electrons draw their (then Gaussian: skewness < 0.15)
    output directly with the same mean and variance; fainter ones draw Poisson then Gamma exactly."""

    def read(self, expected_e: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy read of pixels with `expected_e` mean photo-electrons [e-]."""
        out = np.empty(expected_e.shape)
        lam = np.ascontiguousarray(expected_e, dtype=float).ravel()
        _read(lam, self.excess_noise, self.read_noise_e, self.GAUSSIAN_ABOVE_E, rng, out.ravel())
        return out


@numba.njit(cache=True, nogil=True)
def _read(lam, excess, read_noise, gaussian_above, rng, out):  # pragma: no cover - compiled
    gain_var = 2.0 if excess else 1.0
    for i in range(lam.size):
        m = max(lam[i], 0.0)
        if m >= gaussian_above:
            v = m + math.sqrt(m * gain_var + read_noise * read_noise) * rng.standard_normal()
        else:
            n = rng.poisson(m)
            v = float(n)
            if excess and n > 0:
                v = rng.standard_gamma(float(n))
            if read_noise > 0:
                v += read_noise * rng.standard_normal()
        out[i] = v
