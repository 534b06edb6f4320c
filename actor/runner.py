"""The `Runner` protocol: what the actor's frame loop drives, and the two controllers behind it.

- `po4ao.actor.episodes.EpisodeRunner` (`--controller po4ao`): warm-up (integrator + exploration
  noise), then the learned policy, with the divergence guard; one ReplayChunk per episode;
- `IntegratorRunner` (`--controller integrator`): the plain leaky integrator forever, the plant's
  internal law (`po4ao.common.control.integrator`), no learning and no replay. It is the reference
  of the bus-vs-internal equivalence test.

Both implement every member, so the frame loop never asks what a runner can do.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.control.integrator import Integrator
from po4ao.common.transport.messages import ReplayChunk

from .options import CONTROLLERS


@runtime_checkable
class Runner(Protocol):
    """o_t -> v_t for the frame loop, plus what it needs between frames."""

    episode: int
    """Episodes closed so far [-]."""
    guard_events: int
    """Times the divergence guard handed the loop to the integrator [-]."""
    guard_reason: str
    """Why the guard last fired ('' before)."""
    suspended_version: int
    """The policy version the guard keeps out of the loop (0: none) [-]."""

    @property
    def phase(self) -> str:
        """'warmup', 'policy' or 'integrator'."""

    @property
    def controller(self) -> str:
        """The law that answers the next frame: 'integrator' or 'po4ao' (the Cmd's `controller`)."""

    @property
    def policy_version(self) -> int:
        """The version of the policy in the loop (0: none) [-]."""

    def step(self, obs: np.ndarray) -> np.ndarray:
        """o_t (n_act,) -> the full DM command v_t (n_act,) [DM command units]; may close an episode."""

    def prepare_next(self) -> bool:
        """Between frames, after the command is out: the work that does not need the next
        observation; True if there was some. Optional for correctness: step gives the same command."""

    def take_finished(self) -> ReplayChunk | None:
        """The episode the last step closed, once (its envelope unstamped), or None."""

    def offer_weights(self, arch: dict[str, Any], tensors: dict[str, np.ndarray], version: int) -> bool:
        """Keep these weights for the next episode boundary if they are newer and of this runner's
        architecture; False (refused) otherwise."""


class IntegratorRunner:
    """The plain leaky integrator, forever, with the actor's `control.gain` / `control.leak`. No
    learning: `take_finished` never returns an episode (no replay is shipped) and `offer_weights`
    refuses every policy. Episodes are still counted every `po4ao.episode_frames` frames for the status."""

    phase = "integrator"
    controller = "integrator"
    policy_version = 0

    def __init__(self, cfg: config_mod.Config, n_act: int):
        self.integrator = Integrator(n_act, cfg.control.gain, cfg.control.leak)
        self.episode_frames = max(int(cfg.po4ao.episode_frames), 1)
        self.episode = 0
        self.guard_events = 0
        self.guard_reason = ""
        self.suspended_version = 0
        self._in_episode = 0

    def step(self, obs: np.ndarray) -> np.ndarray:
        v = self.integrator.step(np.asarray(obs, dtype=float))
        self._in_episode += 1
        if self._in_episode == self.episode_frames:
            self._in_episode = 0
            self.episode += 1
        return v

    def prepare_next(self) -> bool:
        return False  # the integrator needs o_t: nothing to do ahead

    def take_finished(self) -> None:
        return None

    def offer_weights(self, arch: dict[str, Any], tensors: dict[str, np.ndarray], version: int) -> bool:
        return False


def make_runner(controller: str, cfg: config_mod.Config, mask: np.ndarray, modal_basis: np.ndarray,
                n_controlled: int) -> Runner:
    """The runner for `--controller`."""
    if controller == "integrator":
        return IntegratorRunner(cfg, int(np.count_nonzero(mask)))
    if controller == "po4ao":
        from .episodes import EpisodeRunner  # torch: only for the learned controller

        return EpisodeRunner(cfg, mask, modal_basis, n_controlled)
    raise ValueError(f"unknown controller {controller!r}; expected one of {', '.join(CONTROLLERS)}")


__all__ = ["IntegratorRunner", "Runner", "make_runner"]
