"""What the actor's frame loop counts (`ActorCounters`): its end of the frames link's counts (the link is
`po4ao.common.transport.frames_link`: which `Obs` it answers, `ObsGate`, and the `Cmd` it sends,
`CommandOut`) and the loop's own.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from po4ao.common.service.counting import Counters, Rejections, rejections

log = logging.getLogger("po4ao.actor")


@dataclass
class ActorCounters(Counters):
    """What the actor's frame loop counts (its links count the replay and the weights)."""

    frames: int = 0
    """Observations answered with a command [frames]."""
    late_frames: int = 0
    """Answered later than one frame period after the Obs was received [frames]."""
    skipped_obs: int = 0
    """Valid Obs left unanswered because a newer one was already waiting (realtime, behind; they
    still enter the runner's history), or overwritten by newer ones in the subscription's ring
    before they were read (missing rows) [frames]."""
    stale_obs: int = 0
    """Obs of a frame not newer than the last answered (duplicate or out of order) [frames]."""
    missed_frames: int = 0
    """Frames of the plant never seen (numbers jumped over) [frames]."""
    plant_safe_mode_obs: int = 0
    """Obs taken while the plant said its safe mode drove the DM [frames]."""
    plant_restarts: int = 0
    """Obs from a new plant session: the plant restarted, followed [-]."""
    nonfinite_cmds: int = 0
    """Commands that could not be sent (not finite): the last good one went instead [frames]."""
    policy_swaps: int = 0
    """Episode boundaries at which another policy version took over [-]."""
    learner_waits: int = 0
    """Lockstep training: episode boundaries at which the loop waited for the learner's weights [-]."""
    learner_wait_s: float = 0.0
    """... the time those waits took in all [s] ..."""
    learner_wait_timeouts: int = 0
    """... and the waits that ran out (po4ao.sync_timeout_s) or found no learner alive: the loop went on with the policy it had [-]."""
    rejected_obs: Rejections = rejections("Obs", log)
    optical_gains_taken: int = 0
    """OpticalGains measurements handed to the runner (the linear controllers' compensation) [-]."""
    rejected_optical_gains: Rejections = rejections("OpticalGains", log)


__all__ = ["ActorCounters"]
