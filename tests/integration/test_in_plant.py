"""The integrator phases of `po4ao run` inside the plant's process (--in-plant, the default) against
the same phases over the bus (--no-in-plant): real supervisor, real processes, on `tiny`.

Known answer: both are the leaky integrator v_t = clip(leak v_(t-1) - g o_t) on the same turbulence,
the command of frame t applied before frame t + 1 is simulated (lockstep), and the standalone rounds
o_t and v_t to float32 as the wire does: the telemetry is the same bit for bit, so every figure of
merit is equal. (In float64 the residuals differed by ~1e-7 relative, and on `nominal` the detector's
noise draws, whose count depends on the signal, fell out of step after ~300 frames: up to 0.9 %
per frame, 3e-5 on the evaluation rms.)
"""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest

from po4ao.common import config as config_mod
from po4ao.compose.bench import resume_state
from po4ao.compose.run import Experiment, RunOptions, phases

SETS = ["po4ao.episode_frames=200", "po4ao.warmup_episodes=1"]
OPTS = dict(controllers=["integrator"], gain_scan=[0.6], train_episodes=0, eval_episodes=2)
FRAMES, EVAL_FROM = 3 * 200, 200
LABELS = ("integrator", "integrator-g0.60")


def _table(md: str, header: str) -> dict[str, list[str]]:
    """{method: its cells} of the report's table whose header row starts with `header`."""
    lines = md.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(header))
    rows = {}
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        cells = [c.strip() for c in ln.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def _run(out, in_plant: bool) -> tuple[dict, list[tuple[str, int, str]]]:
    cfg = config_mod.load("tiny", SETS)
    ticks: list[tuple[str, int, str]] = []
    exp = Experiment(cfg, RunOptions(**OPTS, in_plant=in_plant), out, progress=False, argv=["test"],
                     on_frames=lambda label, n, text: ticks.append((label, n, text)))
    summary = exp.run()
    assert summary is not None
    return summary, ticks


@pytest.mark.slow
def test_in_plant_integrator_phases_give_the_bus_runs_residuals_and_report(tmp_path):
    plant_dir, bus_dir = tmp_path / "in-plant", tmp_path / "bus"
    s_plant, ticks = _run(plant_dir, True)
    s_bus, _ = _run(bus_dir, False)

    # the run record says where each phase ran; no actor, one plant child that exited cleanly
    rec_plant = json.loads((plant_dir / "run.json").read_text())["phases"]
    rec_bus = json.loads((bus_dir / "run.json").read_text())["phases"]
    for lb in LABELS:
        assert rec_plant[lb]["in_plant"] is True and rec_bus[lb]["in_plant"] is False
        assert list(rec_plant[lb]["children"]) == ["plant"] and rec_plant[lb]["exits"] == {"plant": 0}
        assert "--standalone" in rec_plant[lb]["children"]["plant"]["argv"]
        assert set(rec_bus[lb]["children"]) == {"plant", "actor"}
        assert not (plant_dir / "services" / f"actor-{lb}.json").exists()
        assert json.loads((plant_dir / "services" / f"plant-{lb}.json").read_text())["frames"] == FRAMES
        # the progress bar reached every frame of the phase
        assert sum(n for label, n, _ in ticks if label == lb) == FRAMES
    assert rec_plant["integrator-g0.60"]["gain"] == 0.6

    # the same telemetry bit for bit: residuals, commands, observations, modes, long exposure
    for lb in LABELS:
        with h5py.File(plant_dir / "telemetry" / f"{lb}.h5") as a, h5py.File(bus_dir / "telemetry" / f"{lb}.h5") as b:
            pa, pb = a["plant"], b["plant"]
            assert pa["residual_nm"].shape == pb["residual_nm"].shape == (FRAMES,)
            for name in ("residual_nm", "command", "obs", "residual_modes_nm", "frame", "long_exposure"):
                np.testing.assert_array_equal(pa[name][()], pb[name][()], err_msg=f"{lb}: {name}")
    with h5py.File(plant_dir / "telemetry" / "integrator.h5") as a, h5py.File(plant_dir / "telemetry" / "integrator-g0.60.h5") as b:
        r_ref, r_scan = a["plant"]["residual_nm"][()], b["plant"]["residual_nm"][()]
    assert np.abs(r_ref[EVAL_FROM:] / r_scan[EVAL_FROM:] - 1).max() > 1e-3  # each ran its own gain

    # the summaries agree in every figure of merit and every frame count; only the bus has latencies
    for lb in LABELS:
        a, b = s_plant["controllers"][lb], s_bus["controllers"][lb]
        for key in ("strehl_1450", "peak_intensity", "residual_nm_rms", "oracle_nm_rms", "open_loop_nm_rms", "tip_tilt_nm_rms",
                    "modal_variance", "frames", "eval_frames", "stats_from", "safe_mode_frames", "safe_mode_frames_eval", "policy_frames_eval",
                    "answered_frames", "held_frames", "dropped_frames", "injected_drops"):
            assert a[key] == b[key], (lb, key, a[key], b[key])
        assert a["answered_frames"] == FRAMES and a["safe_mode_frames"] == 0 and a["dropped_frames"] == 0
        assert "latency_us_p50" in b and "latency_us_p50" not in a
    assert s_plant["best_integrator"] == s_bus["best_integrator"]
    assert s_plant["control_law"] == s_bus["control_law"]

    # the report's tables: the same cells but the latencies
    md_a, md_b = (plant_dir / "report.md").read_text(), (bus_dir / "report.md").read_text()
    assert _table(md_a, "| method | Strehl") == _table(md_b, "| method | Strehl")
    assert _table(md_a, "| method | answered") == _table(md_b, "| method | answered")
    timing = _table(md_a, "| method | latency")
    assert all(cells[2] == "0" for cells in timing.values())  # dropped frames: none in either
    assert "- in_plant: integrator, integrator-g0.60" in md_a

    # a bench resumes on the bus folder, its phases finished whichever way they ran
    cfg = config_mod.load("tiny", SETS)
    planned = phases(RunOptions(**OPTS))
    options = dataclasses.asdict(RunOptions(**OPTS, in_plant=True))
    assert resume_state(bus_dir, config_mod.to_toml(cfg), planned, FRAMES, EVAL_FROM, options).status == "done"
    (bus_dir / "summary.json").unlink()
    partial = resume_state(bus_dir, config_mod.to_toml(cfg), planned, FRAMES, EVAL_FROM, options)
    assert partial.status == "partial" and set(partial.keep) == set(LABELS)
