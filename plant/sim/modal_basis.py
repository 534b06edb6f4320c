"""Karhunen-Loeve modal basis of the DM for von Karman turbulence.

The modes are DM commands whose optical paths on the pupil are orthonormal (1 nm rms each), free
of piston, and diagonalise the covariance of the least-squares DM fit of von Karman turbulence,
sorted by decreasing turbulent variance (the first two are tip and tilt). This is the classical
double diagonalisation (Gendron 1994): whiten the DM's geometric covariance, remove piston, then
diagonalise the turbulence statistics in the whitened space.
"""

from __future__ import annotations

import numpy as np
from aotools.turbulence import phase_covariance

MODE_RMS_M = 1e-9
"""Optical path rms of every KL mode over the pupil [m]: modal coefficients read in nm."""


def pupil_phase_covariance(mask: np.ndarray, pixel_m: float, r0_m: float, L0_m: float) -> np.ndarray:
    """Von Karman phase covariance between all illuminated samples [rad^2 at r0's wavelength]."""
    iy, ix = np.nonzero(mask)
    d2 = (ix[:, None] - ix[None, :]) ** 2 + (iy[:, None] - iy[None, :]) ** 2
    # On a grid, separations take few distinct values: evaluate the Bessel function once per value.
    values, inverse = np.unique(d2, return_inverse=True)
    cov = phase_covariance(np.sqrt(values.astype(float)) * pixel_m, r0_m, L0_m)
    return cov[inverse].reshape(d2.shape)


def kl_basis(influence: np.ndarray, phase_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """KL modes as DM commands (n_act, n_act - 1) and their turbulent variances (descending) [nm^2].

    `influence`: DM influence functions on the illuminated samples (n_pix, n_act) [m per unit command];
    `phase_cov`: covariance of the turbulent optical path between those samples [any unit^2].
    """
    n_pix, n_act = influence.shape
    geometric = influence.T @ influence / n_pix
    s, u = np.linalg.eigh(geometric)
    if s[0] <= s[-1] * 1e-12:
        raise ValueError("DM influence functions are degenerate on the pupil")
    whiten = u / np.sqrt(s)  # commands z -> optical paths with unit rms per unit |z|
    shapes = influence @ whiten  # (n_pix, n_act), orthonormal columns (mean-square metric)
    piston = shapes.mean(axis=0)
    piston /= np.linalg.norm(piston)
    project = np.eye(n_act) - np.outer(piston, piston)
    cov = shapes.T @ phase_cov @ shapes / n_pix**2
    cov = project @ cov @ project
    var, v = np.linalg.eigh((cov + cov.T) / 2)
    order = np.argsort(var)[::-1][: n_act - 1]
    v = project @ v[:, order]
    v /= np.linalg.norm(v, axis=0)
    modes = whiten @ v * MODE_RMS_M
    variances = var[order] / MODE_RMS_M**2
    return modes, variances
