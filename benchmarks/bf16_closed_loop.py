"""What bf16 inference costs in control: PO4AO in closed loop on `nominal`, fp32 vs bf16, same weights.

    .venv/bin/python benchmarks/bf16_closed_loop.py [--checkpoint PATH | --train-dir DIR] [--seeds 0 1 2]
        [--frames 6000] [--eval-from 1000] [--json PATH]

1. The weights: a learner checkpoint (`--checkpoint`), or one trained here first by
   `po4ao run --scenario nominal --skip-integrator --no-paced` into `--train-dir` (~10 min on 2 cores).
2. For each seed, for each precision (fp32 first, then bf16 where the CPU has it natively): the
   simulated PAPYRUS system (`po4ao.plant.sim.system.AOSystem` through `SystemStepper`, as the plant
   steps it) and the actor's `EpisodeRunner` resumed on those weights, in one process and lockstep:
   no learner, so every episode runs the same weights, and no bus, so inference is the only thing
   that differs between the two runs of a seed. The runner answers with the integrator until its
   history is full (k + 1 frames), then with the policy.
3. The residual [nm rms] over frames `--eval-from` .. `--frames`, per seed and precision, the
   bf16 / fp32 residual and variance ratios, and the relative difference between the two runs'
   first policy action (the first frame the policy answered: up to there both runs are the same
   frames, the same integrator, the same history, so it is bf16's error alone; after it the
   trajectories part).

Prints a markdown table for docs/benchmarks.md; `--json` writes the records.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from machine import cpu_record

from po4ao.actor.episodes import EpisodeRunner
from po4ao.actor.inference import choose
from po4ao.common import config
from po4ao.common.control.networks import Policy, policy_tensors
from po4ao.common.transport.messages import Obs
from po4ao.learner import checkpoint
from po4ao.plant.sim.system import AOSystem
from po4ao.plant.stepper import SystemStepper

SCENARIO = "nominal"


def train(train_dir: Path) -> Path:
    """Train PO4AO on the scenario with `po4ao run` (PO4AO only, unpaced); the learner's checkpoint."""
    ckpt = train_dir / "services" / "learner-po4ao.ckpt"
    if ckpt.exists():
        return ckpt
    po4ao = Path(sys.executable).with_name("po4ao")
    cmd = [str(po4ao), "run", "--scenario", SCENARIO, "--skip-integrator", "--no-paced", "--rerun", "off",
           "--out", str(train_dir)]
    print("training:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return ckpt


def load_weights(path: Path) -> tuple[dict, dict[str, np.ndarray], int]:
    """(arch, PolicyWeights tensors, version) from a learner checkpoint (our own local file)."""
    state, _meta = checkpoint.load(path)
    arch = state["arch"]
    pol_state = state["policy"]
    policy = Policy(arch, pol_state["modal_q"].numpy())
    policy.load_state_dict(pol_state)
    return arch, policy_tensors(policy), int(state["version"])


def closed_loop(cfg: config.Config, arch: dict, tensors: dict, version: int, precision: str, seed: int,
                frames: int, eval_from: int) -> dict:
    """One closed-loop run; the residual over the evaluation window and the commands sent."""
    system = AOSystem(cfg)
    stepper = SystemStepper(system, frames=frames, stats_from=eval_from)
    path = choose("compiled", precision)
    cal = system.calibration
    runner = EpisodeRunner(cfg, system.geometry.mask, cal.modal_basis, cal.n_controlled, path=path)
    policy = runner.build_policy(arch, tensors)
    assert policy is not None, "the checkpoint's architecture differs from the scenario's"
    assert runner.offer_policy(policy, version, -1)
    f = stepper.reset(seed)
    commands = np.zeros((frames, system.geometry.n_valid), np.float32)
    policy_frames, first_policy = 0, -1
    t0 = time.perf_counter()
    for t in range(frames):
        obs = Obs(loop="bf16", frame=f.frame, obs=f.obs.astype(np.float32), residual_nm=float(f.residual_nm),
                  safe_mode=False, applied_command=stepper.applied_command.astype(np.float32),
                  applied_source=stepper.applied_source, applied_frame=stepper.applied_frame)
        v = runner.step(obs)
        if runner.answered_by == "po4ao":
            policy_frames += 1
            first_policy = t if first_policy < 0 else first_policy
        commands[t] = v
        f = stepper.advance(np.asarray(v, np.float64), policy_version=runner.answered_version)
        runner.prepare_next()
    wall = time.perf_counter() - t0
    summary = stepper.finish()
    return {"precision": precision, "seed": seed, "residual_nm": float(summary["residual_nm_rms"]), "strehl_1450": float(summary["strehl_1450"]),
            "inference": runner.po4ao.describe(cal.n_controlled), "policy_frames": policy_frames, "first_policy_frame": first_policy,
            "wall_s": wall, "commands": commands}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, help="a learner checkpoint to take the weights from")
    p.add_argument("--train-dir", type=Path, default=Path("runs/bf16-train"), help="where to train when no --checkpoint")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="turbulence seeds")
    p.add_argument("--frames", type=int, default=6000, help="frames per run [frames]")
    p.add_argument("--eval-from", type=int, default=1000, help="first frame of the evaluation window [frames]")
    p.add_argument("--json", type=Path, help="write the records here")
    args = p.parse_args()
    torch.set_num_threads(1)
    try:
        choose("compiled", "bf16")
    except ValueError as exc:
        print(f"nothing to compare: {exc}", file=sys.stderr)
        return 2
    ckpt = args.checkpoint or train(args.train_dir)
    arch, tensors, version = load_weights(ckpt)
    cfg = config.load(SCENARIO, [f"po4ao.history={arch['history']}", f"po4ao.filters={arch['filters']}"])
    records, rows = [], []
    for seed in args.seeds:
        runs = {pr: closed_loop(cfg, arch, tensors, version, pr, seed, args.frames, args.eval_from)
                for pr in ("fp32", "bf16")}
        first = runs["fp32"]["first_policy_frame"]
        assert first >= 0 and first == runs["bf16"]["first_policy_frame"], "the policy never answered"
        a, b = runs["fp32"]["commands"][first], runs["bf16"]["commands"][first]
        rel = float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12))
        ratio = (runs["bf16"]["residual_nm"] / runs["fp32"]["residual_nm"]) ** 2
        for r in runs.values():
            records.append({k2: v for k2, v in r.items() if k2 != "commands"})
        rows.append((seed, runs["fp32"]["residual_nm"], runs["bf16"]["residual_nm"], ratio, rel,
                     runs["fp32"]["inference"], runs["bf16"]["inference"]))
        print(f"seed {seed}: fp32 {rows[-1][1]:.1f} nm, bf16 {rows[-1][2]:.1f} nm, variance ratio {ratio:.4f}", flush=True)
    ratios = np.array([r[3] for r in rows])
    cpu = cpu_record()
    head = (f"{datetime.date.today()}, {cpu['model']} ({', '.join(cpu['flags'])}), "
            f"Python {platform.python_version()}, torch {torch.__version__}, scenario {SCENARIO}, policy {arch['history']}/{arch['filters']} "
            f"version {version}, {args.frames} frames, window from {args.eval_from}")
    print("\n" + head + "\n")
    print("| seed | fp32 residual [nm] | bf16 residual [nm] | residual bf16 / fp32 | variance bf16 / fp32 "
          "| first policy command: max rel. difference | paths (fp32 / bf16) |")
    print("|---|---|---|---|---|---|---|")
    for s, r32, r16, ratio, rel, p32, p16 in rows:
        print(f"| {s} | {r32:.2f} | {r16:.2f} | {r16 / r32:.4f} | {ratio:.4f} | {rel:.2e} | {p32} / {p16} |")
    res = np.sqrt(ratios)
    print(f"\nresidual ratio mean {res.mean():.4f} (min {res.min():.4f}, max {res.max():.4f}); "
          f"variance ratio mean {ratios.mean():.4f}")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu, "header": head,
                                         "checkpoint": str(ckpt), "records": records}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
