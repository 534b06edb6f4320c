"""Multi-layer von Karman frozen-flow atmosphere that never repeats.

Each layer is an Assemat & Wilson (2006) "infinite" phase screen: a window slightly larger than the
pupil that is extended, a line at a time, on whichever side the wind carries it toward, with new
phase drawn conditionally on a Fried & Clark (2008) stencil of the window (dense at the edge,
sparse deep inside, which keeps the large scales right; aotools builds the matrices A and B).
Because a square window can be extended on any edge with the same matrices, a layer can move in
any direction. The window is a quarter of the pupil wider than the pupil on each side: the
conditional extension is least exact at the scale of the window, and the guard keeps the pupil's
scales within 10 % of von Karman (tests/unit/test_atmosphere.py).

Sub-pixel motion is bilinear interpolation of the window, as in hcipy's and most AO simulators'
frozen flow. It smooths the sample-scale structure at fractional offsets (structure function at one
sample up to ~25 % low, at four samples < 10 %): scales well below the DM pitch (4 samples).

Screens are generated for r0 = 1 m and scaled: a layer with Cn2 fraction f has r0_l = r0 f^(-3/5), so
its phase is r0^(-5/6) f^(1/2) times the unit screen. Phase is kept as optical path difference [m]
(r0 is quoted at 500 nm), which is achromatic.

The window of each layer lives inside a larger buffer: extending writes one line beside the window
and moves its origin, and the window is copied back to the middle only when it reaches the edge.
The per-frame work (advance every layer, sum the bilinear samples) runs in two compiled kernels.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from aotools.turbulence import infinitephasescreen, phasescreen

R0_WAVELENGTH_M = 500e-9
"""Wavelength at which r0 is quoted [m]."""


def r0_at(r0_m: float, wavelength_m: float) -> float:
    """Fried parameter at `wavelength_m` of one quoted at R0_WAVELENGTH_M: r0 grows as lambda^(6/5) [m]."""
    return r0_m * (wavelength_m / R0_WAVELENGTH_M) ** (6.0 / 5.0)

MARGIN = 48
"""Lines of room on each side of a layer's window before it is moved back to the middle."""

_NORMALS = 256
"""Standard normals drawn ahead per layer (one line of new phase uses `width` of them)."""


class _FriedClarkStencil(infinitephasescreen.PhaseScreen):
    """aotools' conditional-extension matrices with the Fried & Clark (2008) stencil (dense near the
    edge, sparse far into the window), for von Karman statistics; no screen is generated."""

    def __init__(self, width: int, pixel_m: float, L0_m: float):
        self.nx_size = self.requested_nx_size = self.stencil_length = width
        self.stencil_length_factor = 1  # the stencil stays inside the window
        self.pixel_scale = pixel_m
        self.r0 = 1.0
        self.L0 = L0_m
        self.set_X_coords()
        infinitephasescreen.PhaseScreenKolmogorov.set_stencil_coords(self)
        self.calc_seperations()
        self.make_covmats()  # turb.phase_covariance: von Karman
        self.makeAMatrix()
        self.makeBMatrix()


def extension_matrices(width: int, pixel_m: float, L0_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (width, n_stencil), B (width, width) and the stencil (n_stencil, 2) that add one line (r0 = 1 m).

    new = A @ z_stencil + B @ xi with xi standard normal; stencil rows are (line, position): line 0
    is the window's edge line next to the new one, positions run along the line.
    """
    ref = _FriedClarkStencil(width, pixel_m, L0_m)
    return np.ascontiguousarray(ref.A_mat), np.ascontiguousarray(ref.B_mat), ref.stencil_coords.astype(np.int64)


class Atmosphere:
    """Frozen-flow layers summed into the turbulent optical path on an (n_px, n_px) pupil grid."""

    def __init__(
        self,
        n_px: int,
        pixel_m: float,
        r0_m: float,
        L0_m: float,
        cn2_fractions: list[float],
        wind_speed_m_s: list[float],
        wind_direction_deg: list[float],
        dt_s: float,
        guard_px: int | None = None,
    ):
        f = np.asarray(cn2_fractions, dtype=float)
        if np.any(f < 0) or f.sum() <= 0:
            raise ValueError("Cn2 fractions must be non-negative with a positive sum")
        self.n_px = n_px
        self.pixel_m = pixel_m
        """Sample spacing [m]."""
        self.L0_m = L0_m
        """Outer scale [m]."""
        self.dt_s = dt_s
        """Frame time [s]."""
        self.cn2_fractions = f / f.sum()
        self.velocities_px = np.array(
            [[v * math.cos(math.radians(d)), v * math.sin(math.radians(d))] for v, d in zip(wind_speed_m_s, wind_direction_deg)]
        ) * (dt_s / pixel_m)
        """Motion of each layer (vx, vy) per frame [px]."""
        self._max_lines_per_step = int(np.ceil(np.abs(self.velocities_px).sum(axis=1).max())) + 2
        # One sample each side for the bilinear shift, plus `guard_px` each side so that the scales the
        # pupil sees are well inside the window (the conditional extension is least exact at its scale).
        guard_px = max(2, n_px // 4) if guard_px is None else guard_px
        self.width = n_px + 2 + 2 * guard_px
        self.guard_px = guard_px
        self.A, self.B, self.stencil = extension_matrices(self.width, pixel_m, L0_m)
        size = self.width + 2 * MARGIN
        n_layers = len(f)
        self._buffers = np.zeros((n_layers, size, size))
        self._origins = np.full((n_layers, 2), MARGIN, dtype=np.int64)
        self._offsets = np.zeros((n_layers, 2))
        self._normals = np.zeros((n_layers, _NORMALS, self.width))
        self._used = np.zeros(n_layers, dtype=np.int64)
        self._rngs = [np.random.default_rng(0)] * n_layers
        self.frame = 0
        self.set_r0(r0_m)

    @property
    def n_layers(self) -> int:
        return len(self.cn2_fractions)

    def set_r0(self, r0_m: float) -> None:
        """Change the seeing (all layers scale together) [m at 500 nm]."""
        self.r0_m = r0_m
        """Fried parameter at 500 nm [m]."""
        self._weights = np.sqrt(self.cn2_fractions) * r0_m ** (-5 / 6) * R0_WAVELENGTH_M / (2 * np.pi)

    def reset(self, seed: int | np.random.SeedSequence) -> None:
        """Fresh, independent screens for every layer."""
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        self._rngs = [np.random.default_rng(c) for c in ss.spawn(self.n_layers)]
        w = self.width
        big = 4 * w  # a larger FFT screen with subharmonics keeps the low orders right
        self._buffers[:] = 0.0
        self._origins[:] = MARGIN
        self._offsets[:] = 0.0
        for l, rng in enumerate(self._rngs):
            scrn = phasescreen.ft_sh_phase_screen(1.0, big, self.pixel_m, self.L0_m, 1e-10, seed=rng)
            self._buffers[l, MARGIN : MARGIN + w, MARGIN : MARGIN + w] = scrn[:w, :w]
            self._normals[l] = rng.standard_normal((_NORMALS, w))
        self._used[:] = 0
        self.frame = 0

    def step(self) -> None:
        """Advance one frame [dt_s]: every layer moves by its velocity."""
        if self._used.max() + self._max_lines_per_step > _NORMALS:
            for l in np.flatnonzero(self._used + self._max_lines_per_step > _NORMALS):
                self._normals[l] = self._rngs[l].standard_normal((_NORMALS, self.width))
                self._used[l] = 0
        _advance(self._buffers, self._origins, self._offsets, self.velocities_px, self.A, self.B, self.stencil, self._normals, self._used)
        self.frame += 1

    def opd(self) -> np.ndarray:
        """Turbulent optical path difference on the pupil grid [m], (n_px, n_px), a new array."""
        out = np.empty((self.n_px, self.n_px))
        _sum_bilinear(self._buffers, self._origins + self.guard_px, self._offsets, self._weights, out)
        return out

    def layer_phase(self, layer: int) -> np.ndarray:
        """One layer's unit-r0 phase on the pupil grid [rad at 500 nm for r0 = 1 m] (for checks)."""
        w = np.zeros(self.n_layers)
        w[layer] = 1.0
        out = np.empty((self.n_px, self.n_px))
        _sum_bilinear(self._buffers, self._origins + self.guard_px, self._offsets, w, out)
        return out


@numba.njit(cache=True, nogil=True, fastmath=True)
def _sum_bilinear(buffers, origins, offsets, weights, out):  # pragma: no cover - compiled
    """out = sum over layers of weight * bilinear sample of the layer's window at its offset."""
    n = out.shape[0]
    out[:, :] = 0.0
    for l in range(buffers.shape[0]):
        if weights[l] == 0.0:
            continue
        x0 = origins[l, 0] + 1
        y0 = origins[l, 1] + 1
        fx = offsets[l, 0]
        fy = offsets[l, 1]
        w = weights[l]
        c00 = w * (1 - fx) * (1 - fy)
        c01 = w * fx * (1 - fy)
        c10 = w * (1 - fx) * fy
        c11 = w * fx * fy
        b = buffers[l]
        for i in range(n):
            r0 = b[y0 + i]
            r1 = b[y0 + i + 1]
            for j in range(n):
                out[i, j] += c00 * r0[x0 + j] + c01 * r0[x0 + j + 1] + c10 * r1[x0 + j] + c11 * r1[x0 + j + 1]


@numba.njit(cache=True, nogil=True)
def _extend(buf, origin, axis, at_start, A, B, stencil, z):  # pragma: no cover - compiled
    """Add one line beside the window of one layer (axis 0: a column, 1: a row) and move its origin."""
    w = B.shape[0]
    size = buf.shape[0]
    if (at_start and origin[axis] == 0) or (not at_start and origin[axis] + w == size):
        x0, y0 = origin[0], origin[1]
        window = buf[y0 : y0 + w, x0 : x0 + w].copy()
        m = (size - w) // 2
        buf[m : m + w, m : m + w] = window
        origin[0] = m
        origin[1] = m
    x0, y0 = origin[0], origin[1]
    values = np.empty(stencil.shape[0])
    for s in range(stencil.shape[0]):
        k = stencil[s, 0]
        i = stencil[s, 1]
        if axis == 0:
            col = x0 + k if at_start else x0 + w - 1 - k
            values[s] = buf[y0 + i, col]
        else:
            row = y0 + k if at_start else y0 + w - 1 - k
            values[s] = buf[row, x0 + i]
    new = A @ values + B @ z
    if axis == 0:
        col = x0 - 1 if at_start else x0 + w
        for i in range(w):
            buf[y0 + i, col] = new[i]
    else:
        row = y0 - 1 if at_start else y0 + w
        for i in range(w):
            buf[row, x0 + i] = new[i]
    origin[axis] += -1 if at_start else 1


@numba.njit(cache=True, nogil=True)
def _advance(buffers, origins, offsets, velocities, A, B, stencil, normals, used):  # pragma: no cover - compiled
    """Move every layer by its velocity, extending windows as the pupil crosses whole samples."""
    # Frozen flow phi(x, t) = phi0(x - v t): the pupil's sampling point moves by -v on the screen.
    for l in range(buffers.shape[0]):
        for axis in range(2):
            offsets[l, axis] -= velocities[l, axis]
            while offsets[l, axis] < 0.0:
                _extend(buffers[l], origins[l], axis, True, A, B, stencil, normals[l, used[l]])
                used[l] += 1
                offsets[l, axis] += 1.0
            while offsets[l, axis] >= 1.0:
                _extend(buffers[l], origins[l], axis, False, A, B, stencil, normals[l, used[l]])
                used[l] += 1
                offsets[l, axis] -= 1.0
