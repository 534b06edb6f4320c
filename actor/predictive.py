"""`PredictiveRunner` (`--controller predictive`): the data-driven linear predictive controller.

Per frame, in the controlled KL modes (M: the first n_controlled columns of the plant's modal basis):

    c_t = diag(1 / g_opt) M^+ o_t,  u_(t-1) = M^+ v_(t-1)  (v_(t-1): Obs.applied_command, as taken;
                                                           g_opt: the plant's measured optical gains)
    y_t = c_t - u_(t-d)                                    (pseudo-open loop, `po4ao.common.control.predictor`)
    v_t = clip(leak v_(t-1) - g_p M (y_hat_(t+d) + u_(t-1)))

the integrator of the predicted residual y_hat_(t+d) + u_(t-1) (what frame t+d would see if the DM
kept v_(t-1)); g_p = 1 is dead-beat. Phases: 'integrator' (control.gain) for
`predictive.fit_episodes` episodes, then a least-squares fit on a background thread and, from the
next episode boundary, 'predictive'; refitted every `predictive.refit_episodes` from the newest
`predictive.window_frames`. The fit takes only runs of consecutive frames whose commands the DM
took as answered. No replay is shipped and no policy is accepted.

Divergence guard (as PO4AO's): when the observation power or the command step's power (v_t - v_(t-1)) exceeds
`predictive.guard_factor` x its reference for `guard_frames` consecutive frames the predictor
answered, the integrator answers the rest of the episode, and those frames stay out of the fits.
References: the median powers of the last `guard_reference_episodes` episodes not guarded. Why: a POL
predictor assumes the sensor's response it was fitted at; when the pyramid's optical gain drops below
the fit's stability margin (a seeing or vibration transient), the command leaks back into the
predictor's input and runs away within tens of frames, on a modal mix the sensor barely sees, until
the sensor saturates and cannot bring it back. The command's step grows first (on the bench's
telemetry, 20 frames before the command's power and 30 before the observation's, with no false
trips on runs that did not diverge).
"""

from __future__ import annotations

import logging
import threading
from collections import deque

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.control.integrator import integrator_step, leaky_command
from po4ao.common.control.optical_gains import OpticalGainCompensation
from po4ao.common.control.predictor import LagVector, LinearPredictor, PseudoOpenLoop, fit_predictor
from po4ao.common.service.affinity import background_thread
from po4ao.common.transport.messages import FLAG_INTEGRATOR, FLAG_POLICY, Obs

from .rows import DMFollower
from .runner import FixedLaw

log = logging.getLogger("po4ao.actor")

NAME = "predictive"


class PredictiveRunner(FixedLaw):
    """The predictive controller behind the `po4ao.actor.runner.Runner` protocol (see the module)."""

    suspended_version = 0  # the guard keeps no fit out: the predictor answers again from the next episode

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
        """Times the divergence guard handed the rest of an episode to the integrator [-]."""
        self.guard_reason = ""
        """Why the guard last fired ('' before)."""
        self._guarded = False  # the guard fired in this episode: the integrator answers to its end
        self._over = 0  # consecutive predictor frames above the guard's threshold
        self._powers: deque[tuple[float, float]] = deque(maxlen=p.guard_reference_episodes)
        self._reference: tuple[float, float] | None = None  # median (obs, command step) powers; None before an episode
        self._obs_power = self._step_power = 0.0  # this episode's sums of per-frame obs and command-step power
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
        self.optical_gains = OpticalGainCompensation(m, cfg.control.optical_gain_compensation)
        """The measured optical gains the modal measurements are divided by (control.optical_gain_compensation)."""
        self._frame = -1  # the newest Obs frame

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
        return {**self.dm.counts(), "fits": self.fits, "fit_frames": self.fit_frames, "fit_failures": self.fit_failures,
                "optical_gain_updates": self.optical_gains.updates}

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
        t = self._frame = obs.frame
        if missed < 0:
            self.pol.reset()  # a new plant session: its frame numbers are new
        np.matmul(self.Mp, obs.applied_command.astype(np.float64), out=self._u_prev)
        if obs.applied_source != "none":
            clean = missed == 0 and self.dm.flag in (FLAG_POLICY, FLAG_INTEGRATOR) and not self._guarded
            self.pol.command(t - 1, self._u_prev, clean)
        y = self.pol.residual(t, self.optical_gains.scale * (self.Mp @ obs.obs.astype(np.float64)))
        self.lags.push(t, y)

    def step(self, obs: Obs) -> np.ndarray:
        self._follow(obs)
        previous = obs.applied_command.astype(np.float64)
        pred = self.predictor
        o = obs.obs.astype(np.float64)
        if pred is not None and self.lags.full and not self._guarded:
            partial = self._partial if self._partial_for == obs.frame else None
            w_hat = pred.predict(self.lags.h, partial)
            v = leaky_command(previous, self.M @ (-self.hp.gain * (w_hat + self._u_prev)), self.leak)
            self.dm.answered(FLAG_POLICY)
            self.answered_by, self.answered_version = NAME, self._version
            power = self._power(o, v - previous)
            self._guard(power)
        else:  # the integrator phase, a history restarting after a gap, or the guard's rest of the episode
            v = integrator_step(previous, o, self.gain, self.leak)
            self.dm.answered(FLAG_INTEGRATOR)
            self.answered_by, self.answered_version = "integrator", 0
            self._power(o, v - previous)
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

    # -- the guard ------------------------------------------------------------------------------------
    def _power(self, o: np.ndarray, dv: np.ndarray) -> tuple[float, float]:
        """(observation, command step) power of this frame, added to the episode's sums [units^2]."""
        power = (float(o @ o) / len(o), float(dv @ dv) / len(dv))
        self._obs_power += power[0]
        self._step_power += power[1]
        return power

    def _guard(self, power: tuple[float, float]) -> None:
        """One predictor frame's powers against the references: the guard fires after guard_frames in a row above."""
        factor, ref = self.hp.guard_factor, self._reference
        if factor <= 0.0 or ref is None:
            return
        above = [i for i in (1, 0) if power[i] > factor * ref[i]]  # the command step first: it grows first
        self._over = self._over + 1 if above else 0
        if self._over >= self.hp.guard_frames:
            i = above[0]
            self.guard_reason = (f"{('observation', 'command step')[i]} power {power[i]:.3g} above {factor:g} x the "
                                 f"reference {ref[i]:.3g} for {self._over} frames")
            self._guarded, self._over = True, 0
            self.guard_events += 1

    # -- episodes and fits ---------------------------------------------------------------------------
    def _boundary(self) -> None:
        """An episode closed: the guard's references, swap in a finished fit, start one when due."""
        if not self._guarded:
            self._powers.append((self._obs_power / self.episode_frames, self._step_power / self.episode_frames))
            self._reference = tuple(np.median(np.array(self._powers), axis=0))
        self._guarded, self._over = False, 0
        self._obs_power = self._step_power = 0.0
        self.episode += 1
        self.optical_gains.at_boundary(self._frame)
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
