"""The frames link, both ends: the plant's `Obs` out and `Cmd` in, the actor's `Obs` in and `Cmd` out.

Every frame the plant publishes one Obs on `plant/obs` (`ObsWriter`, in `frame_codec`) and applies
the one Cmd on `actor/cmd` that answers it:

- the plant's end, `CmdGate`: a Cmd is applied only if it decodes (schema, version, loop, shape,
  dtype, finite values), its `session` held an actor token of the loop (`alive/actor/<zid>`) when it
  arrived (an actor that answers its last frame and exits at once is still obeyed), and it answers
  the current frame (an earlier one is stale, a later one refused). Anything else is counted by
  reason and never reaches the DM;
- the actor's end, `ObsGate`: an Obs is answered only if it decodes (schema, version, loop, actuator
  count, dtype, finite values) and its `session` holds a plant token of the loop (`alive/plant/<zid>`;
  'publisher' otherwise); duplicate or out-of-order frames of the plant's session are skipped and
  counted, however far back; Obs from another plant session than the last mean the plant restarted:
  the actor follows the new one. `CommandOut` writes each Cmd stamped with the actor's session; a
  command that cannot be encoded (not finite) is replaced by the last good one and counted: a bad
  command is never sent.

Per frame nothing is allocated but small objects: each end reads into buffers it owns
(`frame_codec.FrameReader`: the message it returns is overwritten by the next one) and writes into a
preallocated payload (`frame_codec.ObsWriter`, `CmdWriter`). The counters are the services' own
(they count more than the link); each end names the ones it adds to.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Protocol

import numpy as np

from po4ao.common.service.counting import Rejections

from .frame_codec import CmdWriter, FrameReader, ObsWriter
from .keys import Keys
from .messages import Cmd, MessageError, Obs, OpticalGains, decode

log = logging.getLogger(__name__)

GONE_KEPT = 16
"""Departed actor sessions remembered (only the newest can still have a Cmd queued) [-]."""


class CmdCounts(Protocol):
    """What the plant's end counts."""

    stale_cmds: int
    rejected_cmds: Rejections


class ObsCounts(Protocol):
    """What the actor's end counts."""

    rejected_obs: Rejections
    stale_obs: int
    missed_frames: int
    plant_safe_mode_obs: int
    plant_restarts: int
    nonfinite_cmds: int
    optical_gains_taken: int
    rejected_optical_gains: Rejections


# -- the plant's end ------------------------------------------------------------------------------
class CmdGate:
    """Which commands the plant applies (the module's rules). `on_actor_token` is the liveliness
    watcher of `alive/actor/**`; `accept(payload, frame, arrived_ns)` returns the Cmd to apply for
    `frame`, or None (counted). `now_ns` is the plant's clock [ns], the one that stamps arrivals."""

    def __init__(self, keys: Keys, n_act: int, counts: CmdCounts, now_ns: Callable[[], int],
                 logger: logging.Logger | None = None):
        self.keys, self.counts, self._now_ns = keys, counts, now_ns
        self._log = logger or log
        self.actor_alive = threading.Event()
        """Set while some session holds an actor token of the loop."""
        self.actor_zids: set[str] = set()
        """Zenoh sessions holding an actor token of this loop: the only ones whose Cmd is applied."""
        self._gone: dict[str, int] = {}
        """Sessions whose actor token went, and when [clock ns]: a Cmd that arrived before (an actor that
        answered its last frame and exited while the plant measured the next) is still its actor's."""
        self._reader = FrameReader(Cmd, loop=keys.loop_name, n_act=n_act)

    def on_actor_token(self, key: str, alive: bool) -> None:
        zid = self.keys.token_zid("actor", key)
        if alive:
            if zid is None:
                self._log.warning("an actor token without a session id (%s): its commands will be refused", key)
                return
            self.actor_zids.add(zid)
            self.actor_alive.set()
            self._log.info("actor is alive (%s)", key)
        else:
            if zid in self.actor_zids:
                self._gone[zid] = self._now_ns()
                while len(self._gone) > GONE_KEPT:
                    del self._gone[next(iter(self._gone))]
            self.actor_zids.discard(zid)
            if not self.actor_zids:
                self.actor_alive.clear()
            self._log.warning("actor's liveliness token is gone (%s)", key)

    def accept(self, payload: bytes, frame: int, arrived_ns: int) -> Cmd | None:
        """The Cmd in `payload` if it is valid, from the loop's actor (a session holding an actor
        token when the Cmd arrived) and for `frame`; else None (counted). Valid until the next call."""
        c = self.counts
        try:
            cmd = self._reader.decode(payload)  # into the reader's buffers, valid until the next one
        except MessageError as exc:
            c.rejected_cmds.add(exc.reason, str(exc))
            return None
        if cmd.session not in self.actor_zids and not arrived_ns <= self._gone.get(cmd.session, -1):
            # not the loop's actor (another process on the key, a test tool, a stale actor)
            c.rejected_cmds.add("publisher", f"Cmd from session {cmd.session!r} which holds no actor token of loop {self.keys.loop_name}")
            return None
        if cmd.frame < frame:
            c.stale_cmds += 1  # an answer to an earlier frame: late, never applied out of order
            return None
        if cmd.frame > frame:
            c.rejected_cmds.add("frame", f"Cmd for frame {cmd.frame} while frame {frame} is current")
            return None
        return cmd


# -- the actor's end ------------------------------------------------------------------------------
class ObsGate:
    """Which observations are answered (the module's rules). `on_plant_token` is the liveliness
    watcher of `alive/plant/**`; `accept(payload)` returns the Obs to answer, or None."""

    def __init__(self, keys: Keys, n_act: int, counters: ObsCounts, logger: logging.Logger | None = None):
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

    def __init__(self, keys: Keys, session: str, n_act: int, counters: ObsCounts):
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


__all__ = ["CmdCounts", "CmdGate", "CommandOut", "ObsCounts", "ObsGate", "ObsWriter"]
