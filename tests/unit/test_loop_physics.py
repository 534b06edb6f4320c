"""Loop delay, measurement noise, and the closed loop on the plant's internal integrator."""

from __future__ import annotations

import numpy as np
import pytest

from po4ao.common import config
from po4ao.plant.sim.system import AOSystem
from po4ao.plant.stepper import SystemStepper

NO_TURBULENCE = ("atmosphere.seeing_arcsec=1e-12", "wfs.noise=false")  # r0 ~ 1e11 m: OPD ~ 1e-17 m


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_a_step_on_the_dm_shows_exactly_d_frames_later(make_system, delay):
    s = make_system("tiny", *NO_TURBULENCE, f"loop.delay_frames={delay}")
    step = 5.0 * s.calibration.modal_basis[:, 3]  # 5 nm of one KL mode
    zero = np.zeros_like(step)
    f = s.reset(1)
    seen = []
    for t in range(12):
        seen.append(np.linalg.norm(f.obs))
        f = s.step(step if t >= 4 else zero)  # v_t = step from frame 4 on
    seen = np.array(seen) / np.linalg.norm(step)
    first = int(np.argmax(seen > 0.5))
    assert first == 4 + delay, seen
    assert np.all(seen[:first] < 1e-6) and np.all(np.abs(seen[first:] - 1) < 0.05)


def test_measurement_noise_variance_scales_as_one_over_flux(make_system):
    """Photon-limited (no read noise): slope-noise variance x flux constant within 20 %, from
    ~10^4 to ~10 photo-electrons per pixel (both the Gaussian and the exact Poisson-Gamma draws)."""
    products = []
    for mag in (2.0, 4.5, 7.0, 9.5):
        s = make_system("tiny", "atmosphere.seeing_arcsec=1e-6", "wfs.read_noise_e=0.0", f"star.magnitude={mag}")
        s.reset(5)
        flat = np.zeros((s.pupil.n_px, s.pupil.n_px))
        slopes = np.array([s.measure(flat) for _ in range(400)])
        products.append(slopes.var(axis=0).mean() * s.photons)
    products = np.array(products)
    assert np.all(np.abs(products / products.mean() - 1) < 0.2), products


def test_emccd_excess_noise_doubles_the_photon_noise_variance(make_system):
    variances = []
    for excess in ("true", "false"):
        s = make_system("tiny", "atmosphere.seeing_arcsec=1e-6", "wfs.read_noise_e=0.0", "star.magnitude=6.0", f"wfs.emccd_excess_noise={excess}")
        s.reset(2)
        flat = np.zeros((s.pupil.n_px, s.pupil.n_px))
        variances.append(np.array([s.measure(flat) for _ in range(400)]).var(axis=0).mean())
    assert abs(variances[0] / variances[1] - 2.0) < 0.3


def _closed_loop(system: AOSystem, frames: int, seed: int = 11) -> tuple[dict, np.ndarray]:
    stepper = SystemStepper(system, frames=frames)
    stepper.reset(seed)
    for _ in range(frames):
        stepper.advance(stepper.internal_command())
    return stepper.summary(), stepper.series("residual_nm")


def test_nominal_closed_loop_is_stable_and_far_below_open_loop():
    s = AOSystem(config.load("nominal", ["control.gain=0.4", "control.leak=0.99"]))
    summary, residual = _closed_loop(s, 10_000)
    assert summary["residual_nm_rms"] < 0.2 * summary["open_loop_nm_rms"]
    assert summary["oracle_nm_rms"] < summary["residual_nm_rms"]
    # stable: the last 2000 frames are no worse than frames 2000-4000 (no slow divergence)
    late, early = residual[-2000:], residual[2000:4000]
    assert np.sqrt(np.mean(late**2)) < 1.3 * np.sqrt(np.mean(early**2))
    assert np.max(residual[1000:]) < 0.5 * summary["open_loop_nm_rms"]
    assert summary["strehl_1450"] > 0.5


def test_long_exposure_strehl_rises_with_gain_from_0_1_to_0_5(make_system):
    strehls = []
    for gain in (0.1, 0.2, 0.3, 0.4, 0.5):
        s = AOSystem(config.load("nominal", [f"control.gain={gain}"]))
        summary, _ = _closed_loop(s, 3000)
        strehls.append(summary["strehl_1450"])
    assert np.all(np.diff(strehls) > 0), strehls


def test_measuring_the_next_frame_ahead_gives_the_same_run(tmp_path):
    """With a 2-frame delay frame t + 1 does not depend on v_t: a realtime plant measures it while
    the actor computes (`SystemStepper.prefetch`). The run is the same, frame for frame: observations,
    figures, telemetry (modal residuals, PSF cut-outs) and the long exposure of the statistics window."""
    import h5py

    from po4ao.common.telemetry import TelemetryWriter

    frames, stats_from = 120, 50
    cfg = config.load("tiny", ["science.decimation=7"])
    runs = []
    for ahead in (False, True):
        with TelemetryWriter(tmp_path / f"{ahead}.h5") as tw:
            stepper = SystemStepper(AOSystem(cfg), frames=frames, telemetry=tw, stats_from=stats_from)
            stepper.reset(3)
            obs = []
            for _ in range(frames):
                if ahead:
                    assert stepper.prefetch()
                cmd = stepper.internal_command()  # from the current frame: the prefetched one is not seen yet
                obs.append(stepper.current.obs.copy())
                stepper.advance(cmd)
            runs.append((np.array(obs), stepper.summary(), stepper.system.science.long_exposure()))
    (o0, s0, le0), (o1, s1, le1) = runs
    np.testing.assert_array_equal(o0, o1)
    np.testing.assert_array_equal(le0, le1)
    assert {k: v for k, v in s0.items() if k != "frames_per_s"} == {k: v for k, v in s1.items() if k != "frames_per_s"}
    with h5py.File(tmp_path / "False.h5") as a, h5py.File(tmp_path / "True.h5") as b:
        for name in ("obs", "command", "residual_nm", "residual_modes_nm", "psf", "psf_frame"):
            np.testing.assert_array_equal(a[f"plant/{name}"][()], b[f"plant/{name}"][()], err_msg=name)
        assert len(a["plant/psf"]) == len(range(0, frames, 7))


def test_measuring_ahead_needs_a_delay_of_two_frames():
    stepper = SystemStepper(AOSystem(config.load("tiny", ["loop.delay_frames=1"])), frames=10)
    stepper.reset(1)
    assert not stepper.prefetch()
    with pytest.raises(RuntimeError):
        stepper.system.step_ahead()
