"""Convolutional model of the modulated pyramid, whose sensitivity follows the residual's PSF.

The pyramid is a Fourier-filtering wavefront sensor. Linearised around the light that reaches its
focal mask, each of its four pupil images is a convolution of the phase phi [rad] (Fauvarque et al.
2019, JATIS 5, 039001; Chambouleyron et al. 2020, A&A 644, A6):

    dI_j = IR_j * phi,   TF_j(f) = FT(IR_j)(f) = i sum_xi w(xi) 1_j(xi) [1_j(xi + f) - 1_j(xi - f)]

where 1_j is the indicator of facet j in the focal plane, f the phase's spatial frequency and w the
distribution of the light on the mask over one modulation cycle: the modulation circle convolved
with the PSF. A flat wavefront (calibration) makes w the circle blurred by the diffraction-limited
PSF; a turbulent residual spreads w over the residual's PSF, and light far from the facets' edges
carries no signal: the *optical gains* fall, mode by mode, as the residual grows. That is the
effect this model exists for: the geometric model's (2/pi) asin response grows with the residual
instead, and the full diffractive model is ~50x slower.

Derivation, for facet j with the reference light a point xi on the mask: the detector field is
m_j(xi) + i (M_j,xi * phi) to first order (M_j,xi the inverse transform of the shifted facet
indicator), so the intensity's first-order term has the transform
i Phi(f) [1_j(xi) 1_j(xi + f) - 1_j(xi) 1_j(xi - f)]; summing over xi weighted by w gives TF_j.
Treating the residual's speckles as incoherent reference points, w = circle * PSF_residual, is the
convolutional model's approximation (Chambouleyron et al. 2020 validate it against end-to-end
simulation; here tests/unit/test_convolutional_pyramid.py checks it against `DiffractivePyramid`
and OOPAO). The sum over xi with a quadrant indicator is a 2-D cumulative sum of w, so a new
transfer function costs two FFTs and four cumulative sums.

Time: `follow(residual)` adds one loop frame's residual PSF (at the sensing wavelength) to a window
of `psf_frames` frames; at the window's end (and at the first frame after `reset`) the transfer
functions are rebuilt from the window's mean PSF and hold until the next rebuild. `quadrants(opd)`
applies the current transfer functions and changes nothing, so a push-pull around a residual reads
the sensor's optical gains as the loop left them. Signals saturate at +-1 (all the light on one
side), as every pyramid's normalised signal does.

Discretisation: the pupil field of n phase samples is zero-padded to M = `padding` n, so the focal
plane is sampled at lambda / (padding D) over +-n/2 lambda/D and the PSF's modulation shift is
exact (its transform, the field's autocorrelation, fits in M for padding >= 2). The focal samples sit
at half-integer frequencies (as in `DiffractivePyramid`), so none falls on a facet edge.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.fft

from .pupil import Pupil
from .pyramid import _block_sum, _PyramidBase

FACETS = ((-1, -1), (1, -1), (-1, 1), (1, 1))
"""Signs (x, y) of the four facets, in the order of the pupil images (x-, y-), (x+, y-), (x-, y+), (x+, y+)."""


class ConvolutionalPyramid(_PyramidBase):
    """Linear Fourier model of the modulated pyramid with transfer functions rebuilt from the residual's
    PSF every `psf_frames` loop frames (see module docstring)."""

    def __init__(
        self,
        pupil: Pupil,
        n_sub: int,
        modulation_lambda_over_d: float,
        wavelength_m: float,
        n_modulation_points: int,
        psf_frames: int = 10,
        padding: int = 2,
    ):
        super().__init__(pupil, n_sub, modulation_lambda_over_d, wavelength_m)
        if psf_frames < 1 or padding < 2:
            raise ValueError("psf_frames must be >= 1 and padding >= 2")
        n = pupil.n_px
        M = padding * n
        self.M = M
        """Side of the padded pupil and focal grids [px]."""
        self.psf_frames = psf_frames
        """Loop frames whose mean PSF sets the transfer functions [-]."""
        self._k = 2 * math.pi / wavelength_m
        amp = pupil.mask.astype(np.float64)
        # Half-sample ramp: the focal plane at frequencies k + 1/2 (FFT order), none on an edge.
        j = np.arange(n)
        ramp = np.exp(-1j * np.pi * (j[None, :] + j[:, None]) / M)
        self._field_amp = (amp * ramp).astype(np.complex64)
        self._field = np.zeros((M, M), np.complex64)
        self._psf_norm = 1.0 / (float(amp.sum()) * M * M)
        # The modulation circle as a multiplier of the PSF's transform (a shift theorem per point):
        # the PSF convolved with the circle is fft2(ifft2(psf) * ring).
        theta = 2 * np.pi * np.arange(n_modulation_points) / n_modulation_points
        rho = modulation_lambda_over_d * padding  # circle radius [focal samples]
        x = np.fft.fftfreq(M) * M  # conjugate (pupil-plane) index, FFT order
        ex = np.exp(-2j * np.pi * rho * np.cos(theta)[:, None] * x[None, :] / M)  # (K, M) along x
        ey = np.exp(-2j * np.pi * rho * np.sin(theta)[:, None] * x[None, :] / M)  # (K, M) along y
        self._ring = (ey[:, :, None] * ex[:, None, :]).mean(axis=0).astype(np.complex64)
        # Gather indices of the cumulative sums: A_j(f) = S_j[max(-s_y f_y, 0), max(-s_x f_x, 0)].
        f = np.round(np.fft.fftfreq(M) * M).astype(np.int64)
        self._idx = {+1: (np.clip(-f, 0, None), np.clip(f, 0, None)),  # (at f, at -f) for a facet of sign +1
                     -1: (np.clip(f, 0, None), np.clip(-f, 0, None))}
        self._grad = np.zeros((2, M, M), np.float32)
        m = pupil.mask
        self._mx = m[:, :-1] & m[:, 1:]  # differences between neighbours both in the pupil
        self._my = m[:-1, :] & m[1:, :]
        self._rows, self._cols = (a.astype(np.int64) for a in np.nonzero(self.valid))
        fr = np.fft.fftfreq(M)
        self._dx = (np.exp(2j * np.pi * fr[: M // 2 + 1]) - 1)[None, :]  # forward difference, rfft layout
        self._dy = (np.exp(2j * np.pi * fr) - 1)[:, None]
        # Subaperture binning of the pupil samples: mean over the illuminated ones.
        count = _block_sum(amp, self.p)
        self._inv_count = np.where(count > 0, 1.0 / np.maximum(count, 1.0), 0.0)
        flux = (self.fill * self.p**2 / amp.sum())[self.valid]
        self._quarter_flux = 0.25 * flux
        self.calibration_psf = self.psf(np.zeros((n, n)))
        """PSF of a flat wavefront at the sensing wavelength, focal grid in FFT order (sums to 1)."""
        self.reset()

    # -- state --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the calibration state: transfer functions of a flat wavefront, empty PSF window."""
        self.set_psf(self.calibration_psf)
        self._psf_sum = np.zeros((self.M, self.M))
        self._n_window = 0
        self._fresh = True

    def follow(self, residual_opd: np.ndarray) -> None:
        """Add one loop frame's residual [m] to the PSF window; rebuild the transfer functions when the
        window is full (and at the first frame after `reset`)."""
        self._psf_sum += self.psf(residual_opd)
        self._n_window += 1
        if self._fresh or self._n_window >= self.psf_frames:
            self.set_psf(self._psf_sum / self._n_window)
            self._psf_sum[:] = 0.0
            self._n_window = 0
            self._fresh = False

    def psf(self, opd: np.ndarray) -> np.ndarray:
        """Short-exposure PSF of an optical path map [m] at the sensing wavelength, on the focal grid in
        FFT order (half-integer frequencies), summing to 1."""
        n = self.pupil.n_px
        ph = (np.asarray(opd) * self._k).astype(np.float32)
        field = self._field[:n, :n]
        field.real, field.imag = np.cos(ph), np.sin(ph)  # (numpy's complex exp is ~8x slower)
        field *= self._field_amp
        f = scipy.fft.fft2(self._field, workers=1)
        return (f.real * f.real + f.imag * f.imag).astype(np.float64) * self._psf_norm

    def set_psf(self, psf: np.ndarray) -> None:
        """Transfer functions for light `psf` (focal grid, FFT order) on the mask before modulation."""
        otf = scipy.fft.ifft2(psf.astype(np.float32), workers=1)
        w = scipy.fft.fft2(otf * self._ring, workers=1).real.astype(np.float64)
        w = np.maximum(scipy.fft.fftshift(w), 0.0)  # centred: index c <-> frequency c - M/2 + 1/2
        w /= w.sum()
        self.light_on_mask = w
        """Light on the mask over a modulation cycle, centred focal grid (sums to 1) [-]."""
        h = self.M // 2
        tf_x = np.zeros((self.M, self.M))
        tf_y = np.zeros((self.M, self.M))
        for sx, sy in FACETS:
            # The facet's quadrant, flipped so that its distance from each edge grows with the index.
            q = w[h:] if sy > 0 else w[:h][::-1]
            q = q[:, h:] if sx > 0 else q[:, :h][:, ::-1]
            S = np.zeros((h + 1, h + 1))
            S[:h, :h] = q[::-1, ::-1].cumsum(axis=0).cumsum(axis=1)[::-1, ::-1]
            (iy, iy_neg), (ix, ix_neg) = self._idx[sy], self._idx[sx]
            tf = S.take(iy, axis=0).take(ix, axis=1) - S.take(iy_neg, axis=0).take(ix_neg, axis=1)  # A_j(f) - A_j(-f)
            tf_x += sx * tf
            tf_y += sy * tf
        # TF = i (A(f) - A(-f)): odd and imaginary, so the filtered phase is real (rfft layout). Applied to
        # the phase's differences inside the pupil, TF / (exp(2 pi i f / M) - 1): the pupil's edge is
        # then no phase step (see the module docstring).
        c = self.M // 2 + 1
        with np.errstate(divide="ignore", invalid="ignore"):
            hx = np.where(self._dx != 0, 1j * tf_x[:, :c] / self._dx, 0.0)
            hy = np.where(self._dy != 0, 1j * tf_y[:, :c] / self._dy, 0.0)
        hx[:, 0] = hx[:, 1]  # the limit f_x -> 0 (TF_x vanishes there for light symmetric in x)
        hy[0, :] = 0.5 * (hy[1, :] + hy[-1, :])
        self._h = np.stack([hx, hy]).astype(np.complex64)

    # -- measurement ----------------------------------------------------------------------------
    def signals(self, opd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised signals (sx, sy) of each valid subaperture for an optical path map [m], in [-1, 1]."""
        g = self._grad
        _differences(np.ascontiguousarray(opd, dtype=np.float64), self._k, self._mx, self._my, g)
        spec = scipy.fft.rfft2(g, workers=1)
        spec *= self._h
        s = scipy.fft.irfft2(spec, s=(self.M, self.M), workers=1)
        out = np.empty((2, self.n_valid))
        _bin_clip(s, self.pupil.mask, self.p, self._inv_count, self._rows, self._cols, out)
        return out[0], out[1]

    def quadrants(self, opd: np.ndarray) -> np.ndarray:
        """Light in the four pupil images per valid subaperture (fractions of the flux), (4, n_valid)."""
        sx, sy = self.signals(opd)
        f = self._quarter_flux
        return np.stack([f * (1 - sx) * (1 - sy), f * (1 + sx) * (1 - sy), f * (1 - sx) * (1 + sy), f * (1 + sx) * (1 + sy)])


@numba.njit(cache=True, nogil=True)
def _differences(opd, k, mx, my, g):  # pragma: no cover - compiled
    """g[0] = x-differences, g[1] = y-differences of the phase k opd between neighbours both in the pupil
    (0 elsewhere), in the top-left n x n corner of the padded grids."""
    n = opd.shape[0]
    for i in range(n):
        for j in range(n):
            g[0, i, j] = k * (opd[i, j + 1] - opd[i, j]) if j < n - 1 and mx[i, j] else 0.0
            g[1, i, j] = k * (opd[i + 1, j] - opd[i, j]) if i < n - 1 and my[i, j] else 0.0


@numba.njit(cache=True, nogil=True)
def _bin_clip(s, mask, p, inv_count, rows, cols, out):  # pragma: no cover - compiled
    """Mean of each valid subaperture's illuminated samples of the filtered signals s (2, M, M),
    clipped to [-1, 1]: out (2, n_valid)."""
    for v in range(rows.size):
        r, c = rows[v], cols[v]
        for a in range(2):
            acc = 0.0
            for i in range(r * p, r * p + p):
                for j in range(c * p, c * p + p):
                    if mask[i, j]:
                        acc += s[a, i, j]
            x = acc * inv_count[r, c]
            out[a, v] = min(max(x, -1.0), 1.0)
