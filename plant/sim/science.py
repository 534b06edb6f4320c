"""Near-infrared science camera: instantaneous and long-exposure PSFs, Strehl and peak intensity."""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from .pupil import Pupil


class ScienceCamera:
    """PSFs at `wavelength_m`, sampled at lambda / (padding D), normalised to unit total flux."""

    def __init__(self, pupil: Pupil, wavelength_m: float, padding: int, crop: int = 64):
        self.pupil = pupil
        self.wavelength_m = wavelength_m
        """Science wavelength [m]."""
        self.n_fft = scipy.fft.next_fast_len(pupil.n_px * padding)
        self.crop = min(crop, self.n_fft)
        """Side of the PSF cut-outs kept in telemetry [px]."""
        self._field = np.zeros((self.n_fft, self.n_fft), np.complex64)
        self._amp = pupil.mask.astype(np.float32)
        self.diffraction_limited = self.psf(np.zeros((pupil.n_px, pupil.n_px)))
        self.peak_dl = float(self.diffraction_limited.max())
        """Peak of the diffraction-limited PSF (fraction of the flux in its brightest pixel)."""
        self.reset()

    def reset(self) -> None:
        """Empty the long exposure."""
        self._sum = np.zeros((self.n_fft, self.n_fft))
        self.n_exposures = 0

    def psf(self, opd: np.ndarray) -> np.ndarray:
        """Instantaneous PSF of an optical path map [m], centred, summing to 1."""
        n = self.pupil.n_px
        self._field[:n, :n] = self._amp * np.exp((2j * math.pi / self.wavelength_m) * opd.astype(np.float32))
        f = scipy.fft.fft2(self._field, workers=1, overwrite_x=False)
        img = scipy.fft.fftshift(f.real**2 + f.imag**2)
        return img / img.sum(dtype=np.float64)

    def expose(self, opd: np.ndarray) -> np.ndarray:
        """Take one PSF and add it to the long exposure; returns the PSF."""
        img = self.psf(opd)
        self._sum += img
        self.n_exposures += 1
        return img

    def long_exposure(self) -> np.ndarray:
        """Mean of the PSFs exposed since reset (sums to 1)."""
        return self._sum / max(self.n_exposures, 1)

    def strehl(self, image: np.ndarray | None = None) -> float:
        """Strehl ratio: peak of `image` (default: the long exposure) over the diffraction-limited peak."""
        img = self.long_exposure() if image is None else image
        return float(img.max() / self.peak_dl)

    def peak_intensity(self, image: np.ndarray | None = None) -> float:
        """Fraction of the flux in the brightest pixel of `image` (default: the long exposure)."""
        img = self.long_exposure() if image is None else image
        return float(img.max() / img.sum())

    def cut(self, image: np.ndarray) -> np.ndarray:
        """Central `crop` x `crop` cut-out."""
        c, h = self.n_fft // 2, self.crop // 2
        return image[c - h : c - h + self.crop, c - h : c - h + self.crop]

    def marechal(self, rms_m: float) -> float:
        """Strehl estimate exp(-sigma^2) from a residual rms optical path [m]."""
        return math.exp(-((2 * math.pi * rms_m / self.wavelength_m) ** 2))
