"""The `Runner` protocol: what the actor's frame loop drives, and the controllers behind it.

- `po4ao.actor.episodes.EpisodeRunner` (`--controller po4ao`): warm-up (integrator + exploration
  noise), then the learned policy, with the divergence guard; one ReplayChunk per episode;
- `IntegratorRunner` (`--controller integrator`): the plain leaky integrator forever, the plant's
  internal law (`po4ao.common.control.integrator`), no learning and no replay. It is the reference
  of the bus-vs-internal equivalence test;
- `po4ao.actor.modal_gains.ModalGainsRunner` (`--controller modal-gains`) and
  `po4ao.actor.predictive.PredictiveRunner` (`--controller predictive`): the linear baselines of the
  controller benchmark, tuned or fitted from the loop's own telemetry; no replay either.

Every runner implements `Runner`. Learning is a capability apart, `Learning` (replay out, weights
in, lockstep training's wait): PO4AO's runner has it, the others do not, and the switching runner
asks once, when it takes a runner on. The actor drives them through
`po4ao.actor.switching.SwitchingRunner`, which hands the loop from one to another at an episode
boundary (`at_boundary`, `park`) and passes the operator's settings on (`configure`).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.control.integrator import integrator_step
from po4ao.common.transport.messages import FLAG_INTEGRATOR, FLAG_MISSING, Obs, ReplayChunk

from .rows import DMFollower


@runtime_checkable
class Runner(Protocol):
    """Obs_t -> v_t for the frame loop, plus what it needs between frames. Every Obs the actor
    receives goes through it, in frame order: `step` for the one answered, `observe` for one
    received but skipped; both follow the DM (`po4ao.actor.rows`): v_t from Obs.applied_command."""

    @property
    def episode(self) -> int:
        """The open episode's number [-]."""

    @property
    def guard_events(self) -> int:
        """Times the divergence guard handed the loop to the integrator [-]."""

    @property
    def guard_reason(self) -> str:
        """Why the guard last fired ('' before)."""

    @property
    def suspended_version(self) -> int:
        """The policy version the guard keeps out of the loop (0: none) [-]."""

    @property
    def answered_by(self) -> str:
        """The law that answered the last step (the Cmd's `controller`)."""

    @property
    def answered_version(self) -> int:
        """The policy version that answered the last step (0: none; the Cmd's `policy_version`) [-]."""

    @property
    def phase(self) -> str:
        """po4ao: 'warmup' or 'policy'; 'integrator'; modal-gains: 'tuning', then 'modal-gains';
        predictive: 'integrator' until the first fit, then 'predictive'."""

    @property
    def controller(self) -> str:
        """The law that answers the next frame: 'integrator', 'po4ao', 'modal-gains' or 'predictive'."""

    @property
    def policy_version(self) -> int:
        """The version of the policy in the loop (0: none) [-]."""

    @property
    def counters(self) -> dict[str, int]:
        """The runner's status counters (rows by flag, history refill, ...)."""

    def step(self, obs: Obs) -> np.ndarray:
        """Obs t (decoded, accepted) -> the full DM command v_t (n_act,) [DM command units]; may close an episode."""

    def observe(self, obs: Obs) -> None:
        """Obs t received but not answered: it enters the history (no command); may close an episode."""

    def prepare_next(self) -> bool:
        """Between frames, after the command is out: the work that does not need the next
        observation; True if there was some. Optional for correctness: step gives the same command."""


    def finish(self) -> None:
        """At stop: close the open episode (a learning runner's `take_finished` then returns it)."""



    def at_boundary(self, obs: Obs) -> bool:
        """Whether Obs t would open a new episode (the point where another runner may take the loop)."""


    def park(self, obs: Obs) -> None:
        """Obs t (at a boundary) goes to another runner: row t-1 is final with it, the open episode
        is closed (shipped where it holds a training window), and no row is left open; given an Obs
        later, this runner starts afresh (a new episode, its history refilled)."""

    def configure(self, gain: float, leak: float, hold: bool) -> None:
        """The operator's settings, at an episode boundary: each runner takes what applies to its law
        (gain, leak [-] of the integrator law; hold: keep newer policy versions waiting)."""


@runtime_checkable
class Learning(Protocol):
    """A runner that learns: it ships its episodes as replay and takes the learner's weights."""

    def take_finished(self) -> ReplayChunk | None:
        """The oldest episode closed and not taken yet (its envelope unstamped), or None."""

    def build_policy(self, arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Any | None:
        """A policy built from weights, on any thread (None: another architecture)."""

    def offer_policy(self, policy: Any, version: int, trained_on_episode: int = -1) -> bool:
        """Keep a built policy for the next episode boundary if it is newer; False (refused) otherwise."""

    def awaited_training(self, obs: Obs) -> int:
        """Lockstep training (po4ao.cycles_per_episode > 0): the replay episode that weights must be
        trained on before Obs t is answered, while neither the policy in the loop nor the one waiting
        is; -1: answer now."""


class FixedLaw:
    """What the runners whose law learns nothing from replay share (the integrator and the linear
    baselines): the last row is missing at stop (no Obs will say what the DM did); an episode
    boundary every `episode_frames` answered frames. Needs `self.dm` (a DMFollower) and
    `self._in_episode` (answered frames of the open episode)."""

    dm: DMFollower
    _in_episode: int

    def finish(self) -> None:
        if self.dm.frame >= 0:
            self.dm.rows[FLAG_MISSING] += 1  # the last row: no Obs will say what the DM did

    def at_boundary(self, obs: Obs) -> bool:
        return self._in_episode == 0  # episodes count answered frames

    def park(self, obs: Obs) -> None:
        self.dm.arrive(obs)  # row t-1 final (its flag from Obs t's applied_source)
        self.dm.release()

    def configure(self, gain: float, leak: float, hold: bool) -> None:
        return None  # the linear baselines keep their tuned or fitted law


class IntegratorRunner(FixedLaw):
    """The plain leaky integrator, forever, with the actor's `control.gain` / `control.leak`, from
    the DM's command: v_t = clip(leak * Obs.applied_command - gain * o_t). No learning (not a
    `Learning` runner: no replay is shipped, no policy taken); the rows are followed and counted by
    flag all the same. Episodes are still counted every `po4ao.episode_frames` answered frames for
    the status."""

    phase = "integrator"
    controller = "integrator"
    policy_version = 0
    answered_by = "integrator"
    answered_version = 0

    def __init__(self, cfg: config_mod.Config, n_act: int):
        self.gain, self.leak = cfg.control.gain, cfg.control.leak
        self.dm = DMFollower(n_act, self.leak)
        self.episode_frames = max(int(cfg.po4ao.episode_frames), 1)
        self.episode = 0
        self.guard_events = 0
        self.guard_reason = ""
        self.suspended_version = 0
        self._in_episode = 0

    @property
    def counters(self) -> dict[str, int]:
        return self.dm.counts()

    def step(self, obs: Obs) -> np.ndarray:
        self.dm.arrive(obs)
        v = integrator_step(obs.applied_command.astype(np.float64), obs.obs.astype(np.float64), self.gain, self.leak)
        self.dm.answered(FLAG_INTEGRATOR)
        self._in_episode += 1
        if self._in_episode == self.episode_frames:
            self._in_episode = 0
            self.episode += 1
        return v

    def observe(self, obs: Obs) -> None:
        self.dm.arrive(obs)

    def prepare_next(self) -> bool:
        return False  # the integrator needs o_t: nothing to do ahead

    def configure(self, gain: float, leak: float, hold: bool) -> None:
        """The operator's gain and leak [-] from this frame on (the DM's rows are then read with the new leak)."""
        self.gain, self.leak = float(gain), float(leak)
        self.dm.leak = self.leak


__all__ = ["FixedLaw", "IntegratorRunner", "Learning", "Runner"]
