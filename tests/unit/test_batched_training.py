"""The learner's fast paths against their references: the batched ensemble against separate members,
the in-layout rollout against the concatenating one, bf16 autocast against fp32, checkpoints that
round-trip the batched layout, and the learner's core sets and precision choice."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from po4ao.common import config
from po4ao.common.control.networks import Dynamics, _conv_stack, make_arch, to_grid
from po4ao.common.service.affinity import AffinityError, parse_cpus, pin_to_cpus
from po4ao.learner import checkpoint as ckpt
from po4ao.learner.options import LearnerOptions
from po4ao.learner.precision import resolve_precision
from po4ao.learner.training import Trainer

N = 6
MASK = np.zeros((N, N), bool)
MASK[1:5, :] = True
MASK[0, 2:4] = MASK[5, 2:4] = True
N_ACT = int(MASK.sum())


def _hp(**kw) -> config.PO4AOConfig:
    hp = config.PO4AOConfig(episode_frames=60, warmup_episodes=2, history=3, filters=4, ensemble=3,
                            pretrain_cycles=1, dynamics_steps=2, policy_steps=2, batch_size=8, seed=3)
    for name, v in kw.items():
        setattr(hp, name, v)
    return hp


def _trainer(precision: str = "fp32", **kw) -> Trainer:
    hp = _hp(**kw)
    t = Trainer(hp, MASK, np.linalg.qr(np.random.default_rng(1).standard_normal((N_ACT, N_ACT)))[0], N_ACT - 4,
                leak=1.0, seed=0, precision=precision)
    rng = np.random.default_rng(0)
    for e in range(hp.warmup_episodes):
        t.add_episode(rng.standard_normal((hp.episode_frames, N_ACT)), 0.3 * rng.standard_normal((hp.episode_frames, N_ACT)),
                      warmup=True, episode=e)
    return t


@pytest.mark.parametrize("channels_last", [False, True])
def test_the_batched_ensemble_equals_its_members_run_separately_outputs_and_gradients(channels_last):
    torch.manual_seed(0)
    arch = make_arch(MASK, 3, 4, 0.5)
    members = [_conv_stack(2 * 3 + 1, 4) for _ in range(3)]
    dyn = Dynamics(arch, 3)
    dyn.load_members(members)
    state = torch.randn(5, 6, N, N) * torch.as_tensor(MASK, dtype=torch.float32)
    if channels_last:
        state = state.contiguous(memory_format=torch.channels_last)
        dyn.to(memory_format=torch.channels_last)
    action = torch.randn(5, N_ACT)
    s1, a1 = state.clone().requires_grad_(), action.clone().requires_grad_()
    s2, a2 = state.clone().requires_grad_(), action.clone().requires_grad_()
    got = dyn(s1, a1)
    x = torch.cat([s2, to_grid(a2, dyn.index, N).unsqueeze(1)], dim=1)
    o_t = s2[:, 0].flatten(1)[:, dyn.index]
    want = torch.stack([o_t + m(x).flatten(1)[:, dyn.index] for m in members])
    assert got.shape == (3, 5, N_ACT)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    w = torch.randn_like(want)
    (got * w).sum().backward()
    (want * w).sum().backward()
    torch.testing.assert_close(s1.grad, s2.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a1.grad, a2.grad, rtol=1e-5, atol=1e-6)
    for e, m in enumerate(members):  # each member's slice of the batched gradients is its own
        grads = dyn.member(e)  # weights only; the gradients sit in dyn.net
        for conv, mine, s in zip(m[::2], dyn.net[::2], dyn._slices(e)):
            torch.testing.assert_close(mine.weight.grad[s], conv.weight.grad, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(mine.bias.grad[s], conv.bias.grad, rtol=1e-5, atol=1e-6)
        for a, b in zip(grads.parameters(), m.parameters()):
            torch.testing.assert_close(a, b)
    with pytest.raises(ValueError):
        dyn.load_members(members[:2])


def test_batched_members_start_as_separate_members_do():
    """Same per-member fan-in, so the default initialisation draws each member's weights from the
    distribution a separate stack's come from (the bound 1 / sqrt(fan_in))."""
    torch.manual_seed(0)
    dyn = Dynamics(make_arch(MASK, 16, 32, 0.5), 5)
    ref = _conv_stack(33, 32)
    for mine, conv in zip(dyn.net[::2], ref[::2]):
        bound = float(conv.weight.detach().abs().max())
        assert float(mine.weight.detach().abs().max()) == pytest.approx(bound, rel=0.05)


def _reference_rollout(t: Trainer, state: torch.Tensor) -> torch.Tensor:
    """The rollout as PO4AO writes it: concatenate the new o and a onto the state, channel-first."""
    k, lam = t.hp.history, t.hp.action_penalty
    loss = state.new_zeros(())
    for _ in range(t.hp.horizon):
        a = t.policy(state)
        o_next = t.dynamics(state, a).mean(0)
        loss = loss + (o_next**2).mean() + lam * (a**2).mean()
        state = torch.cat([to_grid(o_next, t._index, N).unsqueeze(1), state[:, : k - 1],
                           to_grid(a, t._index, N).unsqueeze(1), state[:, k : 2 * k - 1]], dim=1)
    return loss


def test_the_in_layout_rollout_equals_the_concatenating_one_value_and_policy_gradients():
    t = _trainer()
    t.train_cycle()
    state, _, _ = t._batch()
    assert state.is_contiguous(memory_format=torch.channels_last)
    got = t.rollout_loss(state)
    g_got = torch.autograd.grad(got, list(t.policy.parameters()))
    want = _reference_rollout(t, state.contiguous())
    g_want = torch.autograd.grad(want, list(t.policy.parameters()))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)


def test_a_checkpoint_of_the_batched_ensemble_round_trips_and_training_goes_on_identically(tmp_path):
    t = _trainer()
    t.train_cycle()
    ckpt.save(tmp_path / "c.ckpt", t.state_dict())
    assert any(k.startswith("net.") for k in t.state_dict()["dynamics"])
    again = _trainer()
    again.load_state_dict(ckpt.load(tmp_path / "c.ckpt")[0])
    for a, b in zip(again.dynamics.state_dict().values(), t.dynamics.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    s1, s2 = t.train_cycle(), again.train_cycle()
    assert s1["dynamics_loss"] == pytest.approx(s2["dynamics_loss"], rel=1e-6)
    assert s1["policy_loss"] == pytest.approx(s2["policy_loss"], rel=1e-6)
    arch, tensors = again.policy_message()
    assert all(v.flags["C_CONTIGUOUS"] for v in tensors.values())  # what the wire format packs


def test_bf16_training_stays_close_to_fp32_and_keeps_fp32_master_weights():
    """Same data, seed and steps: the bf16-autocast losses follow the fp32 ones (bf16 keeps ~3
    significant digits, so a few per cent), and the weights the optimiser holds stay fp32."""
    curves = {}
    for precision in ("fp32", "bf16"):
        t = _trainer(precision, ensemble=2, dynamics_steps=10, policy_steps=4)
        curves[precision] = np.array([[s["dynamics_loss"], s["policy_loss"]] for s in (t.train_cycle() for _ in range(4))])
        assert t.precision == precision
        assert all(p.dtype == torch.float32 for p in (*t.policy.parameters(), *t.dynamics.parameters()))
    np.testing.assert_allclose(curves["bf16"], curves["fp32"], rtol=0.05)
    assert not np.array_equal(curves["bf16"], curves["fp32"])  # bf16 did run


def test_auto_precision_is_bf16_only_where_the_cpu_has_it_natively():
    assert resolve_precision("auto", "cpu", {"avx2", "amx_bf16"})[0] == "bf16"
    assert resolve_precision("auto", "cpu", {"avx512f", "avx512_bf16"})[0] == "bf16"
    p, why = resolve_precision("auto", "cpu", {"avx2", "fma", "avx512f"})
    assert p == "fp32" and "none of" in why
    assert resolve_precision("bf16", "cpu", set())[0] == "bf16"  # asked for: emulated, but honoured
    assert resolve_precision("fp32", "cpu", {"amx_bf16"})[0] == "fp32"
    with pytest.raises(ValueError):
        resolve_precision("fp16", "cpu", set())


def test_core_sets_parse_and_bad_ones_are_refused():
    assert parse_cpus(None) is None and parse_cpus(3) == [3] and parse_cpus("3") == [3]
    assert parse_cpus("0-3") == [0, 1, 2, 3] and parse_cpus("0,2,5") == [0, 2, 5] and parse_cpus("4,0-1") == [0, 1, 4]
    for bad in ("", "a", "3-1", "-1", "1,,2", True, -2):
        with pytest.raises(AffinityError):
            parse_cpus(bad)
    with pytest.raises(ValueError, match="--cpu"):
        LearnerOptions(cpu="2-x").check()
    with pytest.raises(AffinityError, match="not available"):
        pin_to_cpus("0,100000")


def test_pinning_to_a_set_of_the_available_cores_keeps_them_all():
    import os

    before = sorted(os.sched_getaffinity(0))
    try:
        assert pin_to_cpus(",".join(map(str, before))) == before
        assert pin_to_cpus(before[0]) == [before[0]]  # the actor's single-core use
    finally:
        os.sched_setaffinity(0, set(before))
