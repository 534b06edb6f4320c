"""The diffractive pyramid at every sampling it accepts: it samples the pupil field finely enough
(two samples per DM pitch, a focal plane holding the modulation + 5 lambda/D) and closes the loop
on PAPYRUS; a configuration it cannot represent is refused with the quantity and the nearest valid
value (exit code 2 from po4ao-plant)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from po4ao.common import config
from po4ao.common.config import ConfigError
from po4ao.plant.sim.pyramid import field_oversampling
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


@pytest.mark.parametrize("n_sub, n_pupil_px", [(14, 56), (15, 60), (16, 64), (18, 72), (20, 80), (24, 48), (30, 60), (32, 64)])
def test_diffractive_model_closes_the_loop_on_papyrus(n_sub, n_pupil_px):
    cfg = config.load("nominal", ['wfs.model="diffractive"', f"wfs.n_sub={n_sub}", f"telescope.n_pupil_px={n_pupil_px}"])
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
