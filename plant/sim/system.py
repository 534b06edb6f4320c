"""The whole single-conjugate AO plant: atmosphere + vibrations -> DM -> pyramid WFS + science camera.

Time moves only through `reset(seed)` and `step(command)`. Frame t: the turbulence is at t, the DM
holds the command computed from frame t - d (d = loop delay), the WFS measures the residual and the
reconstructor gives o_t. `step(v_t)` queues v_t and moves to frame t + 1. With d >= 2, frame t + 1
does not depend on v_t: `step_ahead()` measures it before v_t is known and `queue(v_t)` follows
(the same frames, in the same order, as `step(v_t)`), so a realtime plant can compute while the
controller does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from po4ao.common.config import Config
from po4ao.common.geometry import DMGeometry

from ..calibration import Calibration, calibrate
from .atmosphere import R0_WAVELENGTH_M, Atmosphere, r0_at
from .convolutional_pyramid import ConvolutionalPyramid
from .delay_line import DelayLine
from .detector import EMCCD, photons_per_frame
from .dm import DeformableMirror
from .modal_basis import MODE_RMS_M, kl_basis, pupil_phase_covariance
from .pupil import Pupil
from .pyramid import DiffractivePyramid, GeometricPyramid, slopes
from .science import ScienceCamera
from .vibration import Vibrations


@dataclass
class Frame:
    """What the plant knows after measuring one frame."""

    frame: int
    """Frame number t."""
    obs: np.ndarray
    """Reconstructed residual o_t in DM-command space (n_act,) [command units]."""
    residual_nm: float
    """True residual optical path rms over the pupil, piston removed [nm]."""
    open_loop_nm: float
    """Turbulence + vibration rms over the pupil, piston removed [nm]."""
    oracle_nm: float
    """Residual of a zero-delay, noise-free fit of the turbulence by the controlled modes [nm]."""
    strehl: float
    """Marechal estimate exp(-sigma^2) at the science wavelength [-]."""
    n_saturated: int
    """Actuators clamped at the stroke limit this frame."""
    psf: np.ndarray | None = None
    """Science PSF when one was taken this frame (decimated), else None."""


@numba.njit(cache=True, nogil=True)
def _residual(turb, dm, mask, out):  # pragma: no cover - compiled
    """out = (turb + dm) on the pupil, 0 outside (turb too is zeroed outside, in place); returns the
    piston-free rms of turb and of out [m]."""
    n = 0
    s1t = s2t = s1r = s2r = 0.0
    for i in range(turb.shape[0]):
        for j in range(turb.shape[1]):
            if mask[i, j]:
                t = turb[i, j]
                r = t + dm[i, j]
                out[i, j] = r
                n += 1
                s1t += t
                s2t += t * t
                s1r += r
                s2r += r * r
            else:
                out[i, j] = 0.0
                turb[i, j] = 0.0
    mt, mr = s1t / n, s1r / n
    return math.sqrt(max(s2t / n - mt * mt, 0.0)), math.sqrt(max(s2r / n - mr * mr, 0.0))


class DelayedLoop:
    """Time for a plant model: frame t + 1 applies the command the delay line hands the DM, then the
    model moves its turbulence on (`_move`) and measures (`_observe`). Both optical models
    (`AOSystem`, `OOPAOSystem`) step through it."""

    _line: DelayLine
    geometry: DMGeometry
    dm: Any  # DeformableMirror, or the OOPAO backend's OOPAODM: apply(command) -> the command applied
    frame: int

    def _move(self) -> None:
        """Turbulence and vibrations one frame on."""
        raise NotImplementedError

    def _observe(self, applied: np.ndarray) -> Frame:
        """Measure the current frame with `applied` on the DM."""
        raise NotImplementedError

    def _first_frame(self) -> Frame:
        """Frame 0 after a reset: a flat DM, the delay line full of zero commands."""
        n_act = self.geometry.n_valid
        self._line.reset(n_act)
        self.frame = 0
        return self._observe(self.dm.apply(np.zeros(n_act)))

    def step(self, command: np.ndarray) -> Frame:
        """Queue v_t (full DM command, computed from frame t) and measure frame t + 1."""
        self._line.push(command)
        return self._advance()

    def step_ahead(self) -> Frame:
        """Measure frame t + 1 before v_t is known (delay >= 2: frame t + 1 applies v_(t+1-d));
        `queue(v_t)` must come before the next step."""
        self._line.check_ahead()
        return self._advance()

    def queue(self, command: np.ndarray) -> None:
        """v_t after a `step_ahead()` (it takes effect d frames after frame t)."""
        self._line.queue(command)

    def _advance(self) -> Frame:
        applied = self.dm.apply(self._line.pop())
        self._move()
        self.frame += 1
        return self._observe(applied)


class AOSystem(DelayedLoop):
    """The simulated telescope + SCAO system of a `Config` (PAPYRUS by default)."""

    def __init__(self, cfg: Config):
        cfg.validate()
        self.cfg = cfg
        t, a, d, w = cfg.telescope, cfg.atmosphere, cfg.dm, cfg.wfs
        self.dt_s = 1.0 / cfg.loop.loop_hz
        self.delay = cfg.loop.delay_frames
        self._line = DelayLine(self.delay)
        self.pupil = Pupil(t.n_pupil_px, t.diameter_m, t.central_obstruction)
        self.geometry = DMGeometry(d.n_act_across, d.n_valid)
        self.dm = DeformableMirror(self.geometry, self.pupil, d.pupil_pitches, d.coupling, d.stroke_m)
        self.atmosphere = Atmosphere(
            t.n_pupil_px, self.pupil.pixel_m, a.r0_m, a.L0_m, a.cn2_fractions, a.wind_speed_m_s, a.wind_direction_deg, self.dt_s
        )
        v = cfg.vibration
        self.vibrations = Vibrations(
            self.pupil, v.frequencies_hz, v.amplitudes_nm, v.angles_deg, v.fluctuation_period_s, v.fluctuation_depth, self.dt_s
        )
        self.wfs: GeometricPyramid | ConvolutionalPyramid | DiffractivePyramid
        if w.model == "fast":
            self.wfs = GeometricPyramid(self.pupil, w.n_sub, w.modulation_lambda_over_d, w.wavelength_m)
        elif w.model == "convolutional":
            self.wfs = ConvolutionalPyramid(self.pupil, w.n_sub, w.modulation_lambda_over_d, w.wavelength_m,
                                            w.modulation_points, w.psf_frames)
        else:
            self.wfs = DiffractivePyramid(self.pupil, w.n_sub, w.modulation_lambda_over_d, w.wavelength_m, w.modulation_points,
                                          cfg.dm.pupil_pitches, t.diameter_m / r0_at(a.r0_m, w.wavelength_m))
        self.detector = EMCCD(w.read_noise_e, w.emccd_excess_noise)
        self.photons = photons_per_frame(
            cfg.star.magnitude, cfg.star.zero_point_ph_s_m2_nm, w.band_nm, t.diameter_m, t.central_obstruction, w.throughput, self.dt_s
        )
        """Detected WFS photons per frame [photons]."""
        self.science = ScienceCamera(self.pupil, cfg.science.wavelength_nm * 1e-9, cfg.science.padding)
        self.calibration = self._calibrate()
        # float32 halves the memory the per-frame products stream through (the matrices exceed L2).
        self._command_matrix32 = self.calibration.command_matrix.astype(np.float32)
        self._obs_ref = self.calibration.command_matrix @ self.calibration.reference_slopes
        self._ctrl_basis_t = np.ascontiguousarray(self.calibration.controlled_basis.T)
        self._mask = self.pupil.mask
        self._n_pix = self.pupil.n_valid
        self._rng = np.random.default_rng(0)
        self.reset(cfg.plant.seed)

    # -- calibration -------------------------------------------------------------------------
    def _calibrate(self) -> Calibration:
        a = self.cfg.atmosphere
        cov = pupil_phase_covariance(self.pupil.mask, self.pupil.pixel_m, a.r0_m, a.L0_m)
        modes, variances = kl_basis(self.dm.influence_matrix(), cov * (R0_WAVELENGTH_M / (2 * math.pi)) ** 2)
        return calibrate(
            lambda c: self.measure(self.dm.opd(c), noise=False),
            modes,
            variances,
            self.cfg.control.n_controlled_modes,
            self.cfg.wfs.calibration_amplitude_nm,
        )

    # -- time ------------------------------------------------------------------------------------
    def reset(self, seed: int) -> Frame:
        """Fresh turbulence, vibrations and noise for `seed`; flat DM; returns frame 0."""
        atm, vib, noise = np.random.SeedSequence(seed).spawn(3)
        self.atmosphere.reset(atm)
        self.vibrations.reset(vib)
        self._rng = np.random.default_rng(noise)
        self.dm.reset()
        self.science.reset()
        if isinstance(self.wfs, ConvolutionalPyramid):
            self.wfs.reset()
        return self._first_frame()

    def _move(self) -> None:
        self.atmosphere.step()
        self.vibrations.step()

    # -- measurement -----------------------------------------------------------------------------
    def turbulence_opd(self) -> np.ndarray:
        """Turbulence + vibrations at the current frame, zero outside the pupil [m]."""
        return self._turbulence() * self._mask

    def _turbulence(self) -> np.ndarray:
        opd = self.atmosphere.opd()
        vib = self.vibrations.opd()
        if vib is not None:
            opd += vib
        return opd

    def measure(self, opd: np.ndarray, noise: bool | None = None) -> np.ndarray:
        """WFS slopes of a residual optical path map [m], with detector noise unless `noise` is False."""
        q = self.wfs.quadrants(opd)
        use_noise = self.cfg.wfs.noise if noise is None else noise
        if use_noise:
            q = self.detector.read(q * self.photons, self._rng)
        self.last_wfs = q
        """The last WFS read, (4, n_valid subapertures) [e-] (noise off: fractions of the flux)."""
        return slopes(q)

    def probe(self, opd: np.ndarray) -> np.ndarray:
        """Noise-free WFS slopes of an optical path map [m] alone, the loop's state untouched (the
        optical-gain probes)."""
        saved = getattr(self, "last_wfs", None)
        try:
            return self.measure(opd, noise=False)
        finally:
            if saved is not None:
                self.last_wfs = saved

    def wfs_images(self) -> np.ndarray:
        """The last WFS read as the detector's four pupil images [e-] (noise off: fractions of the flux)."""
        return self.wfs.pupil_images(self.last_wfs)

    def command_opd(self, command: np.ndarray) -> np.ndarray:
        """The DM's optical path of a command on the pupil grid, zero outside the pupil [m]."""
        return self.dm.opd(command) * self.pupil.mask

    def reconstruct(self, s: np.ndarray) -> np.ndarray:
        """o = C (s - s_ref) [command units]."""
        return (self._command_matrix32 @ s.astype(np.float32)).astype(float) - self._obs_ref

    def modal_coefficients(self, opd: np.ndarray, n: int | None = None) -> np.ndarray:
        """Coefficients of an optical path map on the first n KL modes [nm] (least squares, orthonormal modes)."""
        basis = self.calibration.modal_basis if n is None else self.calibration.modal_basis[:, :n]
        inner = basis.T @ self.dm.project(np.where(self._mask, opd, 0.0)) / self._n_pix
        return inner / MODE_RMS_M**2

    def _observe(self, applied: np.ndarray) -> Frame:
        turb = self._turbulence()
        self.last_turbulence = turb
        residual = np.empty_like(turb)
        open_m, res_m = _residual(turb, self.dm.opd(applied), self._mask, residual)  # masks turb in place too
        self.last_residual = residual
        if isinstance(self.wfs, ConvolutionalPyramid):  # its optical gains follow the loop's residual
            self.wfs.follow(residual)
        o = self.reconstruct(self.measure(residual))
        open_nm = open_m * 1e9
        fitted = self._ctrl_basis_t @ self.dm.project(turb) / (self._n_pix * MODE_RMS_M**2)  # [nm], 1 nm rms modes
        oracle_var = max((open_nm**2 - float(fitted @ fitted)), 0.0)
        psf = None
        if self.frame % self.cfg.science.decimation == 0:
            psf = self.science.expose(residual)
        return Frame(
            frame=self.frame,
            obs=o,
            residual_nm=res_m * 1e9,
            open_loop_nm=open_nm,
            oracle_nm=math.sqrt(oracle_var),
            strehl=self.science.marechal(res_m),
            n_saturated=self.dm.n_saturated_now,
            psf=psf,
        )
