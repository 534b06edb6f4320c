"""The actor and the learner as real processes over loopback Zenoh, with the plant."""

from __future__ import annotations

import json
import time

import numpy as np

from po4ao.common.telemetry import read
from po4ao.common.transport import messages as m
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.status_link import wait_status

# Small learning settings for `tiny` (9x9 DM, 69 actuators): 200-frame episodes, 3 warm-up
# episodes, a short pre-training, so that a whole warm-up -> policy run takes seconds.
LEARN = ["--scenario", "tiny", "--set", "po4ao.episode_frames=200", "--set", "po4ao.warmup_episodes=3",
         "--set", "po4ao.pretrain_cycles=2"]


def _log(svc) -> str:
    """A service's log so far (read from its file: works after the service was stopped, too)."""
    return svc.log.read_text(errors="replace")


def test_actor_integrator_over_the_bus_reproduces_the_plants_internal_integrator(services, loop_name, plant_endpoint, tmp_path):
    """Lockstep plant + `po4ao-actor --controller integrator` over the bus against
    `po4ao-plant --standalone` (its internal integrator), same scenario, seed, gain and leak.

    Delay accounting: in both runs the command v_t computed from frame t's observation is handed
    to the plant before frame t+1 is simulated and takes effect at frame t + d (loop.delay_frames =
    2); the bus adds wall-clock latency, not frames (lockstep waits for the command). So the two
    residual sequences line up frame for frame: no shift.

    Float tolerance: over the bus o_t and v_t travel as float32 (the internal loop keeps float64),
    a ~6e-8 relative rounding per frame that the stable closed loop does not amplify. Measured:
    largest relative difference ~1.2e-7 over 1000 frames. The test allows 2e-5 (two orders of
    magnitude of margin); a real difference is far above it (gain 0.401 instead of 0.4: 8e-3; one
    frame of extra delay: > 1).
    """
    frames = 1000
    bus_tm, alone_tm = tmp_path / "bus.h5", tmp_path / "standalone.h5"
    plant = services("plant", ["po4ao-plant", "--scenario", "tiny", "--loop", loop_name, "--listen", plant_endpoint,
                               "--frames", str(frames), "--wait-actor", "60", "--telemetry", str(bus_tm),
                               "--summary-json", str(tmp_path / "plant.json"), "--no-progress"])
    actor = services("actor", ["po4ao-actor", "--scenario", "tiny", "--controller", "integrator", "--loop", loop_name,
                               "--connect", plant_endpoint, "--frames", str(frames), "--summary-json", str(tmp_path / "actor.json")])
    alone = services("standalone", ["po4ao-plant", "--scenario", "tiny", "--standalone", "--frames", str(frames),
                                    "--telemetry", str(alone_tm), "--no-progress"])
    assert alone.wait(120) == 0, _log(alone)
    assert plant.wait(120) == 0, _log(plant)
    assert actor.wait(30) == 0, _log(actor)

    p = json.loads((tmp_path / "plant.json").read_text())
    assert p["frames"] == frames and p["cmd_frames"] == frames and p["safe_mode_frames"] == 0
    a = json.loads((tmp_path / "actor.json").read_text())
    assert a["frames"] == frames and a["controller"] == "integrator" and a["rejected_obs"] == 0
    assert a["stale_obs"] == 0 and a["missed_frames"] == 0
    assert 0 < a["latency_us_p50"] <= a["latency_us_p99"] <= a["latency_us_max"]

    over_bus, internal = read(bus_tm)["plant"], read(alone_tm)["plant"]
    r_bus = np.asarray(over_bus["residual_nm"], float)
    r_int = np.asarray(internal["residual_nm"], float)
    assert r_bus.shape == r_int.shape == (frames,)
    rel = np.abs(r_bus - r_int) / r_int
    assert rel.max() < 2e-5, f"largest relative difference {rel.max():.3g} at frame {rel.argmax()}"
    # the commands themselves agree to float32 rounding
    np.testing.assert_allclose(over_bus["command"], internal["command"], rtol=0, atol=1e-5)
    assert np.all(over_bus["safe_mode"] == 0)


def test_plant_actor_learner_learn_over_the_bus(services, client_bus, loop_name, plant_endpoint, tmp_path):
    """Plant + PO4AO actor + learner on `tiny`: warm-up completes, at least three policy versions are
    published and taken by the actor, no lockstep frame is lost, replay arrives without gaps."""
    k = Keys(loop_name)
    bus = client_bus("client")
    actor_status = bus.subscribe(k.status("actor"), kind="fifo")
    plant = services("plant", ["po4ao-plant", *LEARN, "--loop", loop_name, "--listen", plant_endpoint,
                               "--frames", "60000", "--wait-actor", "120", "--summary-json", str(tmp_path / "plant.json"),
                               "--no-progress"])
    learner = services("learner", ["po4ao-learner", *LEARN, "--loop", loop_name, "--connect", plant_endpoint,
                                   "--device", "cpu", "--threads", "1", "--summary-json", str(tmp_path / "learner.json")])
    # the learner first, so that it receives the warm-up episodes
    assert bus.wait_alive(k.alive("learner"), timeout_s=90), _log(learner)
    actor = services("actor", ["po4ao-actor", *LEARN, "--loop", loop_name, "--connect", plant_endpoint,
                               "--summary-json", str(tmp_path / "actor.json")])

    deadline = time.monotonic() + 100
    last = None
    while time.monotonic() < deadline:
        if (s := actor_status.recv(timeout_s=0.3)) is not None:  # waits for the next status
            last = m.decode(s.payload, m.Status, loop=loop_name)
        if last is not None and last.counters.get("policy_version", 0) >= 3 and last.counters.get("policy_swaps", 0) >= 3:
            break
        assert plant.proc.poll() is None and actor.proc.poll() is None and learner.proc.poll() is None, \
            (_log(plant)[-2000:], _log(actor)[-2000:], _log(learner)[-2000:])
    assert last is not None and last.counters.get("policy_version", 0) >= 3, (last, _log(actor)[-3000:])
    # the learner's queryable serves the newest weights (what a restarting actor fetches)
    replies = bus.get(k.policy_latest, timeout_s=5.0)
    assert len(replies) == 1
    latest = m.decode(replies[0], m.PolicyWeights, loop=loop_name)
    assert latest.policy_version >= last.counters["policy_version"] and latest.arch["n_act"] == 69

    # stop in data-flow order: the plant (its loop ends between frames), the actor (it ships what
    # it has), then the learner once that has arrived
    assert plant.stop() == 0, _log(plant)
    assert actor.stop() == 0, _log(actor)
    shipped = json.loads((tmp_path / "actor.json").read_text())["replay_chunks"]
    # until the learner reports every chunk the actor shipped
    wait_status(bus, k, "learner", lambda st: st.counters.get("replay_chunks", -1) >= shipped, 30)
    assert learner.stop() == 0, _log(learner)

    p = json.loads((tmp_path / "plant.json").read_text())
    a = json.loads((tmp_path / "actor.json").read_text())
    ln = json.loads((tmp_path / "learner.json").read_text())
    # no lockstep frame lost: every frame answered by the actor, none by the plant's safe mode
    assert p["frames"] > 0 and p["cmd_frames"] == p["frames"] and p["safe_mode_frames"] == 0, p
    assert a["frames"] == p["frames"] and a["stale_obs"] == 0 and a["missed_frames"] == 0 and a["rejected_obs"] == 0
    # warm-up done, then the policy: at least three versions taken at episode boundaries
    assert a["phase"] == "policy" and a["policy_version"] >= 3 and a["policy_swaps"] >= 3, a
    assert a["weights_refused"] == 0 and a["rejected_weights"] == 0
    assert ln["warmup_done"] == 1 and ln["warmup_episodes"] == 3
    assert ln["versions_published"] >= a["policy_version"] >= 3
    # replay: every chunk the actor shipped arrived, in sequence
    assert ln["seq_gaps"] == 0 and ln["seq_restarts"] == 0 and ln["rejected_chunks"] == 0, ln
    assert ln["replay_chunks"] == a["replay_chunks"] == a["episodes"] >= 4, (ln, a)
    # 200 rows an episode; the last, open when the plant stopped, shipped with the rows it had
    assert ln["received_frames"] == a["replay_frames"]
    assert 200 * (a["replay_chunks"] - 1) < a["replay_frames"] <= 200 * a["replay_chunks"]
    assert a["rows_policy"] + a["rows_integrator"] == a["frames"] - 1 and a["rows_held"] == a["rows_safe"] == 0
    assert np.isfinite(ln["dynamics_loss"]) and np.isfinite(ln["policy_loss"])


def _chunk(loop: str, seq: int, episode: int, n_act: int, frames: int, warmup: bool, rng) -> bytes:
    obs = (0.01 * rng.standard_normal((frames, n_act))).astype(np.float32)
    act = (0.005 * rng.standard_normal((frames, n_act))).astype(np.float32)
    return m.encode(m.ReplayChunk(loop=loop, seq=seq, episode=episode, first_frame=episode * frames, obs=obs,
                                  actions=act, frames=episode * frames + np.arange(frames), flags=np.zeros(frames, np.uint8),
                                  warmup=warmup, policy_version=0))


def test_learner_detects_gaps_rejects_bad_chunks_and_resumes_from_its_checkpoint(services, client_bus, loop_name, plant_endpoint, tmp_path):
    """A test peer plays the actor: warm-up chunks with one malformed chunk and one sequence number
    never sent; the learner rejects the bad one, reports both missing numbers as gaps (the rejected
    chunk's seq cannot be trusted, so it counts as missing too), publishes versions 1, 2 and stops
    (--max-versions 2), checkpointing; restarted on the same checkpoint it re-announces version 2,
    then trains on its restored replay and publishes 3."""
    k = Keys(loop_name)
    ckpt = tmp_path / "learner.ckpt"
    common = ["--scenario", "tiny", "--set", "po4ao.episode_frames=200", "--set", "po4ao.warmup_episodes=3",
              "--set", "po4ao.pretrain_cycles=1", "--loop", loop_name, "--connect", plant_endpoint, "--device", "cpu",
              "--threads", "1", "--checkpoint", str(ckpt)]
    # the plant only serves its calibration here (it waits for an actor that never comes)
    services("plant", ["po4ao-plant", "--scenario", "tiny", "--loop", loop_name, "--listen", plant_endpoint,
                       "--frames", "1", "--wait-actor", "600", "--no-progress"])
    bus = client_bus("actor")
    policy_sub = bus.subscribe(k.policy, kind="fifo")
    replay_pub = bus.publisher(k.replay, kind="reliable")
    learner = services("learner1", ["po4ao-learner", *common, "--max-versions", "2", "--summary-json", str(tmp_path / "l1.json")])
    assert bus.wait_alive(k.alive("learner"), timeout_s=90), _log(learner)
    assert replay_pub.wait_matched(timeout_s=30)  # the learner's subscription reaches this session
    rng = np.random.default_rng(0)
    n_act = 69
    replay_pub.put(_chunk(loop_name, 0, 0, n_act, 200, True, rng))
    replay_pub.put(_chunk(loop_name, 1, 1, n_act - 1, 200, True, rng))  # wrong actuator count: rejected
    replay_pub.put(_chunk(loop_name, 2, 2, n_act, 200, True, rng))
    replay_pub.put(_chunk(loop_name, 4, 3, n_act, 200, True, rng))      # seq 3 never sent
    replay_pub.put(_chunk(loop_name, 5, 4, n_act, 200, True, rng))
    assert learner.wait(120) == 0, _log(learner)
    s1 = json.loads((tmp_path / "l1.json").read_text())
    assert s1["seq_gaps"] == 2 and s1["seq_gap_events"] == 2 and s1["rejected_chunks"] == 1 and s1["rejected_chunks_shape"] == 1, s1
    assert s1["warmup_episodes"] == 4 and s1["versions_published"] == 2 and s1["policy_version"] == 2
    assert ckpt.exists() and s1["checkpoints"] >= 1
    assert "missing before seq 4" in _log(learner)

    learner2 = services("learner2", ["po4ao-learner", *common, "--max-versions", "1", "--summary-json", str(tmp_path / "l2.json")])
    assert learner2.wait(120) == 0, _log(learner2)
    s2 = json.loads((tmp_path / "l2.json").read_text())
    assert s2["resumed_version"] == 2 and s2["policy_version"] == 3 and s2["versions_published"] == 1, s2

    versions = []
    deadline = time.monotonic() + 10
    while len(versions) < 4 and time.monotonic() < deadline:
        s = policy_sub.recv(timeout_s=0.5)
        if s is not None:
            w = m.decode(s.payload, m.PolicyWeights, loop=loop_name)
            assert w.arch["n_act"] == n_act and all(np.all(np.isfinite(t)) for t in w.tensors.values())
            versions.append(w.policy_version)
    assert versions == [1, 2, 2, 3], versions  # run 1: 1, 2; run 2: re-announces 2, then trains 3
