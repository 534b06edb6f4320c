"""The OOPAO-backed plant (`plant.backend = "oopao"`): an OOPAO telescope, atmosphere, DM and pyramid
behind `AOSystem`'s interface, so the stepper and the service run it unchanged.

OOPAO (Heritier et al. 2023, https://github.com/cheritier/OOPAO) does the optics; this module maps its
units and conventions onto the plant's:
- DM: a command v [command units, +-1 = the stroke] is OOPAO's `dm.coefs = stroke_m * v` [m] (its
  Gaussian influence functions peak at 1 m), actuators in `DMGeometry` order (`to_coefs`, `to_command`);
- WFS: the slopes s are OOPAO's `wfs.signal` (its reference already removed, so s_ref ~ 0); the
  reconstructor is the plant's own push-pull calibration of the KL modes through OOPAO's
  `InteractionMatrix`, so o_t = C (s_t - s_ref) keeps the native plant's sign and scale;
- KL modes: OOPAO's (or the user's) M2C, rescaled to 1 nm rms of optical path per mode in command units;
- delay: OOPAO leaves it to the script's loop (its tutorials' `frame_delay`); here the plant's queue
  applies it: a command computed from frame t shapes frame t + loop.delay_frames, as in `AOSystem`.
Vibrations and the science camera are the plant's own models on OOPAO's pupil.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import math
from functools import cached_property
from typing import Any

import numpy as np

from po4ao.common.config import Config
from po4ao.common.geometry import DMGeometry

from .calibration import Calibration, calibrate
from .sim.atmosphere import R0_WAVELENGTH_M
from .sim.delay_line import DelayLine
from .sim.detector import photons_per_frame
from .sim.modal_basis import MODE_RMS_M, pupil_phase_covariance
from .sim.pupil import Pupil
from .sim.science import ScienceCamera
from .sim.system import DelayedLoop, Frame
from .sim.vibration import Vibrations


@contextlib.contextmanager
def _quiet():
    """OOPAO prints its objects' properties on construction; the plant logs instead."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _oopao():
    """OOPAO's classes (imported on first use: an optional dependency, `pip install po4ao[oopao]`)."""
    try:
        with _quiet():
            from OOPAO.Atmosphere import Atmosphere
            from OOPAO.calibration.compute_KL_modal_basis import compute_KL_basis
            from OOPAO.calibration.InteractionMatrix import InteractionMatrix
            from OOPAO.DeformableMirror import DeformableMirror
            from OOPAO.OPD_map import OPD_map
            from OOPAO.Pyramid import Pyramid
            from OOPAO.Source import Source
            from OOPAO.Telescope import Telescope
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("plant.backend = 'oopao' needs OOPAO: pip install 'po4ao[oopao]'") from exc
    return dict(Atmosphere=Atmosphere, compute_KL_basis=compute_KL_basis, InteractionMatrix=InteractionMatrix,
                DeformableMirror=DeformableMirror, OPD_map=OPD_map, Pyramid=Pyramid, Source=Source, Telescope=Telescope)


@dataclasses.dataclass(frozen=True, eq=False)
class OOPAOPupil(Pupil):
    """The plant's `Pupil` with OOPAO's sampled pupil as its mask (vibrations and science camera use it)."""

    oopao_pupil: np.ndarray | None = None
    """OOPAO's `tel.pupil` (n_px, n_px)."""

    @cached_property
    def mask(self) -> np.ndarray:
        m = np.asarray(self.oopao_pupil) > 0
        m.setflags(write=False)
        return m


def geometry_of(dm: Any, pitch_m: float | None = None) -> tuple[DMGeometry, np.ndarray]:
    """The `DMGeometry` of an OOPAO DM's actuators on their square grid, and `order`: for each
    actuator in geometry order, its index in OOPAO's (v_ours = v_oopao[order]).

    Raises ValueError when the actuators are not the disc of a square grid (`DMGeometry` can
    describe only those)."""
    xy = np.asarray(dm.coordinates, dtype=float)
    pitch = float(pitch_m or dm.pitch)
    ij = xy / pitch
    ij -= (ij.max(axis=0) + ij.min(axis=0)) / 2
    n_across = int(round(ij[:, 0].max() - ij[:, 0].min())) + 1
    cols = np.rint(ij[:, 0] + (n_across - 1) / 2).astype(int)
    rows = np.rint(ij[:, 1] + (n_across - 1) / 2).astype(int)
    if np.abs(ij[:, 0] + (n_across - 1) / 2 - cols).max() > 0.05 or np.abs(ij[:, 1] + (n_across - 1) / 2 - rows).max() > 0.05:
        raise ValueError("the DM's actuators are not on a square grid of its pitch")
    geometry = DMGeometry(n_across, len(xy))
    flat = rows * n_across + cols
    if not np.array_equal(np.sort(flat), geometry.index):
        raise ValueError(f"the DM's {len(xy)} actuators are not the central disc of a {n_across}^2 grid")
    order = np.argsort(flat)  # geometry.index is sorted row-major
    return geometry, order


class OOPAODM:
    """The DM as the stepper sees it (clamp to +-1, saturation counts) over an OOPAO `DeformableMirror`."""

    def __init__(self, dm: Any, order: np.ndarray, stroke_m: float):
        self.oopao = dm
        self.order = order
        """OOPAO's index of each actuator in geometry order."""
        self.stroke_m = stroke_m
        """Optical path at an actuator for a unit command [m]."""
        self.reset()

    def reset(self) -> None:
        self.n_saturated = 0
        """Actuator-frames clamped since reset."""
        self.n_applied = 0
        """Actuator-frames applied since reset."""
        self.n_saturated_now = 0
        self.oopao.coefs = np.zeros(len(self.order))

    def to_coefs(self, command: np.ndarray) -> np.ndarray:
        """Our command [command units] -> OOPAO's `dm.coefs` [m] (its actuator order)."""
        coefs = np.empty(len(self.order))
        coefs[self.order] = self.stroke_m * np.asarray(command, dtype=float)
        return coefs

    def to_command(self, coefs: np.ndarray) -> np.ndarray:
        """OOPAO's `dm.coefs` [m] -> our command [command units] (geometry order)."""
        return np.asarray(coefs, dtype=float)[self.order] / self.stroke_m

    def apply(self, command: np.ndarray) -> np.ndarray:
        """Clamp to the stroke and set OOPAO's coefficients; returns the command taken."""
        clipped = np.clip(command, -1.0, 1.0)
        self.n_saturated_now = int(np.count_nonzero(clipped != command))
        self.n_saturated += self.n_saturated_now
        self.n_applied += clipped.size
        self.oopao.coefs = self.to_coefs(clipped)
        return clipped


class _WFSView:
    """What the service's rerun view asks of the WFS: its detector image."""

    def __init__(self, wfs: Any):
        self.oopao = wfs

    def pupil_images(self, _reads: Any) -> np.ndarray:
        """The pyramid's detector frame [photons]."""
        return np.asarray(self.oopao.cam.frame, dtype=np.float32)


def _pupil_area_m2(diameter_m: float, obstruction: float) -> float:
    return math.pi / 4 * diameter_m**2 * (1 - obstruction**2)


def build_objects(cfg: Config) -> dict[str, Any]:
    """OOPAO's telescope, guide star, atmosphere, DM and pyramid for a config (the M2C comes later)."""
    oo = _oopao()
    t, a, d, w = cfg.telescope, cfg.atmosphere, cfg.dm, cfg.wfs
    with _quiet():
        tel = oo["Telescope"](resolution=t.n_pupil_px, diameter=t.diameter_m, samplingTime=1.0 / cfg.loop.loop_hz,
                              centralObstruction=t.central_obstruction)
        ngs = oo["Source"](optBand="R2", magnitude=cfg.star.magnitude, display_properties=False)  # 650 +- 150 nm
        ngs * tel
        n = len(a.cn2_fractions)
        atm = oo["Atmosphere"](telescope=tel, r0=a.r0_m, L0=a.L0_m, fractionalR0=list(a.cn2_fractions),
                               windSpeed=list(a.wind_speed_m_s), windDirection=list(a.wind_direction_deg), altitude=[0.0] * n)
        atm.initializeAtmosphere(tel)
        pitch = t.diameter_m / d.pupil_pitches
        geometry = DMGeometry(d.n_act_across, d.n_valid)
        dm = oo["DeformableMirror"](telescope=tel, nSubap=d.pupil_pitches, mechCoupling=d.coupling,
                                    coordinates=geometry.positions * pitch, pitch=pitch, print_dm_properties=False)
        wfs = oo["Pyramid"](nSubap=w.n_sub, telescope=tel, modulation=w.modulation_lambda_over_d, lightRatio=0.5,
                            n_pix_separation=2, n_pix_edge=1, postProcessing="slopesMaps_incidence_flux",
                            nTheta_user_defined=w.modulation_points)
        wfs.nJobs = 1  # a thread pool per frame costs more than it saves on a small pupil
        # the plant's flux budget and detector, in OOPAO's units (flux: photons / s / m^2 over the pupil)
        photons = photons_per_frame(cfg.star.magnitude, cfg.star.zero_point_ph_s_m2_nm, w.band_nm, t.diameter_m,
                                    t.central_obstruction, w.throughput, 1.0 / cfg.loop.loop_hz)
        ngs.nPhoton = photons * cfg.loop.loop_hz / _pupil_area_m2(t.diameter_m, t.central_obstruction)
        wfs.cam.photonNoise, wfs.cam.readoutNoise = True, w.read_noise_e  # (no EMCCD excess-noise factor)
    return dict(tel=tel, ngs=ngs, atm=atm, dm=dm, wfs=wfs)


class OOPAOSystem(DelayedLoop):
    """An OOPAO SCAO model with `AOSystem`'s interface: `reset(seed)`, `step(v_t)`, `step_ahead()` and
    `queue(v_t)`, `calibration`, `geometry`, the figures every `Frame` carries.

    `from_config(cfg)` builds the model from the config; the constructor takes a user's own OOPAO
    objects (`serve`). `M2C`: modes as OOPAO DM coefficients (n_act, n_modes)
    (default: OOPAO's KL basis); its columns are rescaled to 1 nm rms of optical path.
    """

    def __init__(self, cfg: Config, *, tel: Any, ngs: Any, atm: Any, dm: Any, wfs: Any, M2C: np.ndarray | None = None):
        cfg.validate()
        self.cfg = cfg
        self.oopao = dict(tel=tel, ngs=ngs, atm=atm, dm=dm, wfs=wfs)
        """The OOPAO objects."""
        self._oo = _oopao()
        self.dt_s = 1.0 / cfg.loop.loop_hz
        self.delay = cfg.loop.delay_frames
        self._line = DelayLine(self.delay)
        self.geometry, order = geometry_of(dm, cfg.telescope.diameter_m / cfg.dm.pupil_pitches)
        self.dm = OOPAODM(dm, order, cfg.dm.stroke_m)
        self.wfs = _WFSView(wfs)
        t = cfg.telescope
        self.pupil = OOPAOPupil(tel.resolution, tel.D, t.central_obstruction, oopao_pupil=np.asarray(tel.pupil))
        self._mask = self.pupil.mask
        v = cfg.vibration
        self.vibrations = Vibrations(self.pupil, v.frequencies_hz, v.amplitudes_nm, v.angles_deg, v.fluctuation_period_s,
                                     v.fluctuation_depth, self.dt_s)
        self._vib_map = self._oo["OPD_map"](np.zeros((tel.resolution, tel.resolution)))
        self.photons = float(ngs.nPhoton) * self.dt_s * _pupil_area_m2(tel.D, t.central_obstruction)
        """WFS photons per frame [photons] (OOPAO's flux, photons / s / m^2, over the pupil)."""
        cam = wfs.cam
        self._noise = (bool(cam.photonNoise), float(cam.readoutNoise)) if cfg.wfs.noise else (False, 0.0)
        """The WFS camera's photon noise and read noise [e-] when noise is on (taken before calibration turns them off)."""
        self.science = ScienceCamera(self.pupil, cfg.science.wavelength_nm * 1e-9, cfg.science.padding)
        if M2C is None:
            with _quiet():
                M2C = self._oo["compute_KL_basis"](tel, atm, dm, lim=0)
        self.calibration = self._calibrate(np.asarray(M2C, dtype=float))
        cal = self.calibration
        self._obs_ref = cal.command_matrix @ cal.reference_slopes
        self.reset(cfg.plant.seed)

    @classmethod
    def from_config(cls, cfg: Config) -> OOPAOSystem:
        """The OOPAO model of a config: same telescope, atmosphere, DM, pyramid and guide star as `AOSystem`."""
        return cls(cfg, **build_objects(cfg))

    # -- modes and calibration ---------------------------------------------------------------------
    def mode_opd(self, commands: np.ndarray) -> np.ndarray:
        """Optical path on the pupil's samples of DM commands (n_act, k) -> (n_pupil, k) [m]."""
        modes = np.asarray(self.dm.oopao.modes)[self._mask.ravel()]  # (n_pupil, n_act) [m per m of coefficient]
        return modes @ (self.dm.stroke_m * np.asarray(commands)[np.argsort(self.dm.order)])

    def _calibrate(self, M2C: np.ndarray) -> Calibration:
        if M2C.shape[0] != len(self.dm.order):
            raise ValueError(f"M2C has {M2C.shape[0]} rows for a DM of {len(self.dm.order)} actuators")
        basis = M2C[self.dm.order] / self.dm.stroke_m  # command units
        opd = self.mode_opd(basis)
        rms = np.sqrt(np.mean((opd - opd.mean(axis=0)) ** 2, axis=0))
        keep = rms > 1e-6 * rms.max()
        basis = basis[:, keep] * (MODE_RMS_M / rms[keep])  # 1 nm rms each
        opd = self.mode_opd(basis)  # [m per nm of each mode]
        self._modes_pinv = np.linalg.pinv(opd - opd.mean(axis=0))
        """Pupil optical path [m] -> KL coefficients [nm]."""
        a = self.cfg.atmosphere
        cov = pupil_phase_covariance(self._mask, self.pupil.pixel_m, a.r0_m, a.L0_m) * (R0_WAVELENGTH_M / (2 * math.pi)) ** 2
        variances = np.sum((self._modes_pinv @ cov) * self._modes_pinv, axis=1)  # diag(P C P^T) [nm^2]
        n_ctrl = min(self.cfg.control.n_controlled_modes, basis.shape[1])
        ctrl = opd[:, :n_ctrl] - opd[:, :n_ctrl].mean(axis=0)
        self._fit = (ctrl, np.linalg.pinv(ctrl))  # pupil OPD -> its least-squares fit by the controlled modes (low rank)
        tel, ngs, dm, wfs = (self.oopao[k] for k in ("tel", "ngs", "dm", "wfs"))
        amplitude = self.cfg.wfs.calibration_amplitude_nm
        with _quiet():  # OOPAO's push-pull interaction matrix, noise off, in slopes per nm of each mode
            D = self._oo["InteractionMatrix"](ngs=ngs, tel=tel, dm=dm, wfs=wfs, M2C=self.dm.stroke_m * basis[np.argsort(self.dm.order)][:, :n_ctrl],
                                              stroke=amplitude, nMeasurements=min(n_ctrl, 20), noise="off", invert=False,
                                              single_pass=False).D
        s_ref = self._measure_flat()
        R = np.linalg.pinv(D, rcond=1e-3)
        # the same Calibration as `calibrate` gives the native plant (checked against it in the tests)
        return Calibration(basis, variances, n_ctrl, D, R, basis[:, :n_ctrl] @ R, s_ref)

    def _measure_flat(self) -> np.ndarray:
        self.oopao["dm"].coefs = np.zeros(len(self.dm.order))
        return self.measure(np.zeros((self.pupil.n_px, self.pupil.n_px)), noise=False)

    def calibrate_native(self) -> Calibration:
        """The plant's own push-pull calibration (`calibration.calibrate`) through this OOPAO model (a check)."""
        cal = self.calibration

        def measure(command: np.ndarray) -> np.ndarray:
            self.dm.oopao.coefs = self.dm.to_coefs(command)
            return self.measure(np.zeros((self.pupil.n_px, self.pupil.n_px)), noise=False)

        out = calibrate(measure, cal.modal_basis, cal.modal_variance_nm2, cal.n_controlled, self.cfg.wfs.calibration_amplitude_nm)
        self.dm.oopao.coefs = np.zeros(len(self.dm.order))
        return out

    # -- time ------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> Frame:
        """Fresh turbulence, vibrations and noise for `seed`; flat DM; returns frame 0."""
        atm_seed, vib, noise = np.random.SeedSequence(seed).spawn(3)
        with _quiet():
            self.oopao["atm"].generateNewPhaseScreen(seed=int(atm_seed.generate_state(1)[0] % 2**31))
        self.vibrations.reset(vib)
        # OOPAO's detector draws from NumPy's global generator: seeded here so a seed replays the run
        np.random.seed(int(noise.generate_state(1)[0]))
        self._set_noise(self.cfg.wfs.noise)
        self.dm.reset()
        self.science.reset()
        return self._first_frame()

    def _move(self) -> None:
        self.oopao["atm"].update()
        self.vibrations.step()

    # -- measurement -------------------------------------------------------------------------------------
    def _set_noise(self, on: bool) -> None:
        cam = self.oopao["wfs"].cam
        cam.photonNoise, cam.readoutNoise = self._noise if on else (False, 0.0)

    def _propagate(self, turbulence: bool, noise: bool) -> np.ndarray:
        """Light through [atmosphere + vibrations] -> telescope -> DM -> pyramid; OOPAO's signal."""
        tel, ngs, atm, dm, wfs = (self.oopao[k] for k in ("tel", "ngs", "atm", "dm", "wfs"))
        if not noise:
            saved = wfs.cam.photonNoise, wfs.cam.readoutNoise
            self._set_noise(False)
        if turbulence:
            ngs ** atm * tel * self._vib_map * dm * wfs
        else:
            ngs ** tel * self._vib_map * dm * wfs
        if not noise:
            wfs.cam.photonNoise, wfs.cam.readoutNoise = saved
        return np.asarray(wfs.signal, dtype=float).copy()

    def measure(self, opd: np.ndarray, noise: bool | None = None) -> np.ndarray:
        """Slopes (OOPAO's `wfs.signal`) of an optical path map [m] added to the DM's current shape,
        with detector noise unless `noise` is False."""
        self._vib_map.OPD = np.asarray(opd, dtype=float)
        try:
            return self._propagate(False, self.cfg.wfs.noise if noise is None else noise)
        finally:
            self._vib_map.OPD = np.zeros_like(self._vib_map.OPD)

    def probe(self, opd: np.ndarray) -> np.ndarray:
        """Noise-free slopes of an optical path map [m] alone (the DM flat while it is measured), the
        loop's state untouched (the optical-gain probes)."""
        restore = self.dm.oopao.coefs.copy()
        self.dm.oopao.coefs = np.zeros(len(self.dm.order))
        try:
            return self.measure(opd, noise=False)
        finally:
            self.dm.oopao.coefs = restore

    def wfs_images(self) -> np.ndarray:
        """The pyramid's last detector frame [photons]."""
        return self.wfs.pupil_images(self.last_wfs)

    def command_opd(self, command: np.ndarray) -> np.ndarray:
        """The DM's optical path of a command on the pupil grid, zero outside the pupil [m]."""
        out = np.zeros(self._mask.shape)
        out[self._mask] = self.mode_opd(np.asarray(command)[:, None])[:, 0]
        return out

    def reconstruct(self, s: np.ndarray) -> np.ndarray:
        """o = C (s - s_ref) [command units]."""
        return self.calibration.command_matrix @ s - self._obs_ref

    def modal_coefficients(self, opd: np.ndarray, n: int | None = None) -> np.ndarray:
        """Coefficients of an optical path map on the first n KL modes [nm] (least squares on the pupil)."""
        p = self._modes_pinv if n is None else self._modes_pinv[:n]
        return p @ np.asarray(opd)[self._mask]

    def turbulence_opd(self) -> np.ndarray:
        """Turbulence + vibrations at the current frame, zero outside the pupil [m]."""
        return self.last_turbulence.copy()

    def _observe(self, applied: np.ndarray) -> Frame:
        ngs, atm = self.oopao["ngs"], self.oopao["atm"]
        vib = self.vibrations.opd()
        self._vib_map.OPD = vib if vib is not None else np.zeros((self.pupil.n_px, self.pupil.n_px))
        s = self._propagate(True, self.cfg.wfs.noise)
        m = self._mask
        residual = np.where(m, np.asarray(ngs.OPD, dtype=float), 0.0)
        turb = np.where(m, np.asarray(atm.OPD, dtype=float) + self._vib_map.OPD, 0.0)
        self.last_residual, self.last_turbulence = residual, turb
        self.last_wfs = None
        o = self.reconstruct(s)
        t_pix, r_pix = turb[m], residual[m]
        open_m, res_m = float(np.std(t_pix)), float(np.std(r_pix))
        oracle_m = float(np.std(t_pix - self._fit[0] @ (self._fit[1] @ t_pix)))
        psf = None
        if self.frame % self.cfg.science.decimation == 0:
            psf = self.science.expose(residual)
        return Frame(frame=self.frame, obs=o, residual_nm=res_m * 1e9, open_loop_nm=open_m * 1e9, oracle_nm=oracle_m * 1e9,
                     strehl=self.science.marechal(res_m), n_saturated=self.dm.n_saturated_now, psf=psf)


def config_for(cfg: Config, *, tel: Any, atm: Any, dm: Any, wfs: Any, M2C: np.ndarray | None = None,
               loop: Any = None) -> Config:
    """`cfg` with what a user's OOPAO objects say: pupil, loop rate, DM geometry, pyramid, atmosphere,
    modes; `loop` (a `LoopConfig` or a dict of its fields, e.g. {"delay_frames": 2}) sets the loop."""
    from po4ao.common.config import ARCSEC, LoopConfig

    cfg = copy.deepcopy(cfg)
    geometry, _ = geometry_of(dm)
    t, a, d, w = cfg.telescope, cfg.atmosphere, cfg.dm, cfg.wfs
    t.n_pupil_px, t.diameter_m, t.central_obstruction = int(tel.resolution), float(tel.D), float(tel.centralObstruction)
    cfg.loop.loop_hz = 1.0 / float(tel.samplingTime)
    if loop is not None:
        for k, v in (dataclasses.asdict(loop) if isinstance(loop, LoopConfig) else dict(loop)).items():
            setattr(cfg.loop, k, v)
    d.n_act_across, d.n_valid = geometry.n_across, geometry.n_valid
    d.pupil_pitches, d.coupling = float(tel.D / dm.pitch), float(dm.mechCoupling)
    w.n_sub, w.modulation_lambda_over_d = int(wfs.nSubap), float(wfs.modulation)
    a.seeing_arcsec = 0.98 * 500e-9 / float(atm.r0) / ARCSEC
    a.L0_m = float(atm.L0)
    a.cn2_fractions = [float(x) for x in atm.fractionalR0]
    a.wind_speed_m_s = [float(x) for x in atm.windSpeed]
    a.wind_direction_deg = [float(x) for x in atm.windDirection]
    n_modes = np.shape(M2C)[1] if M2C is not None else geometry.n_valid - 1  # KL: all but piston
    cfg.control.n_controlled_modes = min(cfg.control.n_controlled_modes, n_modes, geometry.n_valid - 1)
    cfg.plant.backend = "oopao"
    cfg.validate()
    return cfg


def serve(*, tel: Any, atm: Any, dm: Any, wfs: Any, M2C: np.ndarray | None = None, ngs: Any = None, loop: Any = None,
          argv: list[str] | None = None) -> int:
    """Run the plant (service on the bus, or `--standalone`) on a user's own OOPAO objects.

    `argv`: po4ao-plant's command line (default: sys.argv[1:]), e.g. ["--standalone", "--frames", "2000"]
    or ["--loop", "papyrus", "--listen", "tcp/0.0.0.0:7447"]; its scenario and --set give everything the
    objects do not (gain, seeds, science camera, timeouts). `ngs`: the guide star (default `tel.src`).
    `M2C`: the modes as DM coefficients (default: OOPAO's KL basis). Returns the exit code."""
    from po4ao.common.service.options import run_service

    from . import service
    from .options import PlantOptions

    def body(inv):
        cfg = config_for(inv.cfg, tel=tel, atm=atm, dm=dm, wfs=wfs, M2C=M2C, loop=loop)
        star = ngs if ngs is not None else tel.src
        return service.serve(dataclasses.replace(inv, cfg=cfg),
                             lambda c: OOPAOSystem(c, tel=tel, ngs=star, atm=atm, dm=dm, wfs=wfs, M2C=M2C))

    return run_service("plant", service.DESCRIPTION, PlantOptions, body, service.describe, argv)


__all__ = ["OOPAOSystem", "OOPAODM", "OOPAOPupil", "build_objects", "config_for", "geometry_of", "serve"]
