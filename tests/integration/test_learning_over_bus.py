"""Learning works end to end over the bus: plant, actor and learner as real processes on `tiny` with
strong wind and a tip/tilt vibration; after warm-up and training PO4AO's residual variance is below
0.8x that of the best integrator gain of a scan, on the same turbulence seed and the same frames."""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from po4ao.common import config
from po4ao.common.telemetry import read
from po4ao.plant.stepper import SystemStepper
from po4ao.plant.sim.system import AOSystem

SCENARIO = "tiny"
HARD = [
    "atmosphere.wind_speed_m_s=[25.0,20.0,30.0,35.0,15.0]",  # strong wind: the integrator's delay error dominates
    "vibration.frequencies_hz=[45.0]",
    "vibration.amplitudes_nm=[80.0]",
    "vibration.angles_deg=[30.0]",
    "vibration.fluctuation_depth=0.3",
    "plant.seed=7",
    "po4ao.episode_frames=500",
    "po4ao.warmup_episodes=8",
    "po4ao.pretrain_cycles=6",
]
FRAMES = 60_000
EVAL = 5_000  # the last frames: the same turbulence and noise draws for every controller


def _integrator_variance(gain: float) -> float:
    """The plant's internal integrator on the same seed and frames (what `po4ao-plant --standalone` runs)."""
    cfg = config.load(SCENARIO, [*HARD, f"control.gain={gain}"])
    loop = SystemStepper(AOSystem(cfg), frames=FRAMES)
    loop.reset()
    for _ in range(FRAMES):
        loop.advance(loop.internal_command())
    res = loop.series("residual_nm")
    return float(np.mean(res[-EVAL:] ** 2))


@pytest.mark.slow
def test_po4ao_beats_the_best_integrator_over_the_bus(services, loop_name, plant_endpoint, tmp_path):
    sets = [a for s in HARD for a in ("--set", s)]
    common = ["--scenario", SCENARIO, *sets, "--loop", loop_name]
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--frames", str(FRAMES),
                               "--wait-actor", "120", "--telemetry", str(tmp_path / "po4ao.h5"),
                               "--summary-json", str(tmp_path / "plant.json")])
    cpus = sorted(os.sched_getaffinity(0))  # the actor on one core, the learner on another where there are two
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--cpu", str(cpus[-1]), "--device", "cpu"])
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--cpu", str(cpus[0]),
                               "--summary-json", str(tmp_path / "actor.json")])
    assert plant.wait(900) == 0, plant.output()
    actor.stop()
    learner.stop()
    # Then, once the services are gone (not competing with the learner for the CPU): the integrator
    # scan, one gain per core (spawned: this process may hold Zenoh's threads, which fork does not copy).
    gains = (0.3, 0.5, 0.7, 0.9)
    with ProcessPoolExecutor(min(len(cpus), len(gains)), mp_context=multiprocessing.get_context("spawn")) as pool:
        scan = dict(zip(gains, pool.map(_integrator_variance, gains)))
    res = read(tmp_path / "po4ao.h5")["plant"]["residual_nm"].astype(float)
    po4ao = float(np.mean(res[-EVAL:] ** 2))
    best_gain = min(scan, key=scan.get)
    summary = json.loads((tmp_path / "plant.json").read_text())
    actor_summary = json.loads((tmp_path / "actor.json").read_text())
    print(f"PO4AO {np.sqrt(po4ao):.1f} nm vs best integrator (g={best_gain}) {np.sqrt(scan[best_gain]):.1f} nm: "
          f"variance ratio {po4ao / scan[best_gain]:.3f}; scan {({g: round(float(np.sqrt(v)), 1) for g, v in scan.items()})}; "
          f"policy version {actor_summary.get('policy_version')}, guard events {actor_summary.get('guard_events')}")
    assert summary["safe_mode_frames"] == 0 and summary["cmd_frames"] == FRAMES
    assert actor_summary["policy_version"] >= 3
    assert po4ao < 0.8 * scan[best_gain]
