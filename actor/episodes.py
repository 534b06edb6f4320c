"""The actor's episode runner: warm-up protocol, PO4AO, the divergence guard, episode records.

- warm-up (the first `warmup_episodes` episodes): integrator + exploration noise projected on the
  controlled modes (F N(0, sigma^2 I)), sigma falling linearly from sigma_max (warmup_noise x full
  stroke of 2 command units) in the first episode to 0 after the last;
- policy: a_t = pi_theta(s_t) once weights exist (the integrator until then), new weights taken only
  at episode boundaries, only if newer and of the same architecture;
- dither (an option under trial, off by default): in a `dither_fraction` share of the policy
  episodes, a_t = pi_theta(s_t) + F N(0, sigma_d^2 I) at the frames the policy answers (sigma_d =
  dither_sigma x full stroke, projected like the warm-up noise), so that the dynamics model keeps
  seeing the loop's response to actions the policy would not take; the replay records the DM's
  action, dither included, as always. Which episodes, and each one's noise, follow from
  (seed, episode number) alone: reproducible, and the same after a restart;
- the history follows the DM (`po4ao.actor.rows`): every Obs received enters it (`step` for the
  answered one, `observe` for one received but skipped), with the DM's actions, and v_t =
  clip(leak c_(t-1) + a_t) starts from the DM's command c_(t-1) (Obs.applied_command), never from
  this actor's intent. A break (a frame gap, a new plant session) empties it: the integrator
  answers until k + 1 consecutive frames are in (the state's k observations and k actions all
  real; counted in `history_refill_frames`);
- resume: weights offered before the first Obs (a policy exists at start) put the runner straight
  into the policy phase (no warm-up episode), episodes numbered from the weights'
  trained_on_episode + 1;
- guard: when the observation power exceeds guard_factor x the reference for guard_frames
  consecutive frames the policy answered (or its output is not finite), the integrator runs the
  rest of the episode (recording goes on: those frames teach the model). Reference: the median
  observation power of the last `guard_reference_episodes` episodes that were not guarded. The
  version that tripped stays out, and so does any other, until weights with a newer version and
  trained_on_episode >= the tripped episode are in;
- lockstep training (`po4ao.cycles_per_episode` > 0, `awaited_training`): the Obs that opens policy
  episode e waits in the actor until weights trained on episode e - 2 are in (not the first policy
  episode after a warm-up, nor under the operator's hold);
- operator (`configure`, `restart_warmup`, applied at an episode boundary): the integrator law's
  gain; `hold` keeps newer policy versions waiting (the newest kept, installed at the first boundary
  after the hold ends); a warm-up restart runs `warmup_episodes` episodes of warm-up again from the
  next episode, the noise schedule from its start (sigma_max), policy and guard state kept;
- every episode becomes one `ReplayChunk` (obs, the DM's actions, frames, flags, warm-up, policy
  version), shipped once its last row is final (the next Obs came): the record is the message, its
  envelope (loop, session, seq) left for the `ReplaySender` to stamp. An episode spans
  `episode_frames` plant frames from its first row; its rows run to the last frame received (a gap
  that crosses the end, or a new plant session, ends it early). `finish()` at stop closes the open
  episode with its last row MISSING (its action is never known), if its other rows hold a
  training window (k + 2 rows; shorter: dropped).

It implements `po4ao.actor.runner.Runner` in full; the command law v_t = clip(leak v_(t-1) + a_t)
is the integrator's (`po4ao.common.control.integrator.leaky_command`), whoever gives a_t.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from po4ao.common.config import Config
from po4ao.common.control.integrator import leaky_command
from po4ao.common.control.networks import make_arch, modal_projection, same_architecture
from po4ao.common.transport.messages import FLAG_INTEGRATOR, FLAG_MISSING, FLAG_POLICY, Obs, ReplayChunk

from .controllers import IntegratorController, PO4AOController
from .inference import InferencePath
from .rows import DMFollower, dm_action

log = logging.getLogger("po4ao.actor")

FULL_STROKE = 2.0
"""Commands span [-1, 1]."""
DITHER_STREAM = 2
"""Tags the dither's seed sequences (seed, DITHER_STREAM, episode): apart from the warm-up noise's stream."""

StateHook = Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]
"""(frame, obs history (k, n_act), action history (k, n_act), the policy's action (n_act,)): what
the policy was fed at a frame it answered, newest first, raw units (tests and diagnostics)."""


class EpisodeRunner:
    """PO4AO's runner (a `po4ao.actor.runner.Runner`): warm-up, policy, guard, one ReplayChunk per episode."""

    def __init__(self, cfg: Config, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int, fast: bool = True,
                 path: InferencePath | None = None):
        hp = cfg.po4ao
        self.hp = hp
        self.leak = cfg.control.leak
        self.k = int(hp.history)
        self.n_act = n_act = int(np.asarray(mask).sum())
        self.arch = make_arch(mask, hp.history, hp.filters, hp.action_clip, hp.modal_branch)
        self.modal_q = modal_projection(modal_basis, n_controlled)  # the modal filter is Q Q^T
        self.integrator = IntegratorController(cfg.control.gain)
        self.po4ao = PO4AOController(self.arch, fast=fast, path=path)
        self.rng = np.random.default_rng(hp.seed + 1)
        self.dm = DMFollower(n_act, self.leak)
        T = self.T = hp.episode_frames
        self._obs = np.zeros((T, n_act), np.float32)
        self._act = np.zeros((T, n_act), np.float32)
        self._flags = np.zeros(T, np.uint8)
        self._got = np.zeros(T, bool)  # rows whose Obs came (the guard's power is over these)
        self._n = 0  # rows of the open episode
        self._first_frame = 0
        self._expected = np.zeros(n_act, np.float32)  # the action of the last answer, as the DM would take it
        self._expected_in = False  # ... already in the history (final only once the next Obs agrees)
        self._v32 = np.zeros(n_act, np.float32)
        self.episode = 0
        """The open episode's number (episodes closed so far, unless resumed) [-]."""
        self.warmup_start = 0
        """The first episode of the last warm-up (a restart moves it) [-] ..."""
        self.warmup_end = hp.warmup_episodes
        """... and the episode after it: episodes in [warmup_start, warmup_end) are warm-up (none after a resume) [-]."""
        self.warmup_restarts = 0
        """Warm-ups the operator restarted [-]."""
        self.restart_due = False
        """A warm-up restart waits for the next episode start."""
        self.hold = False
        """The operator holds the policy in the loop: newer versions wait (`offer_policy` keeps the newest)."""
        self._started = False
        self._pending: tuple[Any, int, int] | None = None  # (built policy, version, trained_on_episode)
        self._finished: deque[ReplayChunk] = deque()
        self.guard_events = 0
        """Times the divergence guard fired [-]."""
        self.suspended_version = 0
        """The policy version the guard took out of the loop (0: none) ..."""
        self.tripped_episode = -1
        """... in this episode (-1: none): the policy is back with a newer version trained on it."""
        self.guard_reason = ""
        """Why the guard last fired (for the service's log)."""
        self._powers: deque[float] = deque(maxlen=hp.guard_reference_episodes)
        self.reference_power: float | None = None
        """The guard's reference: median obs power of the last unguarded episodes (None before one) [DM units^2]."""
        self.history_refill_frames = 0
        """Frames the integrator answered while the policy waited for a full history [frames]."""
        self.action_corrections = 0
        """Answers the DM did not take as sent: the history's last action corrected (and the
        prepared layer-1 part recomputed) [frames]."""
        self.unshipped_rows = 0
        """Rows of an episode open at stop too short to ship (no training window in it) [frames]."""
        self.resumed_version = 0
        """The policy version this runner started on, skipping warm-up (0: it did not resume) [-]."""
        self.answered_by = self.integrator.name
        """The law that answered the last step (the Cmd's `controller`)."""
        self.answered_version = 0
        """The policy version that answered it (0: the integrator) [-]."""
        self.state_hook: StateHook | None = None
        """Called with what the policy was fed, at each frame it answers (None: not at all)."""
        self.dither_frames = 0
        """Policy answers that carried the exploration dither [frames]."""
        self._dither = 0.0
        self._dither_rng: np.random.Generator | None = None
        self._guarded = False
        self._over = 0
        self._use_policy = False
        self._sigma = self.noise_sigma(0)

    # -- state ---------------------------------------------------------------------------------------
    def describe_inference(self) -> str:
        """PO4AO's inference path and why, e.g. "compiled C++ (fp32, ...), modal filter dense 241x241"."""
        return self.po4ao.describe(int(np.shape(self.modal_q)[1]))

    @property
    def phase(self) -> str:
        return "warmup" if self.warmup_start <= self.episode < self.warmup_end else "policy"

    @property
    def policy_version(self) -> int:
        return self.po4ao.version

    @property
    def waiting_version(self) -> int:
        """The version of the policy waiting for an episode boundary (0: none) [-]."""
        pending = self._pending
        return pending[1] if pending is not None else 0

    @property
    def controller(self) -> str:
        """The law that answers the next frame (if it follows the last one)."""
        if self._use_policy and not self._guarded and self.dm.run >= self.k:
            return self.po4ao.name
        return self.integrator.name

    @property
    def counters(self) -> dict[str, int]:
        """The runner's counters for the status: rows by flag, refill, corrections, resume, rows not shipped."""
        return {**self.dm.counts(), "history_refill_frames": self.history_refill_frames,
                "action_corrections": self.action_corrections, "resumed_version": self.resumed_version,
                "unshipped_rows": self.unshipped_rows, "dither_frames": self.dither_frames,
                "warmup_restarts": self.warmup_restarts}

    def noise_sigma(self, episode: int) -> float:
        """Exploration-noise rms per actuator in warm-up episode `episode` (counted from the warm-up's
        start: 0 is its first), before the projection on
        the controlled modes (which keeps sqrt(n_controlled / n_act) of it) [command units]."""
        n = self.hp.warmup_episodes
        return self.hp.warmup_noise * FULL_STROKE * max(0.0, 1.0 - episode / n) if episode < n else 0.0

    def dither_sigma(self, episode: int) -> float:
        """Dither rms per actuator in episode `episode`, before the projection on the controlled modes
        [command units]: dither_sigma x full stroke in a dither_fraction share of the policy episodes,
        evenly spread (episode e is one when floor((e + 1) f) > floor(e f)), else 0."""
        f, sigma = self.hp.dither_fraction, self.hp.dither_sigma
        if f <= 0 or sigma <= 0 or self.warmup_start <= episode < self.warmup_end:
            return 0.0
        return sigma * FULL_STROKE if int(np.floor((episode + 1) * f)) > int(np.floor(episode * f)) else 0.0

    def _suspended(self) -> bool:
        p = self.po4ao
        return self.tripped_episode >= 0 and not (p.version > self.suspended_version and p.trained_on >= self.tripped_episode)

    def _start_episode(self, frame: int) -> None:
        if self._pending is not None and not self.hold:
            policy, version, trained_on = self._pending
            self._pending = None
            self.po4ao.install(policy, version, trained_on)
        if not self._started:
            self._started = True
            if self.po4ao.policy is not None:  # a policy exists at start: no second warm-up
                self.episode = max(self.episode, self.po4ao.trained_on + 1)
                self.warmup_end = 0
                self.resumed_version = self.po4ao.version
                log.info("resuming on policy version %d (trained on episodes up to %d): no warm-up, episodes from %d; "
                         "the integrator answers until %d frames of history are in", self.po4ao.version,
                         self.po4ao.trained_on, self.episode, self.k + 1)
        if self.restart_due:  # the operator's new warm-up starts with this episode
            self.restart_due = False
            self.warmup_start, self.warmup_end = self.episode, self.episode + self.hp.warmup_episodes
            self.warmup_restarts += 1
            log.info("warm-up restarted: episodes %d to %d", self.warmup_start, self.warmup_end - 1)
        if self.tripped_episode >= 0 and not self._suspended():
            self.tripped_episode, self.suspended_version = -1, 0  # weights trained on the tripped episode are in
        self._first_frame = frame
        self._n = 0
        self._guarded = False
        self._over = 0
        self._sigma = self.noise_sigma(self.episode - self.warmup_start) if self.phase == "warmup" else 0.0
        self._use_policy = self.phase == "policy" and self.po4ao.policy is not None and not self._suspended()
        self._dither = self.dither_sigma(self.episode) if self._use_policy else 0.0
        self._dither_rng = np.random.default_rng([self.hp.seed, DITHER_STREAM, self.episode]) if self._dither else None

    # -- the hot path --------------------------------------------------------------------------------
    def _arrive(self, obs: Obs, push: bool = True) -> None:
        """Obs t, answered or not: row t-1 final (the DM's action and flag), the episode boundary,
        row t and (push) o_t into the history."""
        dm = self.dm
        missed = dm.arrive(obs)
        if self._n:  # the open episode's last row is now final
            self._act[self._n - 1] = dm.action
            self._flags[self._n - 1] = dm.flag
        if missed == 0:  # the history goes on with the DM's action (what the last answer expected, or not)
            if not self._expected_in:
                self.po4ao.push_action(dm.action)
            elif not np.array_equal(dm.action, self._expected):
                self.po4ao.correct_action(dm.action)  # a held or safe row: the prepared step is stale
                self.action_corrections += 1
        self._expected_in = False
        t = obs.frame
        if missed < 0 or not self._n or t >= self._first_frame + self.T:
            if self._n:
                self._close_episode()
            self._start_episode(t)
        elif missed > 0:  # frames that never reached this actor: missing rows
            rows = slice(self._n, t - self._first_frame)
            self._obs[rows], self._act[rows], self._flags[rows], self._got[rows] = 0.0, 0.0, FLAG_MISSING, False
        i = t - self._first_frame
        self._obs[i] = obs.obs
        self._act[i] = 0.0
        self._flags[i] = FLAG_MISSING  # until the next Obs says what the DM did
        self._got[i] = True
        self._n = i + 1
        if push:
            self.po4ao.push_obs(self._obs[i])

    def step(self, obs: Obs) -> np.ndarray:
        """Obs t -> v_t (full DM command, a new array; float32 on the compiled path); may close an episode."""
        fused = self.po4ao.fused and self.state_hook is None  # the hook reads the history before a_t goes in
        self._arrive(obs, push=not fused)
        o = self._obs[self._n - 1]
        if fused and self._dither:  # (this Obs may have opened a dithered episode) a_t + dither before v_t: not in the kernel
            self.po4ao.push_obs(o)
            fused = False
        answer = FLAG_INTEGRATOR
        policy_answers = self._use_policy and not self._guarded and self.dm.run > self.k
        if fused:
            if policy_answers:  # the compiled path: o_t in -> v_t out (and the DM's action into the history)
                if self.po4ao.step_command(o, self.dm.command, self.leak, self._v32, self._expected):
                    return self._answered_by_policy(obs, o)
                self._trip_guard("the policy's output is not finite")
                policy_answers = False
            else:
                self.po4ao.push_obs(o)
        if policy_answers:
            a = self.po4ao.step(o)
            answer = FLAG_POLICY
            if not np.all(np.isfinite(a)):  # broken weights: the integrator takes this frame and the episode
                self._trip_guard("the policy's output is not finite")
                a, answer = self.integrator.step(o), FLAG_INTEGRATOR
            else:
                if self.state_hook is not None:
                    self._feed_hook(self.state_hook, obs.frame, a)
                if self.reference_power is not None:
                    self._guard(o, self.reference_power)
                if self._dither_rng is not None:  # po4ao.dither > 0
                    d = self._dither * self._dither_rng.standard_normal(self.n_act)
                    a = a + self.modal_q @ (self.modal_q.T @ d)  # projected on the controlled modes
                    self.dither_frames += 1
        elif self._use_policy and not self._guarded:
            self.history_refill_frames += 1
            a = self.integrator.step(o)
        else:
            a = self.integrator.step(o)
            if self._sigma > 0:
                noise = self._sigma * self.rng.standard_normal(self.n_act)
                a = a + self.modal_q @ (self.modal_q.T @ noise)  # projected on the controlled modes
        c = self.dm.command  # the DM's command c_(t-1)
        v = leaky_command(c.astype(np.float64), a, self.leak)
        np.copyto(self._v32, v)  # as it goes out (float32): what the DM will take, if it takes it
        self.po4ao.push_action(dm_action(self._v32, c, self.leak, self._expected))
        self._expected_in = True
        self.dm.answered(answer)
        if answer == FLAG_POLICY:
            self.answered_by, self.answered_version = self.po4ao.name, self.po4ao.version
        else:
            self.answered_by, self.answered_version = self.integrator.name, 0
        return v

    def _answered_by_policy(self, obs: Obs, o: np.ndarray) -> np.ndarray:
        """The tail of a frame the compiled path answered (v_t and the history done in the kernel)."""
        if self.reference_power is not None:
            self._guard(o, self.reference_power)
        self._expected_in = True
        self.dm.answered(FLAG_POLICY)
        self.answered_by, self.answered_version = self.po4ao.name, self.po4ao.version
        return self._v32.copy()  # callers may keep it: a new (n_act,) float32 array, as the other paths give

    def observe(self, obs: Obs) -> None:
        """Obs t received but not answered (a newer one was waiting): into the history, no command."""
        self._arrive(obs)

    def _feed_hook(self, hook: StateHook, frame: int, a: np.ndarray) -> None:
        k = self.k
        s = self.po4ao.history_state().reshape(2 * k, -1)[:, self.po4ao.index].numpy()
        hook(frame, s[:k].copy(), s[k:].copy(), np.array(a))

    def _guard(self, obs: np.ndarray, reference: float) -> None:
        power = float(obs @ obs) / self.n_act
        self._over = self._over + 1 if power > self.hp.guard_factor * reference else 0
        if self._over >= self.hp.guard_frames:
            self._trip_guard(f"observation power {power:.3g} above {self.hp.guard_factor:g} x the reference "
                             f"{reference:.3g} for {self._over} frames")

    def _trip_guard(self, reason: str) -> None:
        """The integrator for the rest of the episode; the policy waits for weights trained on this episode."""
        self.guard_reason = reason
        self._guarded = True
        self.guard_events += 1
        self.suspended_version = self.po4ao.version
        self.tripped_episode = self.episode

    def _close_episode(self) -> None:
        n, warm = self._n, self.phase == "warmup"
        if not self._guarded:
            got = self._obs[:n][self._got[:n]].astype(np.float64)
            self._powers.append(float(np.mean(got**2)))
            self.reference_power = float(np.median(self._powers))
        self._finished.append(ReplayChunk(  # the envelope is the sender's to stamp: an unstamped one cannot be encoded
            loop="", episode=self.episode, first_frame=self._first_frame, obs=self._obs[:n].copy(),
            actions=self._act[:n].copy(), frames=np.arange(self._first_frame, self._first_frame + n, dtype=np.int64),
            flags=self._flags[:n].copy(), warmup=warm, policy_version=self.po4ao.version if self._use_policy else 0))
        self.episode += 1
        self._n = 0

    # -- switching and the operator ------------------------------------------------------------------
    def at_boundary(self, obs: Obs) -> bool:
        """Obs t would open a new episode: the first one, a new plant session, or past the episode's span."""
        return not self._n or obs.session != self.dm.session or obs.frame >= self._first_frame + self.T

    def awaited_training(self, obs: Obs) -> int:
        """Lockstep training (po4ao.cycles_per_episode > 0): when Obs t opens policy episode e, not the
        first after a warm-up, e - 2 while neither the policy in the loop nor the one waiting is trained
        on it; else -1. One episode behind, as a learner fast enough does it beside the loop: episode
        e - 1 is shipped at e's first Obs, trained on while e runs, and its weights go in at e + 1."""
        if self.hp.cycles_per_episode <= 0 or self.hold or not self._n or not self.at_boundary(obs):
            return -1
        e = self.episode + 1
        if self.warmup_start <= e <= self.warmup_end or self.restart_due:  # a warm-up, or the first policy episode
            return -1
        have = max(self.po4ao.trained_on if self.po4ao.policy is not None else -1,
                   self._pending[2] if self._pending is not None else -1)
        return e - 2 if have < e - 2 else -1

    def park(self, obs: Obs) -> None:
        """Obs t goes to another runner: row t-1 final with it, the open episode closed (shipped when
        it holds a training window, k + 2 rows; else dropped, `unshipped_rows`), no row left open.
        Given an Obs again, the runner opens a new episode and refills its history."""
        self.dm.arrive(obs)
        n = self._n
        if n:
            self._act[n - 1] = self.dm.action
            self._flags[n - 1] = self.dm.flag
            if n >= self.k + 2:
                self._close_episode()
            else:
                self.unshipped_rows += n
                self._n = 0
        self._expected_in = False
        self.dm.release()

    def configure(self, gain: float, leak: float, hold: bool) -> None:
        """The operator's settings: the integrator law's gain (warm-up, guard, refill) [-] and the hold;
        the leak stays control.leak (the dynamics model learned the loop with it)."""
        self.integrator.gain = float(gain)
        self.hold = bool(hold)

    def restart_warmup(self) -> None:
        """A new warm-up of `warmup_episodes` episodes from the next episode start."""
        self.restart_due = True

    def finish(self) -> None:
        """At stop: close the open episode, its last row MISSING (no Obs will say what the DM did), if
        its final rows hold a training window (k + 2 rows); a shorter one is dropped (`unshipped_rows`)."""
        if not self._n:
            return
        self.dm.rows[FLAG_MISSING] += 1
        if self._n - 1 >= self.k + 2:
            self._close_episode()
        else:
            self.unshipped_rows += self._n
            self._n = 0

    # -- off the hot path ---------------------------------------------------------------------------
    def prepare_next(self) -> bool:
        """Between frames, once the command of this frame is out: precompute the policy's work that
        does not depend on the next observation (the first layer's history part), so that the next
        step() is left with the critical path only. Optional: step() gives the same commands whether
        or not this was called (it then does the work itself; and redoes it when the next Obs says
        the DM did not take the command as sent). Nothing to do (False) while the integrator answers."""
        if self._use_policy and not self._guarded and self._expected_in and self.dm.run >= self.k:
            return self.po4ao.prepare_next()
        return False

    def take_finished(self) -> ReplayChunk | None:
        """The oldest episode closed and not taken yet, or None."""
        return self._finished.popleft() if self._finished else None

    def build_policy(self, arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Any | None:
        """A policy built from weights (torch modules, the fast path's packed buffers: milliseconds),
        None if of another architecture. Touches no runner state: any thread may call it."""
        if not same_architecture(arch, self.arch):
            return None
        try:
            return self.po4ao.prepare(arch, tensors)
        except ValueError:
            return None

    def offer_policy(self, policy: Any, version: int, trained_on_episode: int = -1) -> bool:
        """Keep a built policy for the next episode boundary if it is newer than the one in the loop
        and the one waiting (microseconds: the boundary only swaps a reference)."""
        newest = max(self.po4ao.version, self._pending[1] if self._pending else 0)
        if version <= newest or policy is None:
            return False
        self._pending = (policy, version, int(trained_on_episode))
        return True

    def offer_weights(self, arch: dict[str, Any], tensors: dict[str, np.ndarray], version: int,
                      trained_on_episode: int = -1) -> bool:
        """build_policy + offer_policy, on the caller's thread."""
        newest = max(self.po4ao.version, self._pending[1] if self._pending else 0)
        if version <= newest:
            return False
        return self.offer_policy(self.build_policy(arch, tensors), version, trained_on_episode)
