"""The one configuration: typed dataclasses, TOML scenario presets and `--set` overrides.

Every field carries a one-line docstring with its unit; those docstrings are also what
`--help` prints for the `--set` keys (see `po4ao.common.service.cli`).
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import functools
import inspect
import math
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

ARCSEC = math.pi / 180 / 3600
"""One arcsecond [rad]."""


class ConfigError(ValueError):
    """A scenario file or override that does not fit the schema."""


@dataclass
class TelescopeConfig:
    """The telescope pupil."""

    diameter_m: float = 1.52
    """Pupil diameter [m] (T152 at OHP)."""
    central_obstruction: float = 0.0
    """Central obstruction as a fraction of the diameter [-]."""
    n_pupil_px: int = 60
    """Phase samples across the pupil diameter [px]; a multiple of wfs.n_sub."""


@dataclass
class AtmosphereConfig:
    """Multi-layer von Karman frozen-flow turbulence."""

    seeing_arcsec: float = 1.0
    """Seeing FWHM at 500 nm [arcsec]; r0 = 0.98 lambda / seeing."""
    L0_m: float = 30.0
    """Outer scale L0 [m]."""
    cn2_fractions: list[float] = field(default_factory=lambda: [0.45, 0.1, 0.1, 0.25, 0.1])
    """Fraction of the Cn2 integral in each layer [-] (normalised to 1)."""
    wind_speed_m_s: list[float] = field(default_factory=lambda: [5.0, 4.0, 8.0, 10.0, 2.0])
    """Wind speed of each layer [m/s]."""
    wind_direction_deg: list[float] = field(default_factory=lambda: [0.0, 72.0, 144.0, 216.0, 288.0])
    """Wind direction of each layer [deg], 0 = +x."""

    @property
    def r0_m(self) -> float:
        """Fried parameter at 500 nm [m]."""
        return 0.98 * 500e-9 / (self.seeing_arcsec * ARCSEC)


@dataclass
class DMConfig:
    """The deformable mirror (ALPAO DM241 on PAPYRUS)."""

    n_act_across: int = 17
    """Actuators across the square grid [-]."""
    n_valid: int = 241
    """Valid actuators: the n_valid grid points nearest the centre [-]."""
    pupil_pitches: float = 15.0
    """Pupil diameter in actuator pitches [-] (15: the effective 15x15 DM on sky)."""
    coupling: float = 0.36
    """Mechanical coupling: influence of an actuator at its neighbour's position [-]."""
    stroke_m: float = 5e-6
    """Optical path difference at an actuator for a unit command [m]; commands clamp to +-1."""


WFS_MODELS = ("convolutional", "fast", "diffractive")
"""The pyramid's optical models (plant/sim/convolutional_pyramid.py, pyramid.py)."""


@dataclass
class WFSConfig:
    """The modulated pyramid wavefront sensor and its detector (OCAM2K EMCCD)."""

    model: str = "convolutional"
    """Optical model: 'convolutional' (Fourier-optics linear model whose optical gains follow the residual's PSF), 'fast' (geometric) or 'diffractive' (full Fourier optics)."""
    modulation_lambda_over_d: float = 5.0
    """Modulation radius [lambda/D] at the central wavelength."""
    band_nm: list[float] = field(default_factory=lambda: [400.0, 900.0])
    """Sensing band [nm]; its centre is the model's wavelength."""
    n_sub: int = 30
    """Detector pixels across each pupil image (subapertures across the pupil) [-]."""
    n_modulation_points: int = 0
    """Points on the modulation circle (diffractive, convolutional and OOPAO models; 0: OOPAO's rule, 4 ceil(2 pi R / 4), one per lambda/D of the perimeter: 32 at 5 lambda/D) [-]."""
    psf_frames: int = 10
    """Loop frames whose mean residual PSF sets the convolutional model's optical gains [-]."""
    throughput: float = 0.2
    """Telescope + bench + detector quantum efficiency to the WFS [-]."""
    read_noise_e: float = 0.3
    """Read noise referred to the input, after EM gain [e- rms per pixel]."""
    emccd_excess_noise: bool = True
    """Model the EMCCD multiplication (excess noise factor sqrt(2))."""
    noise: bool = True
    """Photon and detector noise on (off for calibration checks)."""
    calibration_amplitude_nm: float = 1.0
    """Push-pull amplitude of each KL mode for the interaction matrix [nm rms] (small: the pyramid's linear regime)."""

    @property
    def modulation_points(self) -> int:
        """Points on the modulation circle the models use: n_modulation_points, or OOPAO's rule when 0 [-].
        Fewer than one per lambda/D of the perimeter leave the points apart by more than the PSF's core:
        at 16 points on 5 lambda/D, two of them sit on the facets' edges and both Fourier models give
        tip/tilt a calibration response ~2x a continuous modulation's and optical gains ~0.35 lower."""
        if self.n_modulation_points > 0:
            return self.n_modulation_points
        return 4 * math.ceil(2 * math.pi * self.modulation_lambda_over_d / 4)

    @property
    def wavelength_m(self) -> float:
        """Central sensing wavelength [m]."""
        return 0.5 * (self.band_nm[0] + self.band_nm[1]) * 1e-9


@dataclass
class StarConfig:
    """The guide star."""

    magnitude: float = 0.0
    """V magnitude [mag]."""
    zero_point_ph_s_m2_nm: float = 8.8e7
    """Photon flux of a magnitude-0 star per unit bandwidth [photons/s/m^2/nm]."""


@dataclass
class VibrationConfig:
    """Tip/tilt vibration lines (telescope tracking, fans)."""

    frequencies_hz: list[float] = field(default_factory=list)
    """Frequency of each line [Hz]."""
    amplitudes_nm: list[float] = field(default_factory=list)
    """Mean rms optical path of each line over the pupil [nm]."""
    angles_deg: list[float] = field(default_factory=list)
    """Direction of each line's tilt [deg], 0 = tip (x)."""
    fluctuation_period_s: float = 6.0
    """Time between independent strength levels of each line [s]."""
    fluctuation_depth: float = 0.5
    """Log-normal spread of each line's strength [-] (0 = steady)."""


@dataclass
class LoopConfig:
    """Timing of the control loop."""

    loop_hz: float = 500.0
    """Loop (WFS frame) rate [Hz]."""
    delay_frames: int = 2
    """Total delay: a command computed from frame t shapes the measurement of frame t + d [frames]."""


@dataclass
class ControlConfig:
    """Reconstruction and the integrator law (plant's internal RTC integrator and the actor's)."""

    n_controlled_modes: int = 209
    """KL modes kept in the command matrix [-]."""
    gain: float = 0.4
    """Integrator gain g in v_t = leak * v_(t-1) - g * o_t [-]."""
    leak: float = 0.99
    """Integrator leak alpha [-]."""
    optical_gain_compensation: bool = True
    """The modal-gain and predictive controllers divide each mode's measurement by the sensor's optical gain the plant last measured (OpticalGains, plant.optical_gain_every), from the first episode boundary 100 frames after its probe [-]."""


@dataclass
class ModalGainsConfig:
    """The optimised-modal-gain integrator (`--controller modal-gains`): one gain per KL mode, tuned from the running loop's telemetry."""

    tuning_episodes: int = 2
    """Episodes run at control.gain on every mode while the tuner collects modal residuals [episodes]."""
    retune_episodes: int = 0
    """Tune again every this many episodes from the telemetry under the current gains (0: tune once) [episodes]."""
    gain_min: float = 0.02
    """Smallest gain of the search grid [-]."""
    gain_max: float = 1.0
    """Largest gain of the search grid, before the stability cap [-]."""
    gain_steps: int = 50
    """Gains in the search grid, evenly spaced from gain_min to the cap [-]."""
    gain_margin: float = 1.5
    """Gain margin kept to the loop's stability limit (delay, leak): the grid stops at limit / gain_margin [-]."""
    psd_segment: int = 256
    """Welch segment of the modal PSDs: frequency resolution loop.loop_hz / psd_segment [frames]."""
    noise_band: float = 0.2
    """Top fraction of the band below Nyquist whose mean open-loop PSD is each mode's white-noise level [-]."""


@dataclass
class PredictiveConfig:
    """The data-driven linear predictive controller (`--controller predictive`): a regularised least-squares predictor of the pseudo-open-loop modes."""

    fit_episodes: int = 2
    """Episodes run as the integrator at control.gain before the first fit [episodes]."""
    refit_episodes: int = 1
    """Fit again every this many episodes, from the newest telemetry (0: fit once) [episodes]."""
    history: int = 4
    """Past pseudo-open-loop frames n the predictor regresses on [frames]."""
    regressor: str = "modal"
    """'eof': one spatio-temporal filter over all controlled modes; 'modal': one n-tap filter per mode."""
    window_frames: int = 4000
    """Newest frames of telemetry each fit uses (only runs of consecutive frames the DM took as answered) [frames]."""
    regularisation: list[float] = field(default_factory=lambda: [1e-4, 1e-3, 1e-2, 1e-1, 1.0])
    """Candidate Tikhonov weights lambda relative to the mean (unit-scaled) feature power; several: chosen per mode on the held-out split [-]."""
    holdout_fraction: float = 0.25
    """Newest fraction of a fit's samples held out to choose lambda [-]."""
    gain: float = 1.0
    """Predictor gain g_p of v_t = leak v_(t-1) - g_p (w_hat_(t+d) + v_(t-1)) in the controlled modes (1: dead-beat) [-]."""
    min_response: float = 0.6
    """Lowest sensor response (optical gain) the loop must stay stable at: lambda is raised until it does (0: no check) [-]."""
    guard_factor: float = 5.0
    """Divergence guard: the integrator for the rest of the episode when the observation power or the command step's (v_t - v_(t-1)) exceeds this x its reference (0: no guard) [-]."""
    guard_frames: int = 5
    """... for this many consecutive frames the predictor answered [frames]."""
    guard_reference_episodes: int = 5
    """The guard's references are the median observation and command-step powers of this many recent episodes that were not guarded [episodes]."""


@dataclass
class ScienceConfig:
    """The near-infrared science camera (CRED2)."""

    wavelength_nm: float = 1450.0
    """Science wavelength [nm]."""
    padding: int = 2
    """FFT zero-padding factor: PSF sampling is lambda / (padding D) [-] (2: Nyquist)."""
    decimation: int = 10
    """Compute a science PSF every this many frames [frames]."""


@dataclass
class PlantConfig:
    """The plant service."""

    mode: str = "lockstep"
    """'lockstep' (wait for each command; deterministic) or 'realtime' (tick on the wall clock)."""
    seed: int = 1
    """Seed of every random process of the plant (turbulence, noise, vibrations) [-]."""
    cmd_timeout_s: float = 1.0
    """Lockstep: wait this long for a command before the internal integrator takes the frame [s]."""
    paced: bool = False
    """Lockstep: never step faster than loop.loop_hz, so a learner trains as much per frame as on sky."""
    status_period_s: float = 1.0
    """Time between status messages [s]."""
    inject_drop_fraction: float = 0.0
    """Fault injection: share of the actor's commands the plant discards as if late, in bursts (seeded by plant.seed; lockstep and realtime) [-]."""
    inject_drop_burst: int = 1
    """Fault injection: the longest burst of discarded commands; each burst is 1 .. this many frames [frames]."""
    optical_gain_every: int = 1000
    """Measure the sensor's optical gains (noise-free push-pull of every controlled mode around the loop's residual; the loop's frames are unchanged) every this many frames, in step with the statistics window, lockstep and standalone runs only: a probe takes ~0.1 s on PAPYRUS's convolutional model. Published as OpticalGains for the linear controllers' compensation; the summary has the window's median (0: never) [frames]."""
    # -- plant backend (OOPAO plant) --
    backend: str = "native"
    """The optical model: 'native' (the plant's own simulation) or 'oopao' (OOPAO's, pip install po4ao[oopao])."""


@dataclass
class PO4AOConfig:
    """PO4AO's hyperparameters: one set for every scenario (the paper's turnkey claim)."""

    episode_frames: int = 1000
    """Frames per episode: the actor takes new weights and ships replay only at episode ends [frames]."""
    warmup_episodes: int = 20
    """Integrator + exploration-noise episodes before the first policy [episodes]."""
    warmup_noise: float = 0.01
    """Largest exploration-noise rms per actuator, as a fraction of the full stroke (2 command units) [-]
    (paper: 5 % of PAPYRUS's stroke; here a unit command is 5 um of optical path, and 1 % = 100 nm rms
    per actuator already dominates the first warm-up episodes, as the paper asks)."""
    history: int = 16
    """Past observations and actions in the state, k [frames] (paper 64; CPU preset 16)."""
    filters: int = 32
    """Convolution filters per layer, F [-] (paper 64; CPU preset 32)."""
    ensemble: int = 1
    """Dynamics-model ensemble members, E [-] (paper 5; CPU preset 1)."""
    horizon: int = 4
    """Planning horizon H of the policy rollouts [frames]."""
    action_penalty: float = 0.01
    """lambda in the policy loss sum(mean(o^2) + lambda mean(a^2)) (normalised units) [-]."""
    action_clip: float = 3.0
    """Policy output clip a_max, in warm-up action standard deviations [-]."""
    learning_rate: float = 2e-3
    """Adam learning rate of both models [-]."""
    grad_clip: float = 1.0
    """Gradient-norm clip [-]."""
    batch_size: int = 32
    """Windows per gradient step [-]."""
    dynamics_steps: int = 20
    """Dynamics gradient steps per training cycle [-]."""
    policy_steps: int = 10
    """Policy gradient steps per training cycle [-]."""
    pretrain_cycles: int = 20
    """Training cycles right after warm-up, before the first policy is published [-]."""
    warmup_share: float = 0.25
    """Share of each batch drawn from the warm-up buffer once policy data exists [-]."""
    replay_episodes: int = 200
    """Policy episodes kept in the replay (oldest dropped first) [episodes]."""
    guard_factor: float = 5.0
    """Divergence guard: integrator for the rest of the episode when obs power exceeds this x the reference (median of recent unguarded episodes, guard_reference_episodes) [-]."""
    guard_frames: int = 5
    """... for this many consecutive frames [frames]."""
    guard_reference_episodes: int = 5
    """The guard's reference power is the median observation power of this many recent episodes (warm-up or policy, not guarded) [episodes]."""
    seed: int = 0
    """Seed of network initialisation, sampling and exploration noise [-]."""
    cycles_per_episode: int = 0
    """Lockstep training: the learner trains this many cycles on each new policy episode and the loop waits for them, so a run's PO4AO does not depend on the host's speed (0: the learner trains freely beside the loop, as on sky; lockstep plant only) [cycles]."""
    sync_timeout_s: float = 600.0
    """With cycles_per_episode: the longest the loop waits at an episode boundary for the learner's weights before it goes on with the policy it has [s]."""
    # options under trial (docs/algorithm.md): each off by default, kept (made the default) only where
    # the bench shows it helps on average and hurts no scenario by more than its run-to-run spread
    bootstrap: bool = False
    """Train each dynamics member on its own bootstrap resample of every step's batch (PETS) [-]."""
    rollout_member: str = "mean"
    """Next state of the policy's model rollout: 'mean' of the ensemble, a 'random' member per sample and step, or 'mean-penalty' [-]."""
    disagreement_penalty: float = 0.0
    """With rollout_member 'mean-penalty': weight of the members' prediction variance in the policy loss (normalised units) [-]."""
    policy_ema: float = 0.95
    """Decay beta of the published exponential moving average of the policy weights, updated every policy step (0: publish the raw weights; 0.95 was better in all 18 paired runs of the controller bench) [-]."""
    policy_lr_after_pretrain: float = 0.0
    """Adam learning rate of the policy once pre-training is over (0: learning_rate) [-]."""
    dither_fraction: float = 0.0
    """Share of policy episodes whose policy commands get an exploration dither, evenly spread over the episode numbers [-]."""
    dither_sigma: float = 0.0
    """Dither rms per actuator before the projection on the controlled modes, as a fraction of the full stroke (as warmup_noise) [-]."""
    modal_branch: bool = False
    """A per-mode linear filter beside the policy's convolutions: k taps on o and k on a for each controlled mode, in the policy (starting as the warm-up's integrator) and the dynamics (docs/algorithm.md) [-]."""


@dataclass
class Config:
    """One experiment: the plant's physics and the loop's settings."""

    name: str = "nominal"
    """Scenario name."""
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    star: StarConfig = field(default_factory=StarConfig)
    vibration: VibrationConfig = field(default_factory=VibrationConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    modal_gains: ModalGainsConfig = field(default_factory=ModalGainsConfig)
    predictive: PredictiveConfig = field(default_factory=PredictiveConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    po4ao: PO4AOConfig = field(default_factory=PO4AOConfig)

    def validate(self) -> Config:
        """Raise ConfigError on inconsistent values; return self."""
        a, w, t = self.atmosphere, self.wfs, self.telescope
        n_layers = len(a.cn2_fractions)
        if not (len(a.wind_speed_m_s) == len(a.wind_direction_deg) == n_layers) or n_layers == 0:
            raise ConfigError("atmosphere: cn2_fractions, wind_speed_m_s and wind_direction_deg need one entry per layer")
        v = self.vibration
        if not len(v.frequencies_hz) == len(v.amplitudes_nm) == len(v.angles_deg):
            raise ConfigError("vibration: frequencies_hz, amplitudes_nm and angles_deg need one entry per line")
        if w.model not in WFS_MODELS:
            raise ConfigError(f"wfs.model must be one of {', '.join(map(repr, WFS_MODELS))}, not {w.model!r}")
        if w.n_modulation_points < 0:
            raise ConfigError(f"wfs.n_modulation_points must be >= 0 (0: OOPAO's rule), not {w.n_modulation_points}")
        if w.psf_frames < 1:
            raise ConfigError(f"wfs.psf_frames must be >= 1, not {w.psf_frames}")
        if t.n_pupil_px % w.n_sub:
            raise ConfigError(f"telescope.n_pupil_px ({t.n_pupil_px}) must be a multiple of wfs.n_sub ({w.n_sub})")
        if w.n_sub < self.dm.pupil_pitches - 1:
            raise ConfigError(f"wfs.n_sub ({w.n_sub}) must be at least dm.pupil_pitches - 1 ({self.dm.pupil_pitches - 1:g}): "
                              "fewer subapertures leave DM modes unseen and the loop diverges (measured with both "
                              "optical models: 13 on PAPYRUS's 15 pitches diverges, 14 closes)")
        if self.plant.mode not in ("lockstep", "realtime"):
            raise ConfigError(f"plant.mode must be 'lockstep' or 'realtime', not {self.plant.mode!r}")
        if not 0.0 <= self.plant.inject_drop_fraction < 1.0:
            raise ConfigError(f"plant.inject_drop_fraction must be in [0, 1), not {self.plant.inject_drop_fraction}")
        if self.plant.optical_gain_every < 0:
            raise ConfigError(f"plant.optical_gain_every must be >= 0 (0: never), not {self.plant.optical_gain_every}")
        if self.plant.inject_drop_burst < 1:
            raise ConfigError(f"plant.inject_drop_burst must be >= 1, not {self.plant.inject_drop_burst}")
        if self.plant.backend not in ("native", "oopao"):  # plant backend (OOPAO plant)
            raise ConfigError(f"plant.backend must be 'native' or 'oopao', not {self.plant.backend!r}")
        if self.po4ao.guard_reference_episodes < 1:
            raise ConfigError(f"po4ao.guard_reference_episodes must be >= 1, not {self.po4ao.guard_reference_episodes}")
        if self.loop.delay_frames < 1:
            raise ConfigError("loop.delay_frames must be >= 1 (a command cannot act on the frame it was computed from)")
        if not 0 < self.control.n_controlled_modes < self.dm.n_valid:
            raise ConfigError("control.n_controlled_modes must be in 1 .. dm.n_valid - 1 (piston is never controlled)")
        if self.dm.n_valid > self.dm.n_act_across ** 2:
            raise ConfigError("dm.n_valid exceeds the grid")
        p = self.po4ao
        if p.episode_frames < p.history + 2:
            raise ConfigError(f"po4ao.episode_frames ({p.episode_frames}) must hold a training window of history + 2 = {p.history + 2} frames")
        if p.warmup_episodes < 1 or p.history < 1 or p.horizon < 1 or p.ensemble < 1 or p.filters < 1:
            raise ConfigError("po4ao: warmup_episodes, history, horizon, ensemble and filters must be >= 1")
        # PO4AO's options under trial (bootstrap .. dither_sigma)
        if p.rollout_member not in ("mean", "random", "mean-penalty"):
            raise ConfigError(f"po4ao.rollout_member must be 'mean', 'random' or 'mean-penalty', not {p.rollout_member!r}")
        if p.cycles_per_episode < 0 or p.sync_timeout_s <= 0.0:
            raise ConfigError("po4ao: need cycles_per_episode >= 0 and sync_timeout_s > 0")
        if p.cycles_per_episode and self.plant.mode != "lockstep":
            raise ConfigError("po4ao.cycles_per_episode (lockstep training) needs plant.mode = 'lockstep': a realtime loop cannot wait for the learner")
        if p.disagreement_penalty < 0.0 or not 0.0 <= p.policy_ema < 1.0 or p.policy_lr_after_pretrain < 0.0:
            raise ConfigError("po4ao: need disagreement_penalty >= 0, policy_ema in [0, 1) and policy_lr_after_pretrain >= 0")
        if not 0.0 <= p.dither_fraction <= 1.0 or p.dither_sigma < 0.0:
            raise ConfigError("po4ao: need dither_fraction in [0, 1] and dither_sigma >= 0")
        q = self.predictive  # the predictive controller's fields
        if q.history < 1 or q.fit_episodes < 1 or q.refit_episodes < 0:
            raise ConfigError("predictive: history and fit_episodes must be >= 1, refit_episodes >= 0")
        if q.regressor not in ("eof", "modal"):
            raise ConfigError(f"predictive.regressor must be 'eof' or 'modal', not {q.regressor!r}")
        if q.window_frames < 2 * (q.history + self.loop.delay_frames) or not 0.0 <= q.holdout_fraction < 1.0:
            raise ConfigError("predictive: window_frames must hold 2 (history + loop.delay_frames) frames; holdout_fraction in [0, 1)")
        if not q.regularisation or min(q.regularisation) <= 0.0 or not 0.0 < q.gain <= 1.5 or not 0.0 <= q.min_response < 1.0:
            raise ConfigError("predictive: regularisation needs one or more weights > 0; gain in (0, 1.5]; min_response in [0, 1)")
        if q.guard_factor < 0.0 or q.guard_frames < 1 or q.guard_reference_episodes < 1:
            raise ConfigError("predictive: guard_factor must be >= 0, guard_frames and guard_reference_episodes >= 1")
        mg = self.modal_gains  # the optimised-modal-gain integrator
        if mg.tuning_episodes < 1 or mg.retune_episodes < 0:
            raise ConfigError("modal_gains: tuning_episodes must be >= 1 and retune_episodes >= 0")
        if not 0.0 <= mg.gain_min < mg.gain_max or mg.gain_steps < 2 or mg.gain_margin < 1.0:
            raise ConfigError("modal_gains: need 0 <= gain_min < gain_max, gain_steps >= 2 and gain_margin >= 1")
        if mg.psd_segment < 16 or not 0.0 < mg.noise_band < 1.0:
            raise ConfigError("modal_gains: need psd_segment >= 16 frames and 0 < noise_band < 1")
        return self


FORMER_DEFAULTS: dict[str, Any] = {"po4ao.policy_ema": 0.0, "plant.optical_gain_every": 0,
                                   "control.optical_gain_compensation": False}
"""{dotted key: the value a run written before the key existed ran with}, for the keys whose default
changed after they were added (an option made the default once the bench kept it): a config file
without such a key is read as that value by `po4ao bench`'s resume, not as today's default."""


# ---------------------------------------------------------------------------------------------
# Field documentation (attribute docstrings are not kept at run time: read them from the source).


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Map each field of a dataclass to the docstring written under it."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = nxt.value.value.strip()
    return docs


def describe(cfg: Config | None = None) -> list[tuple[str, str, Any, str]]:
    """Every `section.key` with its type name, current value and docstring."""
    cfg = cfg or Config()
    rows = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            hints = typing.get_type_hints(type(value))
            docs = field_docs(typing.cast(type, type(value)))
            for g in dataclasses.fields(value):
                rows.append((f"{f.name}.{g.name}", _type_name(hints[g.name]), getattr(value, g.name), docs.get(g.name, "")))
        else:
            rows.append((f.name, _type_name(typing.get_type_hints(Config)[f.name]), value, field_docs(Config).get(f.name, "")))
    return rows


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)) if typing.get_origin(tp) is None else str(tp).replace("typing.", "")


# ---------------------------------------------------------------------------------------------
# Loading, overriding, saving.


def scenario_names() -> list[str]:
    """Names of the scenario presets shipped with the package."""
    root = resources.files("po4ao.common") / "scenarios"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def scenario_path(name_or_path: str) -> Path:
    """Resolve a preset name or a TOML file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ConfigError(f"scenario file {p} does not exist")
        return p
    res = resources.files("po4ao.common") / "scenarios" / f"{name_or_path}.toml"
    if not res.is_file():
        raise ConfigError(f"unknown scenario {name_or_path!r}; presets: {', '.join(scenario_names())}")
    return Path(str(res))


def from_dict(data: dict[str, Any], base: Config | None = None) -> Config:
    """Apply a nested dict (as read from TOML) onto `base` (default: the built-in defaults)."""
    cfg = copy.deepcopy(base) if base else Config()
    for key, value in data.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                _set(cfg, f"{key}.{sub}", v)
        else:
            _set(cfg, key, value)
    return cfg


def load(scenario: str = "nominal", overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a scenario preset (name) or TOML file (path), then apply `section.key=value` overrides."""
    path = scenario_path(scenario)
    with open(path, "rb") as fh:
        try:
            data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    cfg = from_dict(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        _set(cfg, key.strip(), _parse_value(raw.strip()))
    return cfg.validate()


def to_dict(cfg: Config) -> dict[str, Any]:
    """The config as a nested plain dict."""
    return dataclasses.asdict(cfg)


def to_toml(cfg: Config) -> str:
    """The effective config as TOML text (what `--print-config` prints and every run saves)."""
    return tomli_w.dumps(to_dict(cfg))


def from_toml(text: str) -> Config:
    """Inverse of `to_toml`."""
    return from_dict(tomllib.loads(text)).validate()


def _parse_value(raw: str) -> Any:
    """A TOML value if it parses as one (numbers, booleans, arrays), else the bare string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _set(cfg: Config, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    target: Any = cfg
    for part in parts[:-1]:
        if not dataclasses.is_dataclass(target) or part not in {f.name for f in dataclasses.fields(target)}:
            raise ConfigError(f"unknown config section {part!r} in {dotted!r}")
        target = getattr(target, part)
    name = parts[-1]
    if not dataclasses.is_dataclass(target) or name not in {f.name for f in dataclasses.fields(target)}:
        raise ConfigError(f"unknown config key {dotted!r}")
    hint = typing.get_type_hints(type(target))[name]
    setattr(target, name, _coerce(hint, value, dotted))


def _coerce(hint: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    try:
        if origin is list:
            (item,) = typing.get_args(hint)
            if not isinstance(value, list):
                raise TypeError
            return [_coerce(item, v, key) for v in value]
        if hint is bool:
            if not isinstance(value, bool):
                raise TypeError
            return value
        if hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError
            return value
        if hint is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError
            return float(value)
        if hint is str:
            if not isinstance(value, str):
                raise TypeError
            return value
    except TypeError:
        raise ConfigError(f"{key}: expected {_type_name(hint)}, got {value!r}") from None
    raise ConfigError(f"{key}: unsupported field type {hint}")


@dataclass
class BusConfig:
    """How a service joins the Zenoh network (set by command-line flags, saved with the run)."""

    loop: str = "papyrus"
    """Loop name: every key lives under po4ao/<loop>/ so experiments on one network stay apart."""
    mode: str = "peer"
    """Zenoh mode: 'peer' (default, no router) or 'client' (of a router)."""
    connect: list[str] = field(default_factory=list)
    """Zenoh endpoints to connect to, e.g. tcp/127.0.0.1:7448."""
    listen: list[str] = field(default_factory=list)
    """Zenoh endpoints to listen on."""
    zenoh_config: str | None = None
    """A Zenoh JSON5 config file; the flags above override its fields."""
