"""Toward ELT-size DMs: the actor's and the learner's cost vs the DM's size, and its exponent.

    .venv/bin/python benchmarks/scaling.py [--n-across 17 40 64 128] [--history 16] [--filters 32]
        [--frames 500] [--cycles 2] [--json PATH]

For each DM size (actuators across the pupil: 17 = PAPYRUS, 40 = SPHERE-like, 64, 128), one run of
`actor_latency.py --n-across N` (the actor's `act` and `prepare_next` on one pinned core, on the
compiled path in `--precision`, the same at every size so that the exponent compares like with
like; the python path where the compiled one is not built) and one of `learner_cycle.py --n-across N` (a training cycle on one core),
each in its own process, so that its peak memory (ru_maxrss from wait4) is its own. Both scripts
build a circular pupil of that size and a random orthonormal modal basis of ~0.87 n_act controlled
modes, which costs what a KL basis costs. A size that does not fit (memory or time) is reported as
such, not left out silently.

Then the exponent alpha of cost ~ n_act^alpha, a least-squares fit in log-log over the sizes
measured: convolutions cost ~ n_act (alpha ~ 1); a dense n_act x n_act modal filter would add a
term ~ n_act^2 that the thin factor (two n_act x m products) keeps at ~ n_act m.

Prints a markdown table for docs/benchmarks.md; `--json` writes the records.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import cpu_record

HERE = Path(__file__).resolve().parent


def child_rss_mib(argv: list[str], timeout_s: float) -> tuple[int, float, str]:
    """(exit code, peak RSS [MiB], the tail of its output) of one benchmark process (reaped here with
    wait4, whose rusage is that child's alone; -9: killed at the timeout)."""
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=HERE, start_new_session=True)
        deadline_code = None
        try:
            _, status, usage = _wait4_timeout(proc.pid, timeout_s)
            deadline_code = os.waitstatus_to_exitcode(status)
            proc.returncode = deadline_code  # reaped here: tell Popen
        except TimeoutError:
            os.killpg(proc.pid, signal.SIGKILL)  # its own children too (learner_cycle.py runs one per configuration)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = deadline_code = -9
        out.seek(0)
        return deadline_code, usage.ru_maxrss / 1024, out.read()[-2000:]


def _wait4_timeout(pid: int, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while True:
        got_pid, status, usage = os.wait4(pid, os.WNOHANG)
        if got_pid == pid:
            return got_pid, status, usage
        if time.monotonic() > deadline:
            raise TimeoutError
        time.sleep(0.2)


def fit_exponent(n: list[float], cost: list[float]) -> float:
    """alpha of cost ~ n^alpha (least squares in log-log; NaN with fewer than two points)."""
    pts = [(a, c) for a, c in zip(n, cost) if c == c and c > 0]
    if len(pts) < 2:
        return float("nan")
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-across", type=int, nargs="+", default=[17, 40, 64, 128], help="DM sizes [actuators across]")
    p.add_argument("--history", type=int, default=16, help="policy history k [frames]")
    p.add_argument("--filters", type=int, default=32, help="policy filters F")
    p.add_argument("--frames", type=int, default=500, help="timed actor frames per size")
    p.add_argument("--cycles", type=int, default=2, help="timed learner cycles per size")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="the actor's and the learner's precision")
    p.add_argument("--timeout-s", type=float, default=900.0, help="longest run of one script at one size [s]")
    p.add_argument("--json", type=Path, help="write the records here")
    args = p.parse_args()
    py = sys.executable
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.n_across:
            row: dict = {"n_across": n}
            aj, lj = Path(tmp) / f"actor-{n}.json", Path(tmp) / f"learner-{n}.json"
            code, rss, tail = child_rss_mib([py, "actor_latency.py", "--n-across", str(n), "--history", str(args.history),
                                             "--filters", str(args.filters), "--frames", str(args.frames), "--json", str(aj)],
                                            args.timeout_s)
            row["actor_rss_mib"] = rss
            if code == 0 and aj.exists():
                recs = [r for r in json.loads(aj.read_text())["records"] if "act_us" in r]
                best = next((r for path in ("compiled", "python") for r in recs
                             if r.get("path") == path and r.get("precision") == args.precision), None)
                if best is not None:
                    row.update(n_act=best.get("n_act"), actor_path=f"{best['path']} {best['precision']}",
                               act_us=best["act_us"]["p50"], prepare_next_us=best["prepare_next_us"]["p50"])
            else:
                row["actor_error"] = f"exit {code}: {tail.strip().splitlines()[-1] if tail.strip() else ''}"
            code, rss, tail = child_rss_mib([py, "learner_cycle.py", "--n-across", str(n), "--history", str(args.history),
                                             "--filters", str(args.filters), "--cycles", str(args.cycles),
                                             "--precision", args.precision, "--json", str(lj)],
                                            args.timeout_s)
            row["learner_rss_mib"] = rss
            if code == 0 and lj.exists():
                rec = json.loads(lj.read_text())["records"][0]
                row.update(cycle_s=rec["cycle_s_median"], n_act=row.get("n_act") or rec.get("n_act"))
            else:
                row["learner_error"] = f"exit {code}: {tail.strip().splitlines()[-1] if tail.strip() else ''}"
            rows.append(row)
            print(json.dumps(row), flush=True)
    n_act = [r.get("n_act") or float("nan") for r in rows]
    alpha = {key: fit_exponent(n_act, [r.get(key, float("nan")) for r in rows]) for key in ("act_us", "prepare_next_us", "cycle_s")}
    cpu = cpu_record()
    head = (f"{datetime.date.today()}, {cpu['model']} ({', '.join(cpu['flags'])}), {os.cpu_count()} vCPU, "
            f"Python {platform.python_version()}, history {args.history}, filters {args.filters}, one core each")
    print("\n" + head + "\n")
    print("| DM (across) | actuators | actor path | act p50 [us] | prepare_next p50 [us] | actor peak RSS [MiB] "
          "| learner cycle [s] | learner peak RSS [MiB] |")
    print("|---|---|---|---|---|---|---|---|")

    def cell(r: dict, key: str, fmt: str, err: str) -> str:
        return format(r[key], fmt) if key in r else r.get(err, "-")

    for r in rows:
        print(f"| {r['n_across']}x{r['n_across']} | {r.get('n_act', '-')} | {r.get('actor_path', '-')} "
              f"| {cell(r, 'act_us', '.0f', 'actor_error')} | {cell(r, 'prepare_next_us', '.0f', 'actor_error')} "
              f"| {r['actor_rss_mib']:.0f} | {cell(r, 'cycle_s', '.2f', 'learner_error')} | {r['learner_rss_mib']:.0f} |")
    print("\nexponent of cost ~ n_act^alpha: " + ", ".join(f"{k} {v:.2f}" for k, v in alpha.items()))
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu, "header": head, "rows": rows, "alpha": alpha}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
