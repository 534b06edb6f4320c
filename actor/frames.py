"""The actor's end of the frames link: which `Obs` it answers (`ObsGate`), the `Cmd` it sends
(`CommandOut`), and what the frame loop counts (`ActorCounters`).

Every Obs is validated (schema, version, loop, actuator count, dtype, finite values) and its
`session` must hold a plant token of the loop (`alive/plant/<zid>`; 'publisher' otherwise); a bad
one is counted by reason and logged (sparsely) and never reaches the controller; duplicate or
out-of-order frames of the plant's session are skipped and counted, however far back. Obs from
another plant session than the last one mean the plant restarted: the actor follows the new one.

Per frame nothing is allocated but small objects: the gate reads each Obs into buffers it owns
(`frame_codec.FrameReader`: the Obs it returns is overwritten by the next one, and the runner copies
what it keeps), and each Cmd is written into a preallocated payload (`frame_codec.CmdWriter`).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np

from po4ao.common.service.counting import Counters, Rejections, rejections
from po4ao.common.transport.frame_codec import CmdWriter, FrameReader
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import MessageError, Obs, OpticalGains, decode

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


class ObsGate:
    """Which observations are answered (the module docstring's rules). `on_plant_token` is the
    liveliness watcher of `alive/plant/**`; `accept(payload)` returns the Obs to answer, or None."""

    def __init__(self, keys: Keys, n_act: int, counters: ActorCounters, logger: logging.Logger | None = None):
        self.keys, self.n_act, self.c = keys, n_act, counters
        self._log = logger or log
        self.plant_zids: set[str] = set()
        """Zenoh sessions holding a plant token of this loop: the only publishers whose Obs are answered."""
        self._token = threading.Event()
        self.plant: str | None = None
        """The plant session answered so far."""
        self.last_frame = -1
        self._reader = FrameReader(Obs, loop=keys.loop_name, n_act=n_act)

    def on_plant_token(self, key: str, alive: bool) -> None:
        zid = self.keys.token_zid("plant", key)
        if zid is None:
            return  # the plant's plain token (for watchers): it names no session
        if alive:
            self.plant_zids.add(zid)
            self._token.set()
        else:
            self.plant_zids.discard(zid)

    def wait_for_plant(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` [s] for a plant session token."""
        return self._token.wait(timeout_s)

    def accept_optical_gains(self, payload: bytes, n_controlled: int) -> OpticalGains | None:
        """The OpticalGains in `payload` if it comes from a plant session of the loop with one gain per
        controlled mode, else None (counted)."""
        try:
            msg = decode(payload, OpticalGains, loop=self.keys.loop_name)
            if msg.gains.shape != (n_controlled,):
                raise MessageError(f"OpticalGains.gains: shape {msg.gains.shape}, not ({n_controlled},) (the controlled modes)",
                                   reason="shape")
        except MessageError as exc:
            self.c.rejected_optical_gains.add(exc.reason, str(exc))
            return None
        if msg.session not in self.plant_zids:
            self.c.rejected_optical_gains.add("publisher", f"OpticalGains from session {msg.session!r}, which holds no plant "
                                                           f"token of loop {self.keys.loop_name}")
            return None
        self.c.optical_gains_taken += 1
        return msg

    def accept(self, payload: bytes) -> Obs | None:
        """The Obs in `payload` if it is to be answered (valid until the next call), else None (counted)."""
        c, loop_name = self.c, self.keys.loop_name
        try:
            obs = self._reader.decode(payload)
        except MessageError as exc:
            c.rejected_obs.add(exc.reason, str(exc))
            return None
        frame = obs.frame
        if obs.session != self.plant:
            if obs.session not in self.plant_zids:
                c.rejected_obs.add("publisher", f"Obs from session {obs.session!r}, which holds no plant token of loop {loop_name}")
                return None
            if self.plant is not None:
                self._log.warning("Obs from a new plant session (%s, frame %d; the last was %s, frame %d): the plant "
                                  "restarted, following it", obs.session, frame, self.plant, self.last_frame)
                c.plant_restarts += 1
            self.plant, self.last_frame = obs.session, frame - 1
        last = self.last_frame
        if frame <= last:
            c.stale_obs += 1  # duplicate or out of order: never answered twice
            return None
        if last >= 0 and frame != last + 1:
            c.missed_frames += frame - last - 1
        self.last_frame = frame
        if obs.safe_mode:
            c.plant_safe_mode_obs += 1
        return obs


class CommandOut:
    """The Cmd of each frame, stamped with this session (the plant applies only an actor token
    holder's). A command that cannot be encoded (not finite) is replaced by the last good one and
    counted: a bad command is never sent."""

    def __init__(self, keys: Keys, session: str, n_act: int, counters: ActorCounters):
        self.loop, self.session, self.c = keys.loop_name, session, counters
        self._writer = CmdWriter(loop=keys.loop_name, session=session, n_act=n_act)
        self._buf = np.zeros(n_act, np.float32)
        self._last_good = np.zeros(n_act, np.float32)

    def encode(self, seq: int, frame: int, command: np.ndarray, policy_version: int, controller: str) -> bytearray:
        """The Cmd's payload: the writer's buffer, valid until the next call (publish it first)."""
        np.copyto(self._buf, command, casting="same_kind")
        try:
            payload = self._writer.encode(seq, frame, self._buf, policy_version, controller)
            self._last_good[:] = self._buf
            return payload
        except MessageError:
            self.c.nonfinite_cmds += 1
            return self._writer.encode(seq, frame, self._last_good, policy_version, controller)


__all__ = ["ActorCounters", "CommandOut", "ObsGate"]
