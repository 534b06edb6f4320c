"""`SystemStepper`: steps the simulated AO system one frame at a time with the command it is given,
records each frame's figures (and telemetry), and summarises the run.

Shared by the standalone run (internal integrator, no bus) and the plant service (commands over the
bus, internal integrator as safe mode), so both report the same numbers the same way. It knows
nothing of buses or clocks: whoever drives it decides which command answers each frame.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.control.integrator import Integrator, integrator_step
from po4ao.common.metrics import group_medians
from po4ao.common.telemetry import TelemetryWriter
from po4ao.common.transport.messages import APPLIED_SOURCES

from .model import PlantModel
from .optical_gains import optical_gains
from .sim.system import AOSystem, Frame

log = logging.getLogger("po4ao.plant")


ROW_KEYS = ("residual_nm", "open_loop_nm", "oracle_nm", "strehl", "n_saturated", "safe_mode", "policy_version")
"""The figures recorded for every frame."""


class SystemStepper:
    """Steps a plant model (`PlantModel`: `AOSystem` or `OOPAOSystem`) frame by frame: `reset` gives frame 0, `advance(command)` records the
    current frame with the command answering it and steps to the next; keeps the figures of every
    frame (ROW_KEYS) and, when given a writer, the telemetry.

    The closed-loop statistics and the long-exposure PSF are taken from frame `stats_from` on:
    by default the second half of `frames` (when known), so the convergence is skipped; an
    experiment sets it to the first frame of its evaluation window, the same for every controller.
    """

    def __init__(self, system: PlantModel, frames: int | None = None, telemetry: TelemetryWriter | None = None,
                 stats_from: int | None = None, optical_gain_every: int | None = None):
        self.system = system
        self.frames = frames
        if stats_from is not None and frames is not None and not 0 <= stats_from < frames:
            raise ValueError(f"stats_from {stats_from} is outside the run's {frames} frames")
        self.stats_from = stats_from if stats_from is not None else (frames // 2 if frames is not None else 0)
        """First frame of the summary statistics and the long exposure [frames]."""
        cfg = system.cfg
        self.integrator = Integrator(system.geometry.n_valid, cfg.control.gain, cfg.control.leak)
        """The internal (RTC) integrator: standalone controller and safe mode."""
        self.telemetry = telemetry
        self.optical_gain_every = cfg.plant.optical_gain_every if optical_gain_every is None else optical_gain_every
        """Probe the sensor's optical gains every this many frames (0: never) [frames]; the summary takes
        the probes of the statistics window."""
        self.optical_gains: list[tuple[int, np.ndarray]] = []
        """(frame, optical gain of every controlled mode) of each probe so far."""
        # Per-frame figures are kept as arrays only for a run of known length; the summary comes from
        # running sums over the statistics window, so an endless service holds constant memory.
        self._series = {k: np.zeros(frames) for k in ROW_KEYS} if frames is not None else None
        self.last_figures: dict[str, float] = {}
        """The figures of the last recorded frame (ROW_KEYS)."""
        self._window_sums = dict.fromkeys(("n", "residual_nm", "open_loop_nm", "oracle_nm", "strehl", "safe_mode"), 0.0)
        """Running sums over the statistics window (squares for the rms figures)."""
        self._recorded = 0
        self.safe_mode_frames = 0
        """Frames recorded on the internal integrator's command [frames]."""
        self.current: Frame | None = None
        """The frame awaiting its command."""
        self.applied_command = np.zeros(system.geometry.n_valid, np.float32)
        """The command the last `advance` gave the DM, clamped to its stroke (zeros after `reset`):
        the next Obs's `applied_command` [DM command units]."""
        self.applied_source = "none"
        """What that command was (messages.APPLIED_SOURCES; 'none' after `reset`)."""
        self.applied_frame = -1
        """The frame whose Obs it answered (-1: none, the internal integrator's) [frames]."""
        self._prefetched: Frame | None = None
        """The next frame, measured ahead by `prefetch` (loop delay >= 2 frames)."""
        self._prefetched_products: tuple[np.ndarray, np.ndarray | None] | None = None
        """The telemetry's products of `current`, taken before `prefetch` moved the system on."""
        self._t0 = time.perf_counter()
        if telemetry is not None:
            self._declare_telemetry(telemetry)

    def _declare_telemetry(self, tw: TelemetryWriter) -> None:
        s = self.system
        n_act, n_modes = s.geometry.n_valid, s.calibration.modal_basis.shape[1]
        crop = s.science.crop
        tw.group("plant", {"config_toml": config_mod.to_toml(s.cfg), "loop_hz": s.cfg.loop.loop_hz, "delay_frames": s.delay,
                          "stats_from": self.stats_from})
        self._tm = {
            "frame": tw.stream("plant", "frame", (), np.int64, "frame", "Frame number t"),
            "obs": tw.stream("plant", "obs", (n_act,), np.float32, "DM command units", "Reconstructed residual o_t = C (s_t - s_ref)"),
            "command": tw.stream("plant", "command", (n_act,), np.float32, "DM command units", "Full DM command v_t computed from frame t (applied d frames later)"),
            "residual_nm": tw.stream("plant", "residual_nm", (), np.float32, "nm", "True residual rms over the pupil, piston removed"),
            "open_loop_nm": tw.stream("plant", "open_loop_nm", (), np.float32, "nm", "Turbulence + vibration rms, piston removed"),
            "oracle_nm": tw.stream("plant", "oracle_nm", (), np.float32, "nm", "Zero-delay noise-free fit residual with the controlled modes"),
            "strehl": tw.stream("plant", "strehl", (), np.float32, "1", "Marechal Strehl estimate at the science wavelength"),
            "n_saturated": tw.stream("plant", "n_saturated", (), np.int32, "actuators", "Actuators clamped this frame"),
            "safe_mode": tw.stream("plant", "safe_mode", (), np.uint8, "bool", "Command from the plant's internal integrator (no actor command)"),
            "policy_version": tw.stream("plant", "policy_version", (), np.int32, "version",
                                        "Policy that made the command (0: an integrator, the actor's or the plant's)"),
            "command_source": tw.stream("plant", "command_source", (), np.uint8, "code",
                                        "What the command was, the next frame's Obs.applied_source, as its index in "
                                        + ", ".join(f"{i} {n}" for i, n in enumerate(APPLIED_SOURCES))
                                        + ": the actor's command for this frame, an earlier one held (a missed tick or a "
                                        "dropped command), the plant's internal integrator (safe mode, or a standalone run)"),
            "command_frame": tw.stream("plant", "command_frame", (), np.int64, "frame",
                                       "The frame whose Obs the command answered (this frame for 'actor', earlier for "
                                       "'held', -1 for 'safe'): the next frame's Obs.applied_frame"),
            "injected_drop": tw.stream("plant", "injected_drop", (), np.uint8, "bool",
                                       "The actor's command for this frame was discarded by fault injection "
                                       "(plant.inject_drop_fraction): the frame is held, or safe when there was nothing to hold"),
            "residual_modes_nm": tw.stream("plant", "residual_modes_nm", (n_modes,), np.float32, "nm", "True residual on the KL modes"),
            "psf": tw.stream("plant", "psf", (crop, crop), np.float32, "fraction of flux", "Science PSF cut-outs (decimated)"),
            "psf_frame": tw.stream("plant", "psf_frame", (), np.int64, "frame", "Frame of each PSF cut-out"),
        }
        tw.write("calibration", "modal_basis", s.calibration.modal_basis.astype(np.float32), "DM command units per nm", "KL modes (1 nm rms each)")
        tw.write("calibration", "mask", s.geometry.mask.astype(np.uint8), "bool", "Valid actuators on the DM grid")
        tw.write("calibration", "command_matrix", s.calibration.command_matrix.astype(np.float32), "DM command units", "Slopes -> DM commands")
        tw.write("calibration", "n_controlled", np.array(s.calibration.n_controlled), "modes", "Controlled KL modes")

    def reset(self, seed: int | None = None) -> Frame:
        """Frame 0 of a fresh run (config's seed by default)."""
        self.current = self.system.reset(self.system.cfg.plant.seed if seed is None else seed)
        self.integrator.reset()
        self.optical_gains = []
        self.applied_command[:] = 0.0
        self.applied_source, self.applied_frame = "none", -1
        self._t0 = time.perf_counter()
        return self.current

    def internal_command(self) -> np.ndarray:
        """The internal integrator's answer to the current frame (standalone control and safe mode)."""
        return self.integrator.step(self.frame.obs)

    def prefetch(self) -> bool:
        """Measure the next frame now, before the current frame's command is known (loop delay >= 2
        frames: the next frame does not depend on it); `advance` then only records and queues. The
        frames are the same as without. False when the delay does not allow it."""
        if self._prefetched is not None:
            return True
        if self.system.delay < 2:
            return False
        self._prefetched_products = self._frame_products(self.frame)  # taken before the system moves on
        self._maybe_probe()
        if self.n_recorded + 1 == self.stats_from:
            self.system.science.reset()  # the long exposure covers the statistics window only
        self._prefetched = self.system.step_ahead()
        return True

    def advance(self, command: np.ndarray, safe_mode: bool = False, policy_version: int = 0, source: str | None = None,
                answered: int | None = None, injected: bool = False) -> Frame:
        """Record the current frame with the command v_t that answers it (made by `policy_version`,
        0 for an integrator), then step to the next frame (or take the prefetched one).

        `source` (APPLIED_SOURCES; default 'safe' in safe mode, else 'actor') and `answered` (the
        frame whose Obs the command answered; default the current frame for 'actor', -1 for 'safe';
        required for 'held') become `applied_*`; `injected`: the actor's command for this frame was
        discarded by fault injection (telemetry only)."""
        f = self.current
        assert f is not None
        if source is None:
            source = "safe" if safe_mode else "actor"
        if answered is None:
            if source == "held":
                raise ValueError("a held command needs the frame it answered")
            answered = f.frame if source == "actor" else -1
        # Safe mode continues from the last applied command, whoever computed it.
        if not safe_mode:
            self.integrator.reset(command)
        np.clip(command, -1.0, 1.0, out=self.applied_command)  # what the DM takes (it clamps alike), no allocation
        self.applied_source, self.applied_frame = source, answered
        self._record(f, command, safe_mode, policy_version, injected)
        if self._prefetched is not None:
            self.system.queue(command)
            self.current, self._prefetched = self._prefetched, None
            return self.current
        self._maybe_probe(recorded=True)
        if self.n_recorded == self.stats_from:
            self.system.science.reset()  # the long exposure covers the statistics window only
        self.current = self.system.step(command)
        return self.current

    def _maybe_probe(self, recorded: bool = False) -> None:
        """Probe the optical gains around the current frame's residual when the schedule says so (the
        system still holds that frame's residual: before `step`, or before `step_ahead` moves it on)."""
        t = self.n_recorded - (1 if recorded else 0)  # the current frame's number
        every = self.optical_gain_every
        if every > 0 and t > 0 and (t - self.stats_from) % every == 0:
            self.optical_gains.append((t, optical_gains(self.system, self.system.last_residual)))

    @property
    def frame(self) -> Frame:
        """The current frame (`current`, once `reset` gave frame 0)."""
        if self.current is None:
            raise RuntimeError("SystemStepper: reset() first")
        return self.current

    def _frame_products(self, f: Frame) -> tuple[np.ndarray, np.ndarray | None] | None:
        """What the telemetry keeps of frame f from the system's state: its modal residual and PSF cut-out."""
        if self.telemetry is None:
            return None
        s = self.system
        return s.modal_coefficients(s.last_residual), (s.science.cut(f.psf) if f.psf is not None else None)

    def _record(self, f: Frame, command: np.ndarray, safe_mode: bool, policy_version: int, injected: bool) -> None:
        row = {"residual_nm": f.residual_nm, "open_loop_nm": f.open_loop_nm, "oracle_nm": f.oracle_nm,
               "strehl": f.strehl, "n_saturated": f.n_saturated, "safe_mode": safe_mode,
               "policy_version": 0 if safe_mode else policy_version}
        self.last_figures = row
        if self._series is not None and self._recorded < len(self._series["residual_nm"]):
            for k, v in row.items():
                self._series[k][self._recorded] = v
        if self._recorded >= self.stats_from:
            sums = self._window_sums
            sums["n"] += 1
            for k in ("residual_nm", "open_loop_nm", "oracle_nm"):
                sums[k] += row[k] * row[k]
            sums["strehl"] += row["strehl"]
            sums["safe_mode"] += safe_mode
        self._recorded += 1
        self.safe_mode_frames += safe_mode
        if self.telemetry is not None:
            tm = self._tm
            values: dict[str, Any] = {**row, "frame": f.frame, "obs": f.obs, "command": command}
            for k, v in values.items():
                tm[k].append(v)
            tm["command_source"].append(APPLIED_SOURCES.index(self.applied_source))
            tm["command_frame"].append(self.applied_frame)
            tm["injected_drop"].append(injected)
            products, self._prefetched_products = self._prefetched_products or self._frame_products(f), None
            assert products is not None  # with telemetry
            modes, psf = products
            tm["residual_modes_nm"].append(modes)
            if psf is not None:
                tm["psf"].append(psf)
                tm["psf_frame"].append(f.frame)

    def series(self, name: str) -> np.ndarray:
        """One figure per recorded frame (ROW_KEYS; runs of known length only)."""
        if self._series is None:
            raise ValueError("per-frame series are kept only for runs of known length (frames=...)")
        return self._series[name][: self._recorded]

    @property
    def n_recorded(self) -> int:
        """Frames recorded so far (each with the command that answered it) [frames]."""
        return self._recorded

    def summary(self) -> dict[str, Any]:
        """Figures of the run so far (closed-loop statistics from frame `stats_from` on)."""
        sums, m = self._window_sums, self._window_sums["n"]

        def rms(k: str) -> float:
            return float(np.sqrt(sums[k] / m)) if m else float("nan")

        s = self.system
        wall = time.perf_counter() - self._t0
        n = self.n_recorded
        le = s.science.long_exposure()
        out = {
            "scenario": s.cfg.name,
            "wfs_model": s.cfg.wfs.model,
            "frames": n,
            "stats_from": self.stats_from,
            "frames_per_s": n / wall if wall > 0 else float("nan"),
            "residual_nm_rms": rms("residual_nm"),
            "open_loop_nm_rms": rms("open_loop_nm"),
            "oracle_nm_rms": rms("oracle_nm"),
            "strehl_1450": s.science.strehl(le),
            "peak_intensity": s.science.peak_intensity(le),
            "strehl_marechal_mean": sums["strehl"] / m if m else float("nan"),
            "saturation_fraction": s.dm.n_saturated / max(s.dm.n_applied, 1),
            "safe_mode_frames": int(self.safe_mode_frames),
            "safe_mode_frames_in_stats": int(sums["safe_mode"]),
            "photons_per_frame": s.photons,
            "science_wavelength_nm": s.cfg.science.wavelength_nm,
            "gain": s.cfg.control.gain,
            "leak": s.cfg.control.leak,
            "seed": s.cfg.plant.seed,
        }
        in_window = [gains for t, gains in self.optical_gains if t >= self.stats_from]
        median = np.median(np.array(in_window), axis=0) if in_window else np.zeros(0)
        out["optical_gain_probes"] = len(in_window)
        out["optical_gain"] = median.round(4).tolist()
        out["optical_gain_median"] = {k: round(v, 4) for k, v in group_medians(median).items()}
        return out

    def finish(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """The summary (with `extra`, e.g. the service's counters), also stored in the telemetry file
        with the long-exposure PSF; call once at the end."""
        out = self.summary()
        out.update(extra or {})
        if self.telemetry is not None:
            sci = self.system.science
            self.telemetry.write("plant", "long_exposure", sci.cut(sci.long_exposure()).astype(np.float32), "fraction of flux", "Long-exposure PSF over the statistics window (from frame stats_from)")
            self.telemetry.write("plant", "diffraction_limited", sci.cut(sci.diffraction_limited).astype(np.float32), "fraction of flux", "Diffraction-limited PSF")
            self.telemetry.group("plant").attrs["summary_json"] = json.dumps(out)
            self.telemetry.flush()
        return out


def wire_integrator_command(stepper: SystemStepper) -> np.ndarray:
    """The leaky integrator's answer v_t to the stepper's current frame, rounded as over the bus: from
    o_t and the DM's last command v_(t-1) as float32 (what an Obs carries), v_t back as float32 (what
    a Cmd carries) [DM command units]. The float64 loop would differ by float32 rounding (~1e-7), and
    the detector's noise draws, whose count depends on the signal (the Poisson / Gamma branch per
    pixel), would then fall out of step with the bus run's after a few hundred frames: the same
    statistics, not the same frames."""
    integ = stepper.integrator
    obs = stepper.frame.obs.astype(np.float32).astype(np.float64)
    v = integrator_step(stepper.applied_command.astype(np.float64), obs, integ.gain, integ.leak)
    return v.astype(np.float32).astype(np.float64)


PROGRESS_LOG_S = 1.0
"""Period of the standalone run's progress log line without a progress bar [s]."""
PROGRESS_LINE = "closed loop: %d of %d frames, %.0f frames/s, residual %.0f nm"
"""That line (frames done, frames, rate, the last frame's residual): what a supervisor reads from the
log of a standalone plant child, which has no bus to report on."""


def run_standalone(
    cfg: config_mod.Config,
    frames: int,
    telemetry: TelemetryWriter | None = None,
    progress: bool = True,
    stop: threading.Event | None = None,
    stats_from: int | None = None,
    system: PlantModel | None = None,
) -> dict[str, Any]:
    """Closed loop on the plant's internal integrator, no bus: `frames` frames from reset (or until `stop`),
    on `system` (default: `AOSystem(cfg)`). `progress`: a progress bar; without it, a PROGRESS_LINE
    log record every PROGRESS_LOG_S and one at the end.

    Every command is the internal integrator's answer to its own frame (`wire_integrator_command`:
    bit-identical to `po4ao-actor --controller integrator` on a lockstep plant), recorded as source
    'safe' (the plant's integrator) with safe_mode 0: here it is the run's controller, not a
    fallback (`po4ao.analysis.telemetry_metrics.frame_accounting` counts such frames as answered)."""
    from tqdm import tqdm

    stepper = SystemStepper(system if system is not None else AOSystem(cfg), frames=frames, telemetry=telemetry,
                            stats_from=stats_from)
    stepper.reset()
    t0 = last_line = time.perf_counter()

    def line() -> None:
        now = time.perf_counter()
        log.info(PROGRESS_LINE, stepper.n_recorded, frames, stepper.n_recorded / max(now - t0, 1e-9),
                 stepper.last_figures.get("residual_nm", float("nan")))

    with tqdm(total=frames, desc=f"{cfg.name} closed loop", unit="frame", disable=not progress, mininterval=0.5) as bar:
        for i in range(frames):
            if stop is not None and stop.is_set():
                log.warning("interrupted after %d frames", i)
                break
            stepper.advance(wire_integrator_command(stepper), source="safe")
            if i % 256 == 255:
                bar.update(256)
                bar.set_postfix(residual_nm=f"{stepper.frame.residual_nm:.0f}", refresh=False)
                if not progress and time.perf_counter() - last_line >= PROGRESS_LOG_S:
                    line()
                    last_line = time.perf_counter()
        bar.update(stepper.n_recorded - bar.n)
    if not progress:
        line()
    return stepper.finish()
