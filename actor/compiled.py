"""The policy's per-frame inference in compiled code: two calls per frame (po4ao.actor.kernels).

`CompiledPolicy` has FastPolicy's interface (po4ao.actor.fastpolicy: the same function, the same
im2col'd history rings and split of layer 1) and one more call, `step(o_t, c_(t-1), leak, v, a)`:
the whole critical path, o_t in -> v_t = clip(leak c_(t-1) + a_t, -1, 1) out, with the action the
DM takes (v_t - leak c_(t-1)) pushed into the action ring; `prepare_next()` between frames. Neither
allocates nor runs per-op Python; both release the GIL while they compute. Inside (policy_kernel.cpp):
channels-last activations on a zero-bordered grid, layer 2 as three GEMMs on shifted views of layer
1's output (no im2col), layer 3 fused with the gather at the valid actuators, MKL's GEMMs and vector
tanh called directly (ATen's mm and libm where a torch build lacks them), vector loops elsewhere.

Precision: fp32 (equal to the reference to float32 rounding, ~2e-6 relative) or bf16 for the history
part, layer 2 and the modal filter (weights, rings and layer 1's output in bf16, the products
accumulated and returned in fp32; o_t's own layer-1 part, layer 3 and the soft clip in fp32), where
the CPU has bf16 natively (~1e-2 relative to fp32 with random weights).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from po4ao.common.control.networks import Policy

from . import kernels
from .fastpolicy import DENSE_FILTER_MAX_BYTES, PackedPolicy, pack_for_engine

PANEL = 64
"""The kernel's modal-filter panel width [columns]."""
DENSE_BUILD_MAX_MACS = 10**9
"""Largest Q Q^T (n_act^2 m multiply-adds, float64, at each policy swap) built where the packed
policy chose the thin form and the kernel would take the dense one; above it the thin one stays."""
DENSE_IN_CACHE_BYTES = 1 << 20
"""Up to this size of the dense filter's stored triangle the kernel's products run from cache [bytes]."""


def modal_filter_thin_compiled(n_act: int, m: int, bf16: bool) -> bool:
    """Whether the kernel applies the modal filter as Q (Q^T y) rather than as the dense symmetric
    matrix (its upper triangle in 64-column panels, about n_act (n_act + 64) / 2 values): by the
    values each streams per frame, the dense ones weighted by their measured cost per value
    relative to the thin ones' (2 in cache, where its extra dot products count; 1.25 from memory).
    Measured on an AVX-512 Xeon (p50 [us], dense / thin): 241 actuators, m = 120: 3.9 / 3.3;
    1272 actuators, m = 320: 129 / 117, m = 400: 139 / 157 (fp32; bf16 alike)."""
    if 4 * n_act * n_act > DENSE_FILTER_MAX_BYTES:
        return True
    pad = lambda x: -(-x // PANEL) * PANEL  # noqa: E731
    dense = n_act * (n_act + PANEL) / 2
    thin = n_act * pad(m) + m * pad(n_act)
    weight = 2.0 if dense * (2 if bf16 else 4) <= DENSE_IN_CACHE_BYTES else 1.25
    return thin < weight * dense


class CompiledPolicy:
    """History rings + the split inference of one policy, in the compiled kernel (see the module's docstring)."""

    def __init__(self, arch: dict[str, Any], policy: Policy | PackedPolicy | None = None, bf16: bool = False):
        module, why = kernels.load()
        if module is None:
            raise RuntimeError(why)
        self.arch = dict(arch)
        self.k, self.f = int(arch["history"]), int(arch["filters"])
        self.n, self.n_act = int(arch["n_across"]), int(arch["n_act"])
        self.bf16 = bool(bf16)
        self._kernel = module.PolicyKernel(self.n, self.k, self.f, np.asarray(arch["mask_index"], np.int64), self.bf16)
        self._a = np.zeros(self.n_act, np.float32)
        self._hist = np.zeros((2 * self.k, self.n_act), np.float32)
        self.packed: PackedPolicy | None = None
        if policy is not None:
            self.set_policy(policy)

    def set_policy(self, policy: Policy | PackedPolicy) -> None:
        """Use this policy from the next act() on (the history is kept)."""
        p = pack_for_engine(policy, self.arch, self.f, self.k, "CompiledPolicy")
        np_ = lambda t: t.detach().numpy()  # noqa: E731
        n_act, m = p.q.shape
        thin = modal_filter_thin_compiled(n_act, m, self.bf16)
        if thin != p.thin and (thin or n_act * n_act * m <= DENSE_BUILD_MAX_MACS):
            # the kernel's own choice: a copy says so in the actor's log
            p = copy.copy(p)
            p.thin = thin
            p.out_mv = None if thin else (p.q_scaled.double() @ p.q.double().T).float().contiguous()
            p.modal = (f"modal filter thin {n_act}x{m} + {m}x{n_act}" if thin
                       else f"modal filter dense {n_act}x{n_act}")
        modal = p.q_scaled if p.thin else p.out_mv
        self._kernel.set_weights(np_(p.w_now), np_(p.w_obs), np_(p.w_act), np_(p.b1), np_(p.w2), np_(p.b2),
                                 np_(p.w3), float(p.b3), np_(modal), np_(p.q), m if p.thin else 0)
        self.packed = p

    def reset(self) -> None:
        """Zero history (as at start-up)."""
        self._kernel.reset()

    def push_obs(self, obs: np.ndarray) -> None:
        """o_t (n_act,) enters the observation ring [raw units]."""
        self._kernel.push_obs(obs)

    def push_action(self, action: np.ndarray) -> None:
        """a_t (n_act,) as applied enters the action ring [raw units]."""
        self._kernel.push_action(action)

    def correct_action(self, action: np.ndarray) -> None:
        """Replace the newest action in the ring (the next act() recomputes the history part) [raw units]."""
        self._kernel.correct_action(action)

    def prepare_next(self) -> bool:
        """Between frames: the next frame's history part of layer 1. False without a policy or when done."""
        return self.packed is not None and self._kernel.prepare_next()

    @property
    def prepared(self) -> bool:
        """Whether act() will find the history part ready."""
        return self._kernel.prepared

    def act(self) -> np.ndarray:
        """a_t for the state whose newest observation is the last one pushed [command units] (a view
        of an internal buffer, overwritten by the next call)."""
        assert self.packed is not None, "no policy set"
        self._kernel.act(self._a)
        return self._a

    def step(self, obs: np.ndarray, c_prev: np.ndarray, leak: float, v_out: np.ndarray, expected: np.ndarray) -> bool:
        """The frame in one call: push o_t; a_t (`last_action`); v_t = clip(leak c_(t-1) + a_t, -1, 1)
        into v_out; the DM's action v_t - leak c_(t-1) into `expected` and the action ring (float32
        (n_act,) each). False if a_t is not finite: then only o_t went in (push the action taken)."""
        assert self.packed is not None, "no policy set"
        return self._kernel.step(obs, c_prev, float(leak), v_out, expected, self._a)

    def last_action(self) -> np.ndarray:
        """a_t of the last act() or step() [command units] (an internal buffer)."""
        return self._a

    def load_history(self, state: torch.Tensor | np.ndarray) -> None:
        """Take a raw-unit state (1 or none, 2k, n, n) as the reference path keeps it."""
        s = np.asarray(state, dtype=np.float32).reshape(2 * self.k, self.n * self.n)
        self._kernel.load_history(np.ascontiguousarray(s[:, np.asarray(self.arch["mask_index"])]))

    def history_state(self) -> torch.Tensor:
        """The raw-unit state (1, 2k, n, n) the reference path would hold (outside-pupil cells zero;
        in bf16 mode, the values as the rings hold them)."""
        self._kernel.read_history(self._hist)
        out = torch.zeros(2 * self.k, self.n * self.n)
        out[:, torch.as_tensor(self.arch["mask_index"], dtype=torch.long)] = torch.from_numpy(self._hist)
        return out.view(1, 2 * self.k, self.n, self.n)
