"""Telemetry analysis (po4ao.analysis) on small synthetic telemetry files with known answers."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from po4ao.analysis import (
    check_same_turbulence,
    compare,
    controller_metrics,
    episode_residuals,
    jsonable,
    load,
    modal_psd,
    tilt_psd,
    write_report,
)
from po4ao.analysis.report import learner_windows
from po4ao.common import config as config_mod
from po4ao.common.telemetry import TelemetryWriter
from po4ao.common.transport.messages import APPLIED_SOURCES

T, STATS_FROM, N_MODES, N_ACT, CROP, HZ, EPISODE = 2000, 1000, 10, 12, 16, 500.0, 200
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _config_toml(seed: int = 7, gain: float = 0.4) -> str:
    cfg = config_mod.Config(name="synthetic")
    cfg.plant.seed = seed
    cfg.control.gain = gain
    cfg.po4ao.episode_frames = EPISODE
    return config_mod.to_toml(cfg)


def write_synthetic(path, residual, *, oracle=2.0, open_loop=None, modes=None, peak=0.05, dl_peak=0.2,
                    seed=7, stats_from=STATS_FROM, policy_version=None, safe_mode=None, summary=None,
                    command_source=None, injected_drop=None):
    """A plant telemetry file with the given per-frame series (scalars broadcast over T frames);
    `command_source` and `injected_drop` only when given (a file of an older plant lacks them)."""
    residual = np.broadcast_to(np.asarray(residual, np.float32), (T,))
    oracle = np.broadcast_to(np.asarray(oracle, np.float32), (T,))
    open_loop = np.broadcast_to(np.asarray(10.0 if open_loop is None else open_loop, np.float32), (T,))
    modes = np.zeros((T, N_MODES), np.float32) if modes is None else np.asarray(modes, np.float32)
    pv = np.zeros(T, np.int32) if policy_version is None else np.asarray(policy_version, np.int32)
    sm = np.zeros(T, np.uint8) if safe_mode is None else np.asarray(safe_mode, np.uint8)
    toml = _config_toml(seed)
    le = np.full((CROP, CROP), (1 - peak) / (CROP * CROP - 1), np.float32)
    le[CROP // 2, CROP // 2] = peak
    dl = np.full((CROP, CROP), (1 - dl_peak) / (CROP * CROP - 1), np.float32)
    dl[CROP // 2, CROP // 2] = dl_peak
    with TelemetryWriter(path, {"config_toml": toml}) as tw:
        tw.group("plant", {"config_toml": toml, "loop_hz": HZ, "delay_frames": 2, "stats_from": stats_from,
                           "summary_json": json.dumps(summary or {"scenario": "synthetic"})})
        cols = {
            "frame": ((), np.int64, np.arange(T)), "residual_nm": ((), np.float32, residual),
            "open_loop_nm": ((), np.float32, open_loop), "oracle_nm": ((), np.float32, oracle),
            "strehl": ((), np.float32, np.full(T, 0.5)), "n_saturated": ((), np.int32, np.zeros(T)),
            "safe_mode": ((), np.uint8, sm), "policy_version": ((), np.int32, pv),
            "obs": ((N_ACT,), np.float32, np.zeros((T, N_ACT))), "command": ((N_ACT,), np.float32, np.zeros((T, N_ACT))),
            "residual_modes_nm": ((N_MODES,), np.float32, modes),
        }
        if command_source is not None:
            cols["command_source"] = ((), np.uint8, np.asarray(command_source))
        if injected_drop is not None:
            cols["injected_drop"] = ((), np.uint8, np.asarray(injected_drop))
        for name, (shape, dtype, data) in cols.items():
            s = tw.stream("plant", name, shape, dtype, "test", "test")
            for row in data:
                s.append(row)
        psf = tw.stream("plant", "psf", (CROP, CROP), np.float32, "fraction of flux", "test")
        psf_frame = tw.stream("plant", "psf_frame", (), np.int64, "frame", "test")
        for f in range(0, T, 100):
            psf.append(le)
            psf_frame.append(f)
        tw.write("plant", "long_exposure", le, "fraction of flux", "test")
        tw.write("plant", "diffraction_limited", dl, "fraction of flux", "test")
        tw.write("calibration", "modal_basis", np.eye(N_ACT, N_MODES, dtype=np.float32), "1", "test")
        tw.write("calibration", "mask", np.ones((4, 3), np.uint8), "bool", "test")
        tw.write("calibration", "n_controlled", np.array(8), "modes", "test")
    return path


def _known_modes() -> np.ndarray:
    m = np.zeros((T, N_MODES), np.float32)
    m[:, 0] = np.where(np.arange(T) % 2 == 0, 1.0, -1.0)  # mean square 1
    m[:, 1] = 2.0  # static: mean square 4 (a static error counts)
    m[:STATS_FROM, 2] = 100.0  # outside the evaluation window: must not count
    return m


def test_controller_metrics_equal_hand_computed_values(tmp_path):
    residual = np.where(np.arange(T) % 2 == 0, 3.0, 4.0)
    residual[:STATS_FROM] = 1000.0  # convergence, outside the window
    safe = np.zeros(T)
    safe[10:15] = 1
    safe[1500:1503] = 1
    p = write_synthetic(tmp_path / "t.h5", residual, modes=_known_modes(), safe_mode=safe,
                        summary={"latency_us_p50": 700.0, "latency_us_p99": 1200.0, "dropped_frames": 3})
    m = controller_metrics(load(p))
    assert m["strehl_1450"] == pytest.approx(0.25, rel=1e-6)
    assert m["peak_intensity"] == pytest.approx(0.05, rel=1e-6)
    assert m["residual_nm_rms"] == pytest.approx(math.sqrt(12.5), rel=1e-6)
    assert m["oracle_nm_rms"] == pytest.approx(2.0)
    assert m["open_loop_nm_rms"] == pytest.approx(10.0)
    assert m["modal_variance"] == pytest.approx([1.0, 4.0] + [0.0] * (N_MODES - 2))
    assert m["tip_tilt_nm_rms"] == pytest.approx(math.sqrt(5.0))
    assert (m["frames"], m["eval_frames"], m["stats_from"]) == (T, T - STATS_FROM, STATS_FROM)
    assert (m["safe_mode_frames"], m["safe_mode_frames_eval"]) == (8, 3)
    assert (m["latency_us_p50"], m["latency_us_p99"], m["dropped_frames"]) == (700.0, 1200.0, 3)


def test_compare_strehl_ratio_peak_ratio_gap_closed_and_best_integrator(tmp_path):
    files = {
        "integrator": write_synthetic(tmp_path / "i.h5", 5.0, peak=0.04),
        "integrator-g0.60": write_synthetic(tmp_path / "g.h5", 4.0, peak=0.045),
        "po4ao": write_synthetic(tmp_path / "p.h5", 3.0, peak=0.08),
    }
    s = compare(files)
    assert s["oracle_nm_rms"] == pytest.approx(2.0)
    assert s["strehl_ratio"] == pytest.approx(0.08 / 0.04, rel=1e-5)
    assert s["relative_peak_intensity"] == pytest.approx(0.04 / 0.08, rel=1e-5)  # paper table 3: integrator / po4ao
    assert s["controllers"]["integrator"]["relative_peak_intensity"] == pytest.approx(0.5, rel=1e-5)
    assert s["gap_closed"] == pytest.approx((25 - 9) / (25 - 4))
    assert s["variance_ratio"] == pytest.approx(9 / 25)
    assert s["best_integrator"] == "integrator-g0.60"
    assert s["gap_closed_vs_best"] == pytest.approx((16 - 9) / (16 - 4))
    assert set(s["controllers"]) == set(files)


def test_compare_with_missing_labels_gives_none_not_a_crash(tmp_path):
    only = compare({"integrator": write_synthetic(tmp_path / "i.h5", 5.0)})
    assert only["controllers"]["integrator"]["residual_nm_rms"] == pytest.approx(5.0)
    for k in ("strehl_ratio", "relative_peak_intensity", "gap_closed", "best_integrator", "gap_closed_vs_best"):
        assert only[k] is None, k
    no_ref = compare({"po4ao": write_synthetic(tmp_path / "p.h5", 3.0)})
    assert no_ref["gap_closed"] is None and no_ref["controllers"]["po4ao"]["relative_peak_intensity"] == pytest.approx(1.0)
    # no gap to close (reference at the oracle): NaN becomes None, and the dict is plain JSON
    flat = compare({"integrator": write_synthetic(tmp_path / "i2.h5", 2.0), "po4ao": write_synthetic(tmp_path / "p2.h5", 2.0)})
    assert flat["gap_closed"] is None
    json.dumps(flat, allow_nan=False)


@pytest.mark.parametrize("change, match", [
    ({"seed": 8}, "seed"),
    ({"open_loop": np.r_[np.full(STATS_FROM, 10.0), np.full(T - STATS_FROM, 11.0)]}, "open_loop"),
    ({"stats_from": 500}, "stats_from"),
])
def test_mismatched_turbulence_raises(tmp_path, change, match):
    a = write_synthetic(tmp_path / "a.h5", 5.0)
    b = write_synthetic(tmp_path / "b.h5", 3.0, **change)
    with pytest.raises(ValueError, match=match):
        compare({"integrator": a, "po4ao": b})


def test_open_loop_differences_before_the_window_or_float_noise_are_accepted(tmp_path):
    ol = np.full(T, 10.0)
    ol[:STATS_FROM] = 50.0  # outside the evaluation window
    a = write_synthetic(tmp_path / "a.h5", 5.0)
    b = write_synthetic(tmp_path / "b.h5", 3.0, open_loop=ol + 1e-5)
    check_same_turbulence({"integrator": load(a), "po4ao": load(b)})


def test_tilt_psd_of_an_80hz_line_peaks_at_80hz_and_integrates_to_the_variance():
    rng = np.random.default_rng(3)
    t = np.arange(4000) / HZ
    modes = np.zeros((4000, 4))
    modes[:, 0] = 30.0 * np.sin(2 * np.pi * 80.0 * t + 0.3) + rng.normal(0, 5.0, t.size)
    modes[:, 1] = rng.normal(0, 5.0, t.size)
    f, p = modal_psd(modes, HZ, (0, 1))
    assert abs(f[np.argmax(p)] - 80.0) <= 1.0
    assert f[-1] == pytest.approx(HZ / 2)
    # Parseval: the one-sided density integrates to the variance of tip + tilt (450 + 25 + 25 nm^2)
    assert np.sum(p) * (f[1] - f[0]) == pytest.approx(500.0, rel=0.1)


def test_tilt_psd_from_a_telemetry_file_uses_the_evaluation_window(tmp_path):
    t = np.arange(T) / HZ
    modes = np.zeros((T, N_MODES))
    modes[:STATS_FROM, 0] = 50.0 * np.sin(2 * np.pi * 40.0 * t[:STATS_FROM])  # only before the window
    modes[STATS_FROM:, 1] = 20.0 * np.sin(2 * np.pi * 150.0 * t[STATS_FROM:])
    f, p = tilt_psd(load(write_synthetic(tmp_path / "t.h5", 5.0, modes=modes)))
    assert abs(f[np.argmax(p)] - 150.0) <= 2.0


def test_episode_residuals_and_phases(tmp_path):
    residual = np.repeat(np.arange(1.0, T // EPISODE + 1), EPISODE)  # episode k has residual k + 1
    pv = np.zeros(T)
    pv[4 * EPISODE:] = 1
    pv[5 * EPISODE + 150:6 * EPISODE] = 0  # guard fell back for the end of episode 5
    ep = episode_residuals(load(write_synthetic(tmp_path / "t.h5", residual, policy_version=pv)))
    assert ep["residual_nm_rms"] == pytest.approx(np.arange(1.0, 11.0))
    assert ep["t_s"][0] == pytest.approx(EPISODE / 2 / HZ)
    assert ep["policy_share"][:4] == pytest.approx(0.0) and ep["policy_share"][5] == pytest.approx(0.75)
    assert ep["policy_share"][6:] == pytest.approx(1.0)


def test_jsonable_converts_numpy_and_nan():
    out = jsonable({"a": np.float32(1.5), "b": np.array([1, 2]), "c": float("nan"), "d": [np.int64(3), np.inf], "e": np.bool_(True)})
    assert out == {"a": 1.5, "b": [1, 2], "c": None, "d": [3, None], "e": True}
    assert type(out["a"]) is float and type(out["d"][0]) is int


def _history(n=12):
    return [{"cycle": i, "version": max(0, i - 3), "t_s": 0.7 * (i + 1), "dynamics_loss": 1.0 / (i + 1),
             "policy_loss": 2.0 / (i + 1), "cycle_s": 0.7, "replay_frames": 200 * i, "pretraining": i < 3} for i in range(n)]


def test_write_report_writes_valid_pngs_referenced_by_report_md(tmp_path):
    rng = np.random.default_rng(0)
    pv = np.zeros(T)
    pv[3 * EPISODE:] = np.repeat(np.arange(1, T // EPISODE - 2), EPISODE)
    files = {
        "integrator": write_synthetic(tmp_path / "i.h5", 5.0 + rng.random(T), modes=rng.normal(0, 2, (T, N_MODES)), peak=0.04),
        "integrator-g0.60": write_synthetic(tmp_path / "g.h5", 4.5 + rng.random(T), modes=rng.normal(0, 1.5, (T, N_MODES))),
        "po4ao": write_synthetic(tmp_path / "p.h5", 3.0 + rng.random(T), modes=rng.normal(0, 1, (T, N_MODES)),
                                 peak=0.08, policy_version=pv),
    }
    run = tmp_path / "run"
    meta = {"frames": T, "eval_from": STATS_FROM, "command": "po4ao run --scenario synthetic"}
    s = write_report(run, files, learner_history=_history(), meta=meta)
    md = (run / "report.md").read_text()
    pngs = sorted(p.name for p in (run / "figures").glob("*.png"))
    assert pngs == sorted(["psf.png", "modal_variance.png", "tilt_psd.png", "residual_time.png", "learning_curve.png",
                           "mse.png", "control_matrix.png", "lag_weights.png", "eigenvalues.png", "contributions.png"])
    referenced = set(re.findall(r"\]\((figures/[^)]+\.png)\)", md))
    assert referenced == {f"figures/{n}" for n in pngs} == set(s["figures"].values())
    for n in pngs:
        data = (run / "figures" / n).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, n
    assert "`synthetic`" in md.splitlines()[0]
    assert "po4ao run --scenario synthetic" in md and "eval_from: 1000" in md
    assert re.search(r"\| integrator \| 20\.0 \| 0\.0400 \| 0\.50 \|", md)  # Strehl %, peak, relative peak
    assert "| po4ao | 40.0 | 0.0800 | - |" in md
    assert json.loads(json.dumps(s, allow_nan=False)) == s
    assert "figures_failed" not in s


def test_write_report_with_only_the_integrator(tmp_path):
    s = write_report(tmp_path / "run", {"integrator": write_synthetic(tmp_path / "i.h5", 5.0)})
    assert "learning_curve.png" not in s["figures"] and "psf.png" in s["figures"]
    assert s["gap_closed"] is None
    assert (tmp_path / "run" / "report.md").is_file()
    json.dumps(s, allow_nan=False)


def _sources(held, safe):
    """command_source codes: the actor's (0) except `held` frames (1) and `safe` frames (2)."""
    src = np.zeros(T, np.uint8)
    src[held] = APPLIED_SOURCES.index("held")
    src[safe] = APPLIED_SOURCES.index("safe")
    return src


def test_frame_accounting_counts_the_telemetry_frames(tmp_path):
    held, safe, injected = [5, 6, 7, 1200, 1201], [100, 101], [6, 7, 1200]
    sm = np.zeros(T)
    sm[safe] = 1
    inj = np.zeros(T)
    inj[injected] = 1
    # the summary's counts differ on purpose: the per-frame telemetry is what is counted
    p = write_synthetic(tmp_path / "t.h5", 5.0, safe_mode=sm, command_source=_sources(held, safe), injected_drop=inj,
                        summary={"dropped_frames": 9, "cmd_frames": 1, "held_frames": 1, "injected_drops": 1})
    t = load(p)
    assert t.series["command_source"].dtype == np.uint8 and "command_frame" not in t.series
    m = controller_metrics(t)
    assert (m["answered_frames"], m["held_frames"], m["safe_mode_frames"], m["dropped_frames"], m["injected_drops"]) == \
        (T - 7, 5, 2, 9, 3)


def test_frame_accounting_of_an_older_file_comes_from_the_plant_summary(tmp_path):
    p = write_synthetic(tmp_path / "old.h5", 5.0, summary={"cmd_frames": T - 4, "held_frames": 4, "dropped_frames": 4})
    m = controller_metrics(load(p))
    assert (m["answered_frames"], m["held_frames"], m["dropped_frames"], m["injected_drops"]) == (T - 4, 4, 4, None)
    bare = controller_metrics(load(write_synthetic(tmp_path / "bare.h5", 5.0)))
    assert (bare["answered_frames"], bare["held_frames"], bare["dropped_frames"], bare["injected_drops"]) == (None,) * 4


def test_learner_windows_reads_the_counters_or_gives_none():
    got = learner_windows({"windows_rejected": 12, "windows_rejected_held": 7, "windows_rejected_gap": 5,
                           "windows_rejected_other": 0, "history": []})
    assert got == {"windows_rejected": 12, "windows_rejected_held": 7, "windows_rejected_safe": None,
                   "windows_rejected_missing": None, "windows_rejected_gap": 5, "windows_rejected_other": 0}
    assert set(learner_windows(None).values()) == {None}


def test_write_report_lists_frames_by_source_and_the_learners_rejected_windows(tmp_path):
    held, safe = list(range(300, 340)), [10]
    inj = np.zeros(T)
    inj[300:330] = 1
    sm = np.zeros(T)
    sm[safe] = 1
    files = {
        "integrator": write_synthetic(tmp_path / "i.h5", 5.0, safe_mode=sm, command_source=_sources(held, safe),
                                      injected_drop=inj, summary={"dropped_frames": 30}),
        "po4ao": write_synthetic(tmp_path / "p.h5", 3.0, command_source=_sources(held[:20], []), injected_drop=inj * 0,
                                 summary={"dropped_frames": 20}),
    }
    learners = {"po4ao": {"windows_rejected": 66, "windows_rejected_held": 40, "windows_rejected_safe": 6,
                          "windows_rejected_missing": 0, "windows_rejected_gap": 20}}
    run = tmp_path / "run"
    s = write_report(run, files, learner_summaries=learners)
    md = (run / "report.md").read_text()
    assert "| integrator | 1959 | 40 | 1 | 30 | 30 | - | - | - | - | - |" in md
    assert "| po4ao | 1980 | 20 | 0 | 20 | 0 | 66 | 40 | 6 | 0 | 20 |" in md
    po, it = s["controllers"]["po4ao"], s["controllers"]["integrator"]
    assert (po["windows_rejected"], po["windows_rejected_gap"], it["windows_rejected"]) == (66, 20, None)
    assert (it["answered_frames"], it["held_frames"], it["injected_drops"]) == (T - 41, 40, 30)
    json.dumps(s, allow_nan=False)
