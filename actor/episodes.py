"""The actor's episode runner: warm-up protocol, PO4AO, the divergence guard, episode records.

- warm-up (the first `warmup_episodes` episodes): integrator + exploration noise projected on the
  controlled modes (F N(0, sigma^2 I)), sigma falling linearly from sigma_max (warmup_noise x full
  stroke of 2 command units) in the first episode to 0 after the last;
- policy: a_t = pi_theta(s_t) once weights exist (the integrator until then), new weights taken only
  at episode boundaries, only if newer and of the same architecture;
- guard: when the observation power exceeds guard_factor x the last warm-up episode's for
  guard_frames consecutive frames (or the policy's output is not finite), the integrator runs the
  rest of the episode (recording goes on: those frames teach the model), and that policy version is
  not tried again: the policy comes back with the next newer version (the learner publishes one
  every cycle, trained on the episode that tripped the guard);
- every episode becomes one `ReplayChunk` (obs, applied actions, warm-up, policy version): the
  record is the message, its envelope (loop, session, seq) left for the `ReplaySender` to stamp.

It implements `po4ao.actor.runner.Runner` in full; the command law v_t = clip(leak v_(t-1) + a_t)
is the integrator's (`po4ao.common.control.integrator.leaky_command`), whoever gives a_t.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from po4ao.common.config import Config
from po4ao.common.control.integrator import leaky_command
from po4ao.common.control.networks import make_arch, modal_filter, same_architecture
from po4ao.common.transport.messages import ReplayChunk

from .controllers import IntegratorController, PO4AOController

FULL_STROKE = 2.0
"""Commands span [-1, 1]."""


class EpisodeRunner:
    """PO4AO's runner (a `po4ao.actor.runner.Runner`): warm-up, policy, guard, one ReplayChunk per episode."""

    def __init__(self, cfg: Config, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int):
        hp = cfg.po4ao
        self.hp = hp
        self.leak = cfg.control.leak
        self.n_act = int(np.asarray(mask).sum())
        self.arch = make_arch(mask, hp.history, hp.filters, hp.action_clip)
        self.filter = modal_filter(modal_basis, n_controlled)
        self.integrator = IntegratorController(cfg.control.gain)
        self.po4ao = PO4AOController(self.arch)
        self.rng = np.random.default_rng(hp.seed + 1)
        T = hp.episode_frames
        self._obs = np.zeros((T, self.n_act), np.float32)
        self._act = np.zeros((T, self.n_act), np.float32)
        self.command = np.zeros(self.n_act)
        self.episode = 0
        self.frame = 0
        self._t = 0
        self._first_frame = 0
        self._pending: tuple[Any, int] | None = None  # (prepared policy, version)
        self._finished: ReplayChunk | None = None
        self.guard_events = 0
        """Times the divergence guard fired [-]."""
        self.suspended_version = 0
        """The policy version the guard took out of the loop (0: none): it waits for a newer one."""
        self.guard_reason = ""
        """Why the guard last fired (for the service's log)."""
        self.reference_power: float | None = None
        self._start_episode()

    # -- state ---------------------------------------------------------------------------------------
    @property
    def phase(self) -> str:
        return "warmup" if self.episode < self.hp.warmup_episodes else "policy"

    @property
    def policy_version(self) -> int:
        return self.po4ao.version

    @property
    def controller(self) -> str:
        if self._use_policy and not self._guarded:
            return self.po4ao.name
        return self.integrator.name

    def noise_sigma(self, episode: int) -> float:
        """Exploration-noise rms per actuator in warm-up episode `episode`, before the projection on
        the controlled modes (which keeps sqrt(n_controlled / n_act) of it) [command units]."""
        n = self.hp.warmup_episodes
        return self.hp.warmup_noise * FULL_STROKE * max(0.0, 1.0 - episode / n) if episode < n else 0.0

    def _start_episode(self) -> None:
        if self._pending is not None:
            policy, version = self._pending
            self._pending = None
            self.po4ao.install(policy, version)
        self._t = 0
        self._guarded = False
        self._over = 0
        self._sigma = self.noise_sigma(self.episode)
        self._use_policy = (self.phase == "policy" and self.po4ao.policy is not None
                            and self.po4ao.version != self.suspended_version)

    # -- the hot path --------------------------------------------------------------------------------
    def step(self, obs: np.ndarray) -> np.ndarray:
        """o_t -> v_t (full DM command)."""
        self.po4ao.push_obs(obs)
        if self._use_policy and not self._guarded:
            a = self.po4ao.step(obs)
            if not np.all(np.isfinite(a)):  # broken weights: the integrator takes this frame and the episode
                self._trip_guard("the policy's output is not finite")
                a = self.integrator.step(obs)
            elif self.reference_power is not None:
                self._guard(obs)
        else:
            a = self.integrator.step(obs)
            if self._sigma > 0:
                a = a + self.filter @ (self._sigma * self.rng.standard_normal(self.n_act))
        v = leaky_command(self.command, a, self.leak)
        applied = v - self.leak * self.command  # what the DM will really do (after the clamp)
        self.command = v
        self.po4ao.push_action(applied)
        self._obs[self._t] = obs
        self._act[self._t] = applied
        self._t += 1
        self.frame += 1
        if self._t == self.hp.episode_frames:
            self._close_episode()
        return v

    def _guard(self, obs: np.ndarray) -> None:
        power = float(obs @ obs) / self.n_act
        self._over = self._over + 1 if power > self.hp.guard_factor * self.reference_power else 0
        if self._over >= self.hp.guard_frames:
            self._trip_guard(f"observation power {power:.3g} above {self.hp.guard_factor:g} x the warm-up's "
                             f"{self.reference_power:.3g} for {self._over} frames")

    def _trip_guard(self, reason: str) -> None:
        """The integrator for the rest of the episode; this policy version stays out until a newer one."""
        self.guard_reason = reason
        self._guarded = True
        self.guard_events += 1
        self.suspended_version = self.po4ao.version

    def _close_episode(self) -> None:
        warm = self.phase == "warmup"
        if warm and self.episode == self.hp.warmup_episodes - 1:
            self.reference_power = float(np.mean(self._obs.astype(float) ** 2))  # the last, quietest warm-up episode
        self._finished = ReplayChunk(  # the envelope is the sender's to stamp: an unstamped one cannot be encoded
            loop="", episode=self.episode, first_frame=self._first_frame, obs=self._obs.copy(), actions=self._act.copy(),
            warmup=warm, policy_version=self.po4ao.version if self._use_policy else 0)
        self.episode += 1
        self._first_frame = self.frame
        self._start_episode()

    # -- off the hot path ---------------------------------------------------------------------------
    def prepare_next(self) -> bool:
        """Between frames, once the command of this frame is out: precompute the policy's work that
        does not depend on the next observation (the first layer's history part), so that the next
        step() is left with the critical path only. Optional: step() gives the same commands whether
        or not this was called (it then does the work itself). Nothing to do (False) while the
        integrator answers (warm-up, no policy yet, guard)."""
        if self._use_policy and not self._guarded:
            return self.po4ao.prepare_next()
        return False

    def take_finished(self) -> ReplayChunk | None:
        """The episode the last step closed (once), or None."""
        rec, self._finished = self._finished, None
        return rec

    def offer_weights(self, arch: dict[str, Any], tensors: dict[str, np.ndarray], version: int) -> bool:
        """Keep newer weights of the same architecture for the next episode boundary (the policy is
        built here, off the per-frame path; the boundary only swaps a reference)."""
        newest = max(self.po4ao.version, self._pending[1] if self._pending else 0)
        if version <= newest or not same_architecture(arch, self.arch):
            return False
        policy = self.po4ao.prepare(arch, tensors)
        if policy is None:
            return False
        self._pending = (policy, version)
        return True
