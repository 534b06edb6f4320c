"""The predictive controller: POL bookkeeping, the least-squares predictor against known answers,
and the runner in a simulated delay-d loop (and the POL relation on the plant itself)."""

from __future__ import annotations

import numpy as np
import pytest

from po4ao.actor.predictive import PredictiveRunner
from po4ao.actor.runner import IntegratorRunner, Runner
from po4ao.actor.switching import SwitchingRunner
from po4ao.common import config
from po4ao.common.control.predictor import (
    LagVector,
    PseudoOpenLoop,
    fit_predictor,
    modal_loop_radius,
    pol_loop_radius,
)
from po4ao.common.transport import messages as msg
from po4ao.plant.stepper import SystemStepper

EPISODE = 500
D = 2


def _cfg(*overrides: str):
    return config.load("tiny", [f"po4ao.episode_frames={EPISODE}", f"loop.delay_frames={D}", *overrides])


class ModalLoop:
    """A delay-d loop in m modes over the Obs messages: frame t's DM holds the command taken after
    frame t - d, o_t = M (gamma (w_t + u_(t-d)) + noise) with u = M^+ v, M a random (n_act, m) basis
    (not orthonormal); the residual r_t = w_t + u_(t-d) is the truth. `skip`: Obs the runner only
    observes (the DM holds), `lost`: Obs that never reach it (the DM holds)."""

    def __init__(self, w: np.ndarray, n_act: int = 12, gamma: float = 1.0, noise: float = 0.0, seed: int = 0,
                 gamma_at=None):
        """gamma_at(t): the sensor's response at frame t (default: gamma at every frame)."""
        self.w, self.gamma, self.noise = w, gamma, noise
        self.gamma_at = gamma_at or (lambda t: self.gamma)
        rng = np.random.default_rng(seed)
        self.M = 0.01 * rng.standard_normal((n_act, w.shape[1]))  # small: commands stay within the stroke
        self.Mp = np.linalg.pinv(self.M)
        self.rng = rng

    def run(self, runner: Runner, frames: int, skip=(), lost=(), on_frame=None) -> np.ndarray:
        """The true residual r_t (frames, m) [nm]; on_frame(t) after each frame."""
        n_act, m = self.M.shape
        taken = np.zeros((frames, n_act), np.float32)  # the command the DM took after each frame
        answered = np.full(frames, -1)  # the frame whose Obs that command answered (-1: held from before)
        res = np.zeros((frames, m))
        last = -1
        for t in range(frames):
            dm = taken[t - D] if t >= D else np.zeros(n_act, np.float32)
            res[t] = self.w[t] + self.Mp @ dm
            o = self.M @ (self.gamma_at(t) * res[t] + self.noise * self.rng.standard_normal(m))
            prev = taken[t - 1] if t else np.zeros(n_act, np.float32)
            source = "none" if t == 0 else ("actor" if answered[t - 1] == t - 1 else "held")
            obs = msg.Obs(loop="t", session="p", frame=t, obs=o.astype(np.float32), residual_nm=0.0, safe_mode=False,
                          applied_command=prev, applied_source=source, applied_frame=last if source != "none" else -1)
            taken[t] = prev  # lost or skipped: the DM holds
            if t in skip:
                runner.observe(obs)
            elif t not in lost:
                taken[t] = np.clip(runner.step(obs), -1.0, 1.0)
                answered[t], last = t, t
                runner.prepare_next()
            if on_frame is not None:
                on_frame(t)
        return res


def _rms(r: np.ndarray, last: int) -> float:
    return float(np.sqrt(np.mean(r[-last:] ** 2)))


def _best_integrator(w: np.ndarray, frames: int, **loop) -> tuple[float, float]:
    """(residual rms, gain) of the integrator at its best gain (0.05 .. 1.2 by 0.05)."""
    runs = []
    for g in np.arange(0.05, 1.21, 0.05):
        r = ModalLoop(w, **loop).run(IntegratorRunner(_cfg(f"control.gain={g:.2f}"), 12), frames)
        rms = _rms(r, 1000)
        runs.append((rms if np.isfinite(rms) else np.inf, float(g)))
    return min(runs)


def _predictive(w: np.ndarray, frames: int, *overrides: str, **loop) -> tuple[float, PredictiveRunner]:
    runner = PredictiveRunner(_cfg("control.gain=0.4", *overrides), np.ones(12, bool), ModalLoop(w, **loop).M, w.shape[1],
                              background=False)
    r = ModalLoop(w, **loop).run(runner, frames)
    return _rms(r, 1000), runner


def _sines(frames: int, m: int = 4, seed: int = 3) -> np.ndarray:
    """Each mode a sum of two sines between 20 and 150 Hz at 1 kHz, plus a static offset [nm]."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None]
    f = rng.uniform(0.02, 0.15, (2, m))
    return np.sin(2 * np.pi * f[0] * t + rng.uniform(0, 6, m)) + 0.5 * np.sin(2 * np.pi * f[1] * t) + 0.3


def _ar2(frames: int, a1: np.ndarray, a2: np.ndarray, seed: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros((frames, len(a1)))
    e = rng.standard_normal(x.shape)
    for t in range(2, frames):
        x[t] = a1 * x[t - 1] + a2 * x[t - 2] + e[t]
    return x


def _frozen_flow(frames: int, m: int = 8, seed: int = 5) -> np.ndarray:
    """Frozen flow over m sensing points one frame's wind apart, seen through a fixed random
    orthonormal modal basis: p_i(t) = s(t - i), s a smooth (low-passed) random signal [nm]."""
    rng = np.random.default_rng(seed)
    s = np.convolve(rng.standard_normal(frames + m + 50), np.hanning(15), mode="same")
    p = np.stack([s[m - i: m - i + frames] for i in range(m)], axis=1)
    q, _ = np.linalg.qr(rng.standard_normal((m, m)))
    return p @ q


# -- bookkeeping -------------------------------------------------------------------------------------
def test_pol_ring_subtracts_the_command_d_frames_back_and_keeps_only_clean_runs():
    pol = PseudoOpenLoop(2, delay=2, capacity=16)
    y = []
    for t in range(10):  # as the runner does: Obs t brings u_(t-1), then y_t
        if t:
            pol.command(t - 1, np.array([t - 1, 1 - t], float), clean=t - 1 != 4)
        v = pol.residual(t, np.array([100.0 + t, 0.0]))
        y.append(None if v is None else v.copy())
    assert y[:2] == [None, None]  # u_(-2), u_(-1): none
    assert [list(v) for v in y[2:]] == [[102.0, t - 2.0] for t in range(2, 10)]  # c_t - u_(t-2)
    assert pol.residual(12, np.zeros(2)) is None  # u_10 never came
    segs = pol.segments(newest=9, window=16, min_length=2)
    assert [len(s) for s in segs] == [4, 3]  # frames 2-5, 7-9: y_6 used the unclean u_4
    np.testing.assert_array_equal(segs[1][:, 0], [102.0] * 3)
    lag = LagVector(2, 3)
    for t, v in enumerate([np.ones(2), 2 * np.ones(2), None, 3 * np.ones(2), 4 * np.ones(2)]):
        lag.push(t, v)
    assert lag.run == 2 and not lag.full and list(lag.h[:4]) == [4, 4, 3, 3]


def test_pol_on_the_plant_is_o_t_minus_the_command_taken_d_frames_before(make_system):
    """SystemStepper, noise off, weak turbulence: with random commands in the controlled modes,
    y_t = M^+ o_t - M^+ v_(t-d) (v as the DM took it) equals the modes the same turbulence gives
    with a flat DM, within 5 % of their rms; a bookkeeping one frame off is 5x worse (~10x measured)."""
    s = make_system("tiny", "wfs.noise=false", "atmosphere.seeing_arcsec=0.3", f"loop.delay_frames={D}")
    M = s.calibration.controlled_basis
    Mp = np.linalg.pinv(M)
    rng = np.random.default_rng(7)
    frames = 60
    commands = M @ (3.0 * rng.standard_normal((frames, M.shape[1]))).T  # ~3 nm per mode

    def run(drive: bool):
        st = SystemStepper(s, frames=frames)
        st.reset(21)
        c, u = [], []
        for t in range(frames):
            c.append(Mp @ st.current.obs)
            u.append(Mp @ st.applied_command.astype(float))  # v_(t-1) as taken: Obs t's applied_command
            st.advance(commands[:, t] if drive else np.zeros(M.shape[0]))
        return np.array(c), np.array(u)

    w, _ = run(False)
    c, u_prev = run(True)
    pol = {}
    for lag in (D - 1, D, D + 1):  # y_t = c_t - u_(t-lag); u_(t-lag) is Obs (t-lag+1)'s applied_command
        t = np.arange(lag + 1, frames)
        pol[lag] = np.sqrt(np.mean((c[t] - u_prev[t - lag + 1] - w[t]) ** 2)) / np.sqrt(np.mean(w[t] ** 2))
    assert pol[D] < 0.05, pol
    assert pol[D - 1] > 5 * pol[D] and pol[D + 1] > 5 * pol[D], pol


def test_pol_loop_radius_of_a_one_tap_predictor_is_the_known_pole():
    """n = 1, d = 1: y_(t+1) = -(1 - gamma) u_t, u_(t+1) = (leak - g) u_t - g f y_(t+1): one pole at
    leak - g + g f (1 - gamma) (and zeros)."""
    for f, g, leak, gamma in ((3.0, 1.0, 1.0, 0.6), (3.0, 1.0, 1.0, 0.8), (2.0, 0.5, 0.99, 0.5)):
        want = abs(leak - g + g * f * (1 - gamma))
        assert abs(pol_loop_radius(np.array([[f]]), 1, 1, gamma, g, leak) - want) < 1e-6


@pytest.mark.parametrize("n, d", [(1, 1), (4, 2), (3, 3)])
def test_modal_loop_radius_is_the_iterated_radius_of_each_modes_own_loop(n, d):
    """The exact per-mode radius (eigenvalues) against `pol_loop_radius` iterating the diagonal
    filter of each mode alone, stable and unstable ones, and the n = d = 1 pole."""
    rng = np.random.default_rng(n + 10 * d)
    w = rng.standard_normal((8, n)) * np.linspace(0.1, 12.0, 8)[:, None]  # from well inside to far outside
    for gamma, g, leak in ((0.6, 1.0, 0.99), (0.8, 0.7, 1.0)):
        exact = modal_loop_radius(w, d, gamma, g, leak)
        iterated = [pol_loop_radius(_diag_filter(w[j:j + 1]), n, d, gamma, g, leak, steps=4000) for j in range(8)]
        assert exact.shape == (8,) and (exact < 1).any() and (exact > 1).any(), exact
        np.testing.assert_allclose(exact, iterated, rtol=2e-3)
    f = 3.0
    assert modal_loop_radius(np.array([[f]]), 1, 0.6, 1.0, 1.0)[0] == pytest.approx(abs(1.0 - 1.0 + f * 0.4))


def _diag_filter(w: np.ndarray) -> np.ndarray:
    """The (m, n m) filter of a 'modal' predictor with taps w (m, n)."""
    m, n = w.shape
    F = np.zeros((m, n * m))
    for k in range(n):
        F[np.arange(m), k * m + np.arange(m)] = w[:, k]
    return F


def test_the_stability_margin_raises_lambda_only_for_the_modes_whose_loop_needs_it():
    """A slow, well predicted mode (a narrow-band AR(2), like tip/tilt's turbulence) and two sines
    whose sharp predictor is unstable at a 0.6 sensor response: with the margin the sines' lambdas
    go up until each loop is stable at 0.6 and 0.8, the slow mode keeps the filter and lambda it has
    without the margin (raising every lambda together, as the EOF fit must, would blur it)."""
    slow = _ar2(6000, np.array([1.95]), np.array([-0.952]))
    x = np.concatenate([slow, _sines(6000, m=2) + 1e-3 * np.random.default_rng(1).standard_normal((6000, 2))], axis=1)
    free = fit_predictor([x], history=4, delay=2, regressor="modal", min_response=0.0)
    kept = fit_predictor([x], history=4, delay=2, regressor="modal", min_response=0.6, leak=0.99)
    w_free, w_kept = (p.F.reshape(3, 4, 3)[np.arange(3), :, np.arange(3)] for p in (free, kept))
    assert max(modal_loop_radius(w_free, 2, 0.6, 1.0, 0.99)[1:]) > 1.0  # the sines need the margin
    assert kept.stable and kept.raised > 0 and kept.raised_modes == 2
    assert kept.lambdas[0] == free.lambdas[0] and (kept.lambdas[1:] > free.lambdas[1:]).all()
    np.testing.assert_allclose(w_kept[0], w_free[0], rtol=1e-12)
    for r in (0.6, 0.8):
        assert (modal_loop_radius(w_kept, 2, r, 1.0, 0.99) < 1.0).all()
    # the slow mode's 2-step prediction with its own lambda vs with the sines' raise
    blurred = fit_predictor([x[:, :1]], history=4, delay=2, regressor="modal", min_response=0.0,
                            regularisation=[float(kept.lambdas[1])])
    err = lambda F: float(np.sqrt(np.mean((x[6:, 0] - sum(F[0, k] * x[4 - k:-2 - k, 0] for k in range(4))) ** 2)))  # noqa: E731
    assert err(kept.F[:, ::3]) < 0.8 * err(blurred.F), (err(kept.F[:, ::3]), err(blurred.F))


# -- the fit against known answers --------------------------------------------------------------------
@pytest.mark.parametrize("regressor", ["eof", "modal"])
def test_ar2_fit_converges_to_the_optimal_two_step_predictor(regressor):
    """x_t = a1 x_(t-1) + a2 x_(t-2) + e_t gives x_(t+2) = (a1^2 + a2) x_t + a1 a2 x_(t-1) + (e_(t+2) + a1 e_(t+1)):
    the optimal 2-step filter from 4 frames is (a1^2 + a2, a1 a2, 0, 0) on each mode and no cross terms."""
    a1, a2 = np.array([1.6, 1.2, 0.5]), np.array([-0.8, -0.5, 0.3])
    x = _ar2(40_000, a1, a2)
    p = fit_predictor([x], history=4, delay=2, regressor=regressor)
    m = 3
    taps = np.stack([np.diag(p.F[:, k * m:(k + 1) * m]) for k in range(4)], axis=1)
    np.testing.assert_allclose(taps[:, :2], np.stack([a1**2 + a2, a1 * a2], axis=1), atol=0.03)
    np.testing.assert_allclose(taps[:, 2:], 0.0, atol=0.03)
    off = p.F.reshape(m, 4, m).copy()
    for k in range(4):
        np.fill_diagonal(off[:, k], 0.0)
    assert np.max(np.abs(off)) < 0.03


def test_ar2_fit_from_closed_loop_telemetry_is_the_open_loop_predictor():
    """The runner's own fit, from the POL of a loop closed by its integrator phase, recovers the
    same 2-step AR(2) filter: the POL does not depend on the controller."""
    a1, a2 = np.array([1.6, 1.2]), np.array([-0.8, -0.5])
    w = _ar2(6 * EPISODE, a1, a2)
    runner = PredictiveRunner(_cfg("predictive.fit_episodes=5", "predictive.refit_episodes=0", "predictive.min_response=0",
                                   f"predictive.window_frames={5 * EPISODE}"),
                              np.ones(12, bool), ModalLoop(w).M, 2, background=False)
    ModalLoop(w).run(runner, 6 * EPISODE)
    assert runner.fits == 1 and runner.fit_frames == 5 * EPISODE - D - (4 + D - 1)  # all clean: y_2 .. y_2499
    F = runner.predictor.F
    np.testing.assert_allclose([F[0, 0], F[1, 1], F[0, 2], F[1, 3]], [a1[0]**2 + a2[0], a1[1]**2 + a2[1], a1[0] * a2[0], a1[1] * a2[1]],
                               atol=0.08)


def test_sines_predictive_residual_is_10x_below_the_best_integrators_3x_with_the_stability_margin():
    """Two sines per mode (20-150 Hz at 1 kHz), delay 2, a little noise: a 4-frame predictor
    predicts them closely; the integrator at its best gain lags by 2 frames. The margin for
    sensor responses down to 0.6 (the default) costs some of the gain. The EOF filter: two sines and
    an offset per mode need more than 4 taps of the mode's own past."""
    w = _sines(4000)
    best, _ = _best_integrator(w, 4000, noise=1e-3)
    bare, runner = _predictive(w, 4000, "predictive.min_response=0", "predictive.regressor=eof", noise=1e-3)
    assert runner.phase == "predictive" and runner.fits >= 2
    assert bare < best / 10, (bare, best)
    robust, runner = _predictive(w, 4000, "predictive.regressor=eof", noise=1e-3)
    assert runner.predictor.raised > 0 and robust < best / 3, (robust, best)


def test_frozen_flow_needs_the_spatio_temporal_filter_eof_2_5x_below_per_mode_5x_below_the_integrator():
    """Frozen flow through a mixing modal basis: each mode alone is a poor predictor of itself,
    the full EOF sees the translation. Residual rms: EOF < 1/2.5 of per-mode's, < 1/5 of the integrator's."""
    w = _frozen_flow(4000)
    best, _ = _best_integrator(w, 4000, noise=1e-3)
    eof, _ = _predictive(w, 4000, "predictive.regressor=eof", "predictive.min_response=0", noise=1e-3)
    modal, _ = _predictive(w, 4000, "predictive.regressor=modal", "predictive.min_response=0", noise=1e-3)
    assert eof < best / 5 and eof < modal / 2.5, (eof, modal, best)


def test_with_a_sensor_response_of_0_7_the_margin_keeps_the_loop_within_35_percent_and_3x_below_the_integrator():
    """o_t = 0.7 (w_t + u_(t-d)) (the pyramid's optical gain): the POL is then 0.7 w - 0.3 u_(t-d), the
    command leaks into the predictor's input and a sharp predictor fed back through it runs away
    (`pol_loop_radius` > 1). With the margin (lambda raised until stable down to 0.6) the residual
    stays within 1.35x of the unit-response loop's and 3x below the best integrator's at 0.7;
    without it the loop does worse."""
    w = _sines(4000)
    unit, _ = _predictive(w, 4000, noise=1e-3)
    low, runner = _predictive(w, 4000, noise=1e-3, gamma=0.7)
    bare, _ = _predictive(w, 4000, "predictive.min_response=0", noise=1e-3, gamma=0.7)
    best, _ = _best_integrator(w, 4000, noise=1e-3, gamma=0.7)
    assert runner.phase == "predictive"
    assert low < 1.35 * unit and low < best / 3 and low < bare, (low, unit, bare, best)
    p = runner.predictor
    assert max(pol_loop_radius(p.F, p.history, p.delay, r, 1.0, 0.99) for r in (0.6, 0.8)) < 1.0


# -- the runner --------------------------------------------------------------------------------------
def test_a_response_drop_below_the_margin_runs_the_predictor_away_and_the_guard_hands_the_episode_to_the_integrator():
    """The sensor's response falls from 1 to 0.1 for 300 frames mid-episode (the pyramid's optical gain
    in a seeing transient), far below the 0.6 the fit is kept stable at. Without the guard the command
    runs away within ~10 frames (the POL then holds 0.9 of it) to the DM's stroke, and the episode's
    residual is >100x the steady loop's; with it the guard fires on the command step's power within 30
    frames, the integrator answers the rest of the episode (its residual <1/5 of the unguarded one's),
    and the predictor answers again from the next episode, as well as before the drop."""
    frames, drop = 6 * EPISODE, range(4 * EPISODE + 100, 4 * EPISODE + 400)
    w = _sines(frames)
    runs = {}
    for factor in (0.0, 5.0):
        cfg = _cfg("control.gain=0.4", f"predictive.guard_factor={factor}")
        runner = PredictiveRunner(cfg, np.ones(12, bool), ModalLoop(w).M, w.shape[1], background=False)
        runner = SwitchingRunner(runner, "predictive", lambda name: None, cfg, learning=False, background=False)
        by: list[str] = []  # as in the actor: the switching runner in the loop, its guard seen through it
        r = ModalLoop(w, noise=1e-3, gamma_at=lambda t: 0.1 if t in drop else 1.0).run(
            runner, frames, on_frame=lambda t, runner=runner, by=by: by.append(runner.answered_by))
        runs[factor] = ([float(np.sqrt(np.mean(e ** 2))) for e in r.reshape(6, EPISODE, -1)], runner, by)
    (bare, unguarded, _), (rms, runner, by) = runs[0.0], runs[5.0]
    steady = rms[3]
    assert unguarded.guard_events == 0 and bare[4] > 100 * steady, (bare, steady)
    assert runner.guard_events == 1 and runner.guard_reason.startswith("command step power"), runner.guard_reason
    fired = next(t for t in drop if by[t] == "integrator")
    # the integrator answered exactly the rest of the guarded episode beyond what it answers unguarded
    extra = runner.counters["rows_integrator"] - unguarded.counters["rows_integrator"]
    assert runner.runner("predictive").guard_events == 1 and extra == 5 * EPISODE - fired, (extra, fired)
    assert fired < drop.start + 30 and set(by[fired: 5 * EPISODE]) == {"integrator"}
    assert rms[4] < bare[4] / 5, (rms, bare)
    assert set(by[5 * EPISODE + 10:]) == {"predictive"} and runner.phase == "predictive" and rms[5] < 1.2 * steady


def test_runner_fits_on_its_thread_only_clean_frames_and_swaps_at_the_next_boundary():
    """Two integrator episodes with two Obs skipped and one lost, a fit on its thread from the clean
    runs only (a known count), the predictor in the loop from the next boundary, not before."""
    w = _ar2(2000, np.array([1.6, 1.2, 0.5]), np.array([-0.8, -0.5, 0.3]))
    runner = PredictiveRunner(_cfg(), np.ones(12, bool), ModalLoop(w).M, 3)
    assert isinstance(runner, Runner) and runner.phase == "integrator" and runner.controller == "integrator"
    seen = {}

    def check(t: int) -> None:
        if t == 1002:  # the 1000th answered frame: the second boundary, the fit started
            assert runner.wait_fit(60.0), "the fit did not finish"
            seen["after_fit"] = (runner.phase, runner.fits, runner.fit_frames)
        if t == 1503:
            seen["next_episode"] = (runner.phase, runner.policy_version, runner.answered_by)

    ModalLoop(w).run(runner, 1600, skip={100, 101}, lost={300}, on_frame=check)
    # clean y: frames 2-101, 104-299, 303-1002 (y_102,103 use the held u_100,101; u_299 never came,
    # u_300 is unclean); samples: (100 - 5) + (196 - 5) + (700 - 5) with n + d - 1 = 5
    assert seen["after_fit"] == ("integrator", 1, 981)
    assert seen["next_episode"] == ("predictive", 1, "predictive")
    c = runner.counters
    assert (c["rows_held"], c["rows_missing"], c["fits"]) == (2, 2, runner.fits)


def test_runner_beats_the_best_integrator_by_20_percent_on_noisy_ar2_turbulence():
    """Resonant AR(2) modes (8-30 Hz at 1 kHz) of different strengths and measurement noise: after its
    fit the runner's residual rms is below 0.8x the integrator's at its best gain."""
    a1, a2 = np.array([1.9, 1.7, 1.2]), np.array([-0.905, -0.75, -0.4])
    w = _ar2(4000, a1, a2) * np.array([0.05, 0.2, 0.5])
    best, _ = _best_integrator(w, 4000, noise=0.05)
    pred, runner = _predictive(w, 4000, noise=0.05)
    assert runner.phase == "predictive" and runner.policy_version == runner.fits - 1 >= 4  # the last waits for a boundary
    assert runner.counters["rows_policy"] > 2000
    assert pred < 0.8 * best, (pred, best)


def test_a_failed_or_unstable_fit_is_not_used_and_is_tried_again_at_the_next_boundary(monkeypatch):
    """With refit_episodes 0 (fit once), a first fit that fails, then one that leaves the loop
    unstable at the minimum sensor response, are both refused (counted); the next one is used."""
    import dataclasses

    import po4ao.actor.predictive as predictive

    real, calls = predictive.fit_predictor, []

    def flaky(*args, **kwargs):
        calls.append(len(calls))
        if len(calls) == 1:
            raise np.linalg.LinAlgError("singular")
        pred = real(*args, **kwargs)
        return dataclasses.replace(pred, stable=False) if len(calls) == 2 else pred

    monkeypatch.setattr(predictive, "fit_predictor", flaky)
    w = _sines(5 * EPISODE)
    runner = PredictiveRunner(_cfg("control.gain=0.4", "predictive.fit_episodes=1", "predictive.refit_episodes=0"),
                              np.ones(12, bool), ModalLoop(w).M, w.shape[1], background=False)
    seen = []
    ModalLoop(w).run(runner, 5 * EPISODE, on_frame=lambda t: seen.append((runner.fit_failures, runner.fits,
                                                                          runner.predictor is not None)))
    assert len(calls) == 3 and runner.fit_failures == 2 and runner.fits == 1
    assert seen[2 * EPISODE - 1][2] is False  # neither refused fit reached the loop
    assert seen[-1][2] is True and runner.phase == "predictive"
