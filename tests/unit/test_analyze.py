"""`po4ao analyze` (po4ao.analysis.analyze) on real tiny-plant telemetry: the JSON numbers against
values recomputed from the files with h5py, the figures, the options and the errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.signal

from po4ao.analysis import analyze as an
from po4ao.common import config as config_mod
from po4ao.common.telemetry import TelemetryWriter
from po4ao.plant.stepper import run_standalone

PO4AO = Path(sys.executable).with_name("po4ao")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FRAMES, STATS_FROM = 1500, 500
VIB_HZ = 80.0


def _plant_run(path: Path, frames: int, stats_from: int, overrides: list[str]) -> Path:
    """A standalone tiny-plant run (internal integrator) writing telemetry to `path`."""
    cfg = config_mod.load("tiny", overrides)
    with TelemetryWriter(path, {"config_toml": config_mod.to_toml(cfg)}) as tw:
        run_standalone(cfg, frames, telemetry=tw, progress=False, stats_from=stats_from)
    return path


def _analyze(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(PO4AO), "analyze", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def vibration_h5(tmp_path_factory) -> Path:
    """An 80 Hz tip vibration of 150 nm, steady (no strength fluctuation), from frame 0."""
    return _plant_run(tmp_path_factory.mktemp("vib") / "integrator.h5", 3000, 0,
                      [f"vibration.frequencies_hz=[{VIB_HZ}]", "vibration.amplitudes_nm=[150.0]",
                       "vibration.angles_deg=[0.0]", "vibration.fluctuation_depth=0.0"])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run folder: integrator (gain 0.4) and integrator-g0.60 on the same turbulence (same seed),
    and a "po4ao" that is a copy of the gain-0.6 run (a stand-in), with a learner history."""
    d = tmp_path_factory.mktemp("run")
    tel = d / "telemetry"
    tel.mkdir()
    _plant_run(tel / "integrator.h5", FRAMES, STATS_FROM, [])
    _plant_run(tel / "integrator-g0.60.h5", FRAMES, STATS_FROM, ["control.gain=0.6"])
    shutil.copy(tel / "integrator-g0.60.h5", tel / "po4ao.h5")
    (d / "services").mkdir()
    hist = [{"cycle": i, "version": i + 1, "t_s": 1.0 + i, "dynamics_loss": 1.0 / (i + 1), "policy_loss": -0.1 * i,
             "pretraining": i == 0} for i in range(4)]
    (d / "services" / "learner-po4ao.json").write_text(json.dumps({"history": hist}))
    return d


@pytest.fixture(scope="module")
def analysis(run_dir) -> dict:
    p = _analyze(str(run_dir), "--lags", "3", "--psd-modes", "0", "5")
    assert p.returncode == 0, p.stderr
    assert "analysis.json" in p.stdout
    return json.loads((run_dir / "analysis" / "analysis.json").read_text())


def test_tilt_psd_of_an_80_hz_vibration_peaks_at_80_hz(vibration_h5, tmp_path):
    out = tmp_path / "out"
    assert an.main([str(vibration_h5), "--out", str(out), "--no-figures", "--psd-modes", "0", "1", "-q"]) == 0
    r = json.loads((out / "analysis.json").read_text())
    tt = r["psd"]["series"]["tip_tilt"]
    assert tt["modes"] == [0, 1]
    e = tt["controllers"]["integrator"]
    assert abs(e["peak_hz"] - VIB_HZ) <= 1.0
    # the JSON's own curve agrees with its peak, and has the resolution to place it
    f, psd = np.array(e["f_hz"]), np.array(e["psd_nm2_per_hz"])
    assert f[1] - f[0] <= 1.0 and f[np.argmax(np.where(f >= 1.0, psd, -1))] == e["peak_hz"]
    # one of tip / tilt carries the line too
    peaks = [r["psd"]["series"][f"mode_{m}"]["controllers"]["integrator"]["peak_hz"] for m in (0, 1)]
    assert any(abs(pk - VIB_HZ) <= 1.0 for pk in peaks)
    assert r["figures"] == {}


def test_analysis_json_keys(analysis, run_dir):
    for key in ("inputs", "options", "scenario", "loop_hz", "labels", "reference", "candidate", "same_turbulence",
                "controllers", "modal_variance", "psd", "mse", "strehl_table", "control_law_setup", "control_law",
                "figures", "runtime_s"):
        assert key in analysis, key
    assert analysis["labels"] == ["po4ao", "integrator", "integrator-g0.60"]  # the paper's table order
    assert analysis["reference"] == "integrator" and analysis["candidate"] == "po4ao"
    assert analysis["same_turbulence"] is True
    assert set(analysis["psd"]["series"]) == {"tip_tilt", "mode_0", "mode_5"}
    assert analysis["options"]["lags"] == 3
    assert Path(analysis["inputs"]["po4ao"]) == run_dir / "telemetry" / "po4ao.h5"


def test_strehl_table_matches_the_telemetry(analysis, run_dir):
    peaks, strehl = {}, {}
    for label in ("integrator", "integrator-g0.60", "po4ao"):
        with h5py.File(run_dir / "telemetry" / f"{label}.h5", "r") as f:
            le, dl = f["plant"]["long_exposure"][()], f["plant"]["diffraction_limited"][()]
        peaks[label], strehl[label] = float(le.max()), float(le.max() / dl.max())
    tab = analysis["strehl_table"]
    assert tab["relative_to"] == "po4ao"
    rows = {r["method"]: r for r in tab["rows"]}
    assert [r["method"] for r in tab["rows"]] == ["po4ao", "integrator", "integrator-g0.60"]
    for label, r in rows.items():
        assert r["target"] == "tiny"
        assert r["strehl"] == pytest.approx(strehl[label], rel=1e-6)
        assert r["strehl_percent"] == pytest.approx(100 * strehl[label], rel=1e-6)
        assert r["peak_intensity"] == pytest.approx(peaks[label], rel=1e-6)
    assert rows["po4ao"]["relative_peak_intensity"] is None
    assert rows["integrator"]["relative_peak_intensity"] == pytest.approx(peaks["integrator"] / peaks["po4ao"], rel=1e-6)
    md = (run_dir / "analysis" / "strehl_table.md").read_text()
    assert md == tab["markdown"]
    assert "| Target | Method | Strehl | relative peak intensity |" in md
    assert f"| tiny | po4ao | {100 * strehl['po4ao']:.1f}% | - |" in md
    assert f"| tiny | integrator | {100 * strehl['integrator']:.1f}% | {peaks['integrator'] / peaks['po4ao']:.2f} |" in md


def test_mse_modal_variance_and_psd_match_the_telemetry(analysis, run_dir):
    for label in ("integrator", "integrator-g0.60"):
        with h5py.File(run_dir / "telemetry" / f"{label}.h5", "r") as f:
            r = f["plant"]["residual_nm"][STATS_FROM:].astype(float)
            modes = f["plant"]["residual_modes_nm"][STATS_FROM:].astype(float)
        m = analysis["mse"][label]
        assert m["frames"] == FRAMES - STATS_FROM
        assert m["mean_nm2"] == pytest.approx(np.mean(r ** 2), rel=1e-6)
        assert m["median_nm2"] == pytest.approx(np.median(r ** 2), rel=1e-6)
        assert analysis["modal_variance"]["per_controller"][label] == pytest.approx(np.mean(modes ** 2, axis=0), rel=1e-5)
        for name, cols in (("tip_tilt", [0, 1]), ("mode_5", [5])):
            e = analysis["psd"]["series"][name]["controllers"][label]
            f, psd = scipy.signal.welch(modes[:, cols], fs=500.0, nperseg=256, axis=0)  # modal_psd's defaults here
            assert e["f_hz"] == pytest.approx(f) and e["psd_nm2_per_hz"] == pytest.approx(psd.sum(axis=1), rel=1e-5)
            assert e["peak_hz"] == f[1:][np.argmax(psd.sum(axis=1)[1:] * (f[1:] >= 1.0))]
    mv = analysis["modal_variance"]["per_controller"]
    ratio = analysis["modal_variance"]["ratio_to_reference"]["integrator-g0.60"]
    assert ratio == pytest.approx(np.array(mv["integrator"]) / np.array(mv["integrator-g0.60"]), rel=1e-9)
    assert analysis["modal_variance"]["n_controlled"] == 60


def test_control_law_numbers(analysis):
    setup = analysis["control_law_setup"]
    assert setup["n_actuators"] == 69 and setup["n_fully_illuminated"] == 37 and len(setup["actuators"]) == 37
    assert setup["actuator"] in setup["actuators"]
    assert setup["lags"] == 3 and setup["weight_lags"] == 18
    for label, gain in (("integrator", 0.4), ("integrator-g0.60", 0.6), ("po4ao", 0.6)):
        c = analysis["control_law"][label]
        assert c["lags"] == 3 and c["columns"] == 3 * 37 and c["leak"] == pytest.approx(0.99)
        assert c["samples"] == FRAMES - STATS_FROM - 2
        assert c["lag0_diag_mean"] == pytest.approx(-gain, rel=0.05)
        assert c["lag0_diag_std"] < 0.01 * gain
        assert c["lag0_offdiag_rms"] < 0.01 * gain and c["lag_ge1_rms"] < 0.01 * gain
        assert len(c["lag_block_rms"]) == 3 and len(c["lag_weights"]) == 3
        assert len(c["eigenvalues"]["real"]) == len(c["eigenvalues"]["imag"]) == 37
        assert np.allclose(c["eigenvalues"]["real"], -gain, atol=0.01 * gain)
        w = c["lag_weights_fit"]
        assert w["lags"] == 18 and len(w["lag_weights"]) == 18 and w["lag_weights"][0] == 1.0
        assert max(w["lag_weights"][1:]) < 1e-4
        assert c["rank"] > 0 and c["condition_number"] > 1
    npz = np.load(Path(analysis["output_dir"]) / "control_law.npz")
    assert npz["C_integrator"].shape == (37, 111) and npz["C18_integrator"].shape == (37, 18 * 37)
    assert np.diag(npz["C_integrator"][:, :37]) == pytest.approx(-0.4, rel=1e-3)


def test_every_figure_is_a_png(analysis, run_dir):
    out = run_dir / "analysis"
    expected = {"modal_variance.png", "psd_tip_tilt.png", "psd_mode_0.png", "psd_mode_5.png", "mse.png",
                "control_matrix.png", "lag_weights.png", "eigenvalues.png", "contributions.png", "learning_curve.png"}
    assert set(analysis["figures"]) == expected and "figures_failed" not in analysis
    for name, rel in analysis["figures"].items():
        data = (out / rel).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5_000, name
    md = (out / "analysis.md").read_text()
    for name in expected:
        assert f"]({name})" in md


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exc:
        an.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: po4ao analyze")
    for opt in ("--out", "--lags", "--weight-lags", "--samples", "--actuator", "--interior-depth", "--rcond",
                "--solver", "--psd-modes", "--psd-fmin", "--reference", "--candidate", "--no-figures", "--quiet"):
        assert opt in out, opt
    assert "analysis.json" in out and "Exit codes" in out


def test_missing_or_empty_input_is_a_usage_error(tmp_path, capsys):
    p = _analyze(str(tmp_path / "nope"))
    assert p.returncode == 2
    assert "no such file or folder" in p.stderr and "nope" in p.stderr
    (tmp_path / "empty").mkdir()
    assert an.main([str(tmp_path / "empty")]) == 2
    assert "no telemetry files" in capsys.readouterr().err


def test_bad_options_are_usage_errors(vibration_h5, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        an.main([str(vibration_h5), "--lags", "19"])
    assert exc.value.code == 2 and "--lags" in capsys.readouterr().err
    assert an.main([str(vibration_h5), "--out", str(tmp_path / "o"), "--psd-modes", "999", "-q"]) == 2
    assert an.main([str(vibration_h5), "--out", str(tmp_path / "o"), "--actuator", "0", "--no-figures", "-q"]) == 2


def test_folder_of_files_and_api(vibration_h5, tmp_path):
    """A plain folder of .h5 files works; the default output is FOLDER/analysis."""
    d = tmp_path / "files"
    d.mkdir()
    shutil.copy(vibration_h5, d / "vib.h5")
    assert an.main([str(d), "--no-figures", "--lags", "1", "--weight-lags", "0", "-q"]) == 0
    r = json.loads((d / "analysis" / "analysis.json").read_text())
    c = r["control_law"]["vib"]
    assert c["lags"] == 1 and c["lag_ge1_rms"] is None and "lag_weights_fit" not in c
    assert c["lag0_diag_mean"] == pytest.approx(-0.4, rel=0.05)
    assert r["strehl_table"]["relative_to"] == "vib"
