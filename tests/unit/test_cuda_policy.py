"""The actor's CUDA-graph policy (po4ao.actor.cuda_graph) against the reference path, and the
`--device cuda` choice (po4ao.actor.inference).

On the CPU, CudaGraphPolicy(capture=False, device="cpu") runs the ops its graphs capture, eagerly:
within 1e-5 relative of the reference through ring wrap, reset, correct_action and a policy swap.
Where torch sees a CUDA device, the captured graphs equal the same ops run eagerly on it.
"""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
import torch

from po4ao.actor.controllers import PO4AOController
from po4ao.actor.cuda_graph import CudaGraphPolicy
from po4ao.actor.fastpolicy import FastPolicy, PackedPolicy
from po4ao.actor.inference import choose
from po4ao.common.control.networks import (
    Policy,
    make_arch,
    modal_projection,
    policy_tensors,
)
from po4ao.common.geometry import DMGeometry

TOL = 1e-5


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(a - ref)) / np.max(np.abs(ref)))


def _policy(arch: dict, n_controlled: int, seed: int) -> Policy:
    rng = np.random.default_rng(seed)
    n_act = arch["n_act"]
    q, _ = np.linalg.qr(rng.standard_normal((n_act, n_act)))
    torch.manual_seed(seed)
    pol = Policy(arch, modal_projection(q, n_controlled))
    with torch.no_grad():  # biases large enough to exercise both slopes of the leaky ReLU
        for p in pol.net.parameters():
            p.mul_(float(rng.uniform(0.5, 2.0)))
        pol.net[0].bias.normal_(0.0, 0.3)
        pol.net[2].bias.normal_(0.0, 0.3)
    pol.obs_scale.fill_(float(rng.uniform(0.005, 0.05)))
    pol.act_scale.fill_(float(rng.uniform(0.001, 0.01)))
    return pol.eval()


def _on_cpu(arch: dict) -> PO4AOController:
    """A controller whose fast path is CudaGraphPolicy's ops on the CPU, eagerly."""
    ctl = PO4AOController(arch, path=choose("python", "fp32"))
    ctl._fast = CudaGraphPolicy(arch, device="cpu", capture=False)
    return ctl


@pytest.mark.parametrize("n_across,n_valid,k,f", [(17, 241, 16, 32), (9, 69, 6, 8), (5, 25, 1, 4)])
def test_eager_ops_equal_the_reference_through_wrap_reset_correction_and_swap(n_across, n_valid, k, f):
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(n_across, n_valid).mask, k, f, 0.08)
    n_act = arch["n_act"]
    dev, ref = _on_cpu(arch), PO4AOController(arch, fast=False)
    assert dev.fused
    rng = np.random.default_rng(k + f)
    worst = 0.0
    for t in range(3 * k + 30):
        if t in (0, 2 * k + 7):  # a policy swap on a live history (dense, then thin modal filter)
            n_ctl = n_act - n_act // 8 if t == 0 else max(1, n_act // 3)
            tensors = policy_tensors(_policy(arch, n_ctl, seed=t + 3))
            assert dev.load(arch, tensors, t + 1) and ref.load(arch, tensors, t + 1)
        if t == k + 3:
            dev.reset_history()
            ref.reset_history()
        o = (rng.standard_normal(n_act) * 0.02).astype(np.float32)
        dev.push_obs(o)
        ref.push_obs(o)
        a, a_ref = dev.step(o), ref.step(o)
        worst = max(worst, _rel(a, a_ref))
        applied = np.clip(a_ref + 0.003 * rng.standard_normal(n_act), -0.05, 0.05).astype(np.float32)
        dev.push_action(applied)
        ref.push_action(applied)
        if t % 3 == 0:
            dev.prepare_next()
        if t % 5 == 1:  # the DM did not take it: a held frame
            dev.correct_action(0.5 * applied)
            ref.correct_action(0.5 * applied)
    assert worst <= TOL, worst
    assert torch.equal(dev.history_state(), ref.history_state())


def _step_matches_fast_path(dev: CudaGraphPolicy, arch: dict, pol: Policy, frames: int, seed: int) -> None:
    """dev.step against FastPolicy + the leaky command law, frame by frame (prepared or not)."""
    n_act = arch["n_act"]
    fast = FastPolicy(arch, pol)
    rng = np.random.default_rng(seed)
    c = np.sign(rng.standard_normal(n_act)).astype(np.float32)  # at the stroke: the clip engages
    v, e = np.zeros(n_act, np.float32), np.zeros(n_act, np.float32)
    clipped = 0
    for t in range(frames):
        leak = 0.99 if t % 2 else 1.0
        o = (rng.standard_normal(n_act) * 0.05).astype(np.float32)
        assert dev.step(o, c, leak, v, e)
        fast.push_obs(o)
        a = fast.act().copy()
        assert _rel(dev.last_action(), a) <= TOL
        np.testing.assert_allclose(v, np.clip(leak * c.astype(np.float64) + a, -1, 1), atol=1e-6)
        np.testing.assert_array_equal(e, v - c * np.float32(leak))  # bit for bit: rows.dm_action's formula
        clipped += int(np.count_nonzero(np.abs(v) == 1.0))
        fast.push_action(e)
        if t % 4 == 2:  # the DM held the frame
            dev.correct_action(0.5 * e)
            fast.correct_action(0.5 * e)
        if t % 3 != 1:
            assert dev.prepare_next() and not dev.prepare_next()
        c = v.copy()
    assert clipped > 0
    assert torch.equal(dev.history_state(), fast.history_state())


def test_one_call_step_gives_the_leaky_command_and_pushes_the_dms_action():
    torch.set_num_threads(1)
    arch = make_arch(DMGeometry(9, 69).mask, 4, 8, 0.08)
    dev = CudaGraphPolicy(arch, _policy(arch, 50, seed=2), device="cpu")
    assert not dev.capture
    _step_matches_fast_path(dev, arch, _policy(arch, 50, seed=2), frames=14, seed=1)
    # a non-finite output: False, and no action pushed
    bad = _policy(arch, 50, seed=2)
    with torch.no_grad():
        bad.net[4].bias.fill_(float("nan"))
    dev.set_policy(bad)
    before = dev.history_state().clone()
    o, c = np.zeros(arch["n_act"], np.float32), np.zeros(arch["n_act"], np.float32)
    v, e = np.zeros_like(o), np.zeros_like(o)
    assert not dev.step(o, c, 0.99, v, e)
    assert torch.equal(dev.history_state()[:, 4:], before[:, 4:])  # the action channels did not move


def test_a_new_policy_of_the_same_shape_reuses_the_static_weights():
    arch = make_arch(DMGeometry(9, 69).mask, 3, 4, 0.08)
    dev = CudaGraphPolicy(arch, _policy(arch, 50, seed=1), device="cpu")
    w = {name: t.data_ptr() for name, t in dev._w.items()}
    dev.set_policy(_policy(arch, 50, seed=2))
    assert {name: t.data_ptr() for name, t in dev._w.items()} == w
    dev.set_policy(_policy(arch, 10, seed=3))  # thin modal filter: another layout
    assert "qt" in dev._w and "out_mv" not in dev._w
    with pytest.raises(ValueError):
        dev.set_policy(PackedPolicy(_policy(make_arch(DMGeometry(9, 69).mask, 3, 8, 0.08), 50, seed=1)))


def test_capture_needs_a_cuda_device():
    arch = make_arch(DMGeometry(5, 25).mask, 2, 4, 0.08)
    with pytest.raises(ValueError, match="CUDA"):
        CudaGraphPolicy(arch, device="cpu", capture=True)


def test_device_cuda_without_a_gpu_falls_back_to_the_cpu_path_and_says_why():
    with mock.patch.object(torch.cuda, "is_available", return_value=False):
        path = choose("auto", "fp32", "cuda")
        assert path.kind in ("compiled", "python")
        assert path.why.startswith("no CUDA device visible to torch: the CPU path")
        assert "no CUDA device" in path.describe()
        assert choose("reference", "auto", "cuda").why.startswith("no CUDA device")


def test_device_cuda_with_a_gpu_chooses_the_cuda_graph_path():
    with mock.patch.object(torch.cuda, "is_available", return_value=True), \
            mock.patch.object(torch.cuda, "get_device_name", return_value="Some GPU"):
        path = choose("auto", "auto", "cuda")
        assert (path.kind, path.precision, path.why) == ("cuda", "fp32", "on Some GPU")
        assert path.describe().startswith("CUDA graph (fp32, on Some GPU")
        assert choose("python", "fp32", "cuda").kind == "python"  # an explicit CPU path wins
        with pytest.raises(ValueError, match="fp32 only"):
            choose("auto", "bf16", "cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device visible to torch")
@pytest.mark.parametrize("k,f", [(16, 32), (64, 64)])
def test_captured_graphs_equal_the_eager_ops_on_the_gpu(k, f, monkeypatch):
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    arch = make_arch(DMGeometry(17, 241).mask, k, f, 0.08)
    pol = _policy(arch, 200, seed=4)
    graphs = CudaGraphPolicy(arch, pol, device="cuda")
    eager = CudaGraphPolicy(arch, pol, device="cuda", capture=False)
    assert graphs.capture and graphs._graphs and not eager._graphs
    n_act = arch["n_act"]
    rng = np.random.default_rng(0)
    c = np.zeros(n_act, np.float32)
    out = {id(p): (np.zeros(n_act, np.float32), np.zeros(n_act, np.float32)) for p in (graphs, eager)}
    for t in range(k + 10):
        o = (rng.standard_normal(n_act) * 0.05).astype(np.float32)
        for p in (graphs, eager):
            assert p.step(o, c, 0.99, *out[id(p)])
            if t % 3:
                p.prepare_next()
        # cuBLAS may choose other kernels under capture: float32 rounding apart, not bit for bit
        np.testing.assert_allclose(graphs.last_action(), eager.last_action(), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(out[id(graphs)][0], out[id(eager)][0], rtol=1e-6, atol=1e-7)
        c = out[id(graphs)][0].copy()
    assert torch.equal(graphs.history_state(), eager.history_state())
    graphs.reset()
    _step_matches_fast_path(graphs, arch, pol, frames=k + 5, seed=2)  # and the CPU's fast path, to 1e-5
