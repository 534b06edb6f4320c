"""The plant as a real process: a test peer plays the actor over loopback Zenoh."""

from __future__ import annotations

import json

import msgpack
import numpy as np

from po4ao.common.control.integrator import Integrator
from po4ao.common.telemetry import read
from po4ao.common.transport import messages as m
from po4ao.common.transport.keys import Keys

FRAMES = 400
BAD_VALUE = 0.7734  # never produced by the integrator below: shows whether a bad command reached the DM


def _bad_commands(loop: str, frame: int, n_act: int, session: str) -> list[tuple[str, bytes]]:
    good = np.full(n_act, BAD_VALUE, np.float32)
    ok = m.encode(m.Cmd(loop=loop, session=session, frame=frame, command=good, policy_version=0, controller="fuzz"))
    raw = msgpack.unpackb(ok, raw=False)

    def variant(**changes) -> bytes:
        d = dict(raw)
        d.update(changes)
        return msgpack.packb(d, use_bin_type=True)

    arr = raw["command"]
    return [
        ("schema", variant(schema="po4ao.Obs")),
        ("version", variant(version=99)),
        ("shape", variant(command={**arr, "shape": [n_act - 1], "data": arr["data"][:-4]})),
        ("dtype", variant(command={"dtype": "<f8", "shape": [n_act], "data": good.astype("<f8").tobytes()})),
        ("nonfinite", variant(command={**arr, "data": np.where(np.arange(n_act) == 3, np.nan, good).astype("<f4").tobytes()})),
        ("nonfinite", variant(command={**arr, "data": np.full(n_act, np.inf, "<f4").tobytes()})),
        ("loop", variant(loop="someone-else")),
        ("msgpack", b"\x93\x01\x02"),
        # well-formed, but naming no session that holds an actor token of the loop
        ("publisher", variant(session="")),
        ("publisher", variant(session="abc123")),
    ]


def test_plant_process_serves_obs_takes_cmds_and_rejects_bad_ones(services, client_bus, loop_name, plant_endpoint, tmp_path):
    out = tmp_path / "run"
    # every frame must be answered by this test's client, which a loaded machine may pause for a
    # second or more: the plant waits up to 30 s for each command before its safe mode takes the frame
    plant = services("plant", ["po4ao-plant", "--scenario", "tiny", "--loop", loop_name, "--listen", plant_endpoint,
                               "--frames", str(FRAMES), "--wait-actor", "60", "--out", str(out),
                               "--set", "plant.cmd_timeout_s=30"])
    bus = client_bus("actor")
    k = Keys(loop_name)
    obs_sub = bus.subscribe(k.obs, kind="fifo")
    status_sub = bus.subscribe(k.status("plant"), kind="fifo")
    cmd_pub = bus.publisher(k.cmd, kind="latest")
    assert bus.wait_alive(k.alive("plant"), timeout_s=60), plant.output()

    cal = []
    for _ in range(50):
        cal = bus.get(k.calibration, timeout_s=2.0)
        if cal:
            break
    calibration = m.decode(cal[0], m.Calibration, loop=loop_name)
    n_act = int(calibration.mask.sum())
    assert n_act == 69 and calibration.n_controlled == 60 and calibration.delay_frames == 2

    bus.liveliness_token(k.alive_token("actor", bus.zid))  # the plant starts frame 0 once an actor is alive
    integ = Integrator(n_act, 0.4, 0.99)
    frames_seen, expected_rejections = [], {}
    for _ in range(FRAMES):
        sample = obs_sub.recv(timeout_s=30)
        assert sample is not None, plant.output()
        obs = m.decode(sample.payload, m.Obs, loop=loop_name, n_act=n_act)
        frames_seen.append(obs.frame)
        if obs.frame % 50 == 10:  # a burst of malformed commands before the good one
            for reason, payload in _bad_commands(loop_name, obs.frame, n_act, bus.zid):
                cmd_pub.put(payload)
                expected_rejections[reason] = expected_rejections.get(reason, 0) + 1
        v = integ.step(np.asarray(obs.obs, float))
        cmd_pub.put(m.encode(m.Cmd(loop=loop_name, session=bus.zid, seq=obs.frame, frame=obs.frame, command=v.astype(np.float32),
                                   policy_version=0, controller="integrator")))
    assert plant.wait(60) == 0, plant.output()
    assert frames_seen == list(range(FRAMES))  # lockstep: every frame, in order, none lost

    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == FRAMES and summary["cmd_frames"] == FRAMES and summary["safe_mode_frames"] == 0
    for reason, n in expected_rejections.items():
        assert summary[f"rejected_cmds_{reason}"] == n, (reason, summary)
    assert summary["rejected_cmds"] == sum(expected_rejections.values())
    assert summary["residual_nm_rms"] < 0.3 * summary["open_loop_nm_rms"]

    tm = read(out / "telemetry.h5")["plant"]
    assert tm["command"].shape == (FRAMES, n_act)
    assert not np.any(np.isclose(tm["command"], BAD_VALUE)), "a rejected command reached the DM"
    assert np.all(np.isfinite(tm["command"])) and tm["safe_mode"].sum() == 0

    statuses = []
    while (s := status_sub.try_recv()) is not None:
        statuses.append(m.decode(s.payload, m.Status, loop=loop_name))
    assert statuses and statuses[-1].state == "stopped"
    assert statuses[-1].counters["rejected_cmds"] == sum(expected_rejections.values())


def test_plant_without_actor_runs_its_integrator_in_safe_mode(services, client_bus, loop_name, plant_endpoint, tmp_path):
    plant = services("plant", ["po4ao-plant", "--scenario", "tiny", "--loop", loop_name, "--listen", plant_endpoint,
                               "--frames", "200", "--wait-actor", "0", "--summary-json", str(tmp_path / "s.json")])
    assert plant.wait(120) == 0, plant.output()
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["safe_mode_frames"] == 200 and summary["residual_nm_rms"] < 0.5 * summary["open_loop_nm_rms"]
    assert "safe mode" in plant.output()


def test_realtime_plant_ticks_on_the_clock_and_reports_drops_and_latency(services, client_bus, loop_name, plant_endpoint, tmp_path):
    """Realtime at 500 Hz with a test peer answering every Obs: every tick is accounted for (actor
    command, held command = dropped, or safe mode) and the obs -> cmd latency is reported."""
    frames = 1000
    bus = client_bus("actor")
    k = Keys(loop_name)
    obs_sub = bus.subscribe(k.obs, kind="latest", size=4)
    cmd_pub = bus.publisher(k.cmd, kind="latest")
    bus.liveliness_token(k.alive_token("actor", bus.zid))
    plant = services("plant", ["po4ao-plant", "--scenario", "tiny", "--set", "plant.mode=\"realtime\"", "--loop", loop_name, "--listen", plant_endpoint,
                               "--frames", str(frames), "--summary-json", str(tmp_path / "s.json")])
    assert bus.wait_alive(k.alive("plant"), timeout_s=60), plant.output()
    integ = Integrator(69, 0.4, 0.99)
    while plant.proc.poll() is None:
        sample = obs_sub.recv(timeout_s=0.5)
        if sample is None:
            continue
        obs = m.decode(sample.payload, m.Obs, loop=loop_name, n_act=69)
        v = integ.step(np.asarray(obs.obs, float))
        cmd_pub.put(m.encode(m.Cmd(loop=loop_name, session=bus.zid, frame=obs.frame, command=v.astype(np.float32),
                                   policy_version=0, controller="integrator")))
    assert plant.wait(30) == 0, plant.output()
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["frames"] == frames and s["mode"] == "realtime"
    # each tick is one of: the actor's command, the last one held, safe mode; a live actor's missed
    # tick is dropped whether it was held or (past the timeout) in safe mode
    assert s["cmd_frames"] + s["held_frames"] + s["safe_mode_frames"] == frames
    assert s["held_frames"] <= s["dropped_frames"] <= s["held_frames"] + s["safe_mode_frames"]
    assert s["cmd_frames"] > frames // 2
    assert 0 < s["latency_us_p50"] <= s["latency_us_p99"]
    assert s["frames_per_s"] < 600  # paced by the 500 Hz clock, not free-running (tiny simulates ~4000 frames/s)
