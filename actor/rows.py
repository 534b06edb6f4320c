"""Following the DM: row t of the actor's record is final when Obs t+1 arrives.

Obs t+1 carries the command the DM took after frame t (`applied_command`, c_t) and where it came
from (`applied_source`, `applied_frame`). With c_(t-1) from Obs t, row t's action is the DM's:

    a_t = c_t - leak c_(t-1)            (float32, `dm_action`)

and its flag (`po4ao.common.transport.messages.REPLAY_FLAGS`): POLICY or INTEGRATOR when this actor
answered frame t and the DM took that answer (source 'actor', frame t), HELD when the DM held an
earlier command ('held': a missed tick, a dropped command, or an Obs this actor skipped), SAFE when
the plant's integrator drove it ('safe'). When Obs t+1 never reaches the actor (a gap in the frame
numbers, a new plant session, or the actor stops), a_t is unknown: zeros, flag MISSING; so are the
rows of the frames whose Obs never came.

`DMFollower` does this for both runners, and counts the final rows by flag.
"""

from __future__ import annotations

import numpy as np

from po4ao.common.transport.messages import FLAG_HELD, FLAG_MISSING, FLAG_SAFE, REPLAY_FLAGS, Obs


def dm_action(command: np.ndarray, previous: np.ndarray, leak: float, out: np.ndarray) -> np.ndarray:
    """a = command - leak * previous in float32, into `out` (float32 (n_act,)); the one formula for
    the action the runner expects (from the command it sends) and the DM's (from the next Obs), so
    that the two are equal, bit for bit, when the DM took the command as sent [DM command units]."""
    np.multiply(previous, np.float32(leak), out=out)
    np.subtract(command, out, out=out)
    return out


class DMFollower:
    """The DM's side of the actor's history, one Obs at a time (`arrive`), whoever answers."""

    def __init__(self, n_act: int, leak: float):
        self.leak = float(leak)
        self.frame = -1
        """The last Obs's frame p (-1: none yet) [frames]."""
        self.session: str | None = None
        """The plant session of the last Obs."""
        self.command = np.zeros(n_act, np.float32)
        """c_(p-1): the DM's command before frame p's answer (Obs p's applied_command) [DM command units]."""
        self.action = np.zeros(n_act, np.float32)
        """The last row finalised: its DM action a [DM command units] ..."""
        self.flag = FLAG_MISSING
        """... and its flag."""
        self.run = 0
        """Consecutive frames received, the last one included (1 after a break) [frames]."""
        self.rows = np.zeros(len(REPLAY_FLAGS), np.int64)
        """Final rows by flag (missing rows of never-seen frames included) [frames]."""
        self._answer = -1  # FLAG_POLICY / FLAG_INTEGRATOR: who answered frame p (-1: not answered)

    def arrive(self, obs: Obs) -> int:
        """Obs t: finalise row p (`action`, `flag`, when there is a row p). Returns the frames missing
        between p and t: 0 when consecutive, -1 when there is no row p of this plant session (the
        first Obs, or a new plant session: row p, if any, is then final as MISSING)."""
        t, p = obs.frame, self.frame
        if self.session is None:
            missed = -1
        else:
            missed = t - p - 1 if obs.session == self.session else -1
            if missed == 0:
                dm_action(obs.applied_command, self.command, self.leak, self.action)
                src = obs.applied_source
                if src == "actor" and obs.applied_frame == p and self._answer >= 0:
                    self.flag = self._answer
                else:
                    self.flag = FLAG_SAFE if src == "safe" else FLAG_HELD
            else:
                self.action.fill(0.0)
                self.flag = FLAG_MISSING
            self.rows[self.flag] += 1
            if missed > 0:
                self.rows[FLAG_MISSING] += missed
        np.copyto(self.command, obs.applied_command)
        self.frame, self.session, self._answer = t, obs.session, -1
        self.run = self.run + 1 if missed == 0 else 1
        return missed

    def answered(self, flag: int) -> None:
        """This actor answered the last Obs (FLAG_POLICY or FLAG_INTEGRATOR: who did)."""
        self._answer = flag

    def release(self) -> None:
        """Another runner follows the DM from the next Obs on (a controller switch): no open row is
        left here, and the next Obs this follower sees starts afresh, as a first one (no row before it)."""
        self.frame, self.session, self._answer, self.run = -1, None, -1, 0

    def counts(self) -> dict[str, int]:
        """Final rows by flag, as status counters `rows_<flag>` [frames]."""
        return {f"rows_{name}": int(n) for name, n in zip(REPLAY_FLAGS, self.rows)}


__all__ = ["DMFollower", "dm_action"]
