"""The actor's compiled policy kernel (po4ao.actor.compiled) against the Python fast path and the
reference, and the choice of the inference path (po4ao.actor.inference).

fp32: within 1e-5 relative of the reference (random harsh weights, ring wrap, reset, correct_action,
policy swap). bf16 (only where the CPU has it natively): within 5e-2 relative of fp32 (measured
~1-1.5e-2 at 16/32 and 64/64 with random weights: bf16's 8-bit mantissa on layer 2 and the history).
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from po4ao.actor import kernels
from po4ao.actor.compiled import CompiledPolicy, modal_filter_thin_compiled
from po4ao.actor.controllers import PO4AOController
from po4ao.actor.fastpolicy import FastPolicy, modal_filter_thin
from po4ao.actor.inference import InferencePath, choose
from po4ao.actor.options import ActorOptions
from po4ao.common.control.networks import (
    Policy,
    make_arch,
    modal_projection,
    policy_tensors,
)
from po4ao.common.geometry import DMGeometry
from po4ao.common.service.cpu import native_bf16

TOL = 1e-5
BF16_TOL = 5e-2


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


# Skipped only on a machine with no C++ compiler: where there is one (CI), ./scripts/setup built the
# kernel, and a kernel that is missing there is a failure, not a skip.
needs_kernel = pytest.mark.skipif(kernels.load()[0] is None and not (shutil.which("c++") or shutil.which("g++")),
                                  reason=f"no C++ compiler here ({kernels.load()[1]})")


@needs_kernel
@pytest.mark.parametrize("n_across,n_valid,k,f", [(17, 241, 16, 32), (9, 69, 6, 8), (9, 69, 3, 24), (5, 25, 1, 4)])
def test_compiled_path_equals_the_reference_through_wrap_reset_correction_and_swap(n_across, n_valid, k, f):
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(n_across, n_valid).mask, k, f, 0.08)
    n_act = arch["n_act"]
    comp = PO4AOController(arch, path=choose("compiled", "fp32"))
    ref = PO4AOController(arch, fast=False)
    assert comp.fused and comp.describe().startswith("compiled C++ (fp32")
    rng = np.random.default_rng(k + f)
    worst = 0.0
    for t in range(3 * k + 30):
        if t in (0, 2 * k + 7):  # a policy swap on a live history
            tensors = policy_tensors(_policy(arch, max(1, n_act - n_act // 8), seed=t + 3, harsh=True))
            assert comp.load(arch, tensors, t + 1) and ref.load(arch, tensors, t + 1)
        if t == k + 3:
            comp.reset_history()
            ref.reset_history()
        o = (rng.standard_normal(n_act) * 0.02).astype(np.float32)
        comp.push_obs(o)
        ref.push_obs(o)
        a, a_ref = comp.step(o), ref.step(o)
        worst = max(worst, _rel(a, a_ref))
        applied = np.clip(a_ref + 0.003 * rng.standard_normal(n_act), -0.05, 0.05).astype(np.float32)
        comp.push_action(applied)
        ref.push_action(applied)
        if t % 3 == 0:
            comp.prepare_next()
        if t % 5 == 1:  # the DM did not take it: a held frame
            comp.correct_action(0.5 * applied)
            ref.correct_action(0.5 * applied)
    assert worst <= TOL, worst
    assert torch.equal(comp.history_state(), ref.history_state())


@needs_kernel
def test_one_call_step_gives_the_leaky_command_and_pushes_the_dms_action():
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(9, 69).mask, 4, 8, 0.08)
    n_act = arch["n_act"]
    pol = _policy(arch, 50, seed=2)
    comp, fast = CompiledPolicy(arch, pol), FastPolicy(arch, pol)
    rng = np.random.default_rng(1)
    c = np.zeros(n_act, np.float32)
    v, e = np.zeros(n_act, np.float32), np.zeros(n_act, np.float32)
    leak = 0.99
    for _ in range(12):
        o = (rng.standard_normal(n_act) * 0.05).astype(np.float32)
        assert comp.step(o, c, leak, v, e)
        fast.push_obs(o)
        a = fast.act().copy()
        assert _rel(comp.last_action(), a) <= TOL
        v_ref = np.clip(leak * c.astype(np.float64) + a, -1, 1)
        np.testing.assert_allclose(v, v_ref, atol=1e-6)
        np.testing.assert_array_equal(e, v - c * np.float32(leak))
        fast.push_action(e)
        assert torch.equal(comp.history_state(), fast.history_state())
        comp.prepare_next()
        c = v.copy()
    # a non-finite output: False, and no action pushed
    bad = policy_tensors(pol)
    bad["net.4.bias"] = np.array([np.nan], np.float32)
    ctl = PO4AOController(arch, path=choose("compiled", "fp32"))
    assert ctl.load(arch, bad, 1)
    before = ctl.history_state().clone()
    assert not ctl.step_command(o, c, leak, v, e)
    after = ctl.history_state()
    assert torch.equal(after[:, 4:], before[:, 4:])  # the action channels did not move


@needs_kernel
@pytest.mark.skipif(not native_bf16(), reason="no native bf16 on this CPU")
@pytest.mark.parametrize("k,f", [(16, 32), (64, 64)])
def test_bf16_is_within_its_bound_of_fp32(k, f):
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(17, 241).mask, k, f, 0.08)
    pol = _policy(arch, 209, seed=5)
    c32, c16 = CompiledPolicy(arch, pol), CompiledPolicy(arch, pol, bf16=True)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(k + 10):
        o = (rng.standard_normal(241) * 0.02).astype(np.float32)
        c32.push_obs(o)
        c16.push_obs(o)
        a = c32.act().copy()
        worst = max(worst, _rel(c16.act(), a))
        c32.push_action(a)
        c16.push_action(a)
        c16.prepare_next()
    assert 0 < worst <= BF16_TOL, worst


def test_without_the_kernel_the_python_path_runs_and_says_why(monkeypatch):
    monkeypatch.setattr(kernels, "_loaded", (None, "extension not built (test)"))
    path = choose("auto", "fp32")
    assert path == InferencePath("python", "fp32", "extension not built (test)")
    assert "python fast path (fp32, extension not built (test))" in path.describe()
    with pytest.raises(ValueError, match="compiled"):
        choose("compiled")
    arch = make_arch(DMGeometry(5, 25).mask, 2, 4, 0.08)
    assert not PO4AOController(arch, path=path).fused


def test_cuda_without_a_device_falls_back_and_bf16_without_native_support_is_refused(monkeypatch):
    if not torch.cuda.is_available():
        assert "no CUDA device visible to torch" in choose("auto", "fp32", "cuda").why
    from po4ao.actor import inference

    monkeypatch.setattr(inference, "native_bf16", lambda: "")
    with pytest.raises(ValueError, match="no native bf16"):
        choose("auto", "bf16")
    assert choose("auto", "auto").precision == "fp32"
    with pytest.raises(ValueError, match="no native bf16"):
        ActorOptions(precision="bf16").check()


@needs_kernel
@pytest.mark.parametrize("bf16", [False, True])
def test_thin_modal_filter_equals_the_reference(bf16):
    """Q (Q^T y) where 2m < n_act, over several 64-column panels with a ragged last one."""
    if bf16 and not native_bf16():
        pytest.skip("no native bf16 on this CPU")
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(17, 241).mask, 4, 16, 0.08)
    comp = CompiledPolicy(arch, _policy(arch, 90, seed=2, harsh=True), bf16=bf16)
    ref = PO4AOController(arch, fast=False)
    assert comp._kernel.thin and comp.packed.thin
    assert ref.load(arch, policy_tensors(_policy(arch, 90, seed=2, harsh=True)), 1)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(12):
        o = (rng.standard_normal(241) * 0.02).astype(np.float32)
        comp.push_obs(o)
        ref.push_obs(o)
        a_ref = ref.step(o)
        worst = max(worst, _rel(comp.act(), a_ref))
        comp.push_action(a_ref)
        ref.push_action(a_ref)
    assert worst <= (BF16_TOL if bf16 else TOL), worst


def test_the_kernels_modal_filter_choice_weighs_what_each_form_streams():
    assert modal_filter_thin_compiled(241, 90, False) and not modal_filter_thin_compiled(241, 209, False)
    assert modal_filter_thin_compiled(1272, 250, False) and not modal_filter_thin_compiled(1272, 400, False)
    assert modal_filter_thin(1272, 400)  # the Python path's rule (operations) differs there
    assert modal_filter_thin_compiled(9000, 8000, False)  # the dense matrix would not fit


@needs_kernel
def test_a_dense_filter_where_the_packed_policy_chose_thin_equals_the_reference():
    torch.set_num_threads(1)
    mask = DMGeometry(30, 716).mask
    arch = make_arch(mask, 2, 4, 0.08)
    n_act = arch["n_act"]
    pol = _policy(arch, 300, seed=4, harsh=True)
    assert modal_filter_thin(n_act, 300) and not modal_filter_thin_compiled(n_act, 300, False)
    comp = CompiledPolicy(arch, pol)
    assert not comp._kernel.thin and comp.packed.modal == f"modal filter dense {n_act}x{n_act}"
    ref = PO4AOController(arch, fast=False)
    assert ref.load(arch, policy_tensors(pol), 1)
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(5):
        o = (rng.standard_normal(n_act) * 0.02).astype(np.float32)
        comp.push_obs(o)
        ref.push_obs(o)
        a_ref = ref.step(o)
        worst = max(worst, _rel(comp.act(), a_ref))
        comp.push_action(a_ref)
        ref.push_action(a_ref)
    assert worst <= TOL, worst
