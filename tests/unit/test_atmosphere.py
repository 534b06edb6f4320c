"""Phase screens against von Karman theory; frozen flow moves each layer by v dt per frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from aotools.turbulence import phase_covariance

from po4ao.plant.sim.atmosphere import R0_WAVELENGTH_M, Atmosphere


def von_karman_structure(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """D(r) = 2 (B(0) - B(r)) [rad^2]."""
    return 2 * (phase_covariance(np.array(1e-12), r0_m, L0_m) - phase_covariance(r_m, r0_m, L0_m))


def single_layer(n_px=32, pixel_m=0.05, L0_m=20.0, speed=None, direction=0.0, dt=1.0):
    speed = pixel_m * 0.8 / dt if speed is None else speed
    return Atmosphere(n_px, pixel_m, 1.0, L0_m, [1.0], [speed], [direction], dt)


def _structure(atm, seps, seeds, samples, every):
    acc = {s: [] for s in seps}
    for seed in range(seeds):
        atm.reset(seed)
        for _ in range(100):  # the initial FFT screen has been carried away: what follows is extension
            atm.step()
        for _k in range(samples):
            for _ in range(every):
                atm.step()
            ph = atm.layer_phase(0)
            for s in seps:
                acc[s].append(np.mean((ph[:, s:] - ph[:, :-s]) ** 2))
                acc[s].append(np.mean((ph[s:, :] - ph[:-s, :]) ** 2))
    return np.array([np.mean(acc[s]) for s in seps])


@pytest.mark.parametrize("direction,speed_px,every", [(0.0, 0.8, 40), (90.0, 0.8, 40), (45.0, 0.5 * math.sqrt(2), 80)])
def test_extended_screen_structure_function_matches_von_karman(direction, speed_px, every):
    """D(r) of the screen itself (sampled at whole-sample positions: no interpolation), after it has
    been extended over many windows, within 10 % of theory from 1 sample to 3/4 of the pupil."""
    atm = Atmosphere(32, 0.05, 1.0, 20.0, [1.0], [speed_px * 0.05], [direction], 1.0)
    seps = [1, 2, 4, 8, 16, 24]
    measured = _structure(atm, seps, seeds=10, samples=25, every=every)
    frac = atm._offsets % 1.0
    assert np.all(np.minimum(frac, 1 - frac) < 1e-6)  # whole-sample positions
    np.testing.assert_allclose(measured, von_karman_structure(np.array(seps) * 0.05, 1.0, 20.0), rtol=0.10)


def test_moving_screen_structure_function_and_variance_with_interpolation():
    """Any direction (fractional offsets, bilinear interpolation): D(r) within 10 % from 4 samples
    (the DM pitch) to half the pupil, and the piston-removed phase variance over the window within 10 %."""
    n, pixel, L0 = 32, 0.05, 20.0
    atm = Atmosphere(n, pixel, 1.0, L0, [1.0], [0.83 * pixel], [126.0], 1.0)
    seps = [4, 8, 16]
    measured = _structure(atm, seps, seeds=10, samples=100, every=37)
    np.testing.assert_allclose(measured, von_karman_structure(np.array(seps) * pixel, 1.0, L0), rtol=0.10)
    # piston-removed variance over the n x n window: mean(C_ii) - mean(C_ij)
    c = (np.arange(n) * pixel)
    xx, yy = np.meshgrid(c, c)
    r = np.hypot(xx.ravel()[:, None] - xx.ravel()[None, :], yy.ravel()[:, None] - yy.ravel()[None, :])
    cov = phase_covariance(r, 1.0, L0)
    theory = float(np.mean(np.diag(cov)) - np.mean(cov))
    # The variance of one window is dominated by its few largest modes (chi^2 with ~3 degrees of
    # freedom): 2000 independent windows make the mean good to ~2.5 % (1 sigma).
    var = []
    for seed in range(20):
        atm.reset(100 + seed)
        for _ in range(100):
            for _ in range(50):  # 41 samples of fresh screen between windows
                atm.step()
            var.append(atm.layer_phase(0).var())
    assert abs(np.mean(var) / theory - 1) < 0.10, (np.mean(var), theory)


def test_phase_scales_with_r0_to_the_minus_5_6():
    a = Atmosphere(24, 0.05, 0.1, 20.0, [0.5, 0.5], [5.0, 3.0], [0.0, 90.0], 0.002)
    a.reset(3)
    opd1 = a.opd()
    a.set_r0(0.2)
    opd2 = a.opd()
    np.testing.assert_allclose(opd2 / opd1, 2 ** (-5 / 6), rtol=1e-12)
    # Cn2 fractions add in variance: one layer carries sqrt(f) of the unit screen.
    np.testing.assert_allclose(a.layer_phase(0) * math.sqrt(0.5) * 0.2 ** (-5 / 6) * R0_WAVELENGTH_M / (2 * math.pi)
                               + a.layer_phase(1) * math.sqrt(0.5) * 0.2 ** (-5 / 6) * R0_WAVELENGTH_M / (2 * math.pi), opd2, rtol=1e-10)


def _peak_shift(a: np.ndarray, b: np.ndarray, max_shift: int) -> tuple[float, float]:
    """(dx, dy) maximising the correlation of b(x) with a(x - d), with a parabolic sub-sample fit."""
    n = a.shape[0]
    m = max_shift
    best = np.full((2 * m + 1, 2 * m + 1), -np.inf)
    for dy in range(-m, m + 1):
        for dx in range(-m, m + 1):
            aa = a[max(0, -dy) : n - max(0, dy), max(0, -dx) : n - max(0, dx)]
            bb = b[max(0, dy) : n - max(0, -dy), max(0, dx) : n - max(0, -dx)]
            aa = aa - aa.mean()
            bb = bb - bb.mean()
            best[dy + m, dx + m] = np.sum(aa * bb) / np.sqrt(np.sum(aa * aa) * np.sum(bb * bb))
    iy, ix = np.unravel_index(np.argmax(best), best.shape)

    def parabola(c_m, c_0, c_p):
        return 0.5 * (c_m - c_p) / (c_m - 2 * c_0 + c_p)

    fx = parabola(best[iy, ix - 1], best[iy, ix], best[iy, ix + 1])
    fy = parabola(best[iy - 1, ix], best[iy, ix], best[iy + 1, ix])
    return ix - m + fx, iy - m + fy


@pytest.mark.parametrize("speed,direction", [(10.0, 0.0), (10.0, 30.0), (6.0, 200.0)])
def test_layer_moves_by_v_dt_per_frame(speed, direction):
    pixel, dt, frames = 0.02, 0.002, 10
    atm = Atmosphere(48, pixel, 0.1, 20.0, [1.0], [speed], [direction], dt)
    atm.reset(7)
    before = atm.layer_phase(0)
    for _ in range(frames):
        atm.step()
    after = atm.layer_phase(0)
    expected = speed * dt * frames / pixel * np.array([math.cos(math.radians(direction)), math.sin(math.radians(direction))])
    dx, dy = _peak_shift(before, after, 14)
    assert abs(dx - expected[0]) < 0.25 and abs(dy - expected[1]) < 0.25, (dx, dy, expected)


def test_screen_never_repeats_and_reset_is_deterministic():
    atm = single_layer(n_px=32)
    atm.reset(1)
    first = atm.layer_phase(0)
    frames = [first]
    for _ in range(20):
        for _ in range(50):
            atm.step()
        frames.append(atm.layer_phase(0))
    def grad(p):
        return np.diff(p, axis=1).ravel()  # small scales: independent screens are uncorrelated

    corr = [np.corrcoef(grad(first), grad(f))[0, 1] for f in frames[2:]]
    assert max(abs(c) for c in corr) < 0.3  # frozen flow carried everything away; nothing comes back
    atm.reset(1)
    np.testing.assert_array_equal(atm.layer_phase(0), first)
