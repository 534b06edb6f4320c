"""Realtime at 500 Hz on `tiny`, with the learner training beside the loop on the machine's cores:
every frame the DM did not take as the actor sent it (a missed tick held, safe mode) is a row the
actor flags as not applied (held, safe or missing) in the replay the learner receives, and no row
flagged applied (policy, integrator) is a frame the DM held; the plant's drop counts equal those
rows, up to the frames outside the replay (before the actor's first episode, and in flight at the
end)."""

from __future__ import annotations

import json
import os

import numpy as np

from po4ao.common.telemetry import read
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import (
    APPLIED_SOURCES,
    FLAG_HELD,
    FLAG_INTEGRATOR,
    FLAG_MISSING,
    FLAG_POLICY,
    FLAG_SAFE,
    ReplayChunk,
    decode,
)
from po4ao.common.transport.status_link import wait_status

FRAMES = 25_000  # 50 s at 500 Hz
LEARN = ["--scenario", "tiny", "--set", "plant.mode=\"realtime\"", "--set", "po4ao.episode_frames=200",
         "--set", "po4ao.warmup_episodes=2", "--set", "po4ao.pretrain_cycles=1",
         # besides the ticks the loaded machine misses: 2 % dropped by injection, so that there are drops to count
         "--set", "plant.inject_drop_fraction=0.02", "--set", "plant.inject_drop_burst=3"]


def test_realtime_drops_are_the_rows_the_replay_flags_not_applied(services, client_bus, loop_name, plant_endpoint, tmp_path):
    common = [*LEARN, "--loop", loop_name]
    cpus = sorted(os.sched_getaffinity(0))
    bus = client_bus("client")
    k = Keys(loop_name)
    replay = bus.subscribe(k.replay, kind="fifo", size=10_000)  # the chunks the learner is sent, seen here too
    learner = services("learner", ["po4ao-learner", *common, "--connect", plant_endpoint, "--device", "cpu",
                                   "--cpu", str(cpus[-1]), "--summary-json", str(tmp_path / "learner.json")])
    actor = services("actor", ["po4ao-actor", *common, "--connect", plant_endpoint, "--cpu", str(cpus[0]),
                               "--wait-learner", "60", "--summary-json", str(tmp_path / "actor.json")])
    plant = services("plant", ["po4ao-plant", *common, "--listen", plant_endpoint, "--frames", str(FRAMES),
                               "--telemetry", str(tmp_path / "t.h5"), "--summary-json", str(tmp_path / "plant.json"),
                               "--no-progress"])
    assert plant.wait(180) == 0, plant.output()[-3000:]
    assert actor.stop() == 0, actor.output()[-3000:]  # ships its open episode, last row missing
    a = json.loads((tmp_path / "actor.json").read_text())
    # the learner has every chunk the actor shipped before it stops (else more frames are "in flight")
    assert wait_status(bus, k, "learner", lambda s: s.counters.get("replay_chunks", 0) >= a["replay_chunks"], 30) is not None
    assert learner.stop(timeout=60) == 0, learner.output()[-3000:]
    p, lr = (json.loads((tmp_path / f"{s}.json").read_text()) for s in ("plant", "learner"))
    tm = read(tmp_path / "t.h5")["plant"]
    source, answered = np.asarray(tm["command_source"]), np.asarray(tm["command_frame"])
    n = len(source)
    assert n == p["frames"] == FRAMES
    took_actor = (source == APPLIED_SOURCES.index("actor")) & (answered == np.arange(n))
    held, safe = source == APPLIED_SOURCES.index("held"), source == APPLIED_SOURCES.index("safe")
    assert (took_actor | held | safe).all()
    assert (took_actor.sum(), held.sum(), safe.sum()) == (p["cmd_frames"], p["held_frames"], p["safe_mode_frames"])

    chunks = {}
    for s in replay.drain():
        c = decode(s.payload, ReplayChunk, loop=loop_name)
        chunks[(c.episode, c.first_frame)] = c
    received = [chunks.get((e["episode"], e["first_frame"])) for e in lr["episodes"]]
    assert received and all(c is not None for c in received), "the test missed a chunk the learner took"
    frames = np.concatenate([c.frames for c in received])
    flags = np.concatenate([c.flags for c in received])
    assert np.all(np.diff(frames) > 0) and frames[-1] < n
    applied = np.isin(flags, (FLAG_POLICY, FLAG_INTEGRATOR))
    last_row = len(frames) - 1 if (received[-1].frames[-1] == frames[-1] and flags[-1] == FLAG_MISSING) else -1
    # no row flagged applied is a frame the DM did not take as sent, and every held / safe row is one
    assert took_actor[frames[applied]].all()
    assert held[frames[flags == FLAG_HELD]].all() and safe[frames[flags == FLAG_SAFE]].all()
    # a missing row whose command the DM took: the next frame's Obs never reached the actor (its row
    # is missing too, or absent), or it is the stopped actor's final row (no Obs will say what the DM did)
    missing = np.flatnonzero(flags == FLAG_MISSING)
    row_of = dict(zip(frames.tolist(), range(len(frames))))
    taken_missing = [i for i in missing if took_actor[frames[i]]]
    for i in taken_missing:
        nxt = row_of.get(int(frames[i]) + 1)
        assert i == last_row or nxt is None or flags[nxt] == FLAG_MISSING, (i, frames[i])
    # the plant's drops: exactly the rows flagged not applied, plus the frames outside the replay
    in_replay = np.zeros(n, bool)
    in_replay[frames] = True
    not_taken = ~took_actor
    outside = np.flatnonzero(not_taken & ~in_replay)
    head, tail = outside[outside < frames[0]], outside[outside > frames[-1]]
    between = outside[(outside > frames[0]) & (outside < frames[-1])]  # Obs lost across an episode's end
    bad_rows = int((~applied).sum()) - len(taken_missing)
    print(f"{n} frames: plant held {p['held_frames']}, safe {p['safe_mode_frames']} (dropped {p['dropped_frames']}); "
          f"replay {len(frames)} rows in {len(received)} episodes: held {int((flags == FLAG_HELD).sum())}, safe "
          f"{int((flags == FLAG_SAFE).sum())}, missing {len(missing)} ({len(taken_missing)} of them taken); outside the replay: head {len(head)}, "
          f"between {len(between)}, tail {len(tail)}; learner windows rejected {lr['windows_rejected']}; "
          f"actor policy version {a.get('policy_version')}")
    assert int(not_taken[in_replay].sum()) == bad_rows
    assert p["held_frames"] + p["safe_mode_frames"] == bad_rows + len(head) + len(between) + len(tail)
    assert n - 1 - frames[-1] <= 2 * 200  # the tail: at most the frames in flight when the actor stopped
    assert not took_actor[between].any()
    # something was dropped and then flagged (a loop that never missed a tick would test nothing), and
    # the policy ran
    assert p["injected_drops"] > 0 and p["held_frames"] > 0 and a.get("policy_version", 0) >= 1
    assert lr["windows_rejected"] > 0
