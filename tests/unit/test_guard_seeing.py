"""The divergence guard and a change of seeing: the actor's runner with a sound policy on a synthetic
observation stream whose power steps up x3, twice (x9 in all, beyond guard_factor x the warm-up's
power): the guard never trips, since its reference (the median power of the recent unguarded
episodes) follows the seeing; a stream that really runs away does trip it."""

from __future__ import annotations

import numpy as np

from po4ao.actor.episodes import EpisodeRunner
from po4ao.common import config
from po4ao.common.control.networks import (
    Policy,
    make_arch,
    modal_projection,
    policy_tensors,
)
from po4ao.common.transport import messages as m

N = 5
MASK = np.ones((N, N), bool)
N_ACT = N * N
EP = 50


class _Plant:
    """Obs of a synthetic stream (independent of the commands) with what the DM took: every command."""

    def __init__(self, seed: int = 0):
        self.frame, self.c = 0, np.zeros(N_ACT, np.float32)
        self.rng = np.random.default_rng(seed)
        self.x = self.rng.standard_normal(N_ACT)

    def step(self, runner: EpisodeRunner, sigma: float) -> None:
        self.x = 0.5 * self.x + np.sqrt(1 - 0.5**2) * self.rng.standard_normal(N_ACT)  # frame power fluctuates ~30 % rms
        obs = m.Obs(loop="seeing", session="p", frame=self.frame, obs=(sigma * self.x).astype(np.float32), residual_nm=0.0,
                    safe_mode=False, applied_command=self.c, applied_source="actor" if self.frame else "none",
                    applied_frame=self.frame - 1)
        self.c = runner.step(obs).astype(np.float32)
        self.frame += 1


def test_a_step_change_of_seeing_does_not_trip_a_sound_policy_and_a_runaway_does():
    cfg = config.Config()
    for name, v in dict(episode_frames=EP, warmup_episodes=2, warmup_noise=0.0, history=4, filters=4).items():
        setattr(cfg.po4ao, name, v)
    hp = cfg.po4ao  # guard_factor, guard_frames, guard_reference_episodes: the defaults
    assert 3 * 3 > hp.guard_factor > 3  # one step stays below the factor, the two together do not
    runner = EpisodeRunner(cfg, MASK, np.eye(N_ACT), N_ACT)
    arch = make_arch(MASK, hp.history, hp.filters, hp.action_clip)
    tensors = policy_tensors(Policy(arch, modal_projection(np.eye(N_ACT), N_ACT)))  # sound: small actions, whatever o
    plant = _Plant()
    sigma0 = 0.01
    controllers = []

    def episodes(n: int, sigma: float) -> None:
        for _ in range(n * EP):
            plant.step(runner, sigma)
            controllers.append(runner.controller)

    episodes(2, sigma0)  # warm-up
    assert runner.offer_weights(arch, tensors, 1, trained_on_episode=1)
    episodes(6, sigma0)
    p0 = runner.reference_power
    episodes(8, np.sqrt(3) * sigma0)  # seeing worse: power x3
    p3 = runner.reference_power
    episodes(8, 3 * sigma0)  # and worse again: x9 the warm-up's
    p9 = runner.reference_power
    print(f"reference power {p0:.3g} -> {p3:.3g} -> {p9:.3g}, guard events {runner.guard_events}")
    assert runner.guard_events == 0 and runner.controller == "po4ao" and runner.policy_version == 1
    assert set(controllers[3 * EP :]) == {"po4ao"}  # the policy answered every frame after its first episode
    assert p3 / p0 > 2.4 and p9 / p0 > 7.2  # the reference followed the seeing
    # a stream that runs away (power x1.5 a frame) trips the guard within a few frames
    sigma, before = 3 * sigma0, len(controllers)
    for _ in range(EP):
        sigma *= np.sqrt(1.5)
        plant.step(runner, sigma)
        controllers.append(runner.controller)
        if runner.guard_events:
            break
    assert runner.guard_events == 1 and len(controllers) - before <= hp.guard_frames + 10
