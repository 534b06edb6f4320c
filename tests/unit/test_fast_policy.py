"""The actor's fast policy path (po4ao.actor.fastpolicy) computes the reference function.

Relative error of a frame: max |a_fast - a_ref| / max |a_ref| over the actuators, a_ref being
Policy.forward on the whole scaled state (what PO4AOController's reference path does), both in
float32. Allowed: 1e-5 (measured ~3e-6 at history 64 / 64 filters: float32 rounding of two summation
orders; the reference itself is ~2e-6 from a float64 pass).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from po4ao.actor.controllers import PO4AOController
from po4ao.actor.episodes import EpisodeRunner
from po4ao.actor.fastpolicy import FastPolicy
from po4ao.common import config
from po4ao.common.control.networks import (
    Policy,
    make_arch,
    modal_projection,
    policy_tensors,
)
from po4ao.common.geometry import DMGeometry
from po4ao.common.transport import messages as m

TOL = 1e-5


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(a - ref)) / np.max(np.abs(ref)))


def _policy(arch: dict, n_controlled: int, seed: int, harsh: bool = False) -> Policy:
    rng = np.random.default_rng(seed)
    n_act = arch["n_act"]
    q, _ = np.linalg.qr(rng.standard_normal((n_act, n_act)))
    torch.manual_seed(seed)
    pol = Policy(arch, modal_projection(q, n_controlled))
    with torch.no_grad():  # random weights, biases large enough to exercise both slopes of the leaky ReLU
        for p in pol.net.parameters():
            p.mul_(float(rng.uniform(0.5, 2.0)) if harsh else 1.0)
        pol.net[0].bias.normal_(0.0, 0.3 if harsh else 0.1)
        pol.net[2].bias.normal_(0.0, 0.3 if harsh else 0.1)
    pol.obs_scale.fill_(float(rng.uniform(0.005, 0.05)))
    pol.act_scale.fill_(float(rng.uniform(0.001, 0.01)))
    return pol.eval()


CASES = [
    # (n_across, n_valid, history, filters, frames)
    (17, 241, 64, 64, 260),  # PAPYRUS, the paper's setting
    (17, 241, 8, 16, 300),
    (6, 32, 5, 8, 400),  # a small grid
    (5, 25, 1, 4, 200),  # history 1: no observation history channels
]


@pytest.mark.parametrize("n_across,n_valid,k,f,frames", CASES)
def test_fast_path_matches_the_reference_forward_over_a_sequence(n_across, n_valid, k, f, frames):
    torch.set_num_threads(1)
    mask = DMGeometry(n_across, n_valid).mask
    arch = make_arch(mask, k, f, 0.08)
    n_act = arch["n_act"]
    n_c = max(1, n_act - n_act // 8)
    fast, ref = PO4AOController(arch), PO4AOController(arch, fast=False)
    rng = np.random.default_rng(k * 1000 + f)
    worst = 0.0
    switch = frames // 2
    for t in range(frames):
        if t in (0, switch):  # the second install: a new policy at an "episode boundary" on a live history
            pol = _policy(arch, n_c, seed=t + 1)
            tensors = policy_tensors(pol)
            assert fast.load(arch, tensors, t + 1) and ref.load(arch, tensors, t + 1)
        o = (rng.standard_normal(n_act) * 0.02 * rng.uniform(0.2, 3.0)).astype(np.float32)
        fast.push_obs(o)
        ref.push_obs(o)
        a = fast.step(o)
        a_ref = ref.step(o)
        assert a.shape == (n_act,) and a.dtype == np.float64
        worst = max(worst, _rel(a, a_ref))
        applied = np.clip(a_ref + 0.003 * rng.standard_normal(n_act), -0.05, 0.05)
        fast.push_action(applied)
        ref.push_action(applied)
        if rng.random() < 0.6:  # sometimes prepared between frames, sometimes not
            fast.prepare_next()
    assert worst <= TOL, worst
    # the fast path's history is the reference's, exactly
    assert torch.equal(fast.history_state(), ref.history_state())


def test_history_round_trips_and_a_policy_installed_after_a_reference_run_sees_it():
    torch.set_num_threads(1)
    mask = DMGeometry(9, 69).mask
    arch = make_arch(mask, 6, 8, 0.08)
    n_act = arch["n_act"]
    rng = np.random.default_rng(3)
    ctl = PO4AOController(arch, fast=False)  # the history fed with no policy yet, reference layout
    for _ in range(10):
        ctl.push_obs(rng.standard_normal(n_act).astype(np.float32))
        ctl.push_action(rng.standard_normal(n_act).astype(np.float32))
    ctl.push_obs(rng.standard_normal(n_act).astype(np.float32))
    state = ctl.history_state()
    ctl.set_fast(True)
    assert torch.equal(ctl.history_state(), state)
    pol = _policy(arch, 50, seed=9)
    assert ctl.load(arch, policy_tensors(pol), 1)
    ref = PO4AOController(arch, fast=False)
    ref.set_fast(False)
    ref._state.copy_(state)
    assert ref.load(arch, policy_tensors(pol), 1)
    assert _rel(ctl.step(None), ref.step(None)) <= TOL
    assert _rel(ctl.reference_step(), ref.step(None)) <= 1e-6
    ctl.set_fast(False)
    assert torch.equal(ctl.history_state(), state)
    # FastPolicy on its own, built from a Policy, with a loaded history
    fp = FastPolicy.from_policy(pol)
    fp.load_history(state)
    assert torch.equal(fp.history_state(), state)
    assert _rel(fp.act().astype(float), ref.step(None)) <= TOL
    fp.reset()
    assert not fp.history_state().any()


def test_winograd_option_is_close_but_off_by_default():
    torch.set_num_threads(1)
    if not torch._nnpack_available():
        pytest.skip("no NNPACK in this torch")
    mask = DMGeometry(17, 241).mask
    arch = make_arch(mask, 8, 32, 0.08)
    pol = _policy(arch, 209, seed=4)
    assert not PO4AOController(arch).winograd
    exact, wino = FastPolicy(arch, pol), FastPolicy(arch, pol, winograd=True)
    state = torch.zeros(1, 16, 17, 17)
    state.view(1, 16, -1)[:, :, arch["mask_index"]] = torch.randn(1, 16, 241) * 0.02
    exact.load_history(state)
    wino.load_history(state)
    a, b = exact.act().copy(), wino.act().copy()
    assert _rel(b, a) < 1e-3


def _runner_cfg(frames: int) -> config.Config:
    cfg = config.Config()
    hp = cfg.po4ao
    hp.history, hp.filters, hp.episode_frames, hp.warmup_episodes = 6, 8, frames, 1
    hp.guard_factor = 1e30
    return cfg


def test_episode_runner_gives_the_same_commands_with_and_without_prepare_next():
    torch.set_num_threads(1)
    frames = 25
    mask = DMGeometry(7, 37).mask
    n_act = int(mask.sum())
    basis, _ = np.linalg.qr(np.random.default_rng(1).standard_normal((n_act, n_act)))
    runners = [EpisodeRunner(_runner_cfg(frames), mask, basis, 30) for _ in range(3)]
    runners[2].po4ao.set_fast(False)  # the reference path
    arch = runners[0].arch
    weights = [policy_tensors(_policy(arch, 30, seed=s)) for s in (11, 12)]
    rng = np.random.default_rng(2)
    applied = np.zeros(n_act, np.float32)  # the DM's command: runner 0's, as the plant would report it
    policy_frames = 0
    for t in range(5 * frames):
        if t == 0:
            assert all(r.offer_weights(arch, weights[0], 1) for r in runners)
        if t == 2 * frames + 3:  # taken at the next boundary, the history live
            assert all(r.offer_weights(arch, weights[1], 2) for r in runners)
        o = (0.1 * rng.standard_normal(n_act) + 0.5 * applied).astype(np.float32)
        obs = m.Obs(loop="t", session="p", frame=t, obs=o, residual_nm=1.0, safe_mode=False, applied_command=applied,
                    applied_source="actor" if t else "none", applied_frame=t - 1)
        vs = [r.step(obs) for r in runners]
        prepared = runners[0].prepare_next()  # runner 0 always, runner 1 never, runner 2: reference
        if runners[0].answered_by == "po4ao":
            policy_frames += 1
            assert prepared
        np.testing.assert_array_equal(vs[0], vs[1])
        assert np.max(np.abs(vs[0] - vs[2])) <= TOL * max(np.max(np.abs(vs[2])), 1e-12) + 1e-12
        applied = vs[0].astype(np.float32)
    assert policy_frames >= 3 * frames - 1
    assert [r.policy_version for r in runners] == [2, 2, 2]


def test_with_large_weights_the_fast_path_is_as_close_to_float64_as_the_reference():
    """Weights up to 8x PyTorch's initial scale and large biases: both float32 passes drift from
    exact arithmetic (here the reference by ~7e-6, the fast path by ~3e-6, hence ~9e-6 between the
    two); the fast path must stay within 1e-5 of a float64 pass."""
    torch.set_num_threads(1)
    mask = DMGeometry(17, 241).mask
    k, f = 64, 64
    arch = make_arch(mask, k, f, 0.08)
    n_act = arch["n_act"]
    pol = _policy(arch, 209, seed=1, harsh=True)
    exact = Policy(arch, np.asarray(pol.modal_q)).double()
    exact.load_state_dict(pol.state_dict())
    fast, ref = PO4AOController(arch), PO4AOController(arch, fast=False)
    tensors = policy_tensors(pol)
    assert fast.load(arch, tensors, 1) and ref.load(arch, tensors, 1)
    rng = np.random.default_rng(5)
    e_fast = e_ref = 0.0
    scale = torch.tensor([1 / float(pol.obs_scale)] * k + [1 / float(pol.act_scale)] * k, dtype=torch.float64)
    for _ in range(80):
        o = (rng.standard_normal(n_act) * 0.02 * rng.uniform(0.2, 3.0)).astype(np.float32)
        fast.push_obs(o)
        ref.push_obs(o)
        a, a_ref = fast.step(o), ref.step(o)
        with torch.no_grad():
            a64 = (exact(ref.history_state().double() * scale[None, :, None, None])[0] * float(pol.act_scale)).numpy()
        e_fast, e_ref = max(e_fast, _rel(a, a64)), max(e_ref, _rel(a_ref, a64))
        applied = np.clip(a_ref + 0.003 * rng.standard_normal(n_act), -0.05, 0.05)
        fast.push_action(applied)
        ref.push_action(applied)
        fast.prepare_next()
    assert e_fast <= TOL, (e_fast, e_ref)


def _modal_policy(arch: dict, n_controlled: int, seed: int) -> Policy:
    pol = _policy(arch, n_controlled, seed)
    with torch.no_grad():  # taps large enough that the branch moves the output (it starts at zero in training)
        pol.modal_w.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(seed))
    return pol


@pytest.mark.parametrize("n_across,n_valid,k,f", [(17, 241, 16, 32), (6, 32, 3, 4)])
def test_modal_branch_on_the_fast_path_matches_the_reference(n_across, n_valid, k, f):
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(n_across, n_valid).mask, k, f, 0.08, modal_branch=True)
    n_act = arch["n_act"]
    n_c = max(2, n_act - n_act // 8)
    fast, ref = PO4AOController(arch), PO4AOController(arch, fast=False)
    assert fast.path.kind == "python" and "modal branch" in fast.describe()  # the kernel has no such branch
    rng = np.random.default_rng(k)
    worst = 0.0
    for t in range(120):
        if t in (7, 60):  # the first policy after 7 frames of history, then a new one (a new Q too)
            pol = _modal_policy(arch, n_c if t == 7 else n_c - 1, seed=t)
            assert fast.load(arch, policy_tensors(pol), t) and ref.load(arch, policy_tensors(pol), t)
        o = (rng.standard_normal(n_act) * 0.02).astype(np.float32)
        fast.push_obs(o)
        ref.push_obs(o)
        applied = 0.003 * rng.standard_normal(n_act)
        if t >= 7:
            a, a_ref = fast.step(o), ref.step(o)
            worst = max(worst, _rel(a, a_ref))
            applied += a_ref
        applied = np.clip(applied, -0.05, 0.05)
        fast.push_action(applied * 0.5)
        ref.push_action(applied * 0.5)
        if t % 5 == 3:  # the DM took another command than the one pushed
            fast.correct_action(applied)
            ref.correct_action(applied)
        if rng.random() < 0.6:
            fast.prepare_next()
    assert worst <= TOL, worst
    fast.push_obs(o)
    ref.push_obs(o)
    a_ref = ref.step(o)
    with torch.no_grad():
        ref.policy.modal_w.zero_()
    assert _rel(ref.step(o), a_ref) > 0.05  # the branch is a real part of the function compared
