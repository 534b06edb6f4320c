"""Multi-layer von Karman frozen-flow atmosphere that never repeats.

Each layer is an Assemat & Wilson (2006) "infinite" phase screen: a window slightly larger than the
pupil that is extended, a row or a column at a time, on whichever side the wind carries it toward,
with new phase drawn conditionally on the two edge rows (aotools builds the conditioning matrices).
Because the extension works on any edge of a square window, a layer can move in any direction.
Sub-pixel motion is bilinear interpolation of the window.

Screens are generated for r0 = 1 m and scaled: a layer with Cn2 fraction f has r0_l = r0 f^(-3/5), so
its phase is r0^(-5/6) f^(1/2) times the unit screen. Phase is kept as optical path difference [m]
(r0 is given at 500 nm), which is achromatic.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from aotools.turbulence import infinitephasescreen, phasescreen

R0_WAVELENGTH_M = 500e-9
"""Wavelength at which r0 is quoted [m]."""


class _ExtensionMatrices:
    """Conditioning matrices for adding one row to an m-wide screen (unit r0), from aotools."""

    _cache: dict[tuple[int, float, float], "_ExtensionMatrices"] = {}

    def __init__(self, width: int, pixel_m: float, L0_m: float):
        ref = infinitephasescreen.PhaseScreenVonKarman(width, pixel_m, 1.0, L0_m, random_seed=0, n_columns=2)
        self.A = np.ascontiguousarray(ref.A_mat)
        self.B = np.ascontiguousarray(ref.B_mat)
        # aotools' stencil is the first two rows, row-major; the new row lands just before row 0.
        assert ref.stencil_coords.shape[0] == 2 * width

    @classmethod
    def get(cls, width: int, pixel_m: float, L0_m: float) -> "_ExtensionMatrices":
        key = (width, round(pixel_m, 12), L0_m)
        if key not in cls._cache:
            cls._cache[key] = cls(width, pixel_m, L0_m)
        return cls._cache[key]


class Layer:
    """One frozen-flow layer seen through an `n_px` pupil grid (phase for r0 = 1 m, in radians at 500 nm).

    The current window (`width` = n_px + 2 samples square) lives inside a larger buffer; extending the
    screen writes one new line beside the window and moves the window's origin, so nothing is copied
    until the window reaches the buffer's edge and is moved back to the middle.
    """

    MARGIN = 48
    """Lines of room on each side of the window before it is moved back to the middle."""

    def __init__(
        self,
        n_px: int,
        pixel_m: float,
        L0_m: float,
        velocity_px: tuple[float, float],
        buffer: np.ndarray | None = None,
        state: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        self.n_px = n_px
        self.width = n_px + 2  # one sample of margin each side for the bilinear shift
        self.pixel_m = pixel_m
        self.L0_m = L0_m
        self.velocity_px = velocity_px
        """Screen motion per frame (vx, vy) [px/frame]."""
        self._mats = _ExtensionMatrices.get(self.width, pixel_m, L0_m)
        size = self.width + 2 * self.MARGIN
        self.buffer = np.zeros((size, size)) if buffer is None else buffer
        assert self.buffer.shape == (size, size)
        # (x0, y0) of the window in the buffer, and the pupil's fractional position in it, in [0, 1);
        # views into the Atmosphere's arrays when given, so one compiled kernel samples every layer.
        self.origin, self.offset = state if state is not None else (np.zeros(2, dtype=np.int64), np.zeros(2))
        self.origin[:] = self.MARGIN
        self.rng = np.random.default_rng(0)

    @property
    def window(self) -> np.ndarray:
        """The current (width, width) window of the screen (a view)."""
        x0, y0 = self.origin
        return self.buffer[y0 : y0 + self.width, x0 : x0 + self.width]

    def reset(self, rng: np.random.Generator) -> None:
        """Draw a fresh screen."""
        self.rng = rng
        big = 4 * self.width  # a larger FFT screen with subharmonics keeps the low orders right
        scrn = phasescreen.ft_sh_phase_screen(1.0, big, self.pixel_m, self.L0_m, 1e-10, seed=rng)
        self.buffer[:] = 0.0
        self.origin[:] = self.MARGIN
        self.window[:] = scrn[: self.width, : self.width]
        self.offset[:] = 0.0

    def step(self) -> None:
        """Advance one frame: the turbulence moves by velocity * dt."""
        # Frozen flow phi(x, t) = phi0(x - v t): the pupil's sampling point moves by -v on the screen.
        for axis in (0, 1):
            self.offset[axis] -= self.velocity_px[axis]
            while self.offset[axis] < 0.0:
                self._extend(axis, at_start=True)
                self.offset[axis] += 1.0
            while self.offset[axis] >= 1.0:
                self._extend(axis, at_start=False)
                self.offset[axis] -= 1.0

    def sample(self) -> np.ndarray:
        """Phase on the pupil grid [rad at 500 nm for r0 = 1 m], (n_px, n_px)."""
        fx, fy = self.offset
        n, w = self.n_px, self.window
        top = (1 - fx) * w[1 : n + 1, 1 : n + 1] + fx * w[1 : n + 1, 2 : n + 2]
        bottom = (1 - fx) * w[2 : n + 2, 1 : n + 1] + fx * w[2 : n + 2, 2 : n + 2]
        return (1 - fy) * top + fy * bottom

    def _extend(self, axis: int, at_start: bool) -> None:
        """Add one column (axis 0 = x) or row (axis 1 = y) on one side of the window."""
        if (self.origin[axis] == 0 and at_start) or (self.origin[axis] + self.width == self.buffer.shape[0] and not at_start):
            self._recentre()
        # View the window so that its first line is the edge the new line goes beside (aotools' convention).
        view = self.window.T if axis == 0 else self.window
        if not at_start:
            view = view[::-1]
        new = self._mats.A @ view[:2].ravel() + self._mats.B @ self.rng.standard_normal(self.width)
        x0, y0 = self.origin
        w = self.width
        if axis == 0:
            col = x0 - 1 if at_start else x0 + w
            self.buffer[y0 : y0 + w, col] = new
        else:
            row = y0 - 1 if at_start else y0 + w
            self.buffer[row, x0 : x0 + w] = new
        self.origin[axis] += -1 if at_start else 1

    def _recentre(self) -> None:
        window = self.window.copy()
        self.origin[:] = self.MARGIN
        self.window[:] = window


class Atmosphere:
    """Several frozen-flow layers summed into the turbulent optical path on the pupil grid."""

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
        self.cn2_fractions = f / f.sum()
        self.r0_m = r0_m
        """Fried parameter at 500 nm [m]."""
        self.L0_m = L0_m
        self.dt_s = dt_s
        self.n_px = n_px
        size = n_px + 2 + 2 * Layer.MARGIN
        n_layers = len(self.cn2_fractions)
        self._buffers = np.zeros((n_layers, size, size))  # one array so one kernel samples all
        self._origins = np.zeros((n_layers, 2), dtype=np.int64)
        self._offsets = np.zeros((n_layers, 2))
        self.layers = []
        for i, (v, d) in enumerate(zip(wind_speed_m_s, wind_direction_deg)):
            vel = (v * dt_s / pixel_m * math.cos(math.radians(d)), v * dt_s / pixel_m * math.sin(math.radians(d)))
            state = (self._origins[i], self._offsets[i])
            self.layers.append(Layer(n_px, pixel_m, L0_m, vel, buffer=self._buffers[i], state=state))
        self._out = np.empty((n_px, n_px))
        self.frame = 0

    @property
    def weights_m(self) -> np.ndarray:
        """Per-layer factor from the unit-r0 screen [rad] to optical path [m]."""
        return np.sqrt(self.cn2_fractions) * self.r0_m ** (-5 / 6) * R0_WAVELENGTH_M / (2 * np.pi)

    def reset(self, seed: int | np.random.SeedSequence) -> None:
        """Fresh, independent screens for every layer."""
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        for layer, child in zip(self.layers, ss.spawn(len(self.layers))):
            layer.reset(np.random.default_rng(child))
        self.frame = 0

    def step(self) -> None:
        """Advance one frame [dt_s]."""
        for layer in self.layers:
            layer.step()
        self.frame += 1

    def opd(self) -> np.ndarray:
        """Turbulent optical path difference on the pupil grid [m], (n_px, n_px)."""
        _sum_bilinear(self._buffers, self._origins, self._offsets, self.weights_m, self._out)
        return self._out.copy()


@numba.njit(cache=True, nogil=True)
def _sum_bilinear(buffers, origins, offsets, weights, out):  # pragma: no cover - compiled
    """out = sum over layers of weight * bilinear sample of each layer's window at its offset."""
    n = out.shape[0]
    out[:, :] = 0.0
    for l in range(buffers.shape[0]):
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
            for j in range(n):
                out[i, j] += (c00 * b[y0 + i, x0 + j] + c01 * b[y0 + i, x0 + j + 1]
                              + c10 * b[y0 + i + 1, x0 + j] + c11 * b[y0 + i + 1, x0 + j + 1])
