"""One controller's telemetry file: load it, and compute its figures of merit over the evaluation window.

The evaluation window is the plant's statistics window: rows from `plant.attrs["stats_from"]` on
(row index = frame number, the plant records from frame 0), the same window its long-exposure PSF
covers. Figures of merit use `po4ao.common.metrics`, so they match the plant's own summary.
"""

from __future__ import annotations

import json
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import scipy.signal

from po4ao.common import config as config_mod
from po4ao.common import metrics
from po4ao.common.telemetry import FORMAT
from po4ao.common.transport.messages import APPLIED_SOURCES

log = logging.getLogger("po4ao.analysis")

_SERIES = ("frame", "residual_nm", "open_loop_nm", "oracle_nm", "strehl", "n_saturated", "safe_mode", "policy_version")
OPTIONAL_SERIES = ("command_source", "command_frame", "injected_drop")
"""Per-frame series loaded when the file has them (what each command was, which frame it answered,
an injected drop: files of older plants lack them)."""
PASSTHROUGH_KEYS = ("latency_us_p50", "latency_us_p99", "latency_us_max", "dropped_frames", "stale_cmds",
                    "rejected_cmds", "cmd_frames", "held_frames", "injected_drops", "frames_per_s",
                    "saturation_fraction", "mode",
                    "window_frames", "window_dropped_frames", "window_policy_frames",
                    "window_latency_us_p50", "window_latency_us_p99", "window_latency_us_max",
                    "optical_gain_probes", "optical_gain", "optical_gain_median")
"""Keys of the plant's summary copied as they are into a controller's metrics (when present)."""


@dataclass
class Telemetry:
    """The per-frame series of one controller's run, as recorded by the plant (numpy arrays).

    Large datasets (obs, command, psf) are not loaded; read them with `dataset`.
    """

    path: Path
    config_toml: str
    """Effective config of the plant [TOML text]."""
    config_dict: dict[str, Any]
    """`config_toml` parsed as a plain nested dict."""
    loop_hz: float
    """Loop rate [Hz]."""
    delay_frames: int
    """Total loop delay [frames]."""
    stats_from: int
    """First frame (row) of the evaluation window [frames]."""
    plant_summary: dict[str, Any]
    """The plant's own summary (its `summary_json` attribute: figures of merit and, from the service,
    its bus counters: latency, dropped frames, rejected commands)."""
    series: dict[str, np.ndarray]
    """Per-frame 1-D series (T,): frame, residual_nm [nm], open_loop_nm [nm], oracle_nm [nm], strehl,
    n_saturated, safe_mode, policy_version; and, when the file has them, command_source (index in
    APPLIED_SOURCES), command_frame [frames], injected_drop."""
    residual_modes_nm: np.ndarray
    """True residual on the KL modes (T, n_modes) [nm]; modes 0 and 1 are tip and tilt."""
    long_exposure: np.ndarray
    """Long-exposure PSF cut-out over the evaluation window [fraction of total flux]."""
    diffraction_limited: np.ndarray
    """Diffraction-limited PSF cut-out [fraction of total flux]."""
    n_controlled: int | None = None
    """Controlled KL modes [-]."""
    _config: config_mod.Config | None = field(default=None, repr=False)

    @property
    def frames(self) -> int:
        """Recorded frames T [frames]."""
        return int(len(self.series["residual_nm"]))

    @property
    def scenario(self) -> str:
        return str(self.config_dict.get("name", self.plant_summary.get("scenario", "?")))

    @property
    def seed(self) -> int | None:
        s = self.config_dict.get("plant", {}).get("seed")
        return None if s is None else int(s)

    def config(self) -> config_mod.Config:
        """The effective config as a `Config` (defaults where the file's TOML does not parse as one)."""
        if self._config is None:
            try:
                self._config = config_mod.from_toml(self.config_toml)
            except (config_mod.ConfigError, tomllib.TOMLDecodeError) as exc:
                log.warning("%s: config does not parse (%s); using the defaults", self.path, exc)
                self._config = config_mod.Config()
        return self._config

    def eval(self, x: np.ndarray) -> np.ndarray:
        """Rows of the evaluation window of a per-frame array."""
        return np.asarray(x)[self.stats_from:]

    def dataset(self, name: str, group: str = "plant") -> np.ndarray:
        """Read any other dataset of the file, e.g. 'obs', 'command', 'psf' or ('modal_basis', 'calibration')."""
        with h5py.File(self.path, "r") as f:
            return f[group][name][()]


def load(path: str | Path) -> Telemetry:
    """Load one controller's telemetry file (series, modal residuals, long-exposure PSFs, attributes)."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        if fmt != FORMAT:
            raise ValueError(f"{path}: format {fmt!r}, expected {FORMAT!r}")
        if "plant" not in f:
            raise ValueError(f"{path}: no 'plant' group")
        p = f["plant"]
        a = p.attrs
        missing = [k for k in (*_SERIES, "residual_modes_nm", "long_exposure", "diffraction_limited") if k not in p]
        if missing:
            raise ValueError(f"{path}: plant group lacks {', '.join(missing)} (run not finished?)")
        config_toml = str(a.get("config_toml", f.attrs.get("config_toml", "")))
        summary = json.loads(a["summary_json"]) if "summary_json" in a else {}
        t = Telemetry(
            path=path,
            config_toml=config_toml,
            config_dict=tomllib.loads(config_toml) if config_toml else {},
            loop_hz=float(a["loop_hz"]),
            delay_frames=int(a.get("delay_frames", -1)),
            stats_from=int(a.get("stats_from", 0)),
            plant_summary=summary,
            series={k: p[k][()] for k in (*_SERIES, *(k for k in OPTIONAL_SERIES if k in p))},
            residual_modes_nm=p["residual_modes_nm"][()],
            long_exposure=p["long_exposure"][()],
            diffraction_limited=p["diffraction_limited"][()],
            n_controlled=int(f["calibration"]["n_controlled"][()]) if "calibration" in f and "n_controlled" in f["calibration"] else None,
        )
    return t


def controller_metrics(t: Telemetry) -> dict[str, Any]:
    """Figures of merit of one run over its evaluation window.

    Returns
    -------
    dict
        strehl_1450 (max long exposure / max diffraction-limited [-]), peak_intensity (brightest pixel of
        the long exposure [fraction of flux]), residual_nm_rms, oracle_nm_rms, open_loop_nm_rms,
        tip_tilt_nm_rms (modes 0 and 1 together) [nm], modal_variance (mean square per KL mode, list [nm^2]),
        frames, eval_frames, stats_from, safe_mode_frames (whole run), safe_mode_frames_eval,
        policy_frames_eval (frames commanded by a policy version > 0), the frames by what drove the
        DM (`frame_accounting`), plus the plant summary's latency / drop counters when present.
    """
    s = {k: t.eval(v) for k, v in t.series.items()}
    modes = t.eval(t.residual_modes_nm)
    le, dl = t.long_exposure, t.diffraction_limited
    out: dict[str, Any] = {
        "strehl_1450": float(le.max() / dl.max()),
        "peak_intensity": float(le.max()),
        "residual_nm_rms": metrics.rms_over_time(s["residual_nm"]),
        "oracle_nm_rms": metrics.rms_over_time(s["oracle_nm"]),
        "open_loop_nm_rms": metrics.rms_over_time(s["open_loop_nm"]),
        "tip_tilt_nm_rms": float(np.sqrt(np.sum(metrics.modal_variance(modes[:, :2])))) if modes.shape[0] else float("nan"),
        "modal_variance": metrics.modal_variance(modes).tolist(),
        "frames": t.frames,
        "eval_frames": int(len(s["residual_nm"])),
        "stats_from": t.stats_from,
        "safe_mode_frames": int(np.sum(t.series["safe_mode"] != 0)),
        "safe_mode_frames_eval": int(np.sum(s["safe_mode"] != 0)),
        "policy_frames_eval": int(np.sum(s["policy_version"] > 0)),
        "saturated_frames_eval": int(np.sum(s["n_saturated"] > 0)),
    }
    for k in PASSTHROUGH_KEYS:
        if k in t.plant_summary:
            out[k] = t.plant_summary[k]
    out.update(frame_accounting(t))
    return out


def frame_accounting(t: Telemetry) -> dict[str, int | None]:
    """What drove the DM, frames over the whole run: answered_frames (the controller's command for
    that frame: the actor's, or in a standalone (in-plant) run the plant's own integrator's),
    held_frames (an earlier one held), safe_mode_frames, dropped_frames (realtime ticks a live
    actor missed and injected drops: the plant's count; 0 in a standalone run, which has no actor
    to miss a frame), injected_drops (commands fault injection discarded). From the per-frame
    telemetry where it has `command_source` / `injected_drop`, else from the plant's summary; None
    where neither says."""
    s, summary = t.series, t.plant_summary

    answered: int | None
    held: int | None

    def known(key: str) -> int | None:
        return int(summary[key]) if key in summary else None

    dropped = known("dropped_frames")
    if "command_source" in s:
        src = np.asarray(s["command_source"])
        # the plant's integrator outside safe mode: a standalone run, where it is the controller
        own = (src == APPLIED_SOURCES.index("safe")) & (np.asarray(s["safe_mode"]) == 0)
        answered = int(np.sum(src == APPLIED_SOURCES.index("actor")) + np.sum(own))
        held = int(np.sum(src == APPLIED_SOURCES.index("held")))
        if dropped is None and len(src) and own.all():
            dropped = 0
    else:
        answered, held = known("cmd_frames"), known("held_frames")
    injected = int(np.sum(s["injected_drop"] != 0)) if "injected_drop" in s else known("injected_drops")
    return {"answered_frames": answered, "held_frames": held, "safe_mode_frames": int(np.sum(s["safe_mode"] != 0)),
            "dropped_frames": dropped, "injected_drops": injected}


def modal_psd(modes_nm: np.ndarray, fs: float, modes: tuple[int, ...] | None = None,
              nperseg: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One-sided temporal PSD (Welch) of modal coefficients, summed over `modes`.

    Parameters
    ----------
    modes_nm : (T,) or (T, n_modes) modal coefficients [nm]
    fs : sampling rate, the loop rate [Hz]
    modes : columns to sum (None: all columns)
    nperseg : Welch segment length [frames] (default: T/4 clipped to 256..1024, at most T)

    Returns
    -------
    f [Hz], psd [nm^2/Hz]: the sum of the PSDs of the chosen modes (for tip and tilt, the PSD of the
    tilt vector: its integral is the tip-tilt variance).
    """
    x = np.asarray(modes_nm, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if modes is not None:
        x = x[:, list(modes)]
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"need at least 2 frames for a PSD, got {n}")
    if nperseg is None:
        nperseg = int(min(n, max(256, min(1024, n // 4))))
    f, p = scipy.signal.welch(x, fs=fs, nperseg=min(nperseg, n), axis=0, detrend="constant", scaling="density")
    return f, p.sum(axis=1)


def tilt_psd(t: Telemetry, modes: tuple[int, ...] = (0, 1)) -> tuple[np.ndarray, np.ndarray]:
    """PSD of the tip-tilt residual (KL modes 0 and 1 summed) over the evaluation window: f [Hz], psd [nm^2/Hz]."""
    return modal_psd(t.eval(t.residual_modes_nm), t.loop_hz, modes)


def running_rms(x: np.ndarray, window: int) -> np.ndarray:
    """Running rms over `window` frames (sqrt of the moving mean of x^2), 'valid' part: len(x) - window + 1 [unit of x]."""
    x = np.asarray(x, dtype=float)
    w = max(1, min(int(window), len(x)))
    if len(x) == 0:
        return x
    c = np.cumsum(np.concatenate([[0.0], x * x]))
    return np.sqrt((c[w:] - c[:-w]) / w)


def episode_residuals(t: Telemetry, episode_frames: int | None = None) -> dict[str, np.ndarray]:
    """Residual rms of each episode (frames [k E, (k+1) E) from frame 0; a last partial episode is kept
    if it holds at least half an episode).

    Returns
    -------
    dict of arrays, one entry per episode: start (first frame), t_s (episode midpoint [s]),
    residual_nm_rms [nm], policy_share (share of frames commanded by a policy version > 0 [-]),
    version (largest policy version in the episode).
    """
    e = int(episode_frames or t.config().po4ao.episode_frames)
    r, v = t.series["residual_nm"], t.series["policy_version"]
    starts = [s for s in range(0, t.frames, e) if t.frames - s >= max(1, e // 2)]
    ends = [min(s + e, t.frames) for s in starts]
    return {
        "start": np.array(starts, dtype=np.int64),
        "t_s": np.array([(s + n) / 2 / t.loop_hz for s, n in zip(starts, ends)]),
        "residual_nm_rms": np.array([metrics.rms_over_time(r[s:n]) for s, n in zip(starts, ends)]),
        "policy_share": np.array([float(np.mean(v[s:n] > 0)) for s, n in zip(starts, ends)]),
        "version": np.array([int(v[s:n].max()) for s, n in zip(starts, ends)], dtype=np.int64),
    }
