"""Optical-gain compensation of the linear baselines (common/control/optical_gains.py).

Known answers: a sensor whose response to mode i is g_i times its calibration's makes c_t = M^+ o_t
read g_i times the residual; once the measured gains are applied, the modal-gain integrator's c_t
and the predictor's pseudo-open loop are the residual itself again. The gains apply at the first
episode boundary APPLY_LAG_FRAMES after their probe, and only from the loop's plant: checked on the
rule, on both runners, and with the actor service on the fake bus taking OpticalGains messages.
"""

from __future__ import annotations

import threading

import numpy as np

from po4ao.actor.modal_gains import ModalGainsRunner
from po4ao.actor.options import ActorOptions
from po4ao.actor.predictive import PredictiveRunner
from po4ao.actor.service import ActorService
from po4ao.common import config as config_mod
from po4ao.common.config import BusConfig
from po4ao.common.control.optical_gains import APPLY_LAG_FRAMES, OpticalGainCompensation
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys

LOOP = "og"
SIDE = 5
MASK = np.ones((SIDE, SIDE), bool)
N_ACT = SIDE * SIDE
N_CTRL = N_ACT - 3
BASIS = np.linalg.qr(np.random.default_rng(0).standard_normal((N_ACT, N_ACT)))[0].astype(np.float32)
EPISODE = 200


def _cfg(*overrides: str) -> config_mod.Config:
    return config_mod.load("tiny", [f"po4ao.episode_frames={EPISODE}", "predictive.fit_episodes=1000", *overrides])


def _obs(frame: int, obs: np.ndarray, session: str = "aa") -> m.Obs:
    return m.Obs(loop=LOOP, session=session, frame=frame, obs=obs.astype(np.float32), residual_nm=1.0, safe_mode=False,
                 applied_command=np.zeros(N_ACT, np.float32), applied_source="actor" if frame else "none",
                 applied_frame=frame - 1 if frame else -1)


def test_the_rule_applies_the_newest_gains_probed_a_lag_before_a_boundary():
    c = OpticalGainCompensation(3)
    assert np.array_equal(c.scale, np.ones(3))
    g1, g2 = np.array([0.5, 0.8, 1.0]), np.array([0.4, 0.5, 2.0])
    c.offer(1000, g1)
    assert not c.at_boundary(1000 + APPLY_LAG_FRAMES - 1)  # too soon after the probe
    c.offer(1050, g2)
    assert c.at_boundary(1000 + APPLY_LAG_FRAMES)  # g1's lag has passed, g2's not
    np.testing.assert_allclose(c.scale, 1 / g1)
    assert c.at_boundary(1050 + APPLY_LAG_FRAMES) and c.updates == 2 and c.applied_frame == 1050
    np.testing.assert_allclose(c.scale, 1 / g2)
    c.offer(900, g1)  # older than the gains in force: ignored
    c.offer(2000, np.ones(4))  # another mode count: ignored
    assert not c.at_boundary(5000)
    off = OpticalGainCompensation(3, enabled=False)
    off.offer(0, g1)
    assert not off.at_boundary(10_000) and np.array_equal(off.scale, np.ones(3))


def _run_runner(runner, gains: np.ndarray, frames: int, rng) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Frames whose observation is M (g * w_t) (a sensor of optical gains g, the DM flat): the runner's
    modal reading of each, and the true w_t."""
    M = BASIS[:, :N_CTRL].astype(np.float64)
    readings, truths = [], []
    for t in range(frames):
        w = rng.standard_normal(N_CTRL)
        if t == 10:
            runner.optical_gains.offer(5, gains)
        runner.step(_obs(t, M @ (gains * w)))
        readings.append(runner.lags.h[:N_CTRL].copy() if isinstance(runner, PredictiveRunner) else runner._c.copy())
        truths.append(w)
    return readings, truths


def test_both_linear_runners_read_the_residual_itself_once_the_gains_apply():
    rng = np.random.default_rng(1)
    gains = rng.uniform(0.4, 0.95, N_CTRL)
    for make in (PredictiveRunner, ModalGainsRunner):
        runner = make(_cfg(), MASK, BASIS, N_CTRL, background=False)
        readings, truths = _run_runner(runner, gains, 2 * EPISODE, rng)
        first = EPISODE  # the boundary at the end of episode 0 (frame 199) applies the probe of frame 5
        for t in (5, first - 1):  # before: the sensor's reading, g * w
            np.testing.assert_allclose(readings[t], gains * truths[t], rtol=1e-4, atol=1e-5)
        for t in (first, 2 * EPISODE - 1):  # after: w
            np.testing.assert_allclose(readings[t], truths[t], rtol=1e-4, atol=1e-5)
        assert runner.counters["optical_gain_updates"] == 1
        off = make(_cfg("control.optical_gain_compensation=false"), MASK, BASIS, N_CTRL, background=False)
        readings, truths = _run_runner(off, gains, EPISODE + 1, rng)
        np.testing.assert_allclose(readings[-1], gains * truths[-1], rtol=1e-4, atol=1e-5)


def test_the_actor_takes_optical_gains_only_from_the_loops_plant():
    """The predictive actor on the fake bus: a valid OpticalGains of the plant's session is applied at the
    next boundary a lag after it; one from a session without a plant token, and one with the wrong
    number of modes, are refused and counted."""
    net = FakeNetwork()
    cfg = _cfg()
    k = Keys(LOOP)
    plant = FakeBus(net, role="plant", cfg=BusConfig(loop=LOOP))
    cal = m.Calibration(loop=LOOP, mask=MASK, modal_basis=BASIS[:, :-1], n_controlled=N_CTRL,
                        command_matrix=np.zeros((N_ACT, 2 * N_ACT), np.float32), loop_hz=500.0, delay_frames=2,
                        config_toml=config_mod.to_toml(cfg))
    payload = m.encode(cal)
    plant.queryable(k.calibration, lambda _p: payload)
    plant.liveliness_token(k.alive_token("plant", plant.zid))
    obs_pub, gains_pub = plant.publisher(k.obs, kind="latest"), plant.publisher(k.optical_gains, kind="lossy")
    stranger = FakeBus(net, role="client", cfg=BusConfig(loop=LOOP))
    stranger_pub = stranger.publisher(k.optical_gains, kind="lossy")
    cmds = plant.subscribe(k.cmd, kind="fifo")
    gains = np.linspace(0.5, 0.9, N_CTRL).astype(np.float32)
    frames = 2 * EPISODE
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as abus:
        actor = ActorService(cfg, abus, k, ActorOptions(controller="predictive", frames=frames, wait_learner=0))
        out: dict = {}
        thread = threading.Thread(target=lambda: out.setdefault("summary", actor.run()), daemon=True)
        thread.start()
        assert plant.wait_alive(k.alive_any("actor"), timeout_s=30)
        for t in range(frames):
            if t == 20:
                stranger_pub.put(m.encode(m.OpticalGains(loop=LOOP, session=stranger.zid, frame=10, gains=gains * 0 + 0.1)))
                gains_pub.put(m.encode(m.OpticalGains(loop=LOOP, session=plant.zid, frame=10, gains=gains[:-1])))
                gains_pub.put(m.encode(m.OpticalGains(loop=LOOP, session=plant.zid, frame=10, gains=gains)))
            obs_pub.put(m.encode(_obs(t, np.full(N_ACT, 1e-3), session=plant.zid)))
            assert cmds.recv(timeout_s=30) is not None, t
        thread.join(30)
    runner = actor.runner.runner("predictive")
    np.testing.assert_allclose(runner.optical_gains.scale, 1 / gains.astype(np.float64), rtol=1e-6)
    assert runner.optical_gains.applied_frame == 10 and runner.optical_gains.updates == 1
    c = actor.counters
    assert c.optical_gains_taken == 1
    assert dict(c.rejected_optical_gains.by_reason) == {"publisher": 1, "shape": 1}
