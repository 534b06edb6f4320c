"""One point of the cross-check against OOPAO (benchmarks/oopao_crosscheck.py), small enough for CI:
the same config (the cross-check's, on a 24-sample pupil, 12x12 pyramid, 7x7 DM of 37 actuators, 30
KL modes; r0 = 0.10 m, gain 0.4, noise off, no leak, 2-frame delay) through `build_system` and
`run_standalone` for the native convolutional, fast and diffractive models and the OOPAO backend,
3 seeds x 300 frames (~30 s, most of it OOPAO's); and the convolutional model and OOPAO at r0 = 0.05 m.

The models simulate the same physics: their closed-loop residuals agree within the cross-check's
x0.75-1.33; the Fourier-optics pyramids (ours and OOPAO's) lose sensitivity on the closed-loop
residual alike (optical gain < 1; the convolutional model within 0.15 of OOPAO's, more as r0
shrinks), the geometric one does not; and the interaction matrices have the same normalised
singular-value spectrum.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("OOPAO", reason="the cross-check runs the OOPAO backend: pip install 'po4ao[oopao]'")

from po4ao.plant.backends import build_system  # noqa: E402
from po4ao.plant.stepper import run_standalone  # noqa: E402

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
SMALL = ["telescope.n_pupil_px=24", "wfs.n_sub=12", "dm.n_act_across=7", "dm.n_valid=37", "dm.pupil_pitches=6.0",
         "control.n_controlled_modes=30"]
SEEDS, FRAMES, DISCARD = (1, 2, 3), 300, 100
PROBED = [0, 1, 4, 14, 29]
"""KL modes (0-based) whose optical gains are probed after each run: tip, tilt, a low, a middle and the last."""


@pytest.fixture(scope="module")
def crosscheck():
    """The benchmark script as a module (it imports its sibling `machine`)."""
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec = importlib.util.spec_from_file_location("oopao_crosscheck", BENCHMARKS / "oopao_crosscheck.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCHMARKS))
    return module


def run_point(crosscheck, models, r0, small=SMALL):
    """Per model: residual rms over the seeds [nm], mean optical gains, the calibration's spectrum."""
    out = {}
    for model in models:
        system = build_system(crosscheck.config_of(model, r0, 0.4, SEEDS[0], small))
        residuals, gains = [], []
        for seed in SEEDS:
            system.cfg.plant.seed = seed
            s = run_standalone(system.cfg, FRAMES, progress=False, stats_from=DISCARD, system=system)
            residuals.append(s["residual_nm_rms"])
            assert s["residual_nm_rms"] < 0.3 * s["open_loop_nm_rms"], (model, s)  # the loop closed
            gains.append(crosscheck.optical_gains(system, system.last_residual.copy(), PROBED))
        out[model] = (float(np.sqrt(np.mean(np.square(residuals)))), np.mean(gains, axis=0), crosscheck.spectrum(system))
    return out


@pytest.fixture(scope="module")
def point(crosscheck):
    return run_point(crosscheck, crosscheck.MODELS, 0.10)


@pytest.fixture(scope="module")
def points_48(crosscheck):
    """The convolutional model and OOPAO on 48 samples (4 per subaperture) at r0 = 0.10 and 0.05 m: on 24,
    OOPAO's pyramid does not close at 0.05 (its focal plane is too narrow for the seeing halo, as ours:
    docs/physics.md)."""
    return {r0: run_point(crosscheck, ("convolutional", "oopao"), r0, [*SMALL, "telescope.n_pupil_px=48"]) for r0 in (0.10, 0.05)}


def test_the_models_run_one_config(crosscheck):
    cfgs = {m: crosscheck.config_of(m, 0.10, 0.4, 1, SMALL) for m in crosscheck.MODELS}
    assert cfgs["oopao"].plant.backend == "oopao" and cfgs["fast"].plant.backend == "native"
    assert (cfgs["fast"].wfs.model, cfgs["diffractive"].wfs.model) == ("fast", "diffractive")
    c = cfgs["oopao"]
    assert c.atmosphere.r0_m == pytest.approx(0.10) and (c.control.gain, c.control.leak, c.wfs.noise) == (0.4, 1.0, False)
    for m in ("convolutional", "fast", "diffractive"):  # everything but the optical model is the same
        a, b = crosscheck.config_mod.to_dict(cfgs[m]), crosscheck.config_mod.to_dict(c)
        for d in (a, b):
            d["plant"].pop("backend"), d["wfs"].pop("model")
        assert a == b


def test_closed_loop_residuals_agree_with_oopao(point):
    ref = point["oopao"][0]
    for model in ("convolutional", "fast", "diffractive"):
        assert 0.75 < point[model][0] / ref < 1.33, {m: v[0] for m, v in point.items()}


def test_diffractive_pyramids_lose_optical_gain_alike_and_the_geometric_one_does_not(point):
    """On a ~100 nm closed-loop residual at 650 nm the diffractive pyramids' response to the probed modes
    drops below their flat-wavefront calibration, most for the highest (beyond the modulation radius,
    where the pyramid senses the phase, not its slope); the geometric model's asin grows instead."""
    fast, diffractive, oopao = (point[m][1] for m in ("fast", "diffractive", "oopao"))
    for g in (diffractive, oopao):
        assert np.all(g < 1.0) and g[-1] < 0.9 and np.all(g < fast - 0.05), (g, fast)
    np.testing.assert_allclose(diffractive, oopao, atol=0.2)
    assert np.all(fast > 1.0)


def test_the_convolutional_model_loses_optical_gain_as_oopao_does(points_48):
    """The bench's default sensor against OOPAO's diffractive pyramid: per mode within 0.15 at r0 =
    0.10 and 0.05 m, and both lower at 0.05."""
    for r0, p in points_48.items():
        np.testing.assert_allclose(p["convolutional"][1], p["oopao"][1], atol=0.15, err_msg=f"r0 = {r0}")
        assert p["convolutional"][1][-1] < 0.95
    for model in ("convolutional", "oopao"):
        g10, g05 = points_48[0.10][model][1], points_48[0.05][model][1]
        assert np.all(g05 < g10 - 0.03), (model, g10, g05)


def test_interaction_matrices_have_the_same_normalised_spectrum(point):
    spectra = {m: np.asarray(v[2]["sv"]) for m, v in point.items()}
    ref = spectra["oopao"] / spectra["oopao"][0]
    for model in ("convolutional", "fast", "diffractive"):
        s = spectra[model] / spectra[model][0]
        assert len(s) == len(ref) == 30
        assert 0.8 < np.median(s) / np.median(ref) < 1.25
        assert 0.5 < (s[0] / s[-1]) / (ref[0] / ref[-1]) < 2.0
