"""Multi-layer von Karman frozen-flow atmosphere that never repeats.

Each layer is an Assemat & Wilson (2006) "infinite" phase screen: a window slightly larger than the
pupil that is extended, a line at a time, on whichever side the wind carries it toward, with new
phase drawn conditionally on the two edge lines (aotools builds the conditioning matrices A and B).
Because a square window can be extended on any edge with the same matrices, a layer can move in
any direction. Sub-pixel motion is bilinear interpolation of the window.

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

MARGIN = 48
"""Lines of room on each side of a layer's window before it is moved back to the middle."""

_NORMALS = 256
"""Standard normals drawn ahead per layer (one line of new phase uses `width` of them)."""


def extension_matrices(width: int, pixel_m: float, L0_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A (width, 2 width) and B (width, width) that add one line beside two existing ones (r0 = 1 m).

    new = A @ [line 0, line 1] + B @ z with z standard normal; line 0 is the one next to the new line.
    """
    ref = infinitephasescreen.PhaseScreenVonKarman(width, pixel_m, 1.0, L0_m, random_seed=0, n_columns=2)
    # aotools' stencil is its first two rows, row-major, and the new row lands before row 0.
    assert ref.stencil_coords.shape[0] == 2 * width and np.all(ref.stencil_coords[:width, 0] == 0)
    return np.ascontiguousarray(ref.A_mat), np.ascontiguousarray(ref.B_mat)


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
        self.width = n_px + 2  # one sample of margin each side for the bilinear shift
        self.A, self.B = extension_matrices(self.width, pixel_m, L0_m)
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
        _advance(self._buffers, self._origins, self._offsets, self.velocities_px, self.A, self.B, self._normals, self._used)
        self.frame += 1

    def opd(self) -> np.ndarray:
        """Turbulent optical path difference on the pupil grid [m], (n_px, n_px), a new array."""
        out = np.empty((self.n_px, self.n_px))
        _sum_bilinear(self._buffers, self._origins, self._offsets, self._weights, out)
        return out

    def layer_phase(self, layer: int) -> np.ndarray:
        """One layer's unit-r0 phase on the pupil grid [rad at 500 nm for r0 = 1 m] (for checks)."""
        w = np.zeros(self.n_layers)
        w[layer] = 1.0
        out = np.empty((self.n_px, self.n_px))
        _sum_bilinear(self._buffers, self._origins, self._offsets, w, out)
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
def _extend(buf, origin, axis, at_start, A, B, z):  # pragma: no cover - compiled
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
    stencil = np.empty(2 * w)
    for k in range(2):
        for i in range(w):
            if axis == 0:
                col = x0 + k if at_start else x0 + w - 1 - k
                stencil[k * w + i] = buf[y0 + i, col]
            else:
                row = y0 + k if at_start else y0 + w - 1 - k
                stencil[k * w + i] = buf[row, x0 + i]
    new = A @ stencil + B @ z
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
def _advance(buffers, origins, offsets, velocities, A, B, normals, used):  # pragma: no cover - compiled
    """Move every layer by its velocity, extending windows as the pupil crosses whole samples."""
    # Frozen flow phi(x, t) = phi0(x - v t): the pupil's sampling point moves by -v on the screen.
    for l in range(buffers.shape[0]):
        for axis in range(2):
            offsets[l, axis] -= velocities[l, axis]
            while offsets[l, axis] < 0.0:
                _extend(buffers[l], origins[l], axis, True, A, B, normals[l, used[l]])
                used[l] += 1
                offsets[l, axis] += 1.0
            while offsets[l, axis] >= 1.0:
                _extend(buffers[l], origins[l], axis, False, A, B, normals[l, used[l]])
                used[l] += 1
                offsets[l, axis] -= 1.0
