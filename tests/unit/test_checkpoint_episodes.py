"""The learner checkpoint's replay episodes, one file each beside it: a save writes only the episodes
it has not written before and deletes the ones the replay dropped; a failed save leaves the previous
checkpoint whole; a missing or altered episode is refused with its reason; the inline format 3 is
still read."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from po4ao.learner import checkpoint as ckpt  # noqa: E402
from po4ao.learner.replay import Replay  # noqa: E402

T, N_ACT = 200, 40


def _replay(episodes: range, warmup: int = 2, maxlen: int = 3) -> Replay:
    r = Replay(max_policy_episodes=maxlen, window=5)
    for e in episodes:
        rng = np.random.default_rng(e)
        r.add(rng.standard_normal((T, N_ACT)), rng.standard_normal((T, N_ACT)), warmup=e < warmup,
              frames=np.arange(e * T, (e + 1) * T), episode=e)
    return r


def _state(r: Replay, version: int) -> dict:
    return {"policy": {"w": torch.arange(6.0) * version}, "version": version, "replay": r.state_dict()}


def _same_replay(a: dict, b: dict) -> None:
    assert a["maxlen"] == b["maxlen"] and a["window"] == b["window"]
    for kind in ("warmup", "policy"):
        assert [e["episode"] for e in a[kind]] == [e["episode"] for e in b[kind]], kind
        for x, y in zip(a[kind], b[kind]):
            for k in ("obs", "actions", "frames", "flags"):
                np.testing.assert_array_equal(x[k], y[k])
                assert np.asarray(x[k]).dtype == np.asarray(y[k]).dtype


def test_a_save_writes_only_new_episodes_and_deletes_the_dropped_ones(tmp_path):
    path, store = tmp_path / "l.ckpt", ckpt.episode_dir(tmp_path / "l.ckpt")
    r = _replay(range(4))  # 2 warm-up, 2 policy episodes
    ckpt.save(path, _state(r, 1), {"replay_seq": 4})
    files = {p.name: p.stat().st_ino for p in store.iterdir()}
    assert len(files) == 4 and all(n.endswith(".npz") for n in files)
    # the file holds the models and the names, not the replay: a small part of the replay's bytes
    replay_bytes = sum(e["obs"].nbytes + e["actions"].nbytes for k in ("warmup", "policy") for e in r.state_dict()[k])
    assert path.stat().st_size < 0.05 * replay_bytes
    state, meta = ckpt.load(path)
    assert state["version"] == 1 and meta["replay_seq"] == 4 and torch.equal(state["policy"]["w"], torch.arange(6.0))
    _same_replay(state["replay"], r.state_dict())

    # two more policy episodes: the FIFO (3) drops episode 2; episodes 0, 1, 3 are not written again
    for e in (4, 5):
        rng = np.random.default_rng(e)
        r.add(rng.standard_normal((T, N_ACT)), rng.standard_normal((T, N_ACT)), warmup=False, episode=e)
    ckpt.save(path, _state(r, 2))
    now = {p.name: p.stat().st_ino for p in store.iterdir()}
    assert len(now) == 5
    kept = set(files) & set(now)
    assert len(kept) == 3 and all(now[n] == files[n] for n in kept)  # the same files, untouched
    assert not any(n.startswith("policy-2-") for n in now)  # the dropped episode's file is gone
    again = Replay(max_policy_episodes=3, window=5)
    again.load_state_dict(ckpt.load(path)[0]["replay"])
    assert [e.episode for e in again.warmup] == [0, 1] and [e.episode for e in again.policy] == [3, 4, 5]
    assert again.n_windows == r.n_windows
    _same_replay(again.state_dict(), r.state_dict())


def test_a_failed_save_leaves_the_previous_checkpoint_whole_and_no_file_of_its_own(tmp_path, monkeypatch):
    path, store = tmp_path / "l.ckpt", ckpt.episode_dir(tmp_path / "l.ckpt")
    r = _replay(range(3))
    ckpt.save(path, _state(r, 1))
    before = sorted(p.name for p in store.iterdir())
    rng = np.random.default_rng(9)
    r.add(rng.standard_normal((T, N_ACT)), rng.standard_normal((T, N_ACT)), warmup=False, episode=9)

    def boom(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save(path, _state(r, 2))
    monkeypatch.undo()
    assert sorted(p.name for p in store.iterdir()) == before  # the new episode's file went with the failed save
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.ckpt", "l.ckpt.episodes"]
    state, _ = ckpt.load(path)
    assert state["version"] == 1 and [e["episode"] for e in state["replay"]["policy"]] == [2]


def test_a_missing_or_altered_episode_is_refused_with_its_reason(tmp_path):
    path, store = tmp_path / "l.ckpt", ckpt.episode_dir(tmp_path / "l.ckpt")
    ckpt.save(path, _state(_replay(range(3)), 1))
    victim = sorted(store.iterdir())[-1]
    with np.load(victim) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["obs"][0, 0] += 1.0
    np.savez(victim, **arrays)
    with pytest.raises(ckpt.CheckpointError, match="digest differs"):
        ckpt.load(path)
    victim.unlink()
    with pytest.raises(ckpt.CheckpointError, match="missing or unreadable.*move it and its .episodes folder away"):
        ckpt.load(path)


def test_a_format_3_checkpoint_with_its_episodes_inline_is_still_read(tmp_path):
    r = _replay(range(3))
    path = tmp_path / "old.ckpt"
    torch.save({"format": 3, "meta": {"replay_seq": 3}, "state": _state(r, 4)}, path)
    state, meta = ckpt.load(path)
    assert state["version"] == 4 and meta["replay_seq"] == 3
    _same_replay(state["replay"], r.state_dict())
    ckpt.save(path, state)  # written again in this format: the episodes move out
    assert len(list(ckpt.episode_dir(path).iterdir())) == 3
    _same_replay(ckpt.load(path)[0]["replay"], r.state_dict())


def test_an_empty_replay_leaves_no_episode_folder(tmp_path):
    path = tmp_path / "l.ckpt"
    ckpt.save(path, _state(_replay(range(2)), 1))
    assert ckpt.episode_dir(path).is_dir()
    ckpt.save(path, _state(Replay(max_policy_episodes=3, window=5), 2))  # a learner started afresh at this path
    assert not ckpt.episode_dir(path).exists()
    assert ckpt.load(path)[0]["replay"]["warmup"] == []
