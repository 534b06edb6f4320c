"""The page's three images as PNGs, rendered on the server from the newest Science: the residual
map, the DM command on the actuator grid, the long-exposure PSF.

Each PNG has the array's own shape (one pixel per sample; the page scales it up, pixelated), and is
rendered at most once per Science frame and at most every `min_period_s`: a page polling faster gets
the cached one.
"""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from PIL import Image

KINDS = ("residual", "command", "psf")
"""The images the console serves (/api/image/<kind>.png)."""
PSF_DECADES = 4.0
"""Range of the PSF's log scale below the diffraction-limited peak [decades]."""


def colour(values: np.ndarray, cmap: str, vmin: float, vmax: float) -> bytes:
    """`values` (H, W) as an RGBA PNG of H x W pixels through matplotlib's colormap `cmap` on
    [vmin, vmax]; NaN is transparent."""
    import matplotlib

    a = np.asarray(values, np.float64)
    span = vmax - vmin if vmax > vmin else 1.0
    x = np.clip((a - vmin) / span, 0.0, 1.0)
    rgba = matplotlib.colormaps[cmap](np.nan_to_num(x), bytes=True)
    rgba[~np.isfinite(a)] = 0
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG")
    return buf.getvalue()


def symmetric(values: np.ndarray) -> tuple[float, float]:
    """A colour range centred on 0 that holds every finite value (at least +-1e-9)."""
    m = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 0.0
    m = max(m, 1e-9)
    return -m, m


def on_grid(command: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The actuator vector `command` (n_act,) on the DM grid `mask` (n_across, n_across), NaN off it."""
    grid = np.full(mask.shape, np.nan)
    grid[mask] = command
    return grid


def render(kind: str, science: Any, mask: np.ndarray | None) -> bytes | None:
    """The PNG of image `kind` from a Science message (None when it does not carry it, or the
    command without the calibration's mask)."""
    if kind == "residual":
        r = getattr(science, "residual_map", None)
        if r is None:
            return None
        r = np.array(r, np.float64)
        pupil = r != 0.0  # the map is 0 outside the pupil: transparent there
        if pupil.any():
            r[pupil] -= r[pupil].mean()  # piston is invisible to the science camera: show the shape
        r[~pupil] = np.nan
        return colour(r, "RdBu_r", *symmetric(r))
    if kind == "command":
        c = getattr(science, "command", None)
        if c is None or mask is None or int(mask.sum()) != len(c):
            return None
        g = on_grid(np.asarray(c, np.float64), np.asarray(mask, bool))
        return colour(g, "RdBu_r", *symmetric(g))
    if kind == "psf":
        p = getattr(science, "psf_long", None)
        if p is None:
            p = science.psf  # a plant without the long exposure: the instantaneous one
        logp = np.log10(np.maximum(np.asarray(p, np.float64), 10.0 ** -PSF_DECADES))
        return colour(logp, "inferno", -PSF_DECADES, 0.0)
    raise KeyError(kind)


class Images:
    """The PNGs of the newest Science of `source()` -> (Science | None, its seq, the mask | None),
    cached per Science frame and rendered at most every `min_period_s` [s]."""

    def __init__(self, source: Callable[[], tuple[Any, int, np.ndarray | None]], min_period_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic):
        self.source, self.min_period_s, self.clock = source, min_period_s, clock
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[int, float, bytes | None]] = {}
        self.renders = 0
        """PNGs rendered so far."""

    def png(self, kind: str) -> bytes | None:
        """The PNG of `kind` (KeyError for an unknown kind), None before the first Science."""
        if kind not in KINDS:
            raise KeyError(kind)
        science, seq, mask = self.source()
        if science is None:
            return None
        now = self.clock()
        with self._lock:
            cached = self._cache.get(kind)
            if cached is not None and (cached[0] == seq or now - cached[1] < self.min_period_s) and cached[2] is not None:
                return cached[2]
            png = render(kind, science, mask)
            self.renders += png is not None
            self._cache[kind] = (seq, now, png)
            return png


__all__ = ["KINDS", "Images", "colour", "on_grid", "render", "symmetric"]
