"""Replay: episodes of (obs, action) sequences, windows that never cross an episode boundary.

Warm-up episodes are kept apart (they hold the exploration that teaches the model what actions do)
and sampled at a set share once policy episodes exist; policy episodes are a bounded FIFO.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np


class Replay:
    def __init__(self, max_policy_episodes: int):
        self.warmup: list[tuple[np.ndarray, np.ndarray]] = []
        self.policy: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max_policy_episodes)

    def add(self, obs: np.ndarray, actions: np.ndarray, warmup: bool) -> None:
        """One episode: obs[t] is o_t and actions[t] the a_t that answered it, (T, n_act) each."""
        obs = np.asarray(obs, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        if obs.shape != actions.shape or obs.ndim != 2:
            raise ValueError(f"episode obs {obs.shape} and actions {actions.shape} must both be (T, n_act)")
        (self.warmup if warmup else self.policy).append((obs, actions))

    @property
    def n_episodes(self) -> int:
        return len(self.warmup) + len(self.policy)

    @property
    def n_frames(self) -> int:
        return sum(len(o) for o, _ in self.warmup) + sum(len(o) for o, _ in self.policy)

    def sample(self, batch: int, length: int, rng: np.random.Generator, warmup_share: float) -> tuple[np.ndarray, np.ndarray]:
        """`batch` windows of `length` consecutive frames, each inside one episode: (B, L, n_act) obs and actions.

        With policy episodes present, round(batch * warmup_share) windows come from the warm-up buffer.
        """
        n_warm = batch if not self.policy else int(round(batch * warmup_share))
        parts = [self._from(self.warmup, n_warm, length, rng), self._from(list(self.policy), batch - n_warm, length, rng)]
        parts = [p for p in parts if p is not None]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    @staticmethod
    def _from(episodes: list, n: int, length: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
        if n <= 0:
            return None
        starts = np.array([max(len(o) - length + 1, 0) for o, _ in episodes])
        if starts.sum() == 0:
            raise ValueError(f"no episode holds a window of {length} frames")
        ep = rng.choice(len(episodes), size=n, p=starts / starts.sum())  # uniform over all valid windows
        obs, act = [], []
        for e in ep:
            s = rng.integers(starts[e])
            o, a = episodes[e]
            obs.append(o[s : s + length])
            act.append(a[s : s + length])
        return np.stack(obs), np.stack(act)

    def state_dict(self) -> dict[str, Any]:
        return {"warmup": list(self.warmup), "policy": list(self.policy), "maxlen": self.policy.maxlen}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.warmup = list(d["warmup"])
        self.policy = deque(d["policy"], maxlen=d["maxlen"])
