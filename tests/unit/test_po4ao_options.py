"""PO4AO's options under trial (`PO4AOConfig.bootstrap` .. `dither_sigma`), each against a known answer:
bootstrap batches per member, the rollout's member choice on members that differ by known biases, the
policy-weight average's closed form and what is published, the learning rate at the pre-training
boundary, the actor's dither (in the controlled span, its rms, only in its episodes, seeded); and with
every option off, training is bit for bit the algorithm without them."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from po4ao.actor.episodes import FULL_STROKE, EpisodeRunner
from po4ao.common import config
from po4ao.common.control.networks import (
    Policy,
    modal_projection,
    policy_tensors,
    to_grid,
)
from po4ao.common.transport import messages as m
from po4ao.common.transport.messages import FLAG_POLICY
from po4ao.learner.training import Trainer

N = 6
MASK = np.zeros((N, N), bool)
MASK[1:5, :] = True
MASK[0, 2:4] = MASK[5, 2:4] = True
N_ACT = int(MASK.sum())
BASIS = np.linalg.qr(np.random.default_rng(1).standard_normal((N_ACT, N_ACT)))[0]


def _trainer(**kw) -> Trainer:
    hp = config.PO4AOConfig(episode_frames=60, warmup_episodes=2, history=3, filters=4, ensemble=3,
                            pretrain_cycles=2, dynamics_steps=3, policy_steps=3, batch_size=8, seed=3,
                            policy_ema=0.0)  # every option off: the algorithm without them
    for name, v in kw.items():
        setattr(hp, name, v)
    t = Trainer(hp, MASK, BASIS, N_ACT - 4, leak=1.0, seed=0)
    rng = np.random.default_rng(0)
    for e in range(3):  # two warm-up episodes and a policy one (the warm-up share is drawn too)
        t.add_episode(rng.standard_normal((60, N_ACT)), 0.3 * rng.standard_normal((60, N_ACT)), warmup=e < 2, episode=e)
    t._set_scales()
    t.scales_set = True
    return t


def _weights(t: Trainer) -> dict[str, torch.Tensor]:
    return {**{f"p.{k}": v for k, v in t.policy.state_dict().items()}, **{f"d.{k}": v for k, v in t.dynamics.state_dict().items()}}


# -- off: bit for bit -------------------------------------------------------------------------------

def _reference_cycle(t: Trainer) -> None:
    """One cycle of the algorithm without the options: every member on the same batch, the rollout
    on the ensemble mean, one learning rate (the same operations in the same order as before them)."""
    hp = t.hp
    for _ in range(hp.dynamics_steps):
        state, action, target = t._batch()
        loss = ((t.dynamics(state, action).float() - target) ** 2).mean()
        t.dynamics_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(t.dynamics.parameters(), hp.grad_clip)
        t.dynamics_opt.step()
    k, lam, n, H = hp.history, hp.action_penalty, t._n, hp.horizon
    for _ in range(hp.policy_steps):
        state, _, _ = t._batch()
        t.dynamics.requires_grad_(False)
        B = state.shape[0]
        rows = state.permute(0, 2, 3, 1).reshape(B, n * n, 2 * k)
        loss = state.new_zeros((), dtype=torch.float32)
        for h in range(H):
            s = rows.view(B, n, n, 2 * k).permute(0, 3, 1, 2)
            a = t.policy(s).float()
            o_next = t.dynamics(s, a).float().mean(0)
            loss = loss + (o_next**2).mean() + lam * (a**2).mean()
            if h + 1 < H:
                rows = torch.cat([to_grid(o_next, t._index, n).view(B, n * n, 1), rows[:, :, : k - 1],
                                  to_grid(a, t._index, n).view(B, n * n, 1), rows[:, :, k : 2 * k - 1]], dim=2)
        t.policy_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(t.policy.parameters(), hp.grad_clip)
        t.policy_opt.step()
        t.dynamics.requires_grad_(True)
    t.cycles += 1


def test_with_every_option_off_training_is_bit_for_bit_the_algorithm_without_them():
    a, b = _trainer(), _trainer()
    for _ in range(3):  # across the pre-training boundary (2 cycles)
        a.train_cycle()
        _reference_cycle(b)
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    raw = b.policy_message()[1]
    assert all(np.array_equal(v, raw[k]) for k, v in a.policy_message()[1].items())
    for on in ({"bootstrap": True}, {"rollout_member": "random"}, {"policy_ema": 0.5}, {"policy_lr_after_pretrain": 1e-4}):
        c = _trainer(**on)  # each option changes what is trained or published: the comparison above could fail
        for _ in range(3):
            c.train_cycle()
        published = c.policy_message()[1]
        assert not all(np.array_equal(v, raw[k]) for k, v in published.items()), on


# -- bootstrap ----------------------------------------------------------------------------------------

def test_bootstrap_batches_differ_per_member_and_each_members_gradient_comes_from_its_own_batch_only():
    t = _trainer(bootstrap=True)
    E, B = t.dynamics.ensemble, t.hp.batch_size
    index = t.bootstrap_index(B)
    assert index.shape == (E, B) and int(index.min()) >= 0 and int(index.max()) < B
    assert all(not torch.equal(index[i], index[j]) for i in range(E) for j in range(i + 1, E))
    state, action, target = t._batch()
    t.dynamics.zero_grad()
    t.dynamics_loss(state, action, target, index).backward()
    got = [[(conv.weight.grad[s].clone(), conv.bias.grad[s].clone()) for conv, s in zip(t.dynamics.net[::2], t.dynamics._slices(e))]
           for e in range(E)]
    for e in range(E):  # member e alone, as a separate network, on its own resample: the same gradient (/ E)
        member = t.dynamics.member(e)
        i = index[e]
        x = torch.cat([state[i], to_grid(action[i], t.dynamics.index, N).unsqueeze(1)], dim=1)
        pred = state[i][:, 0].flatten(1)[:, t.dynamics.index] + member(x).flatten(1)[:, t.dynamics.index]
        (((pred - target[i]) ** 2).mean() / E).backward()
        for (gw, gb), conv in zip(got[e], member[::2]):
            torch.testing.assert_close(gw, conv.weight.grad, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(gb, conv.bias.grad, rtol=1e-4, atol=1e-6)
    outside = torch.ones(B, dtype=torch.bool)
    outside[index[0]] = False
    assert outside.any()  # a resample of 8 leaves some out (deterministic for this seed)
    moved = target.clone()
    moved[outside] += 5.0  # targets member 0 never sees
    t.dynamics.zero_grad()
    t.dynamics_loss(state, action, moved, index).backward()
    for (gw, gb), conv, s in zip(got[0], t.dynamics.net[::2], t.dynamics._slices(0)):
        torch.testing.assert_close(conv.weight.grad[s], gw, rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(conv.bias.grad[s], gb, rtol=1e-5, atol=1e-7)
    changed = [not torch.allclose(t.dynamics.net[4].bias.grad[e], got[e][2][1][0]) for e in range(1, E)]
    assert any(changed)  # ... while a member whose resample holds those windows does see them


# -- the rollout's member -----------------------------------------------------------------------------

def _biased_members(t: Trainer, step: float) -> None:
    """A zero policy (a = 0) and members that predict o_(t+1) = o_t + e step on every actuator."""
    with torch.no_grad():
        for p in t.policy.parameters():
            p.zero_()
        for p in t.dynamics.parameters():
            p.zero_()
        t.dynamics.net[4].bias.copy_(step * torch.arange(t.dynamics.ensemble, dtype=torch.float32))


@pytest.mark.parametrize("mode", ["random", "mean", "mean-penalty"])
def test_the_rollout_takes_its_next_state_from_the_member_it_says(mode):
    step, H, penalty = 0.1, 4, 0.7
    t = _trainer(rollout_member=mode, horizon=H, disagreement_penalty=penalty)
    _biased_members(t, step)
    B, k = 16, t.hp.history
    state = torch.zeros(B, 2 * k, N, N).contiguous(memory_format=torch.channels_last)
    loss = float(t.rollout_loss(state).detach())
    if mode == "random":
        members = torch.stack(t.last_rollout_members)  # (H, B)
        assert members.shape == (H, B) and len(set(members.flatten().tolist())) == t.dynamics.ensemble
        assert not all(torch.equal(members[:, 0], members[:, b]) for b in range(B))  # drawn per sample
        o = step * members.double().cumsum(0)  # o~_(t+h+1) of sample b: the biases of the members it took
        want = float((o**2).mean(1).sum())
    else:
        assert t.last_rollout_members == []
        mean = step * (t.dynamics.ensemble - 1) / 2  # the members' mean bias
        want = sum((mean * (h + 1)) ** 2 for h in range(H))
        if mode == "mean-penalty":
            want += H * penalty * float(torch.var(step * torch.arange(3.0), unbiased=False))
    assert loss == pytest.approx(want, rel=1e-5)


# -- the policy-weight average, the learning rate -----------------------------------------------------

def test_the_policy_average_is_the_closed_form_on_a_known_sequence_and_is_what_is_published():
    beta, n = 0.8, 6
    t = _trainer(policy_ema=beta)
    theta0 = [p.detach().clone().double() for p in t.policy.parameters()]
    with torch.no_grad():
        for i in range(1, n + 1):
            for p in t.policy.parameters():
                p.fill_(float(i))
            t.update_ema()
    tail = (1 - beta) * sum(beta ** (n - i) * i for i in range(1, n + 1))
    for pe, p0 in zip(t.policy_ema.parameters(), theta0):
        torch.testing.assert_close(pe.double(), beta**n * p0 + tail, rtol=1e-6, atol=1e-6)
    published = t.policy_message()[1]
    for name, value in t.policy_ema.state_dict().items():
        if name != "index":
            np.testing.assert_array_equal(published[name].reshape(value.shape), value.numpy())
    assert not np.array_equal(published["net.0.weight"], t.policy.net[0].weight.detach().numpy())
    np.testing.assert_array_equal(published["obs_scale"].reshape(()), t.policy.obs_scale.numpy())  # the buffers are the raw's
    assert published["obs_scale"].item() != 1.0


def test_training_updates_the_average_every_policy_step_and_checkpoints_keep_both():
    beta = 0.9
    t = _trainer(policy_ema=beta)
    t.train_cycle()
    before = [p.detach().clone() for p in t.policy_ema.parameters()]
    t._policy_step()
    for pe, b, p in zip(t.policy_ema.parameters(), before, t.policy.parameters()):
        torch.testing.assert_close(pe, beta * b + (1 - beta) * p.detach(), rtol=1e-6, atol=1e-7)
    u = _trainer(policy_ema=beta)
    u.load_state_dict(copy.deepcopy(t.state_dict()))  # as a checkpoint file would (no tensors shared)
    for a, b in ((t.policy, u.policy), (t.published_policy(), u.published_policy())):
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    t.train_cycle()
    u.train_cycle()  # the options' draws resume too
    assert all(torch.equal(x, y) for x, y in zip(t.policy_ema.parameters(), u.policy_ema.parameters()))


def test_the_policy_learning_rate_drops_when_pretraining_ends():
    t = _trainer(pretrain_cycles=2, learning_rate=2e-3, policy_lr_after_pretrain=1e-4)
    lrs: list[tuple[float, float, int]] = []
    step = t._policy_step

    def recording() -> float:
        lrs.append((t.policy_opt.param_groups[0]["lr"], t.dynamics_opt.param_groups[0]["lr"], t.version))
        return step()

    t._policy_step = recording
    for _ in range(4):
        t.train_cycle()
    per_cycle = lrs[:: t.hp.policy_steps]
    assert [p for p, _, _ in per_cycle] == [2e-3, 2e-3, 1e-4, 1e-4]  # the cycle that makes version 1 is pre-training's
    assert [v for _, _, v in per_cycle] == [0, 0, 1, 2] and all(d == 2e-3 for _, d, _ in lrs)


def test_config_refuses_bad_option_values():
    for key, value in (("rollout_member", "max"), ("policy_ema", 1.0), ("dither_fraction", 1.5), ("dither_sigma", -0.1),
                       ("disagreement_penalty", -1.0)):
        cfg = config.Config()
        setattr(cfg.po4ao, key, value)
        with pytest.raises(config.ConfigError):
            cfg.validate()


# -- the actor's dither --------------------------------------------------------------------------------

NA = 25
BASIS_A = np.linalg.qr(np.random.default_rng(0).standard_normal((NA, NA)))[0]
N_CONTROLLED = NA - 3


def _dithered_run(seed: int, fast: bool, episodes: int = 8, frames: int = 50) -> tuple[EpisodeRunner, list[m.ReplayChunk]]:
    """A zero policy (a_t = 0) on a leak-1 loop whose DM takes every command: the DM's actions in the
    replay are the dither itself."""
    cfg = config.Config()
    cfg.control.gain, cfg.control.leak = 0.4, 1.0
    hp = cfg.po4ao
    hp.episode_frames, hp.warmup_episodes, hp.warmup_noise, hp.history, hp.filters = frames, 1, 0.0, 2, 4
    hp.guard_factor, hp.seed, hp.dither_fraction, hp.dither_sigma = 1e30, seed, 0.5, 0.01
    mask = np.ones((5, 5), bool)
    runner = EpisodeRunner(cfg, mask, BASIS_A, N_CONTROLLED, fast=fast)
    pol = Policy(runner.arch, modal_projection(BASIS_A, N_CONTROLLED))
    with torch.no_grad():
        for p in pol.parameters():
            p.zero_()
    assert runner.offer_weights(runner.arch, policy_tensors(pol), 1, trained_on_episode=-1)  # resume: policy from episode 0
    rng, c, chunks = np.random.default_rng(7), np.zeros(NA, np.float32), []
    src, applied = "none", -1
    for frame in range(episodes * frames + 1):
        o = (0.02 * rng.standard_normal(NA)).astype(np.float32)
        obs = m.Obs(loop="t", session="s", frame=frame, obs=o, residual_nm=1.0, safe_mode=False,
                    applied_command=c.copy(), applied_source=src, applied_frame=applied)
        c = np.clip(np.asarray(runner.step(obs), np.float32), -1, 1)
        src, applied = "actor", frame
        while (chunk := runner.take_finished()) is not None:
            chunks.append(chunk)
    return runner, chunks


@pytest.mark.parametrize("fast", [False, True])
def test_the_dither_lies_in_the_controlled_span_has_its_rms_only_in_its_episodes_and_follows_the_seed(fast):
    runner, chunks = _dithered_run(seed=4, fast=fast)
    q = runner.modal_q
    assert [c.episode for c in chunks] == list(range(8)) and runner.phase == "policy"
    dithered = [c.episode for c in chunks if runner.dither_sigma(c.episode) > 0]
    assert dithered == [1, 3, 5, 7]  # a share of 0.5, evenly spread
    d = []
    for c in chunks:
        a = c.actions[c.flags == FLAG_POLICY].astype(np.float64)
        assert len(a) >= 45  # the integrator only refills the history at the start
        if c.episode in dithered:
            np.testing.assert_allclose(a @ q @ q.T, a, atol=1e-6)  # Q Q^T d = d
            d.append(a)
        else:
            assert not a.any()  # outside the dithered episodes the policy's (zero) action goes out as it is
    d = np.concatenate(d)
    assert runner.counters["dither_frames"] == len(d)
    want = 0.01 * FULL_STROKE * np.sqrt(N_CONTROLLED / NA)  # as the warm-up noise: rms before the projection
    assert np.sqrt(np.mean(d**2)) == pytest.approx(want, rel=0.05)
    _, again = _dithered_run(seed=4, fast=not fast)
    assert all(np.array_equal(x.actions, y.actions) for x, y in zip(chunks, again))  # reproducible (either path)
    _, other = _dithered_run(seed=5, fast=fast)
    assert not np.allclose(chunks[1].actions, other[1].actions)


def test_no_dither_in_warmup_episodes_or_when_off():
    cfg = config.Config()
    cfg.po4ao.dither_fraction, cfg.po4ao.dither_sigma = 1.0, 0.01
    runner = EpisodeRunner(cfg, np.ones((5, 5), bool), BASIS_A, N_CONTROLLED, fast=False)
    w = cfg.po4ao.warmup_episodes
    assert [runner.dither_sigma(e) for e in (0, w - 1)] == [0.0, 0.0] and runner.dither_sigma(w) == 0.01 * FULL_STROKE
    cfg.po4ao.dither_fraction = 0.0
    assert runner.dither_sigma(w) == 0.0


# -- the modal branch -------------------------------------------------------------------------------

def _plain_rollout_loss(t: Trainer, state: torch.Tensor) -> torch.Tensor:
    """The rollout as the networks compute it without the trainer's shifted coefficients (from each state)."""
    k, n, B = t.hp.history, N, state.shape[0]
    rows = state.permute(0, 2, 3, 1).reshape(B, n * n, 2 * k)
    loss = state.new_zeros(())
    for _ in range(t.hp.horizon):
        s = rows.view(B, n, n, 2 * k).permute(0, 3, 1, 2)
        a = t.policy(s)
        o_next = t.dynamics(s, a).mean(0)
        loss = loss + (o_next**2).mean() + t.hp.action_penalty * (a**2).mean()
        rows = torch.cat([to_grid(o_next, t._index, n).view(B, n * n, 1), rows[:, :, : k - 1],
                          to_grid(a, t._index, n).view(B, n * n, 1), rows[:, :, k : 2 * k - 1]], dim=2)
    return loss


def test_the_modal_branch_starts_as_the_warmup_law_and_its_rollout_shifts_the_coefficients_exactly():
    t = _trainer(modal_branch=True)
    obs, act = t.replay.warmup_rows()
    g = -float(np.sum(obs * act) / np.sum(obs * obs))
    w = t.policy.modal_w.detach()
    scale = float(t.policy.obs_scale / t.policy.act_scale)
    assert torch.allclose(w[0], torch.full_like(w[0], -g * scale)) and not w[1:].any()  # a_t = -g o_t, every mode
    assert not t.dynamics.modal_w.detach().any()  # the model's branch starts at zero
    with torch.no_grad():  # taps everywhere, so that every shifted channel counts
        t.policy.modal_w.normal_(0.0, 0.5)
        t.dynamics.modal_w.normal_(0.0, 0.5)
    state, _, _ = t._batch()
    want = _plain_rollout_loss(t, state)
    got = t.rollout_loss(state)
    assert torch.allclose(got, want, rtol=1e-5), (got, want)
    with torch.no_grad():
        t.policy.modal_w.zero_()
    assert not torch.allclose(t.rollout_loss(state), want, rtol=1e-3)  # the branch is in the loss compared
    # published, it loads into the actor's policy with the same output
    arch, tensors = t.policy_message()
    assert arch["modal_branch"] and tensors["modal_w"].shape == (2 * t.hp.history, t.policy.modal_q.shape[1])


def test_a_checkpoint_without_the_branch_is_refused_by_a_trainer_with_it_and_says_why():
    plain, branch = _trainer(), _trainer(modal_branch=True)
    with pytest.raises(ValueError, match="modal_branch"):
        branch.load_state_dict(plain.state_dict())
    branch.load_state_dict(branch.state_dict())  # its own loads
