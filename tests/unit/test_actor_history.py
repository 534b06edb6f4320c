"""The actor's history follows the DM (po4ao.actor.rows, po4ao.actor.episodes): rows, flags and the
DM's actions for hand-built Obs sequences, no command jump after safe mode, restart resume, the
guard's rules, and the state test: what the actor feeds the policy is, frame for frame, the state
the learner builds from the actor's own ReplayChunks (`learner.replay.state_from_rows`), on the
reference and the fast inference paths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from po4ao.actor.episodes import EpisodeRunner
from po4ao.actor.runner import IntegratorRunner, Learning
from po4ao.common import config
from po4ao.common.control.networks import (
    Policy,
    modal_projection,
    policy_tensors,
)
from po4ao.common.transport import messages as m
from po4ao.common.transport.messages import (
    FLAG_HELD,
    FLAG_INTEGRATOR,
    FLAG_MISSING,
    FLAG_POLICY,
    FLAG_SAFE,
)
from po4ao.learner.replay import state_from_rows

N = 5
MASK = np.ones((N, N), bool)
N_ACT = N * N
BASIS = np.linalg.qr(np.random.default_rng(0).standard_normal((N_ACT, N_ACT)))[0]
P, I, H, S, M = FLAG_POLICY, FLAG_INTEGRATOR, FLAG_HELD, FLAG_SAFE, FLAG_MISSING


def _cfg(**po4ao) -> config.Config:
    cfg = config.Config()
    cfg.control.gain, cfg.control.leak = 0.4, 0.99
    hp = cfg.po4ao
    hp.episode_frames, hp.warmup_episodes, hp.warmup_noise, hp.history, hp.filters = 8, 1, 0.0, 2, 4
    hp.guard_factor, hp.guard_frames, hp.guard_reference_episodes = 1e30, 3, 3
    for k, v in po4ao.items():
        setattr(hp, k, v)
    return cfg


def _policy(arch: dict, seed: int = 1) -> Policy:
    torch.manual_seed(seed)
    pol = Policy(arch, modal_projection(BASIS, N_ACT - 3))
    with torch.no_grad():
        pol.net[0].bias.normal_(0.0, 0.1)
        pol.net[2].bias.normal_(0.0, 0.1)
    pol.obs_scale.fill_(0.02)
    pol.act_scale.fill_(0.01)
    return pol.eval()


class Loop:
    """The plant's side of the contract: the DM's command c, what each Obs says of it, and what the
    DM does with an answer ('actor': takes it; 'held': holds c, a dropped or missing command;
    'safe': the plant's integrator, here with its own gain and a drift that moves the DM away)."""

    def __init__(self, leak: float = 0.99, seed: int = 0, session: str = "aa", scale: float = 0.02):
        self.leak, self.rng, self.scale = leak, np.random.default_rng(seed), scale
        self.new_session(session)

    def new_session(self, session: str) -> None:
        self.session, self.frame = session, 0
        self.c = np.zeros(N_ACT, np.float32)
        self.source, self.applied_frame, self.last_actor = "none", -1, -1

    def obs(self) -> m.Obs:
        o = (self.scale * self.rng.standard_normal(N_ACT)).astype(np.float32)
        self.o = o
        return m.Obs(loop="t", session=self.session, frame=self.frame, obs=o, residual_nm=1.0,
                     safe_mode=self.source == "safe", applied_command=self.c.copy(), applied_source=self.source,
                     applied_frame=self.applied_frame)

    def apply(self, how: str, v: np.ndarray | None = None) -> None:
        if how == "actor":
            self.c = np.clip(np.asarray(v, np.float32), -1, 1)
            self.source, self.applied_frame = "actor", self.frame
            self.last_actor = self.frame
        elif how == "held":
            self.source, self.applied_frame = "held", self.last_actor
        else:
            self.c = np.clip(self.leak * self.c - 0.9 * self.o + 0.05, -1, 1).astype(np.float32)
            self.source, self.applied_frame = "safe", -1
        self.frame += 1


def _drive(runner, loop: Loop, pattern: str, log: list | None = None) -> list[m.ReplayChunk]:
    """One character a frame: 'a' answered and applied, 'd' answered and dropped (held), 'k' received
    and skipped (held), 'l' lost on the way (held), 's' answered but safe mode ran, 'r' a new plant
    session starts (no frame). `log` gets (obs, command or None, who answered or None, the character)."""
    chunks = []
    for ch in pattern:
        if ch == "r":
            loop.new_session(loop.session + "x")
            continue
        obs = loop.obs()
        v = by = None
        if ch in "ads":
            v = runner.step(obs)
            by = runner.answered_by
            runner.prepare_next()
            loop.apply({"a": "actor", "d": "held", "s": "safe"}[ch], v)
        else:
            if ch == "k":
                runner.observe(obs)
            loop.apply("held")
        if log is not None:
            log.append((obs, v, by, ch))
        while isinstance(runner, Learning) and (c := runner.take_finished()) is not None:
            chunks.append(c)
    return chunks


def _answered(log: list) -> list:
    return [e for e in log if e[1] is not None]


def test_rows_flags_and_dm_actions_of_a_hand_built_sequence():
    runner = EpisodeRunner(_cfg(), MASK, BASIS, N_ACT - 3)
    loop = Loop()
    log: list = []
    # episode 0: frames 0..7; frame 7 lost: the chunk ends at frame 6, whose next Obs never came
    chunks = _drive(runner, loop, "aadkasal" + "aaaaaa" + "r" + "aaaaa", log)
    runner.finish()
    chunks.append(runner.take_finished())
    assert [c.first_frame for c in chunks] == [0, 8, 0]
    assert [c.episode for c in chunks] == [0, 1, 2] and [c.warmup for c in chunks] == [True, False, False]
    c0, c1, c2 = chunks
    np.testing.assert_array_equal(c0.frames, np.arange(7))
    assert list(c0.flags) == [I, I, H, H, I, S, M]
    np.testing.assert_array_equal(c1.frames, np.arange(8, 14))
    assert list(c1.flags) == [I] * 5 + [M]  # the plant restarted after frame 13: its action is unknown
    assert list(c2.flags) == [I] * 4 + [M]  # stopped: the last row is never final
    # the actions are the DM's, c_t - leak c_(t-1), from the next Obs's applied_command; the rows its obs
    seen = {(o.session, o.frame): o for o, _, _, _ in log}
    for c, session in ((c0, "aa"), (c1, "aa"), (c2, "aax")):
        for i, f in enumerate(int(f) for f in c.frames):
            np.testing.assert_array_equal(c.obs[i], seen[(session, f)].obs)
            if c.flags[i] == M:
                assert not c.actions[i].any()
            else:
                want = seen[(session, f + 1)].applied_command - np.float32(0.99) * seen[(session, f)].applied_command
                np.testing.assert_array_equal(c.actions[i], want)
    # held rows: the DM kept its command, so a = (1 - leak) c; the skipped frame's obs is in its row
    np.testing.assert_allclose(c0.actions[2], (1 - 0.99) * seen[("aa", 2)].applied_command, rtol=1e-4, atol=1e-9)
    assert c0.obs[3].any()
    assert runner.counters["rows_held"] == 2 and runner.counters["rows_safe"] == 1
    assert runner.counters["rows_missing"] == 4  # rows 6 and 7 (lost), 13 (restart), the last at stop
    # an episode open at stop without a training window (k + 2 = 4 final rows) is not shipped
    _drive(runner, loop, "aaaa")
    runner.finish()
    assert runner.take_finished() is None and runner.counters["unshipped_rows"] == 4


def test_missing_rows_fill_a_gap_inside_an_episode_and_the_integrator_refills_the_history():
    cfg = _cfg(episode_frames=12, warmup_episodes=0)
    runner = EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3)
    assert runner.offer_policy(runner.build_policy(runner.arch, policy_tensors(_policy(runner.arch))), 1, 5)
    loop = Loop()
    log: list = []
    chunks = _drive(runner, loop, "aaaa" + "ll" + "aaaaaa" + "a", log)
    c = chunks[0]
    assert c.episode == 6 and not c.warmup  # resumed: numbered after the episode the policy was trained on
    np.testing.assert_array_equal(c.frames, np.arange(12))
    assert list(c.flags) == [I, I, P, M, M, M, I, I, P, P, P, P]
    assert not c.obs[4:6].any() and not c.actions[3:6].any() and c.obs[3].any()
    # k = 2: the policy answers once frames t-2 .. t are in (its 2 observations and 2 actions real)
    assert [e[2] for e in _answered(log)][:5] == ["integrator", "integrator", "po4ao", "po4ao", "integrator"]
    assert runner.history_refill_frames == 4  # 2 at start, 2 after the gap
    assert runner.resumed_version == 1


def test_commands_follow_the_dm_and_do_not_jump_after_safe_mode():
    """v_t = clip(leak * applied_command + a_t): after a safe-mode stretch that moved the DM far from
    the actor's last command, the first answer moves it by no more than a normal frame does."""
    cfg = _cfg(episode_frames=50)
    for runner in (EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3), IntegratorRunner(cfg, N_ACT)):
        loop = Loop(scale=0.05)
        log: list = []
        _drive(runner, loop, "a" * 30 + "s" * 15 + "a" * 5, log)
        steps = [np.max(np.abs(v - o.applied_command)) for o, v, _, _ in log]
        normal = max(steps[1:30])
        after = steps[45]
        intent_gap = np.max(np.abs(log[29][1] - log[45][0].applied_command))  # the actor's last command vs the DM's
        assert intent_gap > 5 * normal  # safe mode moved the DM: a command from the actor's own v would jump
        assert after <= normal, (after, normal)
        for o, v, _, _ in log:
            want = np.clip(0.99 * o.applied_command.astype(float) - 0.4 * o.obs.astype(float), -1, 1)
            np.testing.assert_allclose(v, want, rtol=1e-6, atol=1e-7)


def test_restart_resume_skips_warmup_numbers_episodes_on_and_starts_from_the_dms_command():
    cfg = _cfg(episode_frames=10, warmup_episodes=3)
    runner = EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3)
    pol = _policy(runner.arch)
    assert runner.offer_weights(runner.arch, policy_tensors(pol), 7, trained_on_episode=41)
    loop = Loop()
    loop.c = np.full(N_ACT, 0.3, np.float32)  # the DM holds what the previous actor (or safe mode) left
    loop.source = "safe"
    log: list = []
    chunks = _drive(runner, loop, "a" * 21, log)
    assert [c.episode for c in chunks] == [42, 43] and not any(c.warmup for c in chunks)
    assert runner.phase == "policy" and runner.resumed_version == 7 and runner.policy_version == 7
    assert list(chunks[0].flags[:3]) == [I, I, P] and runner.history_refill_frames == 2
    o0, v0, _, _ = log[0]
    assert np.max(np.abs(v0 - 0.3)) < 0.05  # from the DM's 0.3, not from zero
    assert [c.policy_version for c in chunks] == [7, 7]


def test_without_weights_at_start_the_runner_warms_up():
    runner = EpisodeRunner(_cfg(), MASK, BASIS, N_ACT - 3)
    chunks = _drive(runner, Loop(), "a" * 9)
    runner.offer_weights(runner.arch, policy_tensors(_policy(runner.arch)), 1, 0)  # after the first Obs: no resume
    assert chunks[0].warmup and chunks[0].episode == 0 and runner.resumed_version == 0


def test_guard_reference_is_the_median_of_unguarded_episodes_and_a_tripped_version_waits_for_newer_weights():
    cfg = _cfg(episode_frames=10, warmup_episodes=0, guard_factor=4.0, guard_frames=3, guard_reference_episodes=3)
    runner = EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3)
    tensors = policy_tensors(_policy(runner.arch))
    loop = Loop()
    # no weights yet: integrator episodes at three powers; the reference is their median
    for scale in (0.01, 0.03, 0.02):
        loop.scale = scale
        _drive(runner, loop, "a" * 10)
    loop.scale = 0.2
    _drive(runner, loop, "a")  # closes the third
    powers = list(runner._powers)
    assert len(powers) == 3 and powers[1] > powers[2] > powers[0]
    assert runner.reference_power == pytest.approx(powers[2])  # the median: the 0.02 episode's
    assert runner.offer_weights(runner.arch, tensors, 1, trained_on_episode=2)
    _drive(runner, loop, "a" * 10)  # episode 3, loud, integrator: not guarded, a reference
    assert runner.guard_events == 0 and runner.controller == "po4ao"
    powers = list(runner._powers)
    assert len(powers) == 3 and runner.reference_power == pytest.approx(float(np.median(powers)))
    _drive(runner, loop, "a" * 9)  # episode 4: the policy, loud: the guard trips on the third frame
    assert runner.guard_events == 1 and runner.tripped_episode == 4 and runner.suspended_version == 1
    loop.scale = 0.02
    _drive(runner, loop, "a")  # closes episode 4
    assert list(runner._powers) == powers  # a guarded episode is not a reference
    assert runner.offer_weights(runner.arch, tensors, 2, trained_on_episode=3)  # newer, not trained on episode 4
    chunks = _drive(runner, loop, "a" * 20)
    assert runner.policy_version == 2 and runner.controller == "integrator" and runner.tripped_episode == 4
    assert chunks and all(not (c.flags == P).any() and c.policy_version == 0 for c in chunks)
    assert runner.offer_weights(runner.arch, tensors, 3, trained_on_episode=4)  # taken at the next boundary
    chunks = _drive(runner, loop, "a" * 20)
    assert runner.policy_version == 3 and runner.controller == "po4ao" and runner.tripped_episode == -1
    assert [c.policy_version for c in chunks] == [0, 3] and (chunks[-1].flags == P).all()


def test_a_stale_prepared_step_is_recomputed_when_the_dm_did_not_take_the_command():
    """Fast path: the layer-1 history part prepared from the action the actor sent is wrong once the
    next Obs says the DM held or ran safe mode; the runner corrects the action and recomputes."""
    cfg = _cfg(episode_frames=30, warmup_episodes=0)
    runners = [EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3, fast=f) for f in (True, False)]
    tensors = policy_tensors(_policy(runners[0].arch))
    for r in runners:
        assert r.offer_weights(r.arch, tensors, 1)
    loops = [Loop(seed=3), Loop(seed=3)]
    logs: list[list] = [[], []]
    pattern = "aaaaadaasssaakaaadda"
    for r, lp, lg in zip(runners, loops, logs):
        _drive(r, lp, pattern, lg)
    assert runners[0].action_corrections >= 6
    for (_, v_fast, by, _), (_, v_ref, _, _) in zip(*logs):
        assert v_fast is None or by == "integrator" or np.max(np.abs(v_fast - v_ref)) <= 1e-5 * max(np.max(np.abs(v_ref)), 1e-3)


# ---------------------------------------------------------------------------------------------
# The state test


def _frames_table(chunks: list[m.ReplayChunk]) -> dict[int, tuple[np.ndarray, np.ndarray, int]]:
    table = {}
    for c in chunks:
        for i, f in enumerate(c.frames):
            table[int(f)] = (c.obs[i], c.actions[i], int(c.flags[i]))
    return table


def _learner_state(table, t: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The learner's construction on the rows t-k .. t of the actor's chunks, joined across episodes."""
    rows = range(t - k, t + 1)
    assert all(f in table and table[f][2] != M or f == t for f in rows), f"frame {t}: a state over rows never known"
    obs = np.stack([table[f][0] for f in rows])
    act = np.stack([table[f][1] for f in rows])
    return state_from_rows(obs, act, k, k)


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "reference"])
def test_the_state_the_actor_feeds_the_policy_is_the_one_the_learner_builds_from_its_chunks(fast):
    torch.set_num_threads(1)
    k = 4
    cfg = _cfg(episode_frames=23, warmup_episodes=1, history=k, filters=8)
    runner = EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3, fast=fast)
    pol = _policy(runner.arch, seed=4)
    fed: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
    runner.state_hook = lambda frame, oh, ah, a: fed.append((frame, oh, ah, a))
    rng = np.random.default_rng(7)
    loop = Loop(seed=8)
    # random episodes: mostly answered, with drops, skips, losses and safe-mode stretches
    events = rng.choice(list("adkls"), size=600, p=[0.8, 0.06, 0.05, 0.04, 0.05])
    pattern = "a" * 30 + "".join(events)
    chunks = _drive(runner, loop, pattern[:40])
    assert runner.offer_weights(runner.arch, policy_tensors(pol), 1)
    chunks += _drive(runner, loop, pattern[40:])
    runner.finish()
    chunks += [c] if (c := runner.take_finished()) is not None else []
    assert len(fed) > 300
    table = _frames_table(chunks)
    kinds = {H: 0, S: 0, M: 0}
    for c in chunks:
        for f in c.flags:
            kinds[int(f)] = kinds.get(int(f), 0) + 1
    assert kinds[H] > 10 and kinds[S] > 10 and kinds[M] > 10
    scale = torch.tensor([1 / float(pol.obs_scale)] * k + [1 / float(pol.act_scale)] * k)
    held_in_state = 0
    for frame, oh, ah, a in fed:
        o_want, a_want = _learner_state(table, frame, k)
        np.testing.assert_array_equal(oh, o_want, err_msg=f"frame {frame}: observation history")
        np.testing.assert_array_equal(ah, a_want, err_msg=f"frame {frame}: action history")
        held_in_state += any(table[f][2] in (H, S) for f in range(frame - k, frame))
        # and the policy acted on that state (a stale prepared layer 1 would not)
        grid = torch.zeros(1, 2 * k, N * N)
        grid[0, :k] = torch.from_numpy(o_want)
        grid[0, k:] = torch.from_numpy(a_want)
        with torch.no_grad():
            ref = (pol(grid.view(1, 2 * k, N, N) * scale[None, :, None, None])[0] * float(pol.act_scale)).numpy()
        assert np.max(np.abs(a - ref)) <= 1e-5 * np.max(np.abs(ref)), frame
    assert held_in_state > 50  # the states crossed held and safe rows, not only clean ones
