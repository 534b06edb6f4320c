"""PO4AO's options under trial against one bench's baselines: each option set as a `po4ao bench`
that takes the linear controllers' runs from a base bench folder (`--linear-from`) and runs PO4AO
alone, on the same scenarios and seeds (the same turbulence), then one table of the paired
differences.

    .venv/bin/python benchmarks/po4ao_options.py --base runs/bench-nominal3 --out runs/options \\
        --option ema policy_ema=0.95 --option lr-after policy_lr_after_pretrain=5e-4 [--scenarios nominal] [--seeds 3]
        [--json PATH] [--bench-args ...]

`--option NAME KEY=VALUE [KEY=VALUE ...]` (repeatable): po4ao.KEY=VALUE overrides (TOML values) of
one trial, its bench folder OUT/NAME (resumable: run again with the same arguments and finished run
folders are not rerun). The base bench's own PO4AO runs are the reference ("base"). Per option and
scenario: PO4AO's residual per seed [nm rms], its mean, the mean and standard deviation over seeds
of the paired difference to the base's PO4AO (same seed: the same turbulence, so the plant's part of
the spread cancels), the variance ratio to the best linear controller and the frames to beat it.
Markdown to stdout; `--json` writes the records with the CPU model and flags.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import subprocess
import sys
from pathlib import Path

from machine import cpu_name, cpu_record

from po4ao.compose.children import console_script


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", type=Path, required=True, help="the bench folder whose linear runs (and PO4AO, the reference) are taken")
    p.add_argument("--out", type=Path, required=True, help="folder of the trials' bench folders (OUT/NAME)")
    p.add_argument("--option", nargs="+", action="append", default=[], metavar="NAME|KEY=VALUE",
                   help="one trial: its name, then po4ao.KEY=VALUE overrides (repeatable)")
    p.add_argument("--scenarios", nargs="+", default=["nominal"], help="scenarios (default: nominal)")
    p.add_argument("--seeds", type=int, default=3, help="plant seeds 1..N (default 3)")
    p.add_argument("--bench-args", nargs=argparse.REMAINDER, default=[], help="passed on to every `po4ao bench`")
    p.add_argument("--tables-only", action="store_true", help="run nothing: the table of what the folders hold")
    p.add_argument("--json", type=Path, default=None, help="write the records here")
    args = p.parse_args(argv)
    for opt in args.option:
        if len(opt) < 2 or "=" in opt[0] or not all("=" in kv for kv in opt[1:]):
            p.error(f"--option {' '.join(opt)}: expected NAME KEY=VALUE [KEY=VALUE ...]")
    return args


def run_trial(args: argparse.Namespace, name: str, sets: list[str]) -> int:
    cmd = [console_script("po4ao"), "bench", "--scenarios", *args.scenarios, "--seeds", str(args.seeds),
           "--linear-from", str(args.base), "--out", str(args.out / name), "--no-progress", *args.bench_args]
    for kv in sets:
        cmd += ["--set", kv if kv.startswith("po4ao.") else f"po4ao.{kv}"]
    print(f"# {name}: {' '.join(cmd)}", file=sys.stderr, flush=True)
    return subprocess.call(cmd)


def po4ao_row(folder: Path, scenario: str) -> dict | None:
    """PO4AO's per-seed values in a bench folder's bench.json (seeds without a residual left out),
    and how its PO4AO ran (pacing, learner device), or None."""
    try:
        b = json.loads((folder / "bench.json").read_text())
        t = b["scenarios"][scenario]
    except (OSError, ValueError, KeyError):
        return None
    row = t["rows"].get("po4ao")
    if row is None:
        return None
    per_seed = [v for v in zip(t["seeds"], row["residual_nm_rms"]["values"], row["variance_ratio_best_linear"]["values"],
                               row["frames_to_beat"]["values"]) if v[1] is not None]
    if not per_seed:
        return None
    seeds, residual, ratio, ftb = (list(c) for c in zip(*per_seed))
    return {"seeds": seeds, "residual": residual, "ratio": ratio, "frames_to_beat": ftb,
            "paced": b.get("bench", {}).get("paced_po4ao"), "learner_device": b.get("bench", {}).get("learner_device")}


def compare(base: dict, trial: dict) -> dict:
    """The paired (same seed) differences trial - base of PO4AO's residual [nm] and variance ratio."""
    b = dict(zip(base["seeds"], zip(base["residual"], base["ratio"])))
    pairs = [(r - b[s][0], None if q is None or b[s][1] is None else q - b[s][1])
             for s, r, q in zip(trial["seeds"], trial["residual"], trial["ratio"]) if s in b]
    d_res, d_ratio = [p[0] for p in pairs], [p[1] for p in pairs if p[1] is not None]

    def ms(x: list[float]) -> tuple[float | None, float | None]:
        return (statistics.fmean(x) if x else None, statistics.stdev(x) if len(x) > 1 else None)

    return {"paired_seeds": len(pairs), "d_residual_nm": ms(d_res), "d_ratio": ms(d_ratio)}


def fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    trials = [(opt[0], opt[1:]) for opt in args.option]
    if not args.tables_only:
        for name, sets in trials:
            rc = run_trial(args, name, sets)
            if rc != 0:
                print(f"# {name}: po4ao bench exited {rc}; the table has what is there", file=sys.stderr)
                if rc == 130:
                    break
    records = []
    print(f"PO4AO options against {args.base} ({datetime.date.today()}, {cpu_name()}, Python {platform.python_version()})\n")
    print("| scenario | option | overrides | PO4AO residual per seed [nm] | mean [nm] | paired difference [nm] (sd) "
          "| variance ratio to best linear | paired difference of the ratio (sd) | frames to beat |")
    print("|---|---|---|---|---|---|---|---|---|")
    from po4ao.common import config as config_mod

    for scenario in [config_mod.load(s).name for s in args.scenarios]:  # bench.json keys scenarios by name
        base = po4ao_row(args.base, scenario)
        for name, sets in [("base", []), *trials]:
            row = base if name == "base" else po4ao_row(args.out / name, scenario)
            if row is None:
                print(f"| {scenario} | {name} | {' '.join(sets)} | not run | - | - | - | - | - |")
                continue
            c = compare(base, row) if base is not None and name != "base" else None
            if c is not None and any(row[k] != base[k] for k in ("paced", "learner_device") if None not in (row[k], base[k])):
                print(f"# {name}: PO4AO ran paced={row['paced']} on {row['learner_device']}, the base's paced="
                      f"{base['paced']} on {base['learner_device']}: not the same protocol", file=sys.stderr)
            ratios = [q for q in row["ratio"] if q is not None]
            ratio = statistics.fmean(ratios) if ratios else float("nan")
            print(f"| {scenario} | {name} | {' '.join(sets) or '(defaults)'} | {', '.join(f'{r:.2f}' for r in row['residual'])} "
                  f"| {statistics.fmean(row['residual']):.2f} | "
                  + (f"{fmt(c['d_residual_nm'][0], '+.2f')} ({fmt(c['d_residual_nm'][1])})" if c else "-")
                  + f" | {ratio:.3f} | "
                  + (f"{fmt(c['d_ratio'][0], '+.3f')} ({fmt(c['d_ratio'][1], '.3f')})" if c else "-")
                  + f" | {', '.join('-' if f is None else str(int(f)) for f in row['frames_to_beat'])} |")
            records.append({"scenario": scenario, "option": name, "overrides": sets, **row, **(c or {})})
    if args.json:
        args.json.write_text(json.dumps({"date": str(datetime.date.today()), "cpu": cpu_record(), "base": str(args.base),
                                         "records": records}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
