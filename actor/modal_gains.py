"""`--controller modal-gains`: the leaky integrator with one gain per controlled KL mode, tuned from
the running loop's telemetry (Gendron & Lena 1994; the math: `po4ao.common.control.modal_gains`).

Per frame, with M the first n_controlled columns of the plant's KL basis and M^+ its pseudo-inverse:

    c_t = diag(1 / g_opt) M^+ o_t,    v_t = clip(leak v_(t-1) - M (g * c_t), +-1)

(v_(t-1) = Obs.applied_command, as the integrator), so the command stays in the controlled span;
g_opt are the sensor's optical gains the plant measured (`po4ao.common.control.optical_gains`; ones
until the first, or with control.optical_gain_compensation off).
Phases: 'tuning', at control.gain on every mode for `modal_gains.tuning_episodes` episodes while the
c_t are recorded; then 'modal-gains' with the tuned gains g. With `retune_episodes` > 0 the gains
are tuned again every that many episodes, from the newest `tuning_episodes` episodes of c_t taken
under the gains in force. No learning, no replay, no policy (as `IntegratorRunner`).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.control import modal_gains as mg
from po4ao.common.control.integrator import leaky_command
from po4ao.common.control.optical_gains import OpticalGainCompensation
from po4ao.common.service.affinity import background_thread
from po4ao.common.transport.messages import FLAG_INTEGRATOR, Obs

from .rows import DMFollower
from .runner import FixedLaw


class ModalGainsRunner(FixedLaw):
    """The optimised-modal-gain integrator behind the `Runner` protocol (`po4ao.actor.runner`).

    Per frame: one (m x n_act) and one (n_act x m) product (~20 us at 241 x 209 in float64, against
    ~8 us for the plain integrator). The tuning runs off the loop thread: at 209 modes and 2000
    frames it costs 20-50 ms of CPU (measured on a shared 2-core machine; the Welch PSDs most of it,
    the grid search over 50 gains ~1 ms), 10-25 frames at 500 Hz, so the episode boundary that closes
    the data starts it on a background thread (the lowest SCHED_FIFO priority, below the loop's), and
    the first episode boundary after it is done puts its gains in the loop. `background=False` runs
    it in the boundary's step instead (deterministic, for tests)."""

    policy_version = 0
    answered_version = 0

    def __init__(self, cfg: config_mod.Config, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int,
                 background: bool = True):
        n_act = int(np.count_nonzero(mask))
        M = np.asarray(modal_basis, dtype=np.float64)[:, :n_controlled]
        if M.shape[0] != n_act:
            raise ValueError(f"modal_basis has {M.shape[0]} rows, the mask {n_act} actuators")
        self._M = np.ascontiguousarray(M)
        self._pinv = np.ascontiguousarray(np.linalg.pinv(M))  # (m, n_act): c = M^+ o
        m = M.shape[1]
        self.hp = cfg.modal_gains
        self.leak = float(cfg.control.leak)
        self.delay = int(cfg.loop.delay_frames)
        self.loop_hz = float(cfg.loop.loop_hz)
        self.grid = mg.gain_grid(self.delay, self.leak, self.hp.gain_min, self.hp.gain_max, self.hp.gain_steps,
                                 self.hp.gain_margin)
        """The gains the tuner chooses from [-]."""
        self.gains = np.full(m, float(cfg.control.gain))
        """The gain of each controlled mode in the loop (control.gain on all while tuning) [-]."""
        self.last_tuning: mg.ModalTuning | None = None
        """The result the gains in the loop came from (None while tuning)."""
        self.tunings = 0
        """Tunings whose gains entered the loop [-]."""
        self.background = background
        self.dm = DMFollower(n_act, self.leak)
        self.episode_frames = max(int(cfg.po4ao.episode_frames), 1)
        self.episode = 0
        self.guard_events = 0
        self.guard_reason = ""
        self.suspended_version = 0
        self._in_episode = 0
        self._capacity = max(int(self.hp.tuning_episodes), 1) * self.episode_frames
        self._rec = np.empty((self._capacity, m))  # c_t under the gains in force [coefficient units]
        self._n = 0
        self._recording = True
        self._since = 0  # episodes closed since the gains in force entered the loop
        self._pending: mg.ModalTuning | None = None  # a finished tuning, for the next boundary
        self._worker: threading.Thread | None = None
        self._tuning_frames = 0
        self._tuning_us = 0
        self.tuning_errors = 0
        """Tunings that failed (the gains in force stayed) [-]."""
        self.tuning_error = ""
        """Why the last one failed ('' before)."""
        self._c = np.empty(m)
        self._gc = np.empty(m)
        self.optical_gains = OpticalGainCompensation(m, cfg.control.optical_gain_compensation)
        """The measured optical gains the modal measurements are divided by (control.optical_gain_compensation)."""
        self._frame = -1  # the newest Obs frame

    @property
    def phase(self) -> str:
        """'tuning' until the first tuned gains are in the loop, then 'modal-gains'."""
        return "modal-gains" if self.tunings else "tuning"

    @property
    def controller(self) -> str:
        """The law of the next frame: 'integrator' (control.gain on every mode) while tuning, then 'modal-gains'."""
        return "modal-gains" if self.tunings else "integrator"

    @property
    def answered_by(self) -> str:
        """The law that answered the last step (the Cmd's `controller`)."""
        return self.controller

    @property
    def counters(self) -> dict[str, int]:
        return {**self.dm.counts(), "modal_tunings": self.tunings, "modal_tuning_frames": self._tuning_frames,
                "modal_tuning_us": self._tuning_us, "modal_tuning_errors": self.tuning_errors,
                "optical_gain_updates": self.optical_gains.updates}

    def _record(self, o: np.ndarray) -> np.ndarray:
        """c_t = diag(1 / g) M^+ o_t (into a scratch array; g: the optical gains in force), kept while
        recording, the newest `_capacity` frames in a ring [coefficient units]."""
        np.matmul(self._pinv, o, out=self._c)
        self._c *= self.optical_gains.scale
        if self._recording:
            self._rec[self._n % self._capacity] = self._c
            self._n += 1
        return self._c

    def _recorded(self) -> np.ndarray:
        """The ring's frames in time order (a new array)."""
        if self._n <= self._capacity:
            return self._rec[: self._n].copy()
        head = self._n % self._capacity
        return np.concatenate([self._rec[head:], self._rec[:head]])

    def step(self, obs: Obs) -> np.ndarray:
        self.dm.arrive(obs)
        self._frame = obs.frame
        c = self._record(obs.obs.astype(np.float64))
        np.multiply(self.gains, c, out=self._gc)
        v = leaky_command(obs.applied_command.astype(np.float64), -(self._M @ self._gc), self.leak)
        self.dm.answered(FLAG_INTEGRATOR)
        self._in_episode += 1
        if self._in_episode == self.episode_frames:
            self._in_episode = 0
            self.episode += 1
            self._boundary()
        return v

    def observe(self, obs: Obs) -> None:
        self.dm.arrive(obs)
        self._frame = obs.frame
        self._record(obs.obs.astype(np.float64))  # the DM held: still a frame of the loop's time series

    def _boundary(self) -> None:
        """An episode closed: put a finished tuning's gains in, or start a due tuning; then choose
        whether the next episode is recorded (the newest tuning_episodes episodes before a tuning)."""
        self.optical_gains.at_boundary(self._frame)
        if self._pending is not None:
            self._swap_in(self._pending)  # restarts the count: _since = 0
        else:
            self._since += 1
        hp = self.hp
        period = hp.tuning_episodes if self.tunings == 0 else hp.retune_episodes  # 0: never again
        busy = self._worker is not None and self._worker.is_alive()
        # a tuning takes the newest tuning_episodes episodes of frames (Obs answered or not: the ring is
        # full once that many episodes were answered under the gains in force)
        if period and self._since >= period and not busy and self._pending is None and self._n >= self._capacity:
            data, gains = self._recorded(), self.gains.copy()
            self._n, busy = 0, True
            if self.background:
                self._worker = threading.Thread(target=self._tune, args=(data, gains), name="modal-gains-tuner",
                                                daemon=True)
                self._worker.start()
            else:
                self._tune(data, gains)
                if self._pending is not None:
                    self._swap_in(self._pending)
                busy = False
        period = hp.tuning_episodes if self.tunings == 0 else hp.retune_episodes  # after an inline swap too
        self._recording = bool(period) and not busy and self._pending is None and \
            self._since >= period - hp.tuning_episodes

    def _tune(self, data: np.ndarray, gains: np.ndarray) -> None:
        """The tuning itself (the worker thread's body, or inline); its result waits in `_pending`."""
        if self.background:
            background_thread()
        t0 = time.perf_counter_ns()
        seg = min(int(self.hp.psd_segment), data.shape[0])
        try:
            result = mg.tune_gains(data, gains, self.grid, self.delay, self.leak, self.loop_hz, seg, self.hp.noise_band)
        except Exception as exc:  # noqa: BLE001 - a failed tuning keeps the gains in force, never ends the loop
            self.tuning_error = f"{type(exc).__name__}: {exc}"
            self.tuning_errors += 1
            return
        if not (np.all(np.isfinite(result.gains)) and np.all(np.isfinite(result.predicted))):
            self.tuning_error, self.tuning_errors = "non-finite gains or predicted variance", self.tuning_errors + 1
            return
        self._tuning_us = (time.perf_counter_ns() - t0) // 1000
        self._tuning_frames = int(data.shape[0])
        self._pending = result  # one reference assignment: the loop thread sees all of it or nothing

    def _swap_in(self, result: mg.ModalTuning) -> None:
        """The tuned gains enter the loop (at an episode boundary)."""
        self.gains = np.array(result.gains, dtype=np.float64)
        self.last_tuning, self._pending = result, None
        self.tunings += 1
        self._since, self._n = 0, 0

    def wait_tuning(self, timeout: float) -> bool:
        """Block until no tuning is running (True), or `timeout` [s] passed (False); for tests and stop."""
        w = self._worker
        if w is not None:
            w.join(timeout)
            return not w.is_alive()
        return True

    def prepare_next(self) -> bool:
        return False  # the law needs o_t: nothing to do ahead

    def park(self, obs: Obs) -> None:
        super().park(obs)
        self._n = 0  # a tuning takes an unbroken series of c_t: recording starts again when back in the loop



__all__ = ["ModalGainsRunner"]
