"""Faults with real processes: fuzzed messages on every subscribed key, a foreign
publisher on the command key, the actor and the learner killed and restarted."""

from __future__ import annotations

import json
import re
import signal
import time

import h5py
import msgpack
import numpy as np

from po4ao.common import config
from po4ao.common.control.networks import (
    Policy,
    make_arch,
    modal_projection,
    policy_tensors,
)
from po4ao.common.geometry import DMGeometry
from po4ao.common.rerun_log import entity_rows
from po4ao.common.transport.calibration_link import fetch_calibration
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import (
    Cmd,
    Obs,
    PolicyWeights,
    ReplayChunk,
    decode,
    encode,
)
from po4ao.common.transport.status_link import wait_status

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
    assert pub.wait_matched(timeout_s=30), f"no subscriber on {pub.key}"  # a just-declared publisher's route
    for _ in range(n):
        pub.put(variants[int(rng.integers(len(variants)))])
        if pause_s:
            time.sleep(pause_s)  # paces the publisher


_wait_status = wait_status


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
                               actions=np.full((200, N_ACT), MARKER, np.float32), frames=np.arange(200),
                               flags=np.zeros(200, np.uint8), warmup=True, policy_version=0))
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
    # valid but stale, and from this test's session, which holds no plant token: refused as 'publisher'
    obs = encode(Obs(loop=loop_name, seq=0, t_ns=0, frame=frames - 50, obs=np.full(N_ACT, MARKER, np.float32),
                     residual_nm=1.0, safe_mode=False, applied_command=np.full(N_ACT, MARKER, np.float32),
                     applied_source="actor", applied_frame=frames - 51))
    _fuzz(bus.publisher(k.obs, kind="reliable"), [obs, *_mutations(obs, "obs", rng)], PER_KEY, rng, 0.002)
    skipped_before = int(before.counters.get("skipped_obs", 0)) if before else 0

    def refused(st) -> float:
        return st.counters.get("rejected_obs", 0) + st.counters.get("stale_obs", 0) + st.counters.get("skipped_obs", 0) - skipped_before

    _wait_status(bus, k, "actor", lambda st: refused(st) >= PER_KEY, 30)  # every one handled (else the count below fails)
    assert actor.stop() == 0, actor.output()[-3000:]
    assert learner.stop() == 0, learner.output()[-3000:]

    p = json.loads((tmp_path / "plant.json").read_text())
    a = json.loads((tmp_path / "actor.json").read_text())
    lr = json.loads((tmp_path / "learner.json").read_text())
    # every fuzzed message is accounted for, under its reason
    # the well-formed commands name no actor session ('publisher'); the others fail decoding first
    assert p["rejected_cmds"] == PER_KEY and 0 < p["rejected_cmds_publisher"] < PER_KEY
    assert p["cmd_frames"] == frames and p["safe_mode_frames"] == 0
    assert lr["rejected_chunks"] == PER_KEY and lr["replay_chunks"] == a["replay_chunks"] and lr["seq_gaps"] == 0
    # the fuzzed weights: rejected, refused, or superseded by a newer one waiting with them; none taken.
    # The actor offers only the newest waiting, so a learner's version may be superseded by its next one
    # too: at most the versions it received (published and from the query) less those it took
    handled = a["rejected_weights"] + a["weights_refused"] + a["weights_superseded"]
    assert PER_KEY <= handled <= PER_KEY + lr["versions_published"] + a["weights_from_query"] - a["weights_offered"], (handled, a, lr)
    assert a["rejected_obs"] + a["stale_obs"] + a["skipped_obs"] - skipped_before == PER_KEY
    assert a["rejected_obs_publisher"] > 0 and a["frames"] == frames  # the valid ones were never answered
    # nothing reached the DM
    with h5py.File(tmp_path / "t.h5") as f:
        applied = f["plant/command"][()]
    assert applied.shape == (frames, N_ACT) and not np.any(np.isclose(applied, MARKER, atol=1e-6))


def _rms_steps(command: np.ndarray) -> np.ndarray:
    """rms over the actuators of each frame-to-frame change of the DM command: row t is v_t - v_(t-1)
    (row 0: nan) [DM command units]."""
    out = np.full(len(command), np.nan)
    out[1:] = np.sqrt(np.mean(np.diff(command.astype(float), axis=0) ** 2, axis=1))
    return out


def test_actor_killed_in_the_policy_phase_a_restarted_one_resumes_the_policy_without_a_jump(
        services, client_bus, loop_name, plant_endpoint, tmp_path):
    """kill -9 of the actor while its policy is in the loop: the plant keeps the loop closed in safe
    mode; a new actor fetches the learner's latest weights and answers with the policy within 2
    episodes, with no second warm-up (the learner's warm-up buffer does not grow), and its first
    commands continue from the DM's command (no larger change than a normal frame's)."""
    ep = 200
    common = [*TINY, "--loop", loop_name]
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--set", "plant.paced=true",
                               "--telemetry", str(tmp_path / "t.h5"), "--summary-json", str(tmp_path / "plant.json")])
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu",
                                   "--summary-json", str(tmp_path / "learner.json")])
    actor1 = services("actor1", ["po4ao-actor", *common, "--connect", plant_endpoint, "--wait-learner", "60"])
    bus = client_bus("client")
    k = Keys(loop_name)
    # the policy in the loop (the actor's runner runs a version), then kill the actor
    assert _wait_status(bus, k, "actor", lambda st: st.counters.get("policy_version", 0) >= 1
                        and st.counters.get("policy_phase", 0) == 1, 180) is not None
    actor1.proc.send_signal(signal.SIGKILL)
    actor1.wait(10)
    st = _wait_status(bus, k, "plant", lambda st: st.state == "safe_mode", 30)
    assert st is not None, plant.output()[-3000:]
    frames_in_safe = st.counters["frames"]
    # the loop stays closed on the plant's integrator
    st2 = _wait_status(bus, k, "plant", lambda s: s.counters["frames"] > frames_in_safe + 200, 30)
    assert st2 is not None and st2.state == "safe_mode" and st2.counters["residual_nm"] < 200
    before = _wait_status(bus, k, "learner", lambda s: True, 10).counters
    actor2 = services("actor2", ["po4ao-actor", *common, "--connect", plant_endpoint, "--summary-json", str(tmp_path / "actor2.json")])
    st3 = _wait_status(bus, k, "plant", lambda s: s.state == "running" and s.counters["cmd_frames"] > 0, 120)
    assert st3 is not None, plant.output()[-3000:]
    # the new actor runs the loop a while: its episodes reach the learner
    after = _wait_status(bus, k, "learner", lambda s: s.counters.get("policy_episodes", 0) >= before["policy_episodes"] + 3, 120)
    assert after is not None, learner.output()[-3000:]
    assert actor2.stop() == 0
    a2 = json.loads((tmp_path / "actor2.json").read_text())
    assert a2["weights_from_query"] >= 1 and a2["frames"] > 0  # it fetched the learner's latest weights
    assert a2["resumed_version"] >= 1  # ... and went straight to the policy phase with it
    assert learner.stop(timeout=60) == 0
    lr = json.loads((tmp_path / "learner.json").read_text())
    # no second warm-up: the warm-up buffer is what the first actor gave it
    assert after.counters["warmup_episodes"] == before["warmup_episodes"] == lr["warmup_episodes"] == 2
    assert lr["policy_episodes"] >= before["policy_episodes"] + 3
    assert plant.stop() == 0  # SIGTERM: a clean stop, the telemetry complete and readable
    p = json.loads((tmp_path / "plant.json").read_text())
    assert p["safe_mode_frames"] > 0 and p["cmd_frames"] > 0
    with h5py.File(tmp_path / "t.h5") as f:
        safe = f["plant/safe_mode"][()].astype(bool)
        assert len(safe) == p["frames"] == len(f["plant/command"])
        command = f["plant/command"][()]
        version = f["plant/policy_version"][()]
    assert safe.sum() == p["safe_mode_frames"]
    first_safe = int(np.argmax(safe))
    assert first_safe > 0 and not safe[:first_safe].any()  # the first actor until it was killed
    assert not safe[first_safe:].all()  # then the new actor took over again (until it was stopped)
    resumed = first_safe + int(np.argmax(~safe[first_safe:]))  # the new actor's first command
    assert safe[first_safe:resumed].all() and version[:first_safe].max() >= 1
    # the policy answers within 2 episodes of the new actor's first command
    policy_frames = np.flatnonzero(version[resumed:] >= 1)
    assert policy_frames.size and policy_frames[0] < 2 * ep, policy_frames[:3]
    # no jump: the first commands change the DM's command no more than a normal frame does (the
    # 99th percentile of the frame-to-frame changes with a policy in the loop, the restart's first
    # 50 frames aside; warm-up's exploration noise would make it loose)
    steps = _rms_steps(command)
    policy_in_loop = (version >= 1) & ~np.isnan(steps)
    policy_in_loop[resumed : resumed + 50] = False
    normal = float(np.percentile(steps[policy_in_loop], 99))
    first = steps[resumed : resumed + 5]  # the new actor's first 5 commands (its integrator, the history refilling)
    held = float(np.sqrt(np.mean(command[resumed - 1].astype(float) ** 2)))
    print(f"restart at frame {resumed}: first changes {np.round(first[:5], 5)}, max {first.max():.5f}; normal p99 "
          f"{normal:.5f}; the DM's command rms {held:.5f}; first policy frame {resumed + policy_frames[0]}")
    assert first.max() <= normal
    assert held > 2 * normal  # starting from zeros (or an intent the DM never took) would have jumped (by held)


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
    # and continuing the actor's replay sequence from its checkpoint: the chunks shipped since that
    # checkpoint (received by the killed learner after it, or shipped while none was up) are a gap,
    # fetched again from the actor
    assert l2["seq_restarts"] == 0 and l2["seq_gaps"] >= 1 and l2["chunks_recovered"] >= 1, l2
    assert actor.stop() == 0
    a = json.loads((tmp_path / "actor.json").read_text())
    # newer versions kept coming; at most the restarted learner's re-announcement of its resumed
    # version was refused (the actor had it already)
    assert a["policy_version"] > v_actor and a["rejected_weights"] == 0 and a["weights_refused"] <= 1


def test_replay_lost_with_an_expired_link_is_recovered_from_the_actor(services, client_bus, loop_name, plant_endpoint, tmp_path):
    """The learner is frozen (SIGSTOP) for 4 s, past the 1 s link lease: Zenoh drops its links and
    the chunks the actor ships meanwhile are lost on the way. Resumed, the learner finds them
    missing and fetches every one from the actor's resend queryable: none is lost for good."""
    frames = 6000  # paced: 12 s of loop, 30 episodes of 200 frames
    common = [*TINY, "--loop", loop_name]
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--frames", str(frames),
                               "--set", "plant.paced=true"])
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu",
                                   "--summary-json", str(tmp_path / "learner.json")])
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--wait-learner", "60",
                               "--summary-json", str(tmp_path / "actor.json")])
    bus = client_bus("client")
    k = Keys(loop_name)
    assert _wait_status(bus, k, "learner", lambda st: st.counters.get("replay_chunks", 0) >= 3, 120) is not None
    learner.proc.send_signal(signal.SIGSTOP)
    try:
        time.sleep(4.0)  # the thing under test: a learner frozen past the 1 s link lease
    finally:
        learner.proc.send_signal(signal.SIGCONT)
    assert plant.wait(300) == 0, plant.output()[-3000:]
    shipped = _wait_status(bus, k, "actor", lambda st: True, 10).counters["replay_chunks"]
    st = _wait_status(bus, k, "learner", lambda s: s.counters.get("replay_chunks") == shipped and s.counters.get("chunks_missing") == 0, 60)
    assert st is not None, learner.output()[-3000:]
    assert actor.stop() == 0 and learner.stop(timeout=60) == 0
    a = json.loads((tmp_path / "actor.json").read_text())
    lr = json.loads((tmp_path / "learner.json").read_text())
    assert lr["seq_gaps"] >= 1, "the freeze lost nothing: the test did not test recovery"
    # at stop the actor ships its open episode too (its last row missing): one more than its status said
    assert lr["replay_chunks"] == a["replay_chunks"] and a["replay_chunks"] in (shipped, shipped + 1)
    assert lr["chunks_abandoned"] == 0
    assert lr["chunks_recovered"] + lr["chunks_late"] == lr["seq_gaps"] and a["replay_resent"] >= lr["chunks_recovered"]
    assert lr["rejected_chunks"] == 0 and lr["seq_restarts"] == 0


def _runaway_policy(cfg, cal, gain: float = 0.5) -> dict:
    """A policy whose action is +gain x o_t (the integrator's sign reversed): it pushes the DM away.
    Layer 1 splits o_t into its positive and negative parts, layer 2 passes them on, layer 3 adds
    them back: leaky ReLU(x) - leaky ReLU(-x) = 1.01 x."""
    hp = cfg.po4ao
    arch = make_arch(cal.mask, hp.history, hp.filters, hp.action_clip)
    policy = Policy(arch, modal_projection(cal.modal_basis, cal.n_controlled))
    t = policy_tensors(policy)
    for name in t:
        if name.startswith("net."):
            t[name] = np.zeros_like(t[name])
    t["net.0.weight"][0, 0, 1, 1], t["net.0.weight"][1, 0, 1, 1] = 1.0, -1.0
    t["net.2.weight"][0, 0, 1, 1] = t["net.2.weight"][1, 1, 1, 1] = 1.0
    t["net.4.weight"][0, 0, 1, 1], t["net.4.weight"][0, 1, 1, 1] = gain, -gain
    return {"arch": arch, "tensors": t}


def test_divergence_guard_keeps_a_tripped_version_out_until_one_trained_on_the_tripped_episode(
        services, client_bus, loop_name, plant_endpoint, tmp_path):
    """A test session plays the learner. Version 1 pushes the DM away: the actor takes it at an
    episode boundary and within a few frames the guard hands the loop to the integrator, logs why,
    and keeps it out. Version 2 is newer and sound (the integrator's law as a policy) but trained on
    episodes before the tripped one: it stays out too. Version 3, the same law trained on the tripped
    episode, comes into the loop at the next boundary and stays. The plant never goes to safe mode."""
    ep, frames = 200, 10_000
    common = [*TINY, "--loop", loop_name]
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--frames", str(frames),
                               "--set", "plant.paced=true", "--summary-json", str(tmp_path / "plant.json")])
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--summary-json", str(tmp_path / "actor.json")])
    bus = client_bus("client")
    k = Keys(loop_name)
    cmds = bus.subscribe(k.cmd, kind="fifo", size=100_000)
    cal = fetch_calibration(bus, k, timeout_s=60)
    assert cal is not None and bus.wait_alive(k.alive_any("actor"), timeout_s=60)
    cfg = config.load("tiny", ["po4ao.episode_frames=200"])
    bad, sound = _runaway_policy(cfg, cal), _runaway_policy(cfg, cal, gain=-0.5)  # a = +0.5 o; a = -0.5 o
    policy_pub = bus.publisher(k.policy, kind="reliable")
    assert policy_pub.wait_matched(timeout_s=30)  # the publisher's route reaches the actor
    policy_pub.put(encode(PolicyWeights(loop=loop_name, seq=0, policy_version=1, **bad)))
    st = _wait_status(bus, k, "actor", lambda s: s.counters.get("guard_events", 0) >= 1, 60)
    assert st is not None, actor.output()[-3000:]
    tripped = re.search(r"divergence guard at frame (\d+): .*? the rest of episode (\d+)", actor.output())
    assert tripped is not None, actor.output()[-3000:]
    trip_frame, trip_episode = int(tripped.group(1)), int(tripped.group(2))
    assert _wait_status(bus, k, "actor", lambda s: s.counters["episodes"] >= trip_episode + 2, 30) is not None
    policy_pub.put(encode(PolicyWeights(loop=loop_name, seq=1, policy_version=2, trained_on_episode=trip_episode - 1, **sound)))
    st = _wait_status(bus, k, "actor", lambda s: s.counters["episodes"] >= trip_episode + 5, 30)
    assert st is not None and st.counters["guard_events"] == 1
    policy_pub.put(encode(PolicyWeights(loop=loop_name, seq=2, policy_version=3, trained_on_episode=trip_episode, **sound)))
    assert plant.wait(120) == 0, plant.output()[-3000:]
    assert actor.stop() == 0

    seen = [decode(s.payload, Cmd, loop=loop_name, n_act=N_ACT) for s in cmds.drain()]
    by_frame = {c.frame: (c.controller, c.policy_version) for c in seen}
    po4ao = {v: sorted(f for f, (c, pv) in by_frame.items() if c == "po4ao" and pv == v) for v in (1, 2, 3)}
    v1, v3 = po4ao[1], po4ao[3]
    # version 1: taken at an episode boundary, guarded within the same episode after a few frames, never back
    assert v1 and v1[0] % ep == 0 and v1[-1] - v1[0] + 1 == len(v1) and 5 <= len(v1) < 100, (v1[:3], len(v1))
    assert v1[-1] < trip_frame + 1 and by_frame.get(v1[-1] + 1, ("?",))[0] == "integrator"
    assert po4ao[2] == []  # newer, sound, but not trained on the tripped episode: never in the loop
    # version 3: in the loop from an episode boundary to the end, unguarded
    assert v3 and v3[0] % ep == 0 and v3 == list(range(v3[0], frames)), (v3[:3], len(v3), frames)
    between = {by_frame[f][0] for f in range(v1[-1] + 1, v3[0]) if f in by_frame}
    assert between == {"integrator"} and v3[0] - v1[0] >= 5 * ep
    a = json.loads((tmp_path / "actor.json").read_text())
    p = json.loads((tmp_path / "plant.json").read_text())
    assert a["guard_events"] == 1 and a["policy_version"] == 3
    assert p["safe_mode_frames"] == 0 and p["cmd_frames"] == frames
    log_text = actor.output()
    assert log_text.count("divergence guard at frame") == 1 and "observation power" in log_text
    assert f"policy version 1 stays out of the loop until a newer one trained on episode {trip_episode} arrives" in log_text


def test_sigterm_stops_each_service_cleanly_with_its_files_complete(services, client_bus, loop_name, plant_endpoint, tmp_path):
    """SIGTERM to the learner, then the actor, then the plant, each while the loop runs: each exits 0
    and leaves its files whole: the learner's checkpoint (loadable, at its last version), every
    summary, the plant's telemetry (every dataset one row per frame) and each service's rerun
    recording, with one row per frame (per training cycle) up to the signal."""
    from po4ao.learner import checkpoint as ckpt_mod

    common = [*TINY, "--loop", loop_name]
    out = {name: tmp_path / f"{name}.json" for name in ("plant", "actor", "learner")}
    rrd = {name: tmp_path / f"{name}.rrd" for name in out}
    ckpt = tmp_path / "learner.ckpt"
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--set", "plant.paced=true",
                               "--telemetry", str(tmp_path / "t.h5"), "--summary-json", str(out["plant"]),
                               "--rerun", "save", str(rrd["plant"])])
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu",
                                   "--checkpoint", str(ckpt), "--checkpoint-every", "600",
                                   "--summary-json", str(out["learner"]), "--rerun", "save", str(rrd["learner"])])
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--wait-learner", "60",
                               "--summary-json", str(out["actor"]), "--rerun", "save", str(rrd["actor"])])
    bus = client_bus("client")
    k = Keys(loop_name)
    assert _wait_status(bus, k, "learner", lambda s: s.counters.get("policy_version", 0) >= 2, 180) is not None
    assert learner.stop(timeout=60) == 0, learner.output()[-3000:]
    f0 = _wait_status(bus, k, "plant", lambda s: True, 10).counters["frames"]
    st = _wait_status(bus, k, "plant", lambda s: s.counters["frames"] > f0 + 400, 30)
    assert st is not None and st.state == "running"  # the actor goes on without its learner
    assert actor.stop() == 0, actor.output()[-3000:]
    assert _wait_status(bus, k, "plant", lambda s: s.state == "safe_mode", 30) is not None
    assert plant.stop() == 0, plant.output()[-3000:]

    s = {name: json.loads(p.read_text()) for name, p in out.items()}
    # the learner: its final checkpoint (saved on SIGTERM, the periodic one is 10 min away) holds its last version
    state, meta = ckpt_mod.load(ckpt)
    assert meta["version"] == s["learner"]["policy_version"] >= 2 and s["learner"]["checkpoints"] == 1
    # the plant: every frame in every dataset, up to the signal
    n = s["plant"]["frames"]
    with h5py.File(tmp_path / "t.h5") as f:
        lengths = {name: len(d) for name, d in f["plant"].items() if isinstance(d, h5py.Dataset) and d.ndim and name != "calibration"}
        assert f["plant/safe_mode"][()].sum() == s["plant"]["safe_mode_frames"] > 0
    assert n > 0 and lengths["command"] == n and sum(1 for v in lengths.values() if v == n) >= 5, lengths
    # the rerun recordings: flushed to the last frame (cycle) on SIGTERM
    rows = {name: entity_rows(p) for name, p in rrd.items()}
    assert rows["plant"]["/plant/residual_nm"] == n
    assert rows["actor"]["/actor/latency_us"] == s["actor"]["frames"] > 0
    assert rows["learner"]["/learner/dynamics_loss"] == s["learner"]["cycles"] > 0
