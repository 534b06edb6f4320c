"""Modulated pyramid wavefront sensor, in two optical models with the same output.

Both return the light in the four pupil images, per subaperture, as fractions of the incoming flux:
`(4, n_valid_subapertures)` in the order (x-, y-), (x+, y-), (x-, y+), (x+, y+), where x+ is the half
of the focal plane that a positive x-gradient of the optical path moves the spot into. The
detector (noise) and the slope computation (`slopes`) are shared, so both models are calibrated
and used the same way.

- `GeometricPyramid` (fast): geometric optics. A ray with local tilt alpha on a pyramid modulated on
  a circle of radius R spends a fraction (1/pi) arccos(-alpha_x / R) of the modulation period on the
  x+ side, so the signal is (2/pi) arcsin(alpha_x / R), saturating at +-1 for |alpha_x| >= R: the
  sensor's known saturation beyond the modulation. alpha is each subaperture's mean gradient (what
  its detector pixel integrates). Applying the arcsin per phase sample instead made the model
  strongly non-linear for small high-order modes whose sample-scale gradients exceed R, where the
  real (diffractive) sensor is linear: geometric optics does not hold at the sample scale.
- `DiffractivePyramid`: Fourier optics. For each of K points on the modulation circle the pupil field
  is propagated to the focal plane (FFT), multiplied by the pyramid's four-facet phase mask and
  propagated back; the intensities are summed over the modulation. Monochromatic at the band centre.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.fft

from .pupil import Pupil


def _block_sum(a: np.ndarray, p: int) -> np.ndarray:
    n = a.shape[-1] // p
    return a.reshape(a.shape[:-2] + (n, p, n, p)).sum(axis=(-3, -1))


class _PyramidBase:
    def __init__(self, pupil: Pupil, n_sub: int, modulation_lambda_over_d: float, wavelength_m: float):
        if pupil.n_px % n_sub:
            raise ValueError("pupil samples must be a multiple of the subapertures across")
        self.pupil = pupil
        self.n_sub = n_sub
        self.p = pupil.n_px // n_sub
        """Phase samples across one subaperture [px]."""
        self.wavelength_m = wavelength_m
        self.modulation_lambda_over_d = modulation_lambda_over_d
        self.modulation_rad = modulation_lambda_over_d * wavelength_m / pupil.diameter_m
        """Modulation radius on sky [rad]."""
        fill = _block_sum(pupil.mask.astype(float), self.p) / self.p**2
        self.fill = fill
        """Illuminated fraction of each subaperture, (n_sub, n_sub)."""
        self.valid = fill >= 0.5
        """Subapertures used for slopes, (n_sub, n_sub) bool."""
        self.n_valid = int(self.valid.sum())

    @property
    def n_slopes(self) -> int:
        return 2 * self.n_valid

    def pupil_images(self, quadrants: np.ndarray) -> np.ndarray:
        """The detector as an AO engineer sees it: the four pupil images of (4, n_valid) quadrant
        signals, tiled 2 x 2, zero outside the valid subapertures, (2 n_sub, 2 n_sub) [same unit]."""
        n = self.n_sub
        img = np.zeros((2 * n, 2 * n), dtype=np.asarray(quadrants).dtype)
        for k, (r, c) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            img[r * n:(r + 1) * n, c * n:(c + 1) * n][self.valid] = quadrants[k]
        return img


class GeometricPyramid(_PyramidBase):
    """Fast geometric-optics modulated pyramid (see module docstring)."""

    def __init__(self, pupil: Pupil, n_sub: int, modulation_lambda_over_d: float, wavelength_m: float):
        super().__init__(pupil, n_sub, modulation_lambda_over_d, wavelength_m)
        m = pupil.mask
        n = pupil.n_px
        # Finite differences between neighbouring samples that are both in the pupil; each belongs to
        # the subaperture of its first sample.
        mx = np.zeros((n, n), bool)
        mx[:, :-1] = m[:, :-1] & m[:, 1:]
        my = np.zeros((n, n), bool)
        my[:-1, :] = m[:-1, :] & m[1:, :]
        cx = _block_sum(mx.astype(float), self.p)
        cy = _block_sum(my.astype(float), self.p)
        # Weight of each difference in its subaperture's mean (0 where a sample is outside the pupil).
        self._wx = mx / np.maximum(np.kron(cx, np.ones((self.p, self.p))), 1)
        self._wy = my / np.maximum(np.kron(cy, np.ones((self.p, self.p))), 1)
        self._sub_rows, self._sub_cols = (a.astype(np.int64) for a in np.nonzero(self.valid))
        total = m.sum()
        flux = (self.fill * self.p**2 / total)[self.valid]  # share of the pupil's light per subaperture
        self._quarter_flux = 0.25 * flux
        self._scale = 1.0 / (pupil.pixel_m * self.modulation_rad)  # optical-path difference -> alpha / R

    def local_signals(self, opd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Subaperture-averaged geometric signals (sx, sy) in [-1, 1] for an optical path map [m]."""
        q = self.quadrants(opd)
        inv = 1.0 / np.maximum(q.sum(axis=0), 1e-300)
        return (q[1] + q[3] - q[0] - q[2]) * inv, (q[2] + q[3] - q[0] - q[1]) * inv

    def quadrants(self, opd: np.ndarray) -> np.ndarray:
        """Light in the four pupil images per valid subaperture (fractions of the flux), (4, n_valid)."""
        q = np.empty((4, self.n_valid))
        _geometric_quadrants(
            np.ascontiguousarray(opd, dtype=float), self._wx, self._wy, self._scale, self.p, self._sub_rows, self._sub_cols,
            self._quarter_flux, _ASIN, q,
        )
        return q


FIELD_SAMPLES_PER_PITCH = 2
"""The diffractive model samples the pupil field at least this many times per DM actuator pitch [-]."""
FOCAL_MARGIN_LAMBDA_OVER_D = 5.0
"""Focal-plane field of view the diffractive model keeps beyond the modulation radius [lambda/D]."""
MAX_HALO_OUTSIDE = 0.2
"""Largest share of the light that the uncorrected seeing halo may throw beyond the focal plane's
edge, averaged over the modulation [-]. Measured on OOPAO's PAPYRUS-like 16x16 configuration: a
focal plane losing 21 % gave the same residual as one 4x wider (within 1 %); losing 28 % (r0 = 0.05 m)
diverged to 1.5-3x the wider one's residual."""
KOLMOGOROV_HALO = 0.023 * 2.0 * math.pi * 3.0 / 5.0
"""Share of the light beyond spatial frequency f of a Kolmogorov phase screen, in units of
(r0 f)^(-5/3): the integral of 0.023 r0^(-5/3) f^(-11/3) over the plane outside radius f [-]."""


def halo_outside(n_field: int, modulation_lambda_over_d: float, d_over_r0: float) -> float:
    """Share of the light the seeing halo throws past the edge of a focal plane n_field / 2 lambda/D
    wide in each direction, the PSF displaced by the modulation radius: the Kolmogorov wing beyond
    (n_field / 2 - R) lambda/D, KOLMOGOROV_HALO (D/r0 / (n_field/2 - R))^(5/3) [-]. An AO loop
    corrects only inside its control radius (pitches / 2 lambda/D, inside the focal plane): the wing
    beyond is the open-loop one, and the light there wraps onto the opposite facets (periodic FFT)."""
    reach = n_field / 2.0 - modulation_lambda_over_d
    if d_over_r0 <= 0:
        return 0.0
    if reach <= 0:
        return 1.0
    return min(1.0, KOLMOGOROV_HALO * (d_over_r0 / reach) ** (5.0 / 3.0))


def field_oversampling(n_sub: int, n_pupil_px: int, pupil_pitches: float, modulation_lambda_over_d: float,
                       d_over_r0: float = 0.0) -> int:
    """The factor u (a divisor of the phase samples per subaperture) by which the diffractive model
    samples the pupil field more finely than the subapertures: the smallest u for which the field has
    FIELD_SAMPLES_PER_PITCH samples per DM pitch, the focal plane (n_sub u / 2 lambda/D in each
    direction) holds the modulation circle plus FOCAL_MARGIN_LAMBDA_OVER_D, and the seeing halo of
    `d_over_r0` (D / r0 at the sensing wavelength) loses at most MAX_HALO_OUTSIDE past its edge.

    Why: sampled at the subapertures only, the field exp(i phi) aliases the DM's highest spatial
    frequencies, and the light the modulation and the turbulence throw past the focal plane's edge
    wraps onto the opposite facet: on PAPYRUS's 15-pitch DM that made 16 subapertures (and 15, 18)
    diverge while 20 and 30 closed, and at r0 = 0.05 m the 16x16 model with u = 2 diverged where u = 4
    closed. Raises ConfigError when no divisor of n_pupil_px / n_sub is fine enough, naming the
    nearest telescope.n_pupil_px that is."""
    from po4ao.common.config import ConfigError

    need = max(FIELD_SAMPLES_PER_PITCH * pupil_pitches, 2.0 * (modulation_lambda_over_d + FOCAL_MARGIN_LAMBDA_OVER_D))

    def fits(n_field: int) -> bool:
        return n_field >= need - 1e-9 and halo_outside(n_field, modulation_lambda_over_d, d_over_r0) <= MAX_HALO_OUTSIDE

    p = n_pupil_px // n_sub
    for u in range(1, p + 1):
        if p % u == 0 and fits(n_sub * u):
            return u
    u_min = next(u for u in range(1, 10_000) if fits(n_sub * u))
    halo = halo_outside(n_pupil_px, modulation_lambda_over_d, d_over_r0)
    raise ConfigError(
        f"wfs.model 'diffractive' needs at least {need:g} field samples across the pupil ({FIELD_SAMPLES_PER_PITCH} per DM "
        f"pitch: {FIELD_SAMPLES_PER_PITCH} x dm.pupil_pitches = {FIELD_SAMPLES_PER_PITCH * pupil_pitches:g}; a focal plane "
        f"holding the modulation + {FOCAL_MARGIN_LAMBDA_OVER_D:g} lambda/D: {2.0 * (modulation_lambda_over_d + FOCAL_MARGIN_LAMBDA_OVER_D):g}), "
        f"and enough that the seeing halo at D/r0 = {d_over_r0:.1f} (at the sensing wavelength) loses at most "
        f"{MAX_HALO_OUTSIDE:.0%} past the focal plane's edge ({halo:.1%} with {n_pupil_px}); telescope.n_pupil_px = "
        f"{n_pupil_px} gives at most {n_pupil_px} with wfs.n_sub = {n_sub}: "
        f"use telescope.n_pupil_px = {n_sub * u_min} (or a multiple of it)")


class DiffractivePyramid(_PyramidBase):
    """Fourier-optics modulated pyramid (see module docstring): the field sampled u times per
    subaperture across the pupil (`field_oversampling`), 2x padding, the detector binned back to
    the subapertures."""

    def __init__(
        self,
        pupil: Pupil,
        n_sub: int,
        modulation_lambda_over_d: float,
        wavelength_m: float,
        n_modulation_points: int,
        pupil_pitches: float,
        d_over_r0: float = 0.0,
    ):
        super().__init__(pupil, n_sub, modulation_lambda_over_d, wavelength_m)
        self.u = field_oversampling(n_sub, pupil.n_px, pupil_pitches, modulation_lambda_over_d, d_over_r0)
        """Field samples per subaperture, across [-]."""
        n = n_sub * self.u
        M = 2 * n
        self.M = M
        self.p_field = self.p // self.u
        """Phase samples per field sample, across [px]."""
        fill = _block_sum(pupil.mask.astype(float), self.p_field) / self.p_field**2
        self.amplitude = np.sqrt(fill)
        """Field amplitude of each pupil-field sample (sqrt of its illuminated fraction)."""
        self._inv_count = np.where(fill > 0, 1 / np.maximum(fill * self.p_field**2, 1), 0.0)
        j = np.arange(n)
        x = j[None, :] - (n - 1) / 2
        y = j[:, None] - (n - 1) / 2
        theta = 2 * np.pi * np.arange(n_modulation_points) / n_modulation_points
        R = modulation_lambda_over_d
        tilts = np.exp(2j * np.pi * R * (np.cos(theta)[:, None, None] * x + np.sin(theta)[:, None, None] * y) / n)
        # Half-sample ramp: the focal plane is sampled at half-integer frequencies, so no sample sits on
        # the pyramid's edges. Pupil placed at [n/2, 3n/2) of the padded array.
        pos = j + n // 2
        ramp = np.exp(-1j * np.pi * (pos[None, :] + pos[:, None]) / M)
        self._input = (tilts * ramp * self.amplitude).astype(np.complex64)
        k = np.arange(M)
        nu = np.where(k < M // 2, k + 0.5, k + 0.5 - M)
        s = n / 2  # each facet shifts its image by half a pupil: the four images tile the 2n x 2n plane
        self._mask = np.exp(2j * np.pi * s * (np.abs(nu)[None, :] + np.abs(nu)[:, None]) / M).astype(np.complex64)
        self._padded = np.zeros((n_modulation_points, M, M), np.complex64)
        self._sl = slice(n // 2, n // 2 + n)
        self._norm = 1.0 / (n_modulation_points * float(np.sum(self.amplitude**2)) * M * M)

    def intensity(self, opd: np.ndarray) -> np.ndarray:
        """Detector-plane intensity summed over the modulation, binned to the subapertures, (2 n_sub,
        2 n_sub), as fractions of the flux."""
        binned = _block_sum(np.where(self.pupil.mask, opd, 0.0), self.p_field) * self._inv_count
        phasor = np.exp((2j * np.pi / self.wavelength_m) * binned).astype(np.complex64)
        self._padded[:, self._sl, self._sl] = self._input * phasor
        f = scipy.fft.fft2(self._padded, workers=1, overwrite_x=False)
        f *= self._mask
        g = scipy.fft.ifft2(f, workers=1, overwrite_x=True, norm="forward")
        img = (g.real**2 + g.imag**2).sum(axis=0) * self._norm
        return _block_sum(img, self.u) if self.u > 1 else img

    def quadrants(self, opd: np.ndarray) -> np.ndarray:
        """Light in the four pupil images per valid subaperture (fractions of the flux), (4, n_valid)."""
        img = self.intensity(opd)
        n = self.n_sub
        # x+ focal half -> columns [0, n); y+ -> rows [0, n) (each facet shifts by -n/2).
        blocks = (img[n:, n:], img[n:, :n], img[:n, n:], img[:n, :n])
        return np.stack([b[self.valid] for b in blocks])


def _asin_series() -> np.ndarray:
    """Coefficients c_k of asin(x) / x = sum c_k (x^2)^k on |x| <= 1/2 (least squares, error < 1e-9)."""
    x = np.linspace(1e-6, 0.5, 4000)
    return np.polynomial.polynomial.polyfit(x * x, np.arcsin(x) / x, 6)


_ASIN = _asin_series()


@numba.njit(cache=True, nogil=True, inline="always")
def _asin(t, c):  # pragma: no cover - compiled
    """arcsin on [-1, 1]: a polynomial on |t| <= 1/2, asin(t) = pi/2 - 2 asin(sqrt((1 - t) / 2)) above
    (libm's asin costs ~13 ns; the geometric WFS evaluates thousands per frame)."""
    a = abs(t)
    if a > 0.5:
        u = math.sqrt((1.0 - a) * 0.5)
        z = u * u
    else:
        u = a
        z = a * a
    z2 = z * z
    p = (c[0] + c[1] * z) + z2 * (c[2] + c[3] * z) + z2 * z2 * (c[4] + c[5] * z + z2 * c[6])  # Estrin
    r = u * p
    if a > 0.5:
        r = math.pi / 2 - 2.0 * r
    return r if t >= 0 else -r


@numba.njit(cache=True, nogil=True, fastmath=True)
def _geometric_quadrants(opd, wx, wy, scale, p, rows, cols, quarter_flux, coef, q):  # pragma: no cover - compiled
    """(2/pi) arcsin(clip(alpha / R)) of each valid subaperture's mean gradients, turned into the four
    pupil images' light: f/4 (1 +- sx)(1 +- sy)."""
    k = 2.0 / math.pi
    for s in range(rows.size):
        ax = 0.0
        ay = 0.0
        for i in range(rows[s] * p, rows[s] * p + p):
            for j in range(cols[s] * p, cols[s] * p + p):
                if wx[i, j] > 0.0:  # (also keeps the last column/row from reading past the edge)
                    ax += wx[i, j] * (opd[i, j + 1] - opd[i, j])
                if wy[i, j] > 0.0:
                    ay += wy[i, j] * (opd[i + 1, j] - opd[i, j])
        sx = k * _asin(min(max(ax * scale, -1.0), 1.0), coef)
        sy = k * _asin(min(max(ay * scale, -1.0), 1.0), coef)
        f = quarter_flux[s]
        q[0, s] = f * (1 - sx) * (1 - sy)
        q[1, s] = f * (1 + sx) * (1 - sy)
        q[2, s] = f * (1 - sx) * (1 + sy)
        q[3, s] = f * (1 + sx) * (1 + sy)


def slopes(quadrants: np.ndarray) -> np.ndarray:
    """Pyramid slopes [sx, sy] (2 n_valid,) normalised by the mean light per subaperture."""
    out = np.empty(2 * quadrants.shape[1])
    _slopes(np.ascontiguousarray(quadrants, dtype=float), out)
    return out


@numba.njit(cache=True, nogil=True)
def _slopes(q, out):  # pragma: no cover - compiled
    n = q.shape[1]
    total = 0.0
    for i in range(n):
        total += q[0, i] + q[1, i] + q[2, i] + q[3, i]
    inv = 1.0 / max(total / n, 1e-12)
    for i in range(n):
        a = q[3, i] - q[0, i]
        b = q[1, i] - q[2, i]
        out[i] = (a + b) * inv
        out[n + i] = (a - b) * inv
