"""Faults with real processes (issue 6): fuzzed messages on every subscribed key, a foreign
publisher on the command key, the actor and the learner killed and restarted."""

from __future__ import annotations

import json
import signal
import time

import h5py
import msgpack
import numpy as np
import pytest

from po4ao.common.geometry import DMGeometry
from po4ao.common.keys import Keys
from po4ao.common.messages import Cmd, Obs, PolicyWeights, ReplayChunk, Status, decode, encode
from po4ao.common.networks import Policy, make_arch, policy_tensors

TINY = ["--scenario", "tiny", "--set", "po4ao.episode_frames=200", "--set", "po4ao.warmup_episodes=2",
        "--set", "po4ao.pretrain_cycles=1", "--set", "plant.cmd_timeout_s=0.3"]
N_ACT = 69
MARKER = 0.4321  # a value only the fuzzer's arrays carry
PER_KEY = 2500  # x 4 keys = 10 000 messages


def _mutations(valid: bytes, array_field: str, rng: np.random.Generator, extra: list[bytes] = ()) -> list[bytes]:
    """Malformed variants of one valid message: random bytes, truncated msgpack, wrong schema,
    version, loop, missing field, wrong shape and dtype, NaN, Inf, a huge declared array."""
    base = msgpack.unpackb(valid)

    def edit(**changes) -> bytes:
        d = dict(base)
        d.update(changes)
        return msgpack.packb(d)

    def array(shape, dtype="<f4", fill=MARKER) -> dict:
        return {"dtype": dtype, "shape": list(shape), "data": np.full(shape, fill, np.dtype(dtype)).tobytes()}

    shape = base[array_field]["shape"]
    out = [
        rng.bytes(int(rng.integers(1, 400))),
        valid[: int(rng.integers(1, len(valid) - 1))],
        edit(schema="po4ao.Nope"),
        edit(version=99),
        edit(loop="another-loop"),
        msgpack.packb({k: v for k, v in base.items() if k != array_field}),
        edit(**{array_field: array([*shape[:-1], shape[-1] + 1])}),
        edit(**{array_field: array(shape, "<f8")}),
        edit(**{array_field: array(shape, fill=np.nan)}),
        edit(**{array_field: array(shape, fill=np.inf)}),
        edit(**{array_field: {"dtype": "<f4", "shape": [10**9, N_ACT], "data": b"\0" * 64}}),
        *extra,
    ]
    return out


def _fuzz(pub, variants: list[bytes], n: int, rng: np.random.Generator, pause_s: float) -> None:
    time.sleep(0.5)  # a just-declared publisher's routes take a moment to reach the subscribers
    for i in range(n):
        pub.put(variants[int(rng.integers(len(variants)))])
        if pause_s:
            time.sleep(pause_s)


def _wait_status(bus, keys: Keys, service: str, pred, timeout_s: float):
    sub = bus.subscribe(keys.status(service), kind="latest", size=16)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            s = sub.recv(timeout_s=0.5)
            if s is not None:
                st = decode(s.payload, Status, loop=keys.loop)
                if pred(st):
                    return st
        return None
    finally:
        sub.close()


def test_ten_thousand_fuzzed_messages_reach_neither_the_dm_nor_the_replay(services, client_bus, loop_name, plant_endpoint, tmp_path):
    rng = np.random.default_rng(5)
    frames = 8000  # paced at 500 Hz: 16 s of loop for the fuzzing of the command, replay and policy keys
    common = [*TINY, "--loop", loop_name]
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--frames", str(frames), "--set", "plant.paced=true",
                               "--telemetry", str(tmp_path / "t.h5"), "--summary-json", str(tmp_path / "plant.json")])
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu",
                                   "--summary-json", str(tmp_path / "learner.json")])
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--wait-learner", "60",
                               "--summary-json", str(tmp_path / "actor.json")])
    bus = client_bus("client")
    k = Keys(loop_name)
    assert bus.wait_alive(k.alive_any("actor"), timeout_s=120) and bus.wait_alive(k.alive_any("learner"), timeout_s=120)

    mask = DMGeometry(9, N_ACT).mask
    cmd = encode(Cmd(loop=loop_name, seq=0, frame=10, command=np.full(N_ACT, MARKER, np.float32), policy_version=0, controller="x"))
    chunk = encode(ReplayChunk(loop=loop_name, seq=10**6, episode=0, first_frame=0, obs=np.full((200, N_ACT), MARKER, np.float32),
                               actions=np.full((200, N_ACT), MARKER, np.float32), warmup=True, policy_version=0))
    arch = make_arch(mask, 16, 32, 3.0)
    policy = Policy(arch, np.eye(N_ACT))
    tensors = policy_tensors(policy)
    old = encode(PolicyWeights(loop=loop_name, seq=0, policy_version=1, arch=arch, tensors=tensors))
    other_arch = encode(PolicyWeights(loop=loop_name, seq=0, policy_version=10**6,
                                      arch={**arch, "filters": 8}, tensors=policy_tensors(Policy({**arch, "filters": 8}, np.eye(N_ACT)))))
    weights_base = msgpack.unpackb(old)
    nan_weights = msgpack.packb({**weights_base, "tensors": {**weights_base["tensors"], "net.0.bias": {
        "dtype": "<f4", "shape": [32], "data": np.full(32, np.nan, np.float32).tobytes()}}})

    # during the loop: the command key (a foreign publisher), the replay key, the policy key
    # reliable publishers (BLOCK) for the fuzz of the latest-value keys too: a DROP publisher may
    # shed samples under load, and then the counts could not be compared
    cmd_pub = bus.publisher(k.cmd, kind="reliable")
    _fuzz(cmd_pub, [cmd, *_mutations(cmd, "command", rng)], PER_KEY, rng, 0.002)
    replay_pub = bus.publisher(k.replay, kind="reliable")
    _fuzz(replay_pub, _mutations(chunk, "obs", rng), PER_KEY, rng, 0.0)
    policy_pub = bus.publisher(k.policy, kind="reliable")
    # 'old' is version 1: refused once the actor has taken the learner's first policy; sent only then
    assert _wait_status(bus, k, "actor", lambda st: st.counters.get("weights_offered", 0) >= 1, 120) is not None
    _fuzz(policy_pub, [old, other_arch, nan_weights, b"\x93\x01", old[:50]], PER_KEY, rng, 0.0005)
    assert plant.wait(300) == 0, plant.output()[-3000:]

    # the loop is over: the idle actor takes every observation it is sent, one by one
    before = _wait_status(bus, k, "actor", lambda st: True, 10)
    # a stale frame: 50 frames back (an Obs more than RESTART_FRAMES back is, by design, a restarted plant)
    obs = encode(Obs(loop=loop_name, seq=0, t_ns=0, frame=frames - 50, obs=np.full(N_ACT, MARKER, np.float32),
                     residual_nm=1.0, safe_mode=False))
    _fuzz(bus.publisher(k.obs, kind="reliable"), [obs, *_mutations(obs, "obs", rng)], PER_KEY, rng, 0.002)
    time.sleep(1.0)
    assert actor.stop() == 0, actor.output()[-3000:]
    assert learner.stop() == 0, learner.output()[-3000:]

    p = json.loads((tmp_path / "plant.json").read_text())
    a = json.loads((tmp_path / "actor.json").read_text())
    lr = json.loads((tmp_path / "learner.json").read_text())
    # every fuzzed message is accounted for, under its reason
    assert p["rejected_cmds"] == p["rejected_publisher"] == PER_KEY
    assert p["cmd_frames"] == frames and p["safe_mode_frames"] == 0
    assert lr["rejected_chunks"] == PER_KEY and lr["replay_chunks"] == a["replay_chunks"] and lr["seq_gaps"] == 0
    assert a["rejected_weights"] + a["weights_refused"] + a["weights_superseded"] == PER_KEY
    skipped_before = int(before.counters.get("skipped_obs", 0)) if before else 0
    assert a["rejected_obs"] + a["stale_obs"] + a["skipped_obs"] - skipped_before == PER_KEY
    assert a["stale_obs"] > 0 and a["frames"] == frames  # the valid-but-stale ones were never answered
    # nothing reached the DM
    with h5py.File(tmp_path / "t.h5") as f:
        applied = f["plant/command"][()]
    assert applied.shape == (frames, N_ACT) and not np.any(np.isclose(applied, MARKER, atol=1e-6))


def test_actor_killed_plant_keeps_the_loop_closed_and_a_new_actor_takes_over(services, client_bus, loop_name, plant_endpoint, tmp_path):
    common = [*TINY, "--loop", loop_name]
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--set", "plant.paced=true",
                               "--telemetry", str(tmp_path / "t.h5"), "--summary-json", str(tmp_path / "plant.json")])
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu"])
    actor1 = services("actor1", ["po4ao-actor", *common, "--connect", plant_endpoint, "--wait-learner", "60"])
    bus = client_bus("client")
    k = Keys(loop_name)
    # wait for the learner's first policy, then kill the actor
    assert _wait_status(bus, k, "learner", lambda st: st.counters.get("policy_version", 0) >= 1, 180) is not None
    actor1.proc.send_signal(signal.SIGKILL)
    actor1.wait(10)
    st = _wait_status(bus, k, "plant", lambda st: st.state == "safe_mode", 30)
    assert st is not None, plant.output()[-3000:]
    frames_in_safe = st.counters["frames"]
    # the loop stays closed on the plant's integrator
    st2 = _wait_status(bus, k, "plant", lambda s: s.counters["frames"] > frames_in_safe + 200, 30)
    assert st2 is not None and st2.state == "safe_mode" and st2.counters["residual_nm"] < 200
    actor2 = services("actor2", ["po4ao-actor", *common, "--connect", plant_endpoint, "--summary-json", str(tmp_path / "actor2.json")])
    st3 = _wait_status(bus, k, "plant", lambda s: s.state == "running" and s.counters["cmd_frames"] > 0, 120)
    assert st3 is not None, plant.output()[-3000:]
    time.sleep(2.0)
    assert actor2.stop() == 0
    a2 = json.loads((tmp_path / "actor2.json").read_text())
    assert a2["weights_from_query"] >= 1 and a2["frames"] > 0  # it fetched the learner's latest weights
    learner.stop()
    assert plant.stop() == 0  # SIGTERM: a clean stop, the telemetry complete and readable
    p = json.loads((tmp_path / "plant.json").read_text())
    assert p["safe_mode_frames"] > 0 and p["cmd_frames"] > 0
    with h5py.File(tmp_path / "t.h5") as f:
        safe = f["plant/safe_mode"][()]
        assert len(safe) == p["frames"] == len(f["plant/command"])
    assert safe.sum() == p["safe_mode_frames"]
    first_safe = int(np.argmax(safe))
    assert first_safe > 0 and not safe[:first_safe].any()  # the first actor until it was killed
    assert not safe[first_safe:].all()  # then the new actor took over again (until it was stopped)


def test_learner_killed_actor_keeps_control_and_a_restarted_learner_resumes(services, client_bus, loop_name, plant_endpoint, tmp_path):
    common = [*TINY, "--loop", loop_name]
    ckpt = tmp_path / "learner.ckpt"
    services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--set", "plant.paced=true",
                       "--summary-json", str(tmp_path / "plant.json")])
    learner_args = ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu", "--checkpoint", str(ckpt),
                    "--checkpoint-every", "0"]
    learner1 = services("learner1", learner_args)
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--wait-learner", "60",
                               "--summary-json", str(tmp_path / "actor.json")])
    bus = client_bus("client")
    k = Keys(loop_name)
    assert _wait_status(bus, k, "learner", lambda st: st.counters.get("policy_version", 0) >= 2, 180) is not None
    learner1.proc.send_signal(signal.SIGKILL)
    learner1.wait(10)
    v_actor = _wait_status(bus, k, "actor", lambda st: True, 10).counters["policy_version"]
    # the actor keeps controlling: frames go on, no safe mode
    f0 = _wait_status(bus, k, "plant", lambda st: True, 10).counters["frames"]
    st = _wait_status(bus, k, "plant", lambda s: s.counters["frames"] > f0 + 500, 30)
    assert st is not None and st.state == "running" and st.counters["safe_mode_frames"] == 0
    learner2 = services("learner2", [*learner_args, "--summary-json", str(tmp_path / "learner2.json")])
    st = _wait_status(bus, k, "actor", lambda s: s.counters.get("policy_version", 0) > max(v_actor, 2), 180)
    assert st is not None, learner2.output()[-3000:]
    assert learner2.stop(timeout=60) == 0  # a cycle in flight finishes first (slow on a loaded machine)
    l2 = json.loads((tmp_path / "learner2.json").read_text())
    # resumed from its checkpoint (saved after every cycle; the kill may beat the last save), and
    # numbering after the newest version the actor holds
    assert l2["resumed_version"] >= 1 and l2["policy_version"] > max(l2["resumed_version"], v_actor)
    assert actor.stop() == 0
    a = json.loads((tmp_path / "actor.json").read_text())
    # newer versions kept coming; at most the restarted learner's re-announcement of its resumed
    # version was refused (the actor had it already)
    assert a["policy_version"] > v_actor and a["rejected_weights"] == 0 and a["weights_refused"] <= 1
