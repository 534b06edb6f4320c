"""The optimised-modal-gain integrator (po4ao.common.control.modal_gains, po4ao.actor.modal_gains) on
systems whose answer is known: the rejection and noise transfer functions are the DFTs of a simulated
discrete loop's impulse responses; the stability limit is the closed form 2 sin(pi / (2 (2d - 1))) of
the pure integrator and the simulated loop's; the tuner, on a simulated modal loop, gives a higher
gain to the mode with the faster turbulence and a lower one to the noise-dominated mode, each within
a few % of the brute-force best gain's residual, and beats every single gain; and the runner, driven
with Obs on a simulated delay-d loop, tunes at the end of its tuning episodes and then beats the
integrator at control.gain."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from po4ao.actor.build import make_runner
from po4ao.actor.modal_gains import ModalGainsRunner
from po4ao.actor.runner import IntegratorRunner, Learning, Runner
from po4ao.common import config
from po4ao.common.control import modal_gains as mg
from po4ao.common.transport.messages import Obs

FS = 500.0


def simulate(w: np.ndarray, n: np.ndarray, gains, delay: int, leak: float) -> tuple[np.ndarray, np.ndarray]:
    """The modal loop v_t = leak v_(t-1) - g o_t, o_t = w_t + v_(t-d) + n_t, from v = 0, for each
    column (mode) of w, n (T, m): (measured o, true residual r = w_t + v_(t-d))."""
    T, m = w.shape
    g = np.broadcast_to(np.asarray(gains, dtype=float), (m,))
    v = np.zeros((T, m))
    r = np.zeros((T, m))
    state = np.zeros(m)
    for t in range(T):
        r[t] = w[t] + (v[t - delay] if t >= delay else 0.0)
        state = leak * state - g * (r[t] + n[t])
        v[t] = state
    return r + n, r


def turbulence(rng: np.random.Generator, corner_hz: float, frames: int) -> np.ndarray:
    """Unit-variance white noise through a double real pole at `corner_hz` (flat below, f^-4 above)."""
    p = np.exp(-2 * np.pi * corner_hz / FS)
    x = lfilter([1.0], [1.0, -2 * p, p * p], rng.standard_normal(frames + 1000))[1000:]
    return x / x.std()


# --- transfer functions and stability -----------------------------------------------------------

@pytest.mark.parametrize("delay,gain,leak", [(1, 0.5, 0.99), (2, 0.4, 0.99), (2, 0.7, 1.0), (3, 0.3, 0.95)])
def test_rejection_and_noise_transfer_are_the_simulated_loops_responses(delay, gain, leak):
    L = 4096
    impulse, zero = np.zeros((L, 1)), np.zeros((L, 1))
    impulse[0] = 1.0
    f = np.fft.rfftfreq(L, 1.0 / FS)
    o_w, r_w = simulate(impulse, zero, gain, delay, leak)  # turbulence impulse
    o_n, r_n = simulate(zero, impulse, gain, delay, leak)  # noise impulse
    E = mg.rejection_transfer(f, gain, delay, leak, FS)
    N = mg.noise_transfer(f, gain, delay, leak, FS)
    assert np.max(np.abs(np.fft.rfft(r_w[:, 0]) - E)) < 1e-9  # w -> r
    assert np.max(np.abs(np.fft.rfft(o_n[:, 0]) - E)) < 1e-9  # n -> o: the same rejection
    assert np.max(np.abs(np.fft.rfft(r_n[:, 0]) - N)) < 1e-9  # n -> r
    assert np.max(np.abs(N - (E - 1.0))) < 1e-12
    assert abs(E[0] - (1 - leak) / (1 - leak + gain)) < 1e-12  # the static error of the leaky integrator


@pytest.mark.parametrize("delay,limit", [(1, 2.0), (2, 1.0), (3, 2 * np.sin(np.pi / 10))])
def test_stability_limit_of_the_pure_integrator(delay, limit):
    assert mg.stability_limit(delay, 1.0) == pytest.approx(limit, abs=1e-6)


def test_stability_limit_is_where_the_simulated_loop_starts_to_diverge():
    delay, leak = 2, 0.99
    g_lim = mg.stability_limit(delay, leak)
    impulse, zero = np.zeros((3000, 1)), np.zeros((3000, 1))
    impulse[0] = 1.0
    for g, decays in ((0.97 * g_lim, True), (1.03 * g_lim, False)):
        r = simulate(impulse, zero, g, delay, leak)[1][:, 0]
        tail, head = np.abs(r[-200:]).max(), np.abs(r[:200]).max()
        assert (tail < 0.1 * head) == decays, (g, tail, head)
    grid = mg.gain_grid(delay, leak, 0.02, 5.0, 50, 1.5)
    assert grid[0] == 0.02 and grid[-1] == pytest.approx(g_lim / 1.5) and len(grid) == 50
    assert mg.gain_grid(delay, leak, 0.02, 0.5, 10, 1.5)[-1] == 0.5
    with pytest.raises(ValueError):
        mg.gain_grid(delay, leak, 0.9, 1.0, 10, 1.5)


# --- the tuner on a simulated modal loop --------------------------------------------------------

def _three_modes(seed: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Modes: slow turbulence (2 Hz corner), fast turbulence (12 Hz: more servo-lag error), both with
    noise 0.2 rms; and a noise-dominated one (5 Hz, 0.3 rms, noise 0.5 rms)."""
    rng = np.random.default_rng(seed)
    w = np.stack([turbulence(rng, 2.0, frames), turbulence(rng, 12.0, frames), 0.3 * turbulence(rng, 5.0, frames)], 1)
    n = rng.standard_normal((frames, 3)) * [0.2, 0.2, 0.5]
    return w, n


@pytest.mark.parametrize("seed", [0, 1])
def test_tuner_recovers_the_best_gain_of_each_mode(seed):
    delay, leak, g0 = 2, 0.99, 0.4
    w, n = _three_modes(seed, 4000)
    grid = mg.gain_grid(delay, leak, 0.02, 1.0, 50, 1.5)
    o, _ = simulate(w, n, g0, delay, leak)  # the telemetry: the loop at g0 on every mode
    tuning = mg.tune_gains(o, g0, grid, delay, leak, FS, 256, 0.2)
    slow, fast, noisy = tuning.gains
    assert fast > g0 > slow > noisy, tuning.gains
    assert noisy < 0.2
    # brute force on the same turbulence and noise: every grid gain on every mode
    per_gain = np.array([simulate(w, n, g, delay, leak)[1][200:].var(axis=0) for g in grid])  # (G, 3)
    tuned = simulate(w, n, tuning.gains, delay, leak)[1][200:].var(axis=0)
    assert np.all(tuned <= 1.05 * per_gain.min(axis=0)), (tuned, per_gain.min(axis=0))
    assert np.all(np.abs(tuning.gains - grid[per_gain.argmin(axis=0)]) < 0.1)
    assert tuned.sum() < 0.8 * per_gain.sum(axis=1).min()  # every single gain is clearly worse
    assert tuning.noise_psd[2] * FS / 2 == pytest.approx(0.25, rel=0.2)  # the noise plateau: 0.5^2
    assert np.all(tuning.predicted <= tuning.predicted_current + 1e-12)


def test_tuner_is_consistent_under_its_own_gains():
    """Telemetry taken under the tuned gains (per mode) tunes back to about the same gains."""
    delay, leak = 2, 0.99
    w, n = _three_modes(3, 4000)
    grid = mg.gain_grid(delay, leak, 0.02, 1.0, 50, 1.5)
    first = mg.tune_gains(simulate(w, n, 0.4, delay, leak)[0], 0.4, grid, delay, leak, FS, 256, 0.2).gains
    w2, n2 = _three_modes(4, 4000)
    again = mg.tune_gains(simulate(w2, n2, first, delay, leak)[0], first, grid, delay, leak, FS, 256, 0.2).gains
    assert np.all(np.abs(again - first) < 0.08), (first, again)


def test_tuner_with_a_leak_free_integrator_leaves_out_the_bin_it_cannot_see():
    """leak = 1: E(0) = 0, the DC bin's open-loop power is unknown; it is left out, and the gains
    are those of the leaky case (not every mode at the grid's lowest gain with NaN predictions)."""
    delay = 2
    w, n = _three_modes(0, 4000)
    grid = mg.gain_grid(delay, 1.0, 0.02, 1.0, 50, 1.5)
    free = mg.tune_gains(simulate(w, n, 0.4, delay, 1.0)[0], 0.4, grid, delay, 1.0, FS, 256, 0.2)
    leaky = mg.tune_gains(simulate(w, n, 0.4, delay, 0.99)[0], 0.4, grid, delay, 0.99, FS, 256, 0.2)
    assert np.all(np.isfinite(free.predicted)) and np.all(np.isfinite(free.gains))
    slow, fast, noisy = free.gains
    assert fast > 0.4 > slow > noisy, free.gains
    assert np.all(np.abs(free.gains - leaky.gains) < 0.1), (free.gains, leaky.gains)


# --- the runner, over Obs, on a simulated delay-d loop -----------------------------------------

N_ACROSS, N_MODES = 5, 6
MASK = np.ones((N_ACROSS, N_ACROSS), bool)
N_ACT = N_ACROSS * N_ACROSS
BASIS = np.linalg.qr(np.random.default_rng(0).standard_normal((N_ACT, N_ACT)))[0] * 0.3  # not orthonormal
CORNERS = [1.0, 2.0, 12.0, 12.0, 4.0, 4.0]  # [Hz]
TURB = [1.0, 1.0, 1.0, 1.0, 0.3, 0.3]  # [modal units rms]
NOISE = [0.2, 0.2, 0.2, 0.2, 0.6, 0.6]
FAST, NOISY = [2, 3], [4, 5]


def _cfg(episode_frames: int = 1000, tuning: int = 2, retune: int = 0) -> config.Config:
    cfg = config.Config()
    cfg.control.gain, cfg.control.leak = 0.4, 0.99
    cfg.loop.delay_frames, cfg.loop.loop_hz = 2, FS
    cfg.po4ao.episode_frames = episode_frames
    cfg.modal_gains.tuning_episodes, cfg.modal_gains.retune_episodes = tuning, retune
    return cfg.validate()


class DelayLoop:
    """The plant: o_t = M (w_t + n_t) + v_(t-d) in actuator space (the residual in the controlled span),
    the DM takes every command, the next Obs says so; `residual` the true r_t = M w_t + v_(t-d)."""

    def __init__(self, frames: int, delay: int = 2, seed: int = 7):
        rng = np.random.default_rng(seed)
        M = BASIS[:, :N_MODES]
        w = np.stack([a * turbulence(rng, fc, frames) for fc, a in zip(CORNERS, TURB)], 1)
        n = rng.standard_normal((frames, N_MODES)) * NOISE
        self.w, self.n = w @ M.T, n @ M.T
        self.delay, self.frame = delay, 0
        self.commands = [np.zeros(N_ACT, np.float32) for _ in range(delay)]
        self.residual = np.zeros(frames)

    def obs(self) -> Obs:
        t = self.frame
        r = self.w[t] + self.commands[-self.delay]
        self.residual[t] = float(r @ r)
        o = (r + self.n[t]).astype(np.float32)
        return Obs(loop="t", session="s", frame=t, obs=o, residual_nm=0.0, safe_mode=False,
                   applied_command=self.commands[-1].copy(), applied_source="actor" if t else "none",
                   applied_frame=t - 1)

    def take(self, v: np.ndarray) -> None:
        self.commands.append(np.clip(np.asarray(v, np.float32), -1, 1))
        self.frame += 1


def _run(runner, frames: int, on_step=None, loop: DelayLoop | None = None) -> np.ndarray:
    loop = loop or DelayLoop(frames)
    for _ in range(frames):
        v = runner.step(loop.obs())
        if on_step is not None:
            on_step(runner, loop)
        loop.take(v)
    return loop.residual


def test_runner_is_a_runner_and_the_integrator_while_tuning():
    cfg = _cfg(episode_frames=200)
    runner = make_runner("modal-gains", cfg, MASK, BASIS, N_MODES)
    assert isinstance(runner, ModalGainsRunner) and isinstance(runner, Runner)
    assert runner.phase == "tuning" and runner.controller == runner.answered_by == "integrator"
    ref, loop_a, loop_b = IntegratorRunner(cfg, N_ACT), DelayLoop(300), DelayLoop(300)
    for _ in range(300):  # the residual is in the controlled span: M diag(g0) M^+ o = g0 o
        va, vb = runner.step(loop_a.obs()), ref.step(loop_b.obs())
        assert np.max(np.abs(va - vb)) < 1e-5
        loop_a.take(va)
        loop_b.take(vb)
    assert not isinstance(runner, Learning) and runner.prepare_next() is False  # no replay, no weights
    assert runner.counters["rows_integrator"] == 299 and runner.counters["modal_tunings"] == 0
    assert runner.episode == 1


def test_runner_tunes_after_its_tuning_episodes_and_beats_the_integrator():
    cfg, E = _cfg(), 1000
    runner = ModalGainsRunner(cfg, MASK, BASIS, N_MODES, background=False)
    phases = []
    res_modal = _run(runner, 5 * E, on_step=lambda r, loop: phases.append(r.phase))
    assert phases[2 * E - 2] == "tuning" and phases[2 * E - 1] == "modal-gains"  # the boundary's step swaps
    assert runner.tunings == 1 and runner.counters["modal_tunings"] == 1
    assert runner.counters["modal_tuning_frames"] == 2 * E and runner.episode == 5
    g = runner.gains
    assert np.all(g[FAST] > 0.4) and np.all(g[NOISY] < 0.25), g
    res_int = _run(IntegratorRunner(cfg, N_ACT), 5 * E)
    after = slice(2 * E + 100, 5 * E)
    ratio = res_modal[after].mean() / res_int[after].mean()
    assert ratio < 0.85, ratio
    assert res_modal[: 2 * E].mean() == pytest.approx(res_int[: 2 * E].mean(), rel=1e-4)  # same law while tuning


def test_background_tuning_gives_the_inline_gains_at_the_next_boundary():
    cfg, E = _cfg(episode_frames=500), 500
    inline = ModalGainsRunner(cfg, MASK, BASIS, N_MODES, background=False)
    _run(inline, 2 * E, loop=DelayLoop(4 * E))  # the same turbulence and noise as bg's first 2 E frames
    bg = ModalGainsRunner(cfg, MASK, BASIS, N_MODES, background=True)
    loop = DelayLoop(4 * E)
    for t in range(4 * E):
        v = bg.step(loop.obs())
        loop.take(v)
        if t == 2 * E - 1:  # the boundary that closes the data: the tuning runs on its thread
            assert bg.phase == "tuning"
            assert bg.wait_tuning(timeout=30.0)
        if 2 * E <= t < 3 * E - 1:
            assert bg.phase == "tuning"  # its gains wait for the next boundary
    assert bg.phase == "modal-gains" and bg.tunings == 1
    np.testing.assert_allclose(bg.gains, inline.gains, rtol=1e-6)  # same telemetry (the gains ran the same)


def test_retuning_from_data_under_the_tuned_gains():
    cfg, E = _cfg(episode_frames=1000, tuning=1, retune=1), 1000
    runner = ModalGainsRunner(cfg, MASK, BASIS, N_MODES, background=False)
    seen = []
    _run(runner, 4 * E, on_step=lambda r, loop: seen.append(r.gains.copy()) if loop.frame % E == E - 1 else None)
    assert runner.tunings == 4
    assert runner.counters["modal_tuning_frames"] == E
    first, last = seen[0], seen[-1]
    assert np.all(np.abs(last - first) < 0.12), (first, last)  # the tuning is consistent under its own gains
    assert np.all(last[FAST] > 0.4) and np.all(last[NOISY] < 0.25)
