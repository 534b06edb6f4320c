"""The learner's training windows: which positions the contract allows (hand-built flag patterns,
exact counts by reason), that sampling never touches a bad row, the state histories, the warm-up
scales, trained_on_episode from the Trainer to the wire, and old checkpoints refused."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from po4ao.common import config
from po4ao.common.config import BusConfig
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import (
    FLAG_HELD,
    FLAG_INTEGRATOR,
    FLAG_MISSING,
    FLAG_POLICY,
    FLAG_SAFE,
)
from po4ao.learner.replay import GOOD_FLAGS, Replay, state_from_rows, valid_starts

N = 4
MASK = np.ones((N, N), bool)
N_ACT = N * N
LOOP = "windows"


def _brute(frames, flags, window):
    """The contract, row by row: (valid starts, {reason: n})."""
    names = {FLAG_HELD: "held", FLAG_SAFE: "safe", FLAG_MISSING: "missing"}
    starts, rejected = [], {"held": 0, "safe": 0, "missing": 0, "gap": 0}
    for s in range(len(frames) - window + 1):
        for i in range(s, s + window):
            if flags[i] in names:
                rejected[names[flags[i]]] += 1
                break
            if i > s and frames[i] != frames[i - 1] + 1:
                rejected["gap"] += 1
                break
        else:
            starts.append(s)
    return starts, rejected


def test_window_positions_on_a_hand_built_pattern_are_counted_by_the_first_offending_row():
    # 20 rows, windows of 4 (history 2): held at row 5, safe at 10-11, missing at 15, a frame gap
    # before row 18 (frames 0 .. 17, then 30, 31)
    flags = np.zeros(20, np.uint8)
    flags[[1, 7, 17]] = FLAG_INTEGRATOR  # integrator rows are as good as policy rows
    flags[5], flags[10:12], flags[15] = FLAG_HELD, FLAG_SAFE, FLAG_MISSING
    frames = np.r_[np.arange(18), 30, 31]
    starts, counts = valid_starts(frames, flags, 4)
    assert starts.tolist() == [0, 1, 6]
    assert counts.rejected == {"held": 4, "safe": 5, "missing": 4, "gap": 1}  # starts 2-5, 7-11, 12-15, 16
    assert counts.valid + counts.total_rejected == 17


def test_a_gap_before_a_windows_first_row_does_not_reject_it_and_a_flag_beats_a_gap_on_one_row():
    frames = np.array([0, 1, 2, 3, 10, 11, 12, 13])
    starts, counts = valid_starts(frames, np.zeros(8, np.uint8), 4)
    assert starts.tolist() == [0, 4] and counts.rejected["gap"] == 3
    flags = np.zeros(8, np.uint8)
    flags[4] = FLAG_SAFE  # row 4 both follows a gap and is safe: counted as safe
    flags[2] = FLAG_HELD  # ... but the first offending row decides: held, for the windows holding row 2
    starts, counts = valid_starts(frames, flags, 4)
    assert starts.tolist() == [] and counts.rejected == {"held": 3, "safe": 2, "missing": 0, "gap": 0}


def test_window_counts_match_the_contract_on_random_patterns():
    rng = np.random.default_rng(1)
    for _ in range(200):
        T, window = int(rng.integers(1, 40)), int(rng.integers(2, 8))
        flags = rng.choice([FLAG_POLICY, FLAG_INTEGRATOR, FLAG_HELD, FLAG_SAFE, FLAG_MISSING], size=T,
                           p=[0.6, 0.2, 0.1, 0.05, 0.05]).astype(np.uint8)
        frames = np.cumsum(rng.choice([1, 2], size=T, p=[0.93, 0.07])) + 100
        starts, counts = valid_starts(frames, flags, window)
        want_starts, want_rejected = _brute(frames, flags, window)
        assert starts.tolist() == want_starts and counts.rejected == want_rejected


def test_sampled_windows_never_touch_a_bad_row_and_cover_every_valid_window_uniformly():
    rng = np.random.default_rng(2)
    window = 5
    r = Replay(10, window)
    valid = set()
    for e in range(6):
        T = 60
        flags = rng.choice([FLAG_POLICY, FLAG_INTEGRATOR, FLAG_HELD, FLAG_SAFE, FLAG_MISSING], size=T,
                           p=[0.8, 0.1, 0.05, 0.03, 0.02]).astype(np.uint8)
        frames = 1000 * e + np.cumsum(rng.choice([1, 3], size=T, p=[0.97, 0.03]))
        obs = np.zeros((T, N_ACT), np.float32)
        obs[:, 0], obs[:, 1], obs[:, 2] = frames, flags, e  # each row says where it came from
        counts = r.add(obs, rng.standard_normal((T, N_ACT)), warmup=e < 2, frames=frames, flags=flags, episode=e)
        starts, _ = valid_starts(frames, flags, window)
        assert counts.valid == len(starts) > 0
        valid |= {(e, int(frames[s])) for s in starts}
    assert r.n_windows == len(valid) and r.newest_episode == 5
    obs, _ = r.sample(40_000, rng, warmup_share=0.3)
    assert np.all(np.isin(obs[:, :, 1], GOOD_FLAGS))  # no held / safe / missing row, ever
    assert np.all(np.diff(obs[:, :, 0], axis=1) == 1)  # consecutive frames
    got = [(int(e), int(f)) for e, f in zip(obs[:, 0, 2], obs[:, 0, 0])]
    assert set(got) == valid  # every valid window is reachable, nothing else is
    warm = obs[:, 0, 2] < 2
    assert np.mean(warm) == pytest.approx(0.3, abs=1e-9)
    # uniform within each buffer: every window's share is near 1 / (windows of its buffer)
    for in_warm in (True, False):
        keys = [g for g, w in zip(got, warm) if w == in_warm]
        n = np.array(list({k: keys.count(k) for k in set(keys)}.values()))
        assert n.min() > 0.6 * n.mean() and n.max() < 1.4 * n.mean()


def test_state_from_rows_gives_the_newest_first_histories_the_trainer_uses():
    T, k = 12, 3
    obs = np.arange(T, dtype=np.float32)[:, None] * np.ones(N_ACT, np.float32)
    act = 100 + obs
    o_hist, a_hist = state_from_rows(obs, act, 7, k)
    assert o_hist[:, 0].tolist() == [7, 6, 5] and a_hist[:, 0].tolist() == [106, 105, 104]
    batch_o, batch_a = state_from_rows(np.stack([obs, obs + 1000]), np.stack([act, act + 1000]), k, k)
    assert batch_o.shape == (2, k, N_ACT) and batch_o[1, :, 0].tolist() == [1003, 1002, 1001]
    assert batch_a[0, :, 0].tolist() == [102, 101, 100]
    with pytest.raises(ValueError):
        state_from_rows(obs, act, k - 1, k)


def _hp(**kw) -> config.PO4AOConfig:
    hp = config.PO4AOConfig(episode_frames=40, warmup_episodes=2, history=2, filters=4, ensemble=1,
                            pretrain_cycles=1, dynamics_steps=1, policy_steps=1, batch_size=8, seed=3)
    for name, v in kw.items():
        setattr(hp, name, v)
    return hp


def test_the_trainers_batch_uses_state_from_rows_and_its_scales_come_from_valid_rows_only():
    import torch

    from po4ao.common.control.networks import to_grid
    from po4ao.learner.training import Trainer

    hp = _hp()
    trainer = Trainer(hp, MASK, np.eye(N_ACT), N_ACT, leak=1.0, seed=0)
    rng = np.random.default_rng(0)
    for e in range(2):
        obs, act = rng.standard_normal((40, N_ACT)), 0.1 * rng.standard_normal((40, N_ACT))
        flags = np.zeros(40, np.uint8)
        flags[10:14] = FLAG_HELD
        obs[10:14] *= 1000.0  # what a held stretch holds must not set the scales
        act[10:14] *= 1000.0
        trainer.add_episode(obs, act, True, frames=np.arange(40) + 40 * e, flags=flags, episode=e)
    trainer.train_cycle()
    assert float(trainer.policy.obs_scale.flatten()[0]) == pytest.approx(1.0, rel=0.15)
    assert float(trainer.policy.act_scale.flatten()[0]) == pytest.approx(0.1, rel=0.15)
    # the batch: the state is the gridded, normalised histories of row k of each window
    state_rng = np.random.default_rng(9)
    trainer.rng = np.random.default_rng(9)
    state, action, target = trainer._batch()
    o, a = trainer.replay.sample(hp.batch_size, state_rng, hp.warmup_share)
    o_hist, a_hist = state_from_rows(o, a, hp.history, hp.history)
    idx = trainer.policy.index
    want = torch.cat([to_grid(torch.as_tensor(o_hist) / trainer.policy.obs_scale, idx, N),
                      to_grid(torch.as_tensor(a_hist) / trainer.policy.act_scale, idx, N)], dim=1)
    torch.testing.assert_close(state, want)
    torch.testing.assert_close(target, torch.as_tensor(o[:, hp.history + 1]) / trainer.policy.obs_scale)


def test_trained_on_episode_is_the_newest_episode_in_the_replay_when_the_cycle_starts(tmp_path):
    from po4ao.learner import checkpoint as ckpt
    from po4ao.learner.training import Trainer

    hp = _hp(pretrain_cycles=2)
    trainer = Trainer(hp, MASK, np.eye(N_ACT), N_ACT, leak=1.0, seed=0)
    rng = np.random.default_rng(0)

    def add(episode: int, warmup: bool) -> None:
        trainer.add_episode(rng.standard_normal((40, N_ACT)), rng.standard_normal((40, N_ACT)), warmup,
                            frames=np.arange(40) + 40 * episode, episode=episode)

    add(3, True)
    add(1, True)  # arrival order is not episode order: the newest is the largest number
    trainer.train_cycle()
    assert trainer.version == 0 and trainer.trained_on_episode == -1  # pre-training: no version yet
    trainer.train_cycle()
    assert trainer.version == 1 and trainer.trained_on_episode == 3
    add(8, False)
    trainer.train_cycle()
    assert trainer.version == 2 and trainer.trained_on_episode == 8
    ckpt.save(tmp_path / "c.ckpt", trainer.state_dict())
    again = Trainer(hp, MASK, np.eye(N_ACT), N_ACT, leak=1.0, seed=0)
    again.load_state_dict(ckpt.load(tmp_path / "c.ckpt")[0])
    assert again.trained_on_episode == 8 and again.replay.newest_episode == 8
    assert again.replay.n_windows == trainer.replay.n_windows == 3 * 37


def test_the_learner_publishes_trained_on_episode_and_counts_rejected_windows():
    """A LearnerService with a real Trainer on the fake bus: every published version names the newest
    episode in the replay when its cycle started; the window counters add up per reason."""
    from po4ao.learner.options import LearnerOptions
    from po4ao.learner.service import LearnerService
    from po4ao.learner.training import Trainer

    cfg = config.load("tiny", ["po4ao.episode_frames=40", "po4ao.warmup_episodes=2", "po4ao.history=2",
                               "po4ao.filters=4", "po4ao.ensemble=1", "po4ao.pretrain_cycles=1",
                               "po4ao.dynamics_steps=1", "po4ao.policy_steps=1", "po4ao.batch_size=8"])
    net = FakeNetwork()
    k = Keys(LOOP)
    cal = m.Calibration(loop=LOOP, mask=MASK, modal_basis=np.eye(N_ACT, dtype=np.float32), n_controlled=N_ACT - 2,
                        command_matrix=np.zeros((N_ACT, 2 * N_ACT), np.float32), loop_hz=500.0, delay_frames=2,
                        config_toml=config.to_toml(cfg))
    plant = FakeBus(net, role="plant", cfg=BusConfig(loop=LOOP))
    payload = m.encode(cal)
    plant.queryable(k.calibration, lambda _p: payload)
    actor = FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP))
    replay_pub = actor.publisher(k.replay, kind="reliable")
    weights = actor.subscribe(k.policy, kind="fifo")
    rng = np.random.default_rng(0)

    def chunk(seq: int, episode: int, flags: np.ndarray) -> bytes:
        frames = 40 * episode + np.arange(40)
        return m.encode(m.ReplayChunk(loop=LOOP, session=actor.zid, seq=seq, episode=episode, first_frame=int(frames[0]),
                                      obs=rng.standard_normal((40, N_ACT)).astype(np.float32),
                                      actions=rng.standard_normal((40, N_ACT)).astype(np.float32),
                                      frames=frames, flags=flags, warmup=episode < 2, policy_version=0))

    good = np.zeros(40, np.uint8)
    held = good.copy()
    held[20] = FLAG_HELD  # 4 windows of 4 hold row 20
    safe = good.copy()
    safe[0:2] = FLAG_SAFE  # 2 windows
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as bus:
        svc = LearnerService(cfg, bus, k, LearnerOptions(),
                             trainer_factory=lambda c, mask, basis, nc, dev: Trainer(c.po4ao, mask, basis, nc, 1.0, seed=0))
        out: dict = {}
        thread = threading.Thread(target=lambda: out.setdefault("summary", svc.run()), daemon=True)
        thread.start()
        try:
            assert actor.wait_alive(k.alive("learner"), timeout_s=20)
            replay_pub.put(chunk(0, 0, held))
            replay_pub.put(chunk(1, 1, safe))
            got: list[m.PolicyWeights] = []

            def wait_for(cond, timeout_s: float = 30.0) -> None:
                deadline = time.monotonic() + timeout_s
                while not cond():
                    assert time.monotonic() < deadline, "no such version in time"
                    s = weights.recv(timeout_s=0.5)
                    if s is not None:
                        got.append(m.decode(s.payload, m.PolicyWeights, loop=LOOP))

            wait_for(lambda: len(got) >= 2)
            replay_pub.put(chunk(2, 7, good))
            wait_for(lambda: got[-1].trained_on_episode == 7)
        finally:
            svc.stop.set()
            thread.join(30)
    trained_on = [w.trained_on_episode for w in got]
    assert trained_on[0] == 1 and set(trained_on) == {1, 7} and trained_on == sorted(trained_on)
    s = out["summary"]
    assert (s["windows_rejected"], s["windows_rejected_held"], s["windows_rejected_safe"]) == (6, 4, 2)
    assert (s["windows_rejected_missing"], s["windows_rejected_gap"]) == (0, 0)
    assert s["windows_valid"] == 3 * 37 - 6 and s["warmup_episodes"] == 2 and s["policy_episodes"] == 1
    assert [(e["episode"], e["first_frame"], e["windows_rejected"]) for e in s["episodes"]] == [(0, 0, 4), (1, 40, 2), (7, 280, 0)]
    actor.close()
    plant.close()


def test_an_old_checkpoint_is_refused_with_a_reason(tmp_path):
    import torch

    from po4ao.learner import checkpoint as ckpt

    path = tmp_path / "old.ckpt"
    torch.save({"format": 1, "meta": {}, "state": {"version": 3}}, path)
    with pytest.raises(ckpt.CheckpointError, match="format 1.*no frame flags.*move it away"):
        ckpt.load(path)
