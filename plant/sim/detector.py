"""Photometry and the WFS detector: photon noise, EMCCD multiplication (excess noise), read noise."""

from __future__ import annotations

import math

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

    def read(self, expected_e: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy read of pixels with `expected_e` mean photo-electrons [e-]."""
        n = rng.poisson(np.maximum(expected_e, 0.0)).astype(float)
        if self.excess_noise:
            n = rng.gamma(np.maximum(n, 1e-300)) * (n > 0)
        if self.read_noise_e > 0:
            n += rng.normal(0.0, self.read_noise_e, size=n.shape)
        return n
