"""Reconstruction: KL basis properties, noise-free reconstruction of every controlled mode, sign conventions."""

from __future__ import annotations

import numpy as np
import pytest

from po4ao.plant.sim.modal_basis import MODE_RMS_M


@pytest.mark.parametrize("model", ["convolutional", "fast", "diffractive"])
def test_every_controlled_kl_mode_is_reconstructed_within_5_percent(make_system, model):
    s = make_system("nominal", "wfs.noise=false", f"wfs.model={model}")
    if model == "convolutional":
        s.wfs.reset()  # the calibration's transfer functions (the system's reset followed frame 0's turbulence)
    cal = s.calibration
    assert cal.n_controlled == 209 and cal.modal_basis.shape == (241, 240)
    amp = 5.0  # nm rms: the linear regime (edge-dominated high-order modes saturate from ~10 nm)
    errors = []
    for i in range(cal.n_controlled):
        command = amp * cal.modal_basis[:, i]
        slopes = s.measure(s.dm.opd(command) * s.pupil.mask, noise=False)
        modal = cal.modal_reconstructor @ (slopes - cal.reference_slopes)
        expected = np.zeros(cal.n_controlled)
        expected[i] = amp
        errors.append(np.linalg.norm(modal - expected) / amp)
        if i in (0, 100, 208):  # o, in command space, makes the DM shape that was put on it
            o = s.reconstruct(slopes)
            shape_error = np.linalg.norm(s.dm.opd(o - command)[s.pupil.mask]) / np.linalg.norm(s.dm.opd(command)[s.pupil.mask])
            assert shape_error < 0.05
    assert max(errors) < 0.05, (int(np.argmax(errors)), max(errors))


def test_kl_modes_are_orthonormal_piston_free_and_sorted(make_system):
    s = make_system("nominal", "wfs.noise=false")
    B = s.calibration.modal_basis
    shapes = s.dm.influence_matrix() @ B  # (n_pix, n_modes) [m]
    gram = shapes.T @ shapes / shapes.shape[0] / MODE_RMS_M**2
    np.testing.assert_allclose(gram, np.eye(B.shape[1]), atol=1e-6)
    np.testing.assert_allclose(shapes.mean(axis=0) / MODE_RMS_M, 0.0, atol=1e-6)
    var = s.calibration.modal_variance_nm2
    assert np.all(np.diff(var) <= 1e-9 * var[0])
    # the first two are tip and tilt: almost all their shape is a plane
    tip, tilt = s.pupil.tip_tilt()
    plane = np.stack([tip[s.pupil.mask], tilt[s.pupil.mask]], axis=1)
    for k in (0, 1):
        v = shapes[:, k] / MODE_RMS_M
        coef = np.linalg.lstsq(plane, v, rcond=None)[0]
        assert np.sum(coef**2) > 0.95


@pytest.mark.parametrize("model", ["convolutional", "fast", "diffractive"])
def test_positive_x_gradient_gives_positive_x_slopes(make_system, model):
    s = make_system("tiny", "wfs.noise=false", f"wfs.model={model}")
    if model == "convolutional":
        s.wfs.reset()
    xx, yy = s.pupil.coords
    for grad, axis in ((xx, 0), (yy, 1)):
        opd = 0.2 * s.wfs.modulation_rad * grad * s.pupil.mask  # a fifth of the modulation radius
        sl = s.measure(opd, noise=False) - s.calibration.reference_slopes
        n = sl.size // 2
        assert sl[axis * n : (axis + 1) * n].mean() > 0.01
        assert abs(sl[(1 - axis) * n : (2 - axis) * n].mean()) < 0.1 * sl[axis * n : (axis + 1) * n].mean()


def test_geometric_pyramid_saturates_beyond_the_modulation(make_system):
    """Tilt well inside the modulation radius: linear; beyond it every signal is +-1."""
    s = make_system("tiny", "wfs.noise=false", "wfs.model=fast")
    xx, _ = s.pupil.coords
    R = s.wfs.modulation_rad  # [rad]
    signal = []
    for frac in (0.1, 0.2, 0.5, 1.5, 3.0):
        opd = frac * R * xx * s.pupil.mask  # local tilt = frac * R everywhere
        sx, _ = s.wfs.local_signals(opd)
        signal.append(np.median(sx))
    np.testing.assert_allclose(signal[:3], 2 / np.pi * np.arcsin([0.1, 0.2, 0.5]), rtol=1e-6)
    np.testing.assert_allclose(signal[3:], 1.0)
