"""`PredictiveRunner` (`--controller predictive`): the data-driven linear predictive controller.

Per frame, in the controlled KL modes (M: the first n_controlled columns of the plant's modal basis):

    c_t = M^+ o_t,  u_(t-1) = M^+ v_(t-1)                  (v_(t-1): Obs.applied_command, as taken)
    y_t = c_t - u_(t-d)                                    (pseudo-open loop, `po4ao.common.control.predictor`)
    v_t = clip(leak v_(t-1) - g_p M (y_hat_(t+d) + u_(t-1)))

the integrator of the predicted residual y_hat_(t+d) + u_(t-1) (what frame t+d would see if the DM
kept v_(t-1)); g_p = 1 is dead-beat. Phases: 'integrator' (control.gain) for
`predictive.fit_episodes` episodes, then a least-squares fit on a background thread and, from the
next episode boundary, 'predictive'; refitted every `predictive.refit_episodes` from the newest
`predictive.window_frames`. The fit takes only runs of consecutive frames whose commands the DM
took as answered. No replay is shipped and no policy is accepted.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.control.integrator import integrator_step, leaky_command
from po4ao.common.control.predictor import LagVector, LinearPredictor, PseudoOpenLoop, fit_predictor
from po4ao.common.service.affinity import background_thread
from po4ao.common.transport.messages import FLAG_INTEGRATOR, FLAG_POLICY, Obs

from .rows import DMFollower
from .runner import NoLearning

log = logging.getLogger("po4ao.actor")

NAME = "predictive"


class PredictiveRunner(NoLearning):
    """The predictive controller behind the `po4ao.actor.runner.Runner` protocol (see the module)."""

    guard_reason = ""
    suspended_version = 0

    def __init__(self, cfg: config_mod.Config, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int,
                 background: bool = True):
        """background=False: fit on the calling thread at the episode boundary (tests)."""
        p = cfg.predictive
        self.hp = p
        n_act = int(np.count_nonzero(mask))
        self.M = np.ascontiguousarray(np.asarray(modal_basis, float)[:, :n_controlled])
        """Controlled modes (n_act, m) [DM command units per nm]."""
        self.Mp = np.ascontiguousarray(np.linalg.pinv(self.M))
        """M^+ (m, n_act) [nm per DM command unit]."""
        m = self.M.shape[1]
        self.gain, self.leak, self.delay = cfg.control.gain, cfg.control.leak, cfg.loop.delay_frames
        self.episode_frames = max(int(cfg.po4ao.episode_frames), 1)
        self.dm = DMFollower(n_act, self.leak)
        # The ring holds the fit window and one episode more: a fit copying its window on its own
        # thread is a whole episode ahead of the frames the loop overwrites.
        self.pol = PseudoOpenLoop(m, self.delay, p.window_frames + self.episode_frames)
        self.lags = LagVector(m, p.history)
        self.background = background
        self.predictor: LinearPredictor | None = None
        """The predictor in the loop (None: the integrator phase)."""
        self.episode = 0
        self.guard_events = 0
        self.answered_by = "integrator"
        self.answered_version = 0
        self.fits = 0
        """Fits done [-] ..."""
        self.fit_frames = 0
        """... and the samples of the last one [frames]."""
        self.fit_failures = 0
        """Fits that gave no predictor (too few clean frames) or raised [-]."""
        self._version = 0  # the fit number of the predictor in the loop
        self._ready: tuple[LinearPredictor, int] | None = None  # a finished fit, for the next boundary
        self._thread: threading.Thread | None = None
        self._due = False
        self._in_episode = 0
        self._partial: np.ndarray | None = None
        self._partial_for = -1  # the frame `_partial` was prepared for
        self._u_prev = np.zeros(m)

    # -- state ---------------------------------------------------------------------------------------
    @property
    def phase(self) -> str:
        return NAME if self.predictor is not None else "integrator"

    @property
    def controller(self) -> str:
        """The law that answers the next frame (if it follows the last one)."""
        return NAME if self.predictor is not None and self.lags.run >= self.lags.n - 1 else "integrator"

    @property
    def policy_version(self) -> int:
        """The fit number of the predictor in the loop (0: none) [-]."""
        return self._version

    @property
    def counters(self) -> dict[str, int]:
        return {**self.dm.counts(), "fits": self.fits, "fit_frames": self.fit_frames, "fit_failures": self.fit_failures}

    @property
    def fitting(self) -> bool:
        """A fit is running on its thread."""
        return self._thread is not None and self._thread.is_alive()

    def wait_fit(self, timeout: float) -> bool:
        """Block until the running fit (if any) is done, at most `timeout` [s]; True if none runs."""
        if self._thread is not None:
            self._thread.join(timeout)
        return not self.fitting

    # -- frames --------------------------------------------------------------------------------------
    def _follow(self, obs: Obs) -> None:
        """Obs t into the DM's record and the POL ring: u_(t-1) as taken, then y_t."""
        missed = self.dm.arrive(obs)
        t = obs.frame
        if missed < 0:
            self.pol.reset()  # a new plant session: its frame numbers are new
        np.matmul(self.Mp, obs.applied_command.astype(np.float64), out=self._u_prev)
        if obs.applied_source != "none":
            clean = missed == 0 and self.dm.flag in (FLAG_POLICY, FLAG_INTEGRATOR)
            self.pol.command(t - 1, self._u_prev, clean)
        y = self.pol.residual(t, self.Mp @ obs.obs.astype(np.float64))
        self.lags.push(t, y)

    def step(self, obs: Obs) -> np.ndarray:
        self._follow(obs)
        previous = obs.applied_command.astype(np.float64)
        pred = self.predictor
        if pred is not None and self.lags.full:
            partial = self._partial if self._partial_for == obs.frame else None
            w_hat = pred.predict(self.lags.h, partial)
            v = leaky_command(previous, self.M @ (-self.hp.gain * (w_hat + self._u_prev)), self.leak)
            self.dm.answered(FLAG_POLICY)
            self.answered_by, self.answered_version = NAME, self._version
        else:  # the integrator phase, or a history restarting after a gap
            v = integrator_step(previous, obs.obs.astype(np.float64), self.gain, self.leak)
            self.dm.answered(FLAG_INTEGRATOR)
            self.answered_by, self.answered_version = "integrator", 0
        self._in_episode += 1
        if self._in_episode == self.episode_frames:
            self._in_episode = 0
            self._boundary()
        return v

    def observe(self, obs: Obs) -> None:
        self._follow(obs)

    def prepare_next(self) -> bool:
        """F_rest [y_t, ..., y_(t-n+2)]: frame t+1's prediction but for its newest POL frame."""
        pred = self.predictor
        if pred is None or self.lags.run < self.lags.n - 1 or self._partial_for == self.lags.frame + 1:
            return False
        self._partial = pred.partial(self.lags.h[: (self.lags.n - 1) * self.lags.m])
        self._partial_for = self.lags.frame + 1
        return True

    # -- episodes and fits ---------------------------------------------------------------------------
    def _boundary(self) -> None:
        """An episode closed: swap in a finished fit, start one when due."""
        self.episode += 1
        if self._ready is not None:
            self.predictor, self._version = self._ready
            self._ready, self._partial_for = None, -1
        hp = self.hp
        since = self.episode - hp.fit_episodes
        if since == 0 or (since > 0 and hp.refit_episodes > 0 and since % hp.refit_episodes == 0):
            self._due = True
        if self._due and not self.fitting:
            self._due = False
            newest = self.pol.newest
            if self.background:
                self._thread = threading.Thread(target=self._fit, args=(newest,), name="predictive-fit", daemon=True)
                self._thread.start()
            else:
                self._fit(newest)

    def _fit(self, newest: int) -> None:
        """The fit (on its own thread: off SCHED_FIFO first); the result waits for the next boundary."""
        if self.background:
            background_thread()
        hp = self.hp
        try:
            segments = self.pol.segments(newest, hp.window_frames, hp.history + self.delay + 1)
            pred = fit_predictor(segments, hp.history, self.delay, hp.regressor, hp.regularisation, hp.holdout_fraction,
                                 hp.min_response, hp.gain, self.leak)
        except Exception:  # a fit must never take the loop down: the integrator (or the last fit) goes on
            log.exception("predictive: the fit failed")
            pred = None
        if pred is not None and not pred.stable:
            log.warning("predictive: the fit (%d samples) leaves the loop unstable at a %.2f sensor response even "
                        "with lambda raised %d times; not used", pred.samples, hp.min_response, pred.raised)
            pred = None
        if pred is None:
            self.fit_failures += 1
            self._due = True  # tried again at the next episode boundary (a first fit too, with refit_episodes 0)
            return
        self.fits += 1
        self.fit_frames = pred.samples
        self._ready = (pred, self.fits)



__all__ = ["PredictiveRunner"]
