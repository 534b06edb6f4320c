"""Replay: episodes of (obs, action) rows with their plant frames and flags, and the training windows
in them that the contract allows.

A training window is k + 2 rows t-k .. t+1 of one episode (k = po4ao.history). It is valid only if
its frames are consecutive and every row's flag is POLICY or INTEGRATOR (the action was the actor's
and the DM applied it as sent); anything else would teach the model a wrong delay or actions that
never happened. The valid start positions are computed once, when the episode is added, and the
rejected ones counted by the reason of their first offending row (`WindowCounts`). Sampling is
uniform over the valid windows.

Warm-up episodes are kept apart (they hold the exploration that teaches the model what actions do)
and sampled at a set share once policy episodes exist; policy episodes are a bounded FIFO.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from po4ao.common.transport.messages import FLAG_INTEGRATOR, FLAG_POLICY, REPLAY_FLAGS

REJECT_REASONS = ("held", "safe", "missing", "gap")
"""Why a window position is rejected: its first offending row's flag, or 'gap' (that row's frame
does not follow the previous row's). A row with both a gap and a bad flag counts as its flag."""
GOOD_FLAGS = (FLAG_POLICY, FLAG_INTEGRATOR)
"""Flags of the rows a training window may hold."""


def state_from_rows(obs: np.ndarray, actions: np.ndarray, t: int, history: int) -> tuple[np.ndarray, np.ndarray]:
    """The histories the state s_t is built from, newest first, in DM-vector space (raw: before the
    warm-up normalisation and before gridding; the trainer does both after this).

    obs, actions: (..., T, n_act), row i = frame i of one episode (o_i and the DM's action a_i taken
    after it); any leading axes (a batch of windows) are kept. Returns
    obs_hist = (o_t, o_(t-1), ..., o_(t-k+1)) and act_hist = (a_(t-1), ..., a_(t-k)), (..., k, n_act)
    each, k = history; needs k <= t < T. The reference for the Trainer's batched state building
    (which gathers the same rows in one pass; a test holds the two equal).
    """
    obs, actions = np.asarray(obs), np.asarray(actions)
    k, T = history, obs.shape[-2]
    if not k <= t < T:
        raise ValueError(f"row {t} has no {k}-frame history in {T} rows (needs {k} <= t < {T})")
    obs_hist = obs[..., t - k + 1 : t + 1, :][..., ::-1, :]
    act_hist = actions[..., t - k : t, :][..., ::-1, :]
    return np.ascontiguousarray(obs_hist), np.ascontiguousarray(act_hist)


@dataclass
class WindowCounts:
    """One episode's window positions: valid, and rejected by reason (REJECT_REASONS) [windows]."""

    valid: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())


def valid_starts(frames: np.ndarray, flags: np.ndarray, window: int) -> tuple[np.ndarray, WindowCounts]:
    """(start rows of the valid windows of `window` rows, the counts by reason).

    frames: int (T,) increasing plant frames; flags: uint8 (T,) REPLAY_FLAGS codes.
    """
    frames, flags = np.asarray(frames, np.int64), np.asarray(flags, np.uint8)
    T = len(frames)
    n = max(T - window + 1, 0)
    rows = np.arange(T)
    bad_flag = ~np.isin(flags, GOOD_FLAGS)
    gap = np.zeros(T, bool)
    gap[1:] = frames[1:] != frames[:-1] + 1  # row i does not follow row i-1
    # the first bad-flag row at or after each row, and the first gap row after it (a gap at a
    # window's first row concerns the row before the window)
    next_flag = np.minimum.accumulate(np.where(bad_flag, rows, T)[::-1])[::-1]
    next_gap = np.minimum.accumulate(np.where(gap, rows, T)[::-1])[::-1]
    next_gap = np.append(next_gap[1:], T)
    f, g = next_flag[:n], next_gap[:n]
    first = np.minimum(f, g)
    ok = first >= np.arange(n) + window
    counts = WindowCounts(valid=int(ok.sum()))
    by_flag = ~ok & (f <= g)  # a row with both a bad flag and a gap counts as its flag
    for code in np.unique(flags[f[by_flag]]):
        counts.rejected[REPLAY_FLAGS[int(code)]] += int(np.sum(flags[f[by_flag]] == code))
    counts.rejected["gap"] += int(np.sum(~ok & (f > g)))
    return np.flatnonzero(ok).astype(np.int64), counts


@dataclass
class Episode:
    """One episode in the replay: rows and the start rows of its valid windows."""

    obs: np.ndarray
    """(T, n_act) float32 [DM command units]."""
    actions: np.ndarray
    """(T, n_act) float32, the DM's actions [DM command units]."""
    frames: np.ndarray
    """(T,) int64 plant frames [frames]."""
    flags: np.ndarray
    """(T,) uint8 REPLAY_FLAGS codes."""
    episode: int
    """The actor's episode number (ReplayChunk.episode; -1: unknown)."""
    starts: np.ndarray
    """Start rows of the valid training windows."""

    def valid_rows(self, window: int) -> np.ndarray:
        """Bool (T,): the rows some valid window holds (the data training sees)."""
        rows = np.zeros(len(self.obs), bool)
        for s in self.starts:
            rows[s : s + window] = True
        return rows


class Replay:
    def __init__(self, max_policy_episodes: int, window: int):
        if window < 1:
            raise ValueError(f"a training window holds at least one row, not {window}")
        self.window = window
        self.warmup: list[Episode] = []
        self.policy: deque[Episode] = deque(maxlen=max_policy_episodes)

    def add(self, obs: np.ndarray, actions: np.ndarray, warmup: bool, *, frames: np.ndarray | None = None,
            flags: np.ndarray | None = None, episode: int = -1) -> WindowCounts:
        """One episode: obs[t] is o_t and actions[t] the DM's a_t after it, (T, n_act) each; frames
        (T,) its plant frames (default 0 .. T-1) and flags (T,) its REPLAY_FLAGS (default all
        POLICY). Returns its window counts (an episode without a valid window is kept, never sampled)."""
        obs = np.asarray(obs, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        if obs.shape != actions.shape or obs.ndim != 2:
            raise ValueError(f"episode obs {obs.shape} and actions {actions.shape} must both be (T, n_act)")
        T = len(obs)
        frames = np.arange(T, dtype=np.int64) if frames is None else np.asarray(frames, np.int64)
        flags = np.full(T, FLAG_POLICY, np.uint8) if flags is None else np.asarray(flags, np.uint8)
        if frames.shape != (T,) or flags.shape != (T,):
            raise ValueError(f"episode frames {frames.shape} and flags {flags.shape} must both be ({T},)")
        if T > 1 and not np.all(np.diff(frames) > 0):
            raise ValueError("episode frames must increase")
        if flags.size and int(flags.max()) >= len(REPLAY_FLAGS):
            raise ValueError(f"episode flag {int(flags.max())} is not one of 0 .. {len(REPLAY_FLAGS) - 1}")
        starts, counts = valid_starts(frames, flags, self.window)
        (self.warmup if warmup else self.policy).append(Episode(obs, actions, frames, flags, int(episode), starts))
        return counts

    @property
    def n_episodes(self) -> int:
        return len(self.warmup) + len(self.policy)

    @property
    def n_frames(self) -> int:
        return sum(len(e.obs) for e in self.warmup) + sum(len(e.obs) for e in self.policy)

    @property
    def n_windows(self) -> int:
        """Valid training windows held [windows]."""
        return sum(len(e.starts) for e in self.warmup) + sum(len(e.starts) for e in self.policy)

    @property
    def newest_episode(self) -> int:
        """The newest actor episode number held (-1: none, or none known)."""
        return max((e.episode for e in (*self.warmup, *self.policy)), default=-1)

    def warmup_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(obs, actions) of the warm-up rows some valid window holds, (N, n_act) each (the data
        the normalisation scales come from)."""
        rows = [(e.obs[m], e.actions[m]) for e in self.warmup if (m := e.valid_rows(self.window)).any()]
        if not rows:
            n = self.warmup[0].obs.shape[1] if self.warmup else 0
            return np.zeros((0, n), np.float32), np.zeros((0, n), np.float32)
        return np.concatenate([o for o, _ in rows]), np.concatenate([a for _, a in rows])

    def sample(self, batch: int, rng: np.random.Generator, warmup_share: float,
               out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """`batch` valid windows (of `window` rows, each inside one episode): (B, window, n_act) obs and actions.

        With policy episodes holding valid windows, round(batch * warmup_share) windows come from
        the warm-up buffer (first), the rest from the policy episodes; within each, uniform over the
        valid windows. out: float32 (B, window, n_act) arrays to fill and return (no allocation).
        """
        if not self.n_episodes:
            raise ValueError("the replay holds no episode to sample from")
        has_policy = any(len(e.starts) for e in self.policy)
        n_warm = batch if not has_policy else int(round(batch * warmup_share))
        n_act = (self.warmup or list(self.policy))[0].obs.shape[1]
        if out is None:
            out = (np.empty((batch, self.window, n_act), np.float32), np.empty((batch, self.window, n_act), np.float32))
        obs, act = out
        if obs.shape != (batch, self.window, n_act) or act.shape != obs.shape:
            raise ValueError(f"sample buffers {obs.shape}, {act.shape} are not ({batch}, {self.window}, {n_act})")
        self._into(self.warmup, rng, obs[:n_warm], act[:n_warm])
        self._into(self.policy, rng, obs[n_warm:], act[n_warm:])
        return obs, act

    def _into(self, episodes, rng: np.random.Generator, obs: np.ndarray, act: np.ndarray) -> None:
        n = len(obs)
        if n <= 0:
            return
        counts = np.fromiter((len(e.starts) for e in episodes), np.int64, count=len(episodes))
        total = int(counts.sum())
        if total == 0:
            raise ValueError(f"no episode holds a valid window of {self.window} frames")
        ends = np.cumsum(counts)
        pick = rng.integers(total, size=n)  # uniform over all valid windows
        ep = np.searchsorted(ends, pick, side="right")
        at = pick - (ends[ep] - counts[ep])
        L = self.window
        eps = episodes if isinstance(episodes, list) else list(episodes)
        for i, (e, j) in enumerate(zip(ep.tolist(), at.tolist())):
            src = eps[e]
            s = int(src.starts[j])
            obs[i] = src.obs[s : s + L]
            act[i] = src.actions[s : s + L]

    def state_dict(self) -> dict[str, Any]:
        def pack(e: Episode) -> dict[str, Any]:
            return {"obs": e.obs, "actions": e.actions, "frames": e.frames, "flags": e.flags, "episode": e.episode}

        return {"warmup": [pack(e) for e in self.warmup], "policy": [pack(e) for e in self.policy],
                "maxlen": self.policy.maxlen, "window": self.window}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Episodes as `state_dict` wrote them (valid windows recomputed for this replay's window)."""
        def unpack(e: dict[str, Any]) -> Episode:
            starts, _ = valid_starts(e["frames"], e["flags"], self.window)
            return Episode(np.asarray(e["obs"], np.float32), np.asarray(e["actions"], np.float32),
                           np.asarray(e["frames"], np.int64), np.asarray(e["flags"], np.uint8), int(e["episode"]), starts)

        self.warmup = [unpack(e) for e in d["warmup"]]
        self.policy = deque((unpack(e) for e in d["policy"]), maxlen=d["maxlen"])
