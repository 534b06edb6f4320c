"""`po4ao bench` as a user runs it on `tiny`, every controller, short episodes: Ctrl-C during the
first run exits 130 with nothing left running; the same command then resumes and writes the bench
folder (bench.json, bench.md with every column of the table filled, the figures, the run folder),
its numbers those of the run's own summary; a third time, the finished run folder is not rerun; and
a bench with another PO4AO option and --linear-from that folder runs PO4AO alone, the linear rows
those of the first bench."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time

import pytest

from po4ao.compose.children import console_script

CONTROLLERS = ["integrator", "best-gain", "modal-gains", "predictive", "po4ao"]
LABELS = ["integrator", "integrator-g0.60", "modal-gains", "predictive", "po4ao"]
SHORT = ["--scenarios", "tiny", "--seeds", "1", "--controllers", *CONTROLLERS, "--gain-scan", "0.6",
         "--set", "po4ao.episode_frames=200", "--set", "po4ao.warmup_episodes=3", "--set", "po4ao.pretrain_cycles=2",
         "--train-episodes", "8", "--eval-episodes", "3", "--no-progress"]
FRAMES, EVAL_FROM = (3 + 8 + 3) * 200, (3 + 8) * 200


def bench(out, *extra, **kw) -> subprocess.Popen:
    return subprocess.Popen([console_script("po4ao"), "bench", *SHORT, *extra, "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        pytest.fail(f"po4ao bench did not finish within {timeout} s:\n{out}\n{err}")
    return proc.returncode, out, err


def wait_for(read, proc: subprocess.Popen, timeout: float):
    """read()'s first value that is not None, or None once `proc` has exited or `timeout` [s] passed.
    Between reads it waits on the process itself (0.2 s), so an exiting bench ends the wait at once."""
    deadline = time.monotonic() + timeout
    while (value := read()) is None and proc.poll() is None and time.monotonic() < deadline:
        try:
            proc.wait(timeout=0.2)
        except subprocess.TimeoutExpired:
            pass
    return value


def _cells(md: str, row: str) -> list[str]:
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {row}"))
    return [c.strip() for c in line.strip("|").split("|")]


@pytest.mark.slow
def test_bench_on_tiny_interrupts_resumes_and_fills_the_table(tmp_path):
    out = tmp_path / "bench"
    run_dir = out / "tiny-seed1"
    # Ctrl-C once the first controller's services are up: exit 130, every child stopped
    proc = bench(out)

    def integrator_children() -> dict | None:
        try:
            children = json.loads((run_dir / "run.json").read_text())["phases"]["integrator"]["children"]
        except (OSError, ValueError, KeyError):
            return None
        return children or None  # the integrator runs in the plant's process (--in-plant): its one child

    children = wait_for(integrator_children, proc, 180)
    assert children is not None, finish(proc, 5)
    proc.send_signal(signal.SIGINT)
    rc, _, err = finish(proc, 60)
    assert rc == 130, err[-3000:]
    assert f"resume with --out {out}" in err
    for child in children.values():
        with pytest.raises(ProcessLookupError):
            os.kill(child["pid"], 0)

    # the same command again: resumes, runs everything, writes the bench folder
    rc, stdout, err = finish(bench(out), 600)
    assert rc == 0, err[-4000:]
    assert "resuming" in err and f"bench: {out / 'bench.md'}" in stdout
    for name in ("bench.json", "bench.md", "figures/modes-tiny.png", "figures/summary.png", "tiny-seed1/summary.json",
                 "tiny-seed1/report.md", *(f"tiny-seed1/telemetry/{lb}.h5" for lb in LABELS)):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for fig in re.findall(r"\]\((figures/[^)]+\.png)\)", (out / "bench.md").read_text()):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig

    summary = json.loads((run_dir / "summary.json").read_text())
    assert set(LABELS) <= set(summary["controllers"])
    assert summary["frames"] == FRAMES and summary["stats_from"] == EVAL_FROM
    t = json.loads((out / "bench.json").read_text())["scenarios"]["tiny"]
    assert list(t["rows"]) == CONTROLLERS and t["seeds"] == [1]
    oracle = summary["oracle_nm_rms"]
    per = summary["controllers"]
    for row, e in t["rows"].items():
        label = e["label"][0]
        r = e["residual_nm_rms"]["mean"]
        assert r == pytest.approx(per[label]["residual_nm_rms"]) and oracle < r < summary["open_loop_nm_rms"], row
        assert 0 < e["strehl_1450"]["mean"] <= 1 and e["variance_ratio_best_linear"]["mean"] >= 0, row
        for key in ("variance_ratio_best_linear", "gap_closed_integrator", "gap_closed_best_linear", "strehl_ratio_integrator"):
            assert e[key]["mean"] is not None, (row, key)
    best = t["best_linear"][0]
    assert best in LABELS[:4]
    assert min(per[lb]["residual_nm_rms"] for lb in LABELS[:4]) == pytest.approx(per[best]["residual_nm_rms"])
    assert t["rows"]["integrator"]["gap_closed_integrator"]["mean"] == pytest.approx(0.0, abs=1e-12)
    for row in CONTROLLERS[:4]:  # no linear controller below the best one; the best at 1
        ratio = t["rows"][row]["variance_ratio_best_linear"]["mean"]
        assert ratio >= 1 - 1e-12 and (t["rows"][row]["label"][0] != best or ratio == pytest.approx(1.0)), row
    ftb = t["rows"]["po4ao"]["frames_to_beat"]["values"][0]
    assert ftb is None or 0 <= ftb < FRAMES
    md = (out / "bench.md").read_text()
    po4ao = _cells(md, "po4ao")
    assert len(po4ao) == len(_cells(md, "controller")) == 9 and all(c and c != "-" for c in po4ao), po4ao
    for row in ("integrator", "best-gain", "modal-gains", "predictive"):
        assert all(c and c != "-" for i, c in enumerate(_cells(md, row)) if i not in (6, 8)), row  # 6, 8: PO4AO's

    # and once more: the finished run folder is not rerun
    before = {lb: (run_dir / "telemetry" / f"{lb}.h5").stat().st_mtime_ns for lb in LABELS}
    rc, _, err = finish(bench(out), 120)
    assert rc == 0, err[-3000:]
    assert "not rerun" in err
    assert {lb: (run_dir / "telemetry" / f"{lb}.h5").stat().st_mtime_ns for lb in LABELS} == before

    # PO4AO with another option on the same baselines: the linear phases are taken, not run
    other = tmp_path / "ema"
    rc, _, err = finish(bench(other, "--linear-from", str(out), "--set", "po4ao.policy_ema=0.5"), 300)
    assert rc == 0, err[-3000:]
    record = json.loads((other / "tiny-seed1" / "run.json").read_text())["phases"]
    for lb in LABELS[:4]:
        assert record[lb]["reused_from"] == str(run_dir), lb
        assert (other / "tiny-seed1" / "telemetry" / f"{lb}.h5").stat().st_ino == (run_dir / "telemetry" / f"{lb}.h5").stat().st_ino
    assert "reused_from" not in record["po4ao"] and record["po4ao"]["exits"]
    assert "policy_ema = 0.5" in (other / "tiny-seed1" / "config.toml").read_text()
    u = json.loads((other / "bench.json").read_text())["scenarios"]["tiny"]
    for row in CONTROLLERS[:4]:
        assert u["rows"][row]["residual_nm_rms"] == t["rows"][row]["residual_nm_rms"], row
    assert u["rows"]["po4ao"]["residual_nm_rms"]["mean"] is not None
    # a change the linear controllers see is refused before anything runs
    rc, _, err = finish(bench(tmp_path / "refused", "--linear-from", str(out), "--set", "atmosphere.L0_m=10.0"), 60)
    assert rc == 2 and "differs beyond PO4AO's options (in atmosphere.L0_m)" in err, err[-2000:]
