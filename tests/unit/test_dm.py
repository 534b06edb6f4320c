"""DM: geometry, influence functions, stroke; least-squares fitting error against 0.28 (d/r0)^(5/3)."""

from __future__ import annotations

import numpy as np
from aotools.turbulence import phasescreen

from po4ao.common.geometry import DMGeometry
from po4ao.plant.sim.dm import DeformableMirror
from po4ao.plant.sim.pupil import Pupil


def test_papyrus_grid_has_241_valid_actuators_and_gaussian_coupling():
    g = DMGeometry(17, 241)
    assert g.mask.sum() == 241 and g.mask.shape == (17, 17)
    pupil = Pupil(120, 1.52)
    dm = DeformableMirror(g, pupil, 15.0, 0.36, 1e-6)
    assert dm.pitch_px == 8.0
    k = 100
    c = np.zeros(241)
    c[k] = 1.0
    opd = dm.opd(c)
    # opd(r) = stroke * coupling^((r / pitch)^2) around the actuator: 1 at its centre, 0.36 one pitch away
    ax, ay = g.positions[k] * dm.pitch_px  # [samples from the grid centre]
    xx, yy = (co / pupil.pixel_m for co in pupil.coords)
    r = np.hypot(xx - ax, yy - ay) / dm.pitch_px
    near = r < 2.0
    np.testing.assert_allclose(opd[near], 1e-6 * 0.36 ** (r[near] ** 2), rtol=1e-9)
    # the separable product equals the explicit influence matrix
    np.testing.assert_allclose(dm.influence_matrix() @ c, opd[pupil.mask], rtol=1e-10, atol=1e-20)


def test_stroke_limit_clamps_and_counts():
    g = DMGeometry(17, 241)
    dm = DeformableMirror(g, Pupil(60, 1.52), 15.0, 0.36, 1e-6)
    cmd = np.zeros(241)
    cmd[:5] = [1.5, -2.0, 0.99, 1.0, np.float64(1.0000001)]
    applied = dm.apply(cmd)
    assert applied.max() <= 1.0 and applied.min() >= -1.0
    assert dm.n_saturated_now == 3 and dm.n_saturated == 3 and dm.n_applied == 241


def test_fitting_error_matches_hudgin_coefficient():
    """Least-squares DM fit of Kolmogorov screens: residual within 25 % of 0.28 (d/r0)^(5/3) rad^2.

    Measured in the inner 60 % of the pupil radius, where the coefficient is the DM's own: near the
    edge the 241-actuator grid reaches a pitch beyond the pupil and fits better (over the whole pupil
    the residual is ~0.21 (d/r0)^(5/3)). 16 samples per pitch resolve the residual.
    """
    pupil = Pupil(240, 1.52)
    g = DMGeometry(17, 241)
    dm = DeformableMirror(g, pupil, 15.0, 0.36, 1.0)
    IF = dm.influence_matrix()
    IF = IF - IF.mean(axis=0)  # piston-free fit and residual
    pinv = np.linalg.pinv(IF)
    d = 1.52 / 15
    r0 = d  # (d / r0) = 1: expected 0.28 rad^2
    inner = np.hypot(*pupil.coords)[pupil.mask] < 0.6 * 1.52 / 2
    residuals = []
    for seed in range(6):
        scr = phasescreen.ft_sh_phase_screen(r0, 512, pupil.pixel_m, 1e4, 1e-10, seed=seed)[:240, :240]
        phi = scr[pupil.mask]
        phi = phi - phi.mean()
        res = phi - IF @ (pinv @ phi)
        residuals.append(np.mean(res[inner] ** 2))
    sigma2 = float(np.mean(residuals))
    assert 0.75 * 0.28 < sigma2 < 1.25 * 0.28, sigma2
