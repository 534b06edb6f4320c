"""The in-plant integrator phases' parts: which phases may run in the plant, and the progress a
standalone plant logs, read back by the supervisor."""

from __future__ import annotations

import logging

from po4ao.analysis.telemetry_metrics import frame_accounting, load
from po4ao.common import config as config_mod
from po4ao.common.telemetry import TelemetryWriter
from po4ao.compose.in_plant import LogProgress, can_run_in_plant
from po4ao.compose.run import Experiment, Phase, RunOptions
from po4ao.plant.stepper import PROGRESS_LINE, run_standalone


def test_only_the_integrator_on_a_lockstep_plant_without_fault_injection_runs_in_plant():
    cfg = config_mod.load("tiny")
    assert can_run_in_plant(cfg, "integrator")
    for name in ("modal-gains", "predictive", "po4ao"):
        assert not can_run_in_plant(cfg, name), name
    assert not can_run_in_plant(config_mod.load("tiny", ["plant.mode=realtime"]), "integrator")
    assert not can_run_in_plant(config_mod.load("tiny", ["plant.inject_drop_fraction=0.01"]), "integrator")
    exp = Experiment(cfg, RunOptions(in_plant=False), out=None)
    assert not exp.in_plant(Phase("integrator", "integrator", 0.4))


def test_log_progress_reads_the_latest_line_incrementally_across_partial_writes(tmp_path):
    path = tmp_path / "plant.log"
    progress = LogProgress(path)
    assert progress.poll() == 0  # no file yet
    line = "2026-01-01 00:00:00,000 plant INFO po4ao.plant: " + PROGRESS_LINE % (1024, 5000, 2500.0, 71.4) + "\n"
    with open(path, "w") as fh:
        fh.write("some other line\n" + line[:30])  # a line cut mid-write: not read yet
        fh.flush()
        assert progress.poll() == 0
        fh.write(line[30:] + PROGRESS_LINE % (3072, 5000, 2500.0, 69.0) + "\n")
        fh.flush()
        assert progress.poll() == 3072 and progress.residual_nm == 69.0
        fh.write(PROGRESS_LINE % (5000, 5000, 2500.0, float("nan")) + "\n")
    assert progress.poll() == 5000


def test_a_standalone_run_logs_its_last_frame_for_the_supervisor_and_counts_as_answered_not_safe(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="po4ao.plant")
    cfg = config_mod.load("tiny")
    with TelemetryWriter(tmp_path / "t.h5", {"config_toml": config_mod.to_toml(cfg)}) as tw:
        summary = run_standalone(cfg, 300, telemetry=tw, progress=False, stats_from=100)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("closed loop:")]
    path = tmp_path / "plant.log"
    path.write_text("\n".join(lines) + "\n")
    progress = LogProgress(path)
    assert progress.poll() == 300 and 0 < progress.residual_nm < summary["open_loop_nm_rms"]
    assert summary["frames"] == 300
    # the report's frame accounting: every frame the run's controller's answer, none safe or dropped
    t = load(tmp_path / "t.h5")
    assert frame_accounting(t) == {"answered_frames": 300, "held_frames": 0, "safe_mode_frames": 0,
                                   "dropped_frames": 0, "injected_drops": 0}
