"""Learning works end to end over the bus, with 5 % of the actor's commands dropped: plant, actor and
learner as real processes on `tiny` with strong wind and a tip/tilt vibration, the plant discarding
commands in bursts of 1-3 frames as if late (the paper's drop rate). The learner leaves out exactly
the training windows that touch a frame the DM did not take as sent (checked against the plant's
telemetry and its count of injected drops), and after warm-up and training PO4AO's residual
variance is still below 0.8x that of the best integrator gain of a scan (no drops), on the same
turbulence seed and the same frames. benchmarks/drop_learning.py runs the same experiment at 0 %
and 20 % (tests/integration/learning.py holds it)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from po4ao.common import config

sys.path.insert(0, str(Path(__file__).parent))  # pytest imports with importlib: the shared module by its folder
from learning import FRAMES, expected_windows, integrator_scan, run_po4ao  # noqa: E402

from po4ao.common.transport.messages import APPLIED_SOURCES

DROP = 0.05


@pytest.mark.slow
def test_po4ao_beats_the_best_integrator_over_the_bus_with_dropped_commands(services, loop_name, plant_endpoint, tmp_path):
    run = run_po4ao(services, loop_name, plant_endpoint, tmp_path, DROP)
    p, a, lr = run["plant"], run["actor"], run["learner"]
    # Then, once the services are gone (not competing with the learner for the CPU): the integrator scan
    scan = integrator_scan(len(os.sched_getaffinity(0)))
    best_gain = min(scan, key=scan.get)
    po4ao = run["po4ao"]
    window = config.load("tiny").po4ao.history + 2
    expected = expected_windows(run["command_source"], lr["episodes"], window)
    want = {r: sum(e[r] for e in expected) for r in ("held", "safe", "missing", "other", "valid")}
    print(f"PO4AO {np.sqrt(po4ao):.1f} nm vs best integrator (g={best_gain}) {np.sqrt(scan[best_gain]):.1f} nm: "
          f"variance ratio {po4ao / scan[best_gain]:.3f}; scan {({g: round(float(np.sqrt(v)), 1) for g, v in scan.items()})}; "
          f"policy version {a.get('policy_version')}, guard events {a.get('guard_events')}; injected drops "
          f"{p['injected_drops']} of {FRAMES}; windows rejected {lr['windows_rejected']} (held {lr['windows_rejected_held']}, "
          f"safe {lr['windows_rejected_safe']}, missing {lr['windows_rejected_missing']}), expected {want}")
    # the plant: every injected drop is a held frame, marked in its telemetry, at about the share asked
    injected = run["injected_drop"]
    # (a drop at frame 0 would find no command to hold: safe mode for that frame)
    assert p["injected_drops"] == injected.sum() == p["held_frames"] + p["safe_mode_frames"] == p["dropped_frames"]
    assert 0.03 * FRAMES < p["injected_drops"] < 0.07 * FRAMES
    assert p["safe_mode_frames"] <= 1 and p["cmd_frames"] + p["injected_drops"] == FRAMES
    not_taken = run["command_source"] != APPLIED_SOURCES.index("actor")
    assert np.array_equal(np.flatnonzero(not_taken), np.flatnonzero(injected))
    # the learner: exactly the windows that touch a dropped frame (and the actor's last row, which
    # no Obs finalised), per episode and by reason
    got = [(e["windows_valid"], e["windows_rejected"]) for e in lr["episodes"]]
    assert got == [(e["valid"], e["held"] + e["safe"] + e["missing"] + e["other"]) for e in expected]
    assert want["held"] > 0 and want["other"] == 0
    assert (lr["windows_rejected_held"], lr["windows_rejected_safe"], lr["windows_rejected_missing"],
            lr["windows_rejected_gap"]) == (want["held"], want["safe"], want["missing"], 0)
    assert lr["windows_rejected"] == want["held"] + want["safe"] + want["missing"] and lr["windows_valid"] == want["valid"]
    assert a["policy_version"] >= 3
    assert po4ao < 0.8 * scan[best_gain]
