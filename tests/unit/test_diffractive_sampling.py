"""The diffractive pyramid at every sampling it accepts: it samples the pupil field finely enough
(two samples per DM pitch, a focal plane holding the modulation + 5 lambda/D and all but 20 % of the
seeing halo) and closes the loop on PAPYRUS in good and bad seeing; a configuration it cannot
represent is refused with the quantity and the nearest valid value (exit code 2 from po4ao-plant)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from po4ao.common import config
from po4ao.common.config import ConfigError
from po4ao.plant.sim.atmosphere import r0_at
from po4ao.plant.sim.pyramid import (
    KOLMOGOROV_HALO,
    MAX_HALO_OUTSIDE,
    field_oversampling,
    halo_outside,
)
from po4ao.plant.sim.system import AOSystem
from po4ao.plant.stepper import SystemStepper

FRAMES = 1500
BIN = Path(__file__).resolve().parents[2] / ".venv" / "bin"


@pytest.mark.parametrize("n_sub, n_pupil_px, u", [
    (30, 60, 1), (32, 64, 1),   # fine enough at the subapertures already
    (16, 64, 2), (15, 60, 2), (20, 80, 2), (18, 72, 2), (24, 48, 2),
    (14, 56, 4),                # only the full phase sampling has 2 samples per pitch
])
def test_oversampling_is_the_smallest_divisor_that_samples_the_field(n_sub, n_pupil_px, u):
    assert field_oversampling(n_sub, n_pupil_px, 15.0, 5.0) == u


def test_a_wide_modulation_needs_a_wider_focal_plane():
    assert field_oversampling(32, 128, 15.0, 5.0) == 1
    assert field_oversampling(32, 128, 15.0, 12.0) == 2  # 2 x (12 + 5) = 34 > 32 samples


def test_the_halo_share_is_the_kolmogorov_wing_beyond_the_focal_planes_reach():
    # 0.023 r0^(-5/3) f^(-11/3) integrated over the plane outside f0 = reach / D, numerically
    d_over_r0, reach = 22.0, 11.0
    f = np.geomspace(reach, reach * 1e6, 200_001)  # [1/D]
    wing = np.trapezoid(0.023 * d_over_r0 ** (5 / 3) * f ** (-11 / 3) * 2 * np.pi * f, f)
    assert halo_outside(2 * (reach + 5), 5.0, d_over_r0) == pytest.approx(wing, rel=1e-3)
    assert KOLMOGOROV_HALO * (d_over_r0 / reach) ** (5 / 3) == pytest.approx(wing, rel=1e-3)
    assert halo_outside(32, 5.0, 0.0) == 0.0 and halo_outside(10, 5.0, 10.0) == 1.0


def test_bad_seeing_needs_a_wider_focal_plane():
    d = 1.52 / r0_at(0.05, 650e-9)  # OOPAO's 16x16 configuration at r0 = 0.05 m: D/r0 = 22 at 650 nm
    assert halo_outside(32, 5.0, d) > MAX_HALO_OUTSIDE > halo_outside(64, 5.0, d)
    assert field_oversampling(16, 64, 16.0, 5.0, d) == 4
    assert field_oversampling(16, 64, 16.0, 5.0, 1.52 / r0_at(0.10, 650e-9)) == 2
    night3 = config.load("papyrus-night3-alphacas")
    d3 = night3.telescope.diameter_m / r0_at(night3.atmosphere.r0_m, night3.wfs.wavelength_m)
    with pytest.raises(ConfigError, match=r"seeing halo at D/r0 = 41.7 .*use telescope.n_pupil_px = 90"):
        field_oversampling(30, 60, 15.0, 5.0, d3)
    assert field_oversampling(30, 90, 15.0, 5.0, d3) == 3


@pytest.mark.parametrize("scenario, n_sub, n_pupil_px", [
    ("nominal", 14, 56), ("nominal", 15, 60), ("nominal", 16, 64), ("nominal", 18, 72), ("nominal", 20, 80),
    ("nominal", 24, 48), ("nominal", 30, 60), ("nominal", 32, 64),
    ("r0=0.05", 16, 64),  # OOPAO's 16x16 sampling in bad seeing: u = 4 for the halo (u = 2 diverged)
])
def test_diffractive_model_closes_the_loop_on_papyrus(scenario, n_sub, n_pupil_px):
    extra = []
    if scenario.startswith("r0="):
        extra = [f"atmosphere.seeing_arcsec={0.98 * 500e-9 / float(scenario[3:]) * 206264.806:.6f}"]
        scenario = "nominal"
    cfg = config.load(scenario, ['wfs.model="diffractive"', f"wfs.n_sub={n_sub}", f"telescope.n_pupil_px={n_pupil_px}", *extra])
    stepper = SystemStepper(AOSystem(cfg), frames=FRAMES)
    stepper.reset()
    for _ in range(FRAMES):
        stepper.advance(stepper.internal_command())
    res, ol = stepper.series("residual_nm")[FRAMES // 2:], stepper.series("open_loop_nm")[FRAMES // 2:]
    ratio = np.sqrt(np.mean(res**2)) / np.sqrt(np.mean(ol**2))
    assert ratio < 0.35, ratio


def test_unrepresentable_samplings_are_refused_with_the_nearest_valid_value():
    with pytest.raises(ConfigError, match=r"telescope.n_pupil_px = 32"):
        field_oversampling(16, 16, 15.0, 5.0)
    with pytest.raises(ConfigError, match=r"wfs.n_sub \(13\) must be at least dm.pupil_pitches - 1 \(14\)"):
        config.load("nominal", ["wfs.n_sub=13", "telescope.n_pupil_px=52"])
    out = subprocess.run([str(BIN / "po4ao-plant"), "--standalone", "--frames", "10", "--no-progress",
                          "--set", 'wfs.model="diffractive"', "--set", "wfs.n_sub=16", "--set", "telescope.n_pupil_px=16"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "needs at least 30 field samples" in out.stderr and "telescope.n_pupil_px = 32" in out.stderr
