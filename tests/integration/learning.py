"""The learning experiment over the bus, shared by the learning test (tests/integration/
test_learning_over_bus.py: the 5 % drop case) and benchmarks/drop_learning.py (0 / 5 / 20 %), so
that the two cannot drift: plant, actor and learner as real processes on `tiny` with strong wind
and a tip/tilt vibration, the plant discarding a share of the actor's commands in bursts; then the
internal integrator on the same seed and frames, a scan of gains; and the window accounting that
checks the learner against the plant's telemetry."""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.common import config
from po4ao.common.telemetry import read
from po4ao.common.transport.messages import APPLIED_SOURCES
from po4ao.plant.sim.system import AOSystem
from po4ao.plant.stepper import SystemStepper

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
GAINS = (0.3, 0.5, 0.7, 0.9)
DROP_BURST = 3
"""Injected drops come in bursts of 1 .. this many frames [frames]."""


def drop_sets(fraction: float) -> list[str]:
    return [f"plant.inject_drop_fraction={fraction}", f"plant.inject_drop_burst={DROP_BURST}"]


def _integrator_variance(gain: float) -> float:
    """The plant's internal integrator on the same seed and frames, no drops (what `po4ao-plant
    --standalone` runs): the best an integrator does on this turbulence."""
    cfg = config.load(SCENARIO, [*HARD, f"control.gain={gain}"])
    loop = SystemStepper(AOSystem(cfg), frames=FRAMES)
    loop.reset()
    for _ in range(FRAMES):
        loop.advance(loop.internal_command())
    res = loop.series("residual_nm")
    return float(np.mean(res[-EVAL:] ** 2))


def integrator_scan(cpus: int) -> dict[float, float]:
    """{gain: residual variance [nm^2]}, one gain per core (spawned: the caller may hold Zenoh's
    threads, which fork does not copy)."""
    with ProcessPoolExecutor(max(1, min(cpus, len(GAINS))), mp_context=multiprocessing.get_context("spawn")) as pool:
        return dict(zip(GAINS, pool.map(_integrator_variance, GAINS)))


def run_po4ao(start: Callable[[str, list[str]], Any], loop_name: str, endpoint: str, out: Path,
              drop_fraction: float) -> dict[str, Any]:
    """Plant, learner and actor (`start(name, argv)` returns a started `Child`) on FRAMES lockstep
    frames with `drop_fraction` of the commands dropped; returns the services' summaries, PO4AO's
    residual variance over the last EVAL frames [nm^2] and the plant's per-frame command source."""
    sets = [a for s in [*HARD, *drop_sets(drop_fraction)] for a in ("--set", s)]
    common = ["--scenario", SCENARIO, *sets, "--loop", loop_name]
    cpus = sorted(os.sched_getaffinity(0))  # the actor on one core, the learner on another where there are two
    plant = start("plant", ["po4ao-plant", *common, "--listen", endpoint, "--frames", str(FRAMES), "--wait-actor", "120",
                            "--telemetry", str(out / "po4ao.h5"), "--summary-json", str(out / "plant.json")])
    learner = start("learner", ["po4ao-learner", *common, "--connect", endpoint, "--cpu", str(cpus[-1]), "--device", "cpu",
                                "--summary-json", str(out / "learner.json")])
    actor = start("actor", ["po4ao-actor", *common, "--connect", endpoint, "--cpu", str(cpus[0]),
                            "--summary-json", str(out / "actor.json")])
    code = plant.wait(900)
    assert code == 0, plant.output()[-3000:]
    assert actor.stop() == 0, actor.output()[-3000:]
    assert learner.stop(timeout=60) == 0, learner.output()[-3000:]
    tm = read(out / "po4ao.h5")["plant"]
    res = tm["residual_nm"].astype(float)
    summaries = {s: json.loads((out / f"{s}.json").read_text()) for s in ("plant", "actor", "learner")}
    return {"po4ao": float(np.mean(res[-EVAL:] ** 2)), **summaries,
            "command_source": np.asarray(tm["command_source"]), "injected_drop": np.asarray(tm["injected_drop"]).astype(bool)}


def expected_windows(command_source: np.ndarray, episodes: list[dict], window: int) -> list[dict[str, int]]:
    """What the learner should have rejected in each episode it received, from the plant's telemetry
    alone: a row is bad when it is the plant's last frame (no Obs after it says what the DM did:
    the actor's last row is missing), or when the DM did not take the actor's command for its frame
    (held, safe); each window position counted by its first bad row, row by row (the contract,
    written out independently of the learner's code). Episodes must hold consecutive frames."""
    actor, held, safe = (APPLIED_SOURCES.index(s) for s in ("actor", "held", "safe"))
    name = {held: "held", safe: "safe"}
    n_frames = len(command_source)
    out = []
    for e in episodes:
        assert e["last_frame"] - e["first_frame"] + 1 == e["rows"] and e["last_frame"] < n_frames, e  # no frame gap
        reason: list[str | None] = []
        for f in range(e["first_frame"], e["last_frame"] + 1):
            if f == n_frames - 1:
                reason.append("missing")  # whatever the DM did: no Obs told the actor
            elif command_source[f] != actor:
                reason.append(name.get(int(command_source[f]), "other"))
            else:
                reason.append(None)
        counts = {"held": 0, "safe": 0, "missing": 0, "other": 0, "valid": 0}
        for s in range(len(reason) - window + 1):
            first = next((r for r in reason[s : s + window] if r is not None), None)
            counts[first or "valid"] += 1
        out.append(counts)
    return out
