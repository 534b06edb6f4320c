"""`po4ao run` and `po4ao up` as a user runs them: real supervisor, real service processes over Zenoh.

- a whole tiny experiment: every file of the run folder, and summary.json equal to the numbers
  recomputed here from the telemetry files with h5py and numpy alone;
- two runs at once on one Zenoh network (a shared router) under different loop names: each sees
  only its own messages;
- a child killed mid-run: the supervisor exits non-zero within seconds and names it;
- `po4ao up` brings the services up for a client and Ctrl-C stops them cleanly.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from po4ao.common.config import BusConfig, from_toml
from po4ao.common.rerun_log import entity_rows
from po4ao.common.transport.bus import Bus, endpoint, free_port
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Obs, decode
from po4ao.common.transport.status_link import wait_status
from po4ao.compose.children import console_script
from po4ao.plant.service import RERUN_COLUMNS, RERUN_IMAGE_EVERY, RERUN_PSF_EVERY

SHORT = ["--scenario", "tiny", "--set", "po4ao.episode_frames=200", "--set", "po4ao.warmup_episodes=3",
         "--set", "po4ao.pretrain_cycles=2", "--train-episodes", "10", "--eval-episodes", "3", "--no-progress"]
FRAMES, EVAL_FROM = (3 + 10 + 3) * 200, (3 + 10) * 200


def po4ao(args: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen([console_script("po4ao"), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        pytest.fail(f"po4ao did not finish within {timeout} s:\n{out}\n{err}")
    return proc.returncode, out, err


def recompute(path: Path) -> dict:
    """The figures of merit of one controller straight from its HDF5 file (no po4ao code)."""
    with h5py.File(path, "r") as f:
        p = f["plant"]
        w = int(p.attrs["stats_from"])
        le, dl = p["long_exposure"][()], p["diffraction_limited"][()]
        res, orc = p["residual_nm"][w:].astype(float), p["oracle_nm"][w:].astype(float)
        modes = p["residual_modes_nm"][w:].astype(float)
        assert p["frame"][0] == 0 and p["frame"][-1] == len(p["frame"]) - 1
        return {"strehl_1450": float(le.max() / dl.max()), "peak_intensity": float(le.max()),
                "residual_nm_rms": float(np.sqrt(np.mean(res**2))), "oracle_nm_rms": float(np.sqrt(np.mean(orc**2))),
                "modal_variance": np.mean(modes**2, axis=0), "frames": len(p["frame"]), "stats_from": w,
                "safe_mode_frames": int(p["safe_mode"][()].sum()), "policy_version": p["policy_version"][()],
                "config": from_toml(f.attrs["config_toml"])}


def test_po4ao_run_writes_the_run_folder_and_its_numbers_are_the_telemetry(tmp_path):
    out = tmp_path / "run"
    rc, stdout, stderr = finish(po4ao(["run", *SHORT, "--gain-scan", "0.6", "--out", str(out)]), 600)
    assert rc == 0, stderr[-4000:]
    assert f"report: {out / 'report.md'}" in stdout

    labels = ("integrator", "integrator-g0.60", "po4ao")
    over_bus = ("po4ao",)  # the integrators ran in the plant's process (--in-plant, the default): no actor
    expected = ["config.toml", "run.json", "summary.json", "report.md"]
    expected += [f"telemetry/{lb}.h5" for lb in labels]
    expected += [f"services/plant-{lb}.json" for lb in labels] + [f"logs/plant-{lb}.log" for lb in labels]
    expected += [f"services/actor-{lb}.json" for lb in over_bus] + ["services/learner-po4ao.json"]
    expected += [f"logs/actor-{lb}.log" for lb in over_bus] + ["logs/learner-po4ao.log"]
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    figures = re.findall(r"\]\((figures/[^)]+\.png)\)", report)
    assert len(figures) >= 5
    for fig in figures:
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig

    summary = json.loads((out / "summary.json").read_text())
    got = {lb: recompute(out / "telemetry" / f"{lb}.h5") for lb in labels}
    for lb in labels:
        c, r = summary["controllers"][lb], got[lb]
        assert r["frames"] == FRAMES and r["stats_from"] == EVAL_FROM and r["safe_mode_frames"] == 0
        for key in ("strehl_1450", "peak_intensity", "residual_nm_rms"):
            assert c[key] == pytest.approx(r[key], rel=1e-6), (lb, key)
        np.testing.assert_allclose(c["modal_variance"], r["modal_variance"], rtol=1e-6)
        assert c["answered_frames"] == FRAMES and c["dropped_frames"] == 0, lb
        if lb not in over_bus:  # no bus, no latency
            assert "latency_us_p50" not in c and not (out / "services" / f"actor-{lb}.json").exists(), lb
            continue
        for key in ("latency_us_p50", "latency_us_p99", "dropped_frames", "window_latency_us_p99"):
            assert key in c, (lb, key)
        # the timing window is the evaluation window: every frame of it answered in lockstep
        assert c["window_frames"] == FRAMES - EVAL_FROM and c["window_dropped_frames"] == 0
        assert c["window_latency_us_p50"] <= c["window_latency_us_p99"] <= c["window_latency_us_max"]
    # identical turbulence, and the gains each integrator really ran with
    assert got["integrator"]["oracle_nm_rms"] == pytest.approx(got["po4ao"]["oracle_nm_rms"], rel=1e-6)
    assert summary["oracle_nm_rms"] == pytest.approx(got["integrator"]["oracle_nm_rms"], rel=1e-6)
    run = json.loads((out / "run.json").read_text())
    assert run["phases"]["integrator"]["gain"] == 0.4 and run["phases"]["integrator-g0.60"]["gain"] == 0.6
    assert [lb for lb in labels if run["phases"][lb]["in_plant"]] == ["integrator", "integrator-g0.60"]
    for lb in labels:
        assert got[lb]["config"].plant.seed == got["integrator"]["config"].plant.seed
    # the comparisons, from the recomputed numbers
    i, p = got["integrator"], got["po4ao"]
    assert summary["strehl_ratio"] == pytest.approx(p["strehl_1450"] / i["strehl_1450"], rel=1e-6)
    assert summary["relative_peak_intensity"] == pytest.approx(i["peak_intensity"] / p["peak_intensity"], rel=1e-6)
    gap = (i["residual_nm_rms"] ** 2 - p["residual_nm_rms"] ** 2) / (i["residual_nm_rms"] ** 2 - i["oracle_nm_rms"] ** 2)
    assert summary["gap_closed"] == pytest.approx(gap, rel=1e-6, abs=1e-9)
    # PO4AO really ran: warm-up, then the learned policy in the loop; the learner's curve is in its summary
    assert np.all(p["policy_version"][:600] == 0) and p["policy_version"].max() >= 1
    learner = json.loads((out / "services" / "learner-po4ao.json").read_text())
    assert learner["history"] and learner["seq_gaps"] == 0

    # the rerun recording: all three services of every phase over the bus in one recording, every
    # entity with one row per frame (per image period, per training cycle); the in-plant phases send none
    from rerun.chunk import RrdReader

    recordings = RrdReader(str(out / "recording.rrd")).recordings()
    assert [r.recording_id for r in recordings] == [run["loop"]]
    rows = entity_rows(out / "recording.rrd")
    assert not any(e.startswith("/integrator") for e in rows)
    for lb in over_bus:
        for name in RERUN_COLUMNS:
            assert rows[f"/{lb}/plant/{name}"] == FRAMES, (lb, name)
        for name in ("residual_map", "dm_command", "wfs"):
            assert rows[f"/{lb}/plant/{name}"] == FRAMES // RERUN_IMAGE_EVERY, (lb, name)
        assert rows[f"/{lb}/plant/psf_long"] == FRAMES // RERUN_PSF_EVERY
        for name in ("latency_us", "jitter_us", "step_us", "policy_version", "po4ao_in_loop", "warmup"):
            assert rows[f"/{lb}/actor/{name}"] == FRAMES, (lb, name)
    for name in ("dynamics_loss", "policy_loss", "cycle_s", "replay_frames", "data_age_s", "version"):
        assert rows[f"/po4ao/learner/{name}"] == len(learner["history"]), name
    assert not any("/learner/" in e for e in rows if not e.startswith("/po4ao/"))  # integrators train nothing


def test_two_runs_on_one_network_never_see_each_others_messages(tmp_path):
    router_ep = endpoint(free_port())
    seen: dict[str, set[str]] = {}
    lock = threading.Lock()
    with Bus(BusConfig(loop="router", mode="router", listen=[router_ep]), role="client") as router:
        def on_any(sample) -> None:
            with lock:
                loop = str(sample.key).split("/")[1]
                seen.setdefault(loop, set()).add(str(sample.key).split("/", 2)[2])

        router.subscribe_callback("po4ao/**", on_any)
        runs = {name: po4ao(["run", *SHORT, "--skip-integrator", "--loop", name, "--connect", router_ep,
                             "--out", str(tmp_path / name)]) for name in ("iso-a", "iso-b")}
        results = {name: finish(proc, 600) for name, proc in runs.items()}
    for name, (rc, _, err) in results.items():
        assert rc == 0, f"{name}: {err[-4000:]}"
    assert {"iso-a", "iso-b"} <= set(seen), seen  # both loops' traffic crossed the one router
    for name in ("iso-a", "iso-b"):
        assert {"plant/obs", "actor/cmd", "actor/replay", "learner/policy"} <= seen[name]
        svc = tmp_path / name / "services"
        plant = json.loads((svc / "plant-po4ao.json").read_text())
        actor = json.loads((svc / "actor-po4ao.json").read_text())
        learner = json.loads((svc / "learner-po4ao.json").read_text())
        # every frame answered by its own actor, nothing foreign received, replay one to one
        assert plant["cmd_frames"] == FRAMES and plant["rejected_cmds"] == 0 and plant["stale_cmds"] == 0
        assert actor["rejected_obs"] == 0 and actor["stale_obs"] == 0 and actor["frames"] == FRAMES
        assert actor["rejected_weights"] == 0 and actor["weights_refused"] == 0
        assert learner["rejected_chunks"] == 0 and learner["seq_gaps"] == 0
        assert learner["replay_chunks"] == actor["replay_chunks"] == FRAMES // 200


@pytest.mark.parametrize("victim", ["actor", "learner"])
def test_killing_a_child_stops_the_run_and_names_it(tmp_path, victim):
    out, router_ep, loop = tmp_path / "run", endpoint(free_port()), f"kill-{victim}"
    with Bus(BusConfig(loop=loop, mode="router", listen=[router_ep]), role="client") as bus:
        proc = po4ao(["run", *SHORT[:-5], "--train-episodes", "200", "--eval-episodes", "3", "--no-progress",
                      "--skip-integrator", "--loop", loop, "--connect", router_ep, "--out", str(out)])
        # the loop is running: the plant reports frames answered by the actor
        running = wait_status(bus, Keys(loop), "plant", lambda st: st.counters.get("cmd_frames", 0) >= 200, 180)
        if running is None:
            rc, _, err = finish(proc, 5)  # (fails itself if po4ao still runs: it is stopped first)
            pytest.fail(f"no plant status with frames answered; po4ao exited {rc}: {err[-3000:]}")
        pid = json.loads((out / "run.json").read_text())["phases"]["po4ao"]["children"][victim]["pid"]
        os.kill(pid, signal.SIGKILL)
        rc, _, err = finish(proc, 60)
    assert rc == 1, err
    assert f"{victim} (pid {pid}) killed by SIGKILL" in err
    # and nothing is left running
    for child in json.loads((out / "run.json").read_text())["phases"]["po4ao"]["children"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(child["pid"], 0)


def test_po4ao_up_serves_a_client_and_stops_on_ctrl_c(tmp_path):
    ep, loop = endpoint(free_port()), "up-test"
    proc = po4ao(["up", "--scenario", "tiny", "--controller", "integrator", "--listen", ep, "--loop", loop,
                  "--out", str(tmp_path)])
    ready: list[str] = []
    reader = threading.Thread(target=lambda: ready.append(proc.stdout.readline()), daemon=True)
    reader.start()  # po4ao up prints its line once it has seen every service's token
    try:
        with Bus(BusConfig(loop=loop, connect=[ep]), role="client") as bus:
            k = Keys(loop)
            assert bus.wait_alive(k.alive("plant"), timeout_s=120) and bus.wait_alive(k.alive_any("actor"), timeout_s=120)
            sub = bus.subscribe(k.obs, kind="latest", size=8)
            frames = []
            deadline = time.monotonic() + 60
            while len(frames) < 20 and time.monotonic() < deadline:
                s = sub.recv(timeout_s=1.0)
                if s is not None:
                    frames.append(decode(s.payload, Obs, loop=loop, n_act=69).frame)
            assert len(frames) == 20 and frames == sorted(frames)
        reader.join(120)
    finally:
        proc.send_signal(signal.SIGINT)
    rc, stdout, err = finish(proc, 60)
    assert rc == 0, err
    assert ready and f"--connect {ep} --loop {loop}" in ready[0]
    plant = json.loads((tmp_path / "plant.json").read_text())
    assert plant["cmd_frames"] >= 20 and plant["rejected_cmds"] == 0
