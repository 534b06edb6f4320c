"""The convolutional pyramid (plant/sim/convolutional_pyramid.py) against theory and the diffractive model.

Known answers: in the linear regime (a residual far smaller than the modulation, and no residual) the
optical gains are 1 for both Fourier models; a small tilt gives the geometric modulated pyramid's
(2/pi) alpha / R; around a closed-loop residual the convolutional model's per-mode optical gains
follow the diffractive model's (the full Fourier-optics pyramid), and fall as r0 shrinks. The
config is the OOPAO cross-check's PAPYRUS-like one (64-sample pupil, 16x16 pyramid, 241 actuators,
209 KL modes; noise off), on which the diffractive model closes at r0 = 0.05 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from po4ao.common import config
from po4ao.common.config import ARCSEC
from po4ao.plant.optical_gains import optical_gains
from po4ao.plant.sim.convolutional_pyramid import ConvolutionalPyramid
from po4ao.plant.sim.pupil import Pupil
from po4ao.plant.sim.pyramid import slopes
from po4ao.plant.sim.system import AOSystem
from po4ao.plant.stepper import SystemStepper, wire_integrator_command

CROSSCHECK = ["telescope.n_pupil_px=64", "wfs.n_sub=16", "wfs.noise=false", "dm.pupil_pitches=16.0",
              "control.leak=1.0", "control.gain=0.4", "science.decimation=1000"]
PROBED = [0, 1, 2, 4, 9, 19, 49, 99, 149, 199]
"""KL modes probed (0-based): tip, tilt, the next low orders, then across the controlled range."""


def seeing(r0_m: float) -> str:
    return f"atmosphere.seeing_arcsec={0.98 * 500e-9 / r0_m / ARCSEC!r}"


def system(model: str, r0_m: float, seed: int = 1) -> AOSystem:
    return AOSystem(config.load("nominal", [*CROSSCHECK, f'wfs.model="{model}"', seeing(r0_m), f"plant.seed={seed}"]))


def closed_loop_residuals(s: AOSystem, frames: int = 300, every: int = 10, n: int = 10) -> list[np.ndarray]:
    """Residual maps [m] of a closed loop (the plant's integrator), every `every` frames after `frames`."""
    st = SystemStepper(s, frames=frames + every * n)
    st.reset()
    out = []
    for i in range(frames + every * n):
        st.advance(wire_integrator_command(st), source="safe")
        if i >= frames and (i - frames) % every == 0:
            out.append(s.last_residual.copy())
    return out


@pytest.fixture(scope="module")
def gains() -> dict[float, dict[str, np.ndarray]]:
    """Per r0: the mean optical gains of the probed modes of each model around the same residuals (the
    diffractive loop's), the convolutional model's transfer functions following those residuals."""
    out = {}
    for r0 in (0.10, 0.05):
        diffractive = system("diffractive", r0)
        conv = system("convolutional", r0)
        residuals = closed_loop_residuals(diffractive)
        conv.wfs.set_psf(np.mean([conv.wfs.psf(r) for r in residuals], axis=0))  # as `follow` over them would
        out[r0] = {"diffractive": np.mean([optical_gains(diffractive, r, PROBED) for r in residuals], axis=0),
                   "convolutional": np.mean([optical_gains(conv, r, PROBED) for r in residuals], axis=0)}
    return out


def test_optical_gains_follow_the_diffractive_model_around_a_closed_loop_residual(gains):
    # Every probed mode within 0.1 at r0 = 0.10 and 0.05 m (measured: within 0.03).
    for r0 in (0.10, 0.05):
        d, c = gains[r0]["diffractive"], gains[r0]["convolutional"]
        assert np.all(np.abs(c - d) <= 0.1), (r0, c, d)
    # Both lose sensitivity on the turbulent residual, more as r0 shrinks.
    for model in ("diffractive", "convolutional"):
        g10, g05 = gains[0.10][model], gains[0.05][model]
        assert np.all(g10 < 1.0) and np.median(g05) < np.median(g10) - 0.05, (model, g10, g05)
        assert np.mean(g05[:2]) < np.mean(g10[:2]) - 0.05, (model, g10, g05)


def test_the_linear_regime_gives_unit_optical_gains():
    """A residual far below the modulation radius (a closed-loop residual scaled to ~2 nm rms): the
    optical gains are 1 within 5 % for both Fourier models."""
    diffractive = system("diffractive", 0.10)
    conv = system("convolutional", 0.10)
    residual = closed_loop_residuals(diffractive, frames=200, n=1)[0]
    small = residual * (2e-9 / np.std(residual[diffractive.pupil.mask]))
    for s in (diffractive, conv):
        if isinstance(s.wfs, ConvolutionalPyramid):
            s.wfs.set_psf(s.wfs.psf(small))
        g = optical_gains(s, small, PROBED)
        assert np.all(np.abs(g - 1.0) < 0.05), (type(s.wfs).__name__, g)


def test_a_small_tilt_gives_the_geometric_modulated_pyramid_signal():
    """At low spatial frequency the modulated pyramid is a slope sensor: sx = (2/pi) alpha / R for a
    tilt alpha well inside the modulation radius R (geometric optics, Verinaud 2004), for a circle
    sampled finely enough to be one (64 points; with PAPYRUS's 16, two of them sit on the facets' edge
    and the slope response is 1.46x higher, the diffractive model's 1.96x)."""
    pupil = Pupil(64, 1.52)
    wavelength, R = 650e-9, 5.0
    wfs = ConvolutionalPyramid(pupil, 16, R, wavelength, 64)
    alpha = 0.05 * R * wavelength / pupil.diameter_m  # [rad]
    opd = np.where(pupil.mask, pupil.coords[0] * alpha, 0.0)
    sx, sy = wfs.signals(opd)
    inner = wfs.fill[wfs.valid] > 0.99  # away from the pupil's edge
    expected = 2 / math.pi * 0.05
    assert np.median(sx[inner]) == pytest.approx(expected, rel=0.05)
    assert np.max(np.abs(sy[inner])) < 0.1 * expected
    # The signals saturate at +-1 (all the light on one side): a tilt far beyond the modulation.
    big_x, _ = wfs.signals(opd * 400)
    assert np.max(np.abs(big_x)) == 1.0


def test_follow_changes_only_the_transfer_functions_and_reset_restores_them():
    s = system("convolutional", 0.10)
    s.wfs.reset()  # (the system's reset followed frame 0)
    flat = np.zeros((64, 64))
    turb = s.turbulence_opd()
    probe = s.dm.opd(s.calibration.modal_basis[:, 150]) * s.pupil.mask  # beyond the modulation radius
    before = slopes(s.wfs.quadrants(probe))
    assert np.array_equal(before, slopes(s.wfs.quadrants(probe)))  # measuring changes nothing
    s.wfs.follow(turb)  # the first frame after reset sets them at once
    after = slopes(s.wfs.quadrants(probe))
    assert np.linalg.norm(after) < 0.9 * np.linalg.norm(before)  # open-loop seeing: much less sensitive
    for _ in range(s.wfs.psf_frames - 1):
        s.wfs.follow(flat)  # the window's mean, applied when it is full
    assert np.array_equal(after, slopes(s.wfs.quadrants(probe)))
    s.wfs.follow(flat)
    assert not np.array_equal(after, slopes(s.wfs.quadrants(probe)))
    s.wfs.reset()
    assert np.array_equal(before, slopes(s.wfs.quadrants(probe)))


def test_probing_the_optical_gains_leaves_the_loop_untouched():
    """Two closed loops, one probed at frame 60: the same residuals before and after the probe, bit for bit."""
    runs = []
    for probe in (False, True):
        s = AOSystem(config.load("tiny", ['wfs.model="convolutional"']))
        st = SystemStepper(s, frames=120)
        st.reset()
        res = []
        for i in range(120):
            st.advance(wire_integrator_command(st), source="safe")
            res.append(st.current.residual_nm)
            if probe and i == 60:
                g = optical_gains(s, s.last_residual.copy())
                assert g.shape == (s.calibration.n_controlled,) and np.all(np.isfinite(g))
        runs.append(res)
    assert runs[0] == runs[1]
