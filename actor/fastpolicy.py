"""The policy's per-frame inference, split around the critical path (the same function as `Policy`).

This is the Python fast path (torch ops on preallocated tensors), the fallback where the compiled
kernel is not built; po4ao.actor.compiled runs the same split in C++ (one call per frame, no im2col).

State for frame t (2k channels on the n x n DM grid, raw units; the policy scales them by
1/obs_scale and 1/act_scale):  [o_t, o_(t-1), ..., o_(t-k+1), a_(t-1), ..., a_(t-k)].

The first layer is linear in the state, so its output splits into

    z1 = b1 + W1[o_t] * o_t  +  sum over the 2k-1 other channels of W1[c] * s_c
         `-- critical path --'  `------------ H: known before o_t arrives -------'

`prepare_next()` computes H between frames (after the command of frame t-1 is out, a_(t-1) being
known); `act()` is left with the 1 -> F convolution of o_t, the leaky ReLU, layers 2 and 3, the
soft clip and the modal filter. When `prepare_next()` was not called (or the history or the
policy changed since), `act()` computes H itself: the outputs are the same either way.

How the work is laid out (all float32, preallocated, one torch thread, no tensor allocation per
frame):
- the history is kept as two rings of k im2col'd frames (9 x n^2 each: the 3x3 neighbourhood of
  every grid cell, zeros outside the grid and the pupil), written once per frame (a small gather
  from the actuator vector) and never shifted: a frame's position in the ring and its recency
  select the weight columns instead;
- H = b1 + W1_obs @ ring_obs + W1_act @ ring_act: two or three GEMMs (the ring wraps around);
- the critical path: z1 = H + W1_now (F x 9) @ cols(o_t), leaky ReLU written into a zero-padded
  (F, n+2, n+2) buffer, im2col of it by one strided copy, layer 2 as one GEMM (F x 9F) @ (9F x n^2),
  layer 3 as a (9 x F) @ (F x n^2) GEMM whose nine shifted rows are gathered and summed at the
  valid actuators only, tanh, then the (n_act x n_act) product with the modal filter;
- the scales are folded into the weights: 1/obs_scale and 1/act_scale into W1's columns,
  1/a_max into layer 3, a_max * act_scale into the modal filter. The outputs differ from the
  reference pass by float32 rounding only (~1e-7 relative; the tests allow 1e-5).

Option (off by default): `winograd=True` runs layer 2 through NNPACK's Winograd convolution
(`torch._nnpack_spatial_convolution`), about twice as fast on an AVX2 CPU but not the same
function to float32 rounding (~1e-6 .. 1e-5 relative error on the output).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from po4ao.common.control.networks import Policy

OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
"""The 3x3 kernel's taps in PyTorch's weight order (ky, kx), as grid offsets."""


def gather_tables(n: int, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The index tables of the im2col'd layout on an n x n grid with valid cells `index` (n_act):

    - src (9 n^2,): for tap e and cell p, the actuator at p + offset_e (n_act, the zero slot, where
      that is outside the grid or the pupil): an (n_act + 1)-vector gathered by it is the frame's
      3x3 neighbourhoods;
    - idx3 (10 n_act,): layer 3 at the valid actuators, output[j] = sum_e Y9[e, cell(j) + offset_e]
      over a (9 n^2 + 2)-vector Y9 whose slot 9 n^2 is a zero and 9 n^2 + 1 the bias (the tenth row).
    """
    index = np.asarray(index, dtype=np.int64)
    n_act, P = len(index), n * n
    act_of = np.full(P, n_act, np.int64)  # grid cell -> actuator (n_act: the zero slot)
    act_of[index] = np.arange(n_act)
    src = np.full((9, P), n_act, np.int64)
    idx3 = np.full((10, n_act), 9 * P, np.int64)
    yy, xx = np.divmod(np.arange(P), n)
    yj, xj = np.divmod(index, n)
    for e, (dy, dx) in enumerate(OFFSETS):
        y, x = yy + dy, xx + dx
        ok = (y >= 0) & (y < n) & (x >= 0) & (x < n)
        src[e, ok] = act_of[(y * n + x)[ok]]
        y, x = yj + dy, xj + dx
        ok = (y >= 0) & (y < n) & (x >= 0) & (x < n)
        idx3[e, ok] = e * P + (y * n + x)[ok]
    idx3[9] = 9 * P + 1  # the bias slot
    return src.reshape(-1), idx3.reshape(-1)

DENSE_FILTER_MAX_BYTES = 256 << 20
"""The largest dense (n_act x n_act) float32 modal filter the actor builds; above it, Q (Q^T y) [bytes]."""


def modal_filter_thin(n_act: int, m: int) -> bool:
    """Whether to apply the modal filter as two thin products Q (Q^T y) (2 n_act m multiply-adds)
    rather than one dense (n_act x n_act) product: where that is fewer operations (2m < n_act), or
    where the dense matrix would not fit (`DENSE_FILTER_MAX_BYTES`). This path's rule; the compiled
    kernel, which streams only the dense matrix's triangle, makes its own choice
    (po4ao.actor.compiled.modal_filter_thin_compiled)."""
    return 2 * m < n_act or 4 * n_act * n_act > DENSE_FILTER_MAX_BYTES


class PackedPolicy:
    """A Policy's weights in FastPolicy's layout (built off the per-frame path, in milliseconds)."""

    def __init__(self, policy: Policy):
        arch = policy.arch
        k, f = int(arch["history"]), int(arch["filters"])
        c1, c2, c3 = policy.net[0], policy.net[2], policy.net[4]
        with torch.no_grad():
            inv_obs = 1.0 / float(policy.obs_scale)
            inv_act = 1.0 / float(policy.act_scale)
            a_max = float(policy.a_max)
            w1 = c1.weight.detach().to(torch.float32)  # (F, 2k, 3, 3)
            self.w_now = (w1[:, 0] * inv_obs).reshape(f, 9).contiguous()
            self.w_obs = (w1[:, 1:k] * inv_obs).reshape(f, (k - 1) * 9).contiguous()  # channels o_(t-1) ..
            self.w_act = (w1[:, k:] * inv_act).reshape(f, k * 9).contiguous()  # channels a_(t-1) ..
            self.b1 = c1.bias.detach().to(torch.float32).reshape(f, 1).contiguous()
            self.w2 = c2.weight.detach().to(torch.float32).reshape(f, f * 9).contiguous()
            self.w2_4d = c2.weight.detach().to(torch.float32).contiguous()
            self.b2 = c2.bias.detach().to(torch.float32).contiguous()
            self.b2_col = self.b2.reshape(f, 1).contiguous()
            w3 = c3.weight.detach().to(torch.float32)[0]  # (F, 3, 3)
            self.w3 = (w3.permute(1, 2, 0).reshape(9, f) / a_max).contiguous()  # row = tap (ky, kx)
            self.b3 = float(c3.bias.detach()[0]) / a_max
            q = policy.modal_q.detach().to(torch.float64)
            n_act, m = q.shape
            scale = a_max * float(policy.act_scale)
            self.thin = modal_filter_thin(n_act, m)
            """Whether the modal filter is applied as Q (Q^T y) (else one dense product)."""
            self.q = q.to(torch.float32).contiguous()  # (n_act, m)
            self.qt = self.q.T.contiguous()
            self.q_scaled = (q * scale).to(torch.float32).contiguous()
            # the dense filter (symmetric), a = out_mv @ tanh(.); None where thin
            self.out_mv = None if self.thin else ((q @ q.T) * scale).to(torch.float32).contiguous()
            self.modal = (f"modal filter thin {n_act}x{m} + {m}x{n_act}" if self.thin
                          else f"modal filter dense {n_act}x{n_act}")
            """How the modal filter is applied, for the actor's log."""
            w = getattr(policy, "modal_w", None)
            self.modal_branch = w is not None
            """Whether the policy has the modal branch (networks.modal_output): its taps, scales folded in:"""
            if w is not None:
                w = w.detach().to(torch.float32)
                self.mw_obs = (w[:k] * inv_obs).contiguous()  # (k, m), by recency of o
                self.mw_act = (w[k:] * inv_act).contiguous()  # (k, m), by recency of a
                self.q_branch = (self.q / a_max).contiguous()  # Q c, in the units of layer 3's output / a_max
        self.arch = dict(arch)


def pack_for_engine(policy: Policy | PackedPolicy, arch: dict[str, Any], filters: int, history: int,
                    engine: str) -> PackedPolicy:
    """`policy` packed for an engine built for `arch` (`filters` F, `history` k) that has no modal
    branch (the compiled and the CUDA paths); ValueError if it does not fit."""
    p = policy if isinstance(policy, PackedPolicy) else PackedPolicy(policy)
    if p.arch.get("mask_index") != arch.get("mask_index") or p.w_now.shape[0] != filters \
            or p.w_act.shape[1] != 9 * history:
        raise ValueError(f"the policy's architecture differs from this {engine}'s")
    if p.modal_branch:
        raise ValueError(f"the {engine} has no modal branch: run such a policy on the python path (FastPolicy)")
    return p


class FastPolicy:
    """History rings + the split inference of one policy at a time (see the module's docstring).

    Per frame, in this order: `push_obs(o_t)`, `act()` -> a_t [command units], `push_action(a_t)`,
    then optionally (between frames) `prepare_next()`.
    """

    def __init__(self, arch: dict[str, Any], policy: Policy | PackedPolicy | None = None, winograd: bool = False):
        self.arch = dict(arch)
        self.k = k = int(arch["history"])
        self.f = f = int(arch["filters"])
        self.n = n = int(arch["n_across"])
        self.n_act = n_act = int(arch["n_act"])
        self.winograd = bool(winograd)
        index = np.asarray(arch["mask_index"], dtype=np.int64)
        P = n * n
        self._P = P
        src, idx3 = gather_tables(n, index)
        self._src = torch.from_numpy(src)
        self._idx3 = torch.from_numpy(idx3)

        # history rings: slot-major im2col'd frames, raw units; newest at the head, recency grows with the slot
        self._ring_obs = torch.zeros(k, 9, P)
        self._ring_act = torch.zeros(k, 9, P)
        self._ext = torch.zeros(n_act + 1)  # the frame being pushed, then a zero
        self._ext_np = self._ext.numpy()
        self._head_obs = 0
        self._head_act = 0
        self._n_obs = 0  # frames pushed (keys for H's validity)
        self._n_act = 0
        self._ring_obs_slots = [self._ring_obs[i].view(-1) for i in range(k)]
        self._ring_act_slots = [self._ring_act[i].view(-1) for i in range(k)]
        self._ring_obs_cols = [self._ring_obs[i] for i in range(k)]

        # work buffers
        self._H = torch.zeros(f, P)
        self._h_key: tuple[int, int, int] | None = None
        self._z1 = torch.zeros(f, P)
        self._zpad = torch.zeros(f, n + 2, n + 2)
        self._zpad_in = self._zpad[:, 1 : n + 1, 1 : n + 1]
        self._z1_grid = self._z1.view(f, n, n)
        s0 = self._zpad.stride(0)
        self._cols2_src = self._zpad.as_strided((f, 3, 3, n, n), (s0, n + 2, 1, n + 2, 1))
        self._cols2 = torch.zeros(f, 3, 3, n, n)
        self._cols2_mat = self._cols2.view(f * 9, P)
        self._zpad_4d = self._zpad.unsqueeze(0)
        self._z2 = torch.zeros(f, P)
        self._y9 = torch.zeros(9 * P + 2)
        self._y9_mat = self._y9[: 9 * P].view(9, P)
        self._g3 = torch.zeros(10, n_act)
        self._g3_flat = self._g3.view(-1)
        self._y = torch.zeros(n_act)
        self._a = torch.zeros(n_act)
        self._a_np = self._a.numpy()
        self._u = torch.zeros(n_act)  # Q^T y (its first m entries) where the modal filter is thin
        # the modal branch: rings of the frames' modal coefficients Q^T x (slots as the rings above), built
        # for the Q of the policy set (`_modal_q`), and the branch's sum c over the history
        self._modal_q: torch.Tensor | None = None
        self._mring_obs = self._mring_act = self._mtmp = self._c = self._csum = self._cnow = torch.zeros(0)

        self.packed: PackedPolicy | None = None
        self._generation = 0
        if policy is not None:
            self.set_policy(policy)

    @classmethod
    def from_policy(cls, policy: Policy, winograd: bool = False) -> FastPolicy:
        return cls(policy.arch, policy, winograd=winograd)

    # -- policy and history ------------------------------------------------------------------------
    def set_policy(self, policy: Policy | PackedPolicy) -> None:
        """Use this policy from the next act() on (the history is kept: it is the policy's input)."""
        packed = policy if isinstance(policy, PackedPolicy) else PackedPolicy(policy)
        if packed.arch.get("mask_index") != self.arch.get("mask_index") or packed.w_now.shape[0] != self.f \
                or packed.w_act.shape[1] != 9 * self.k:
            raise ValueError("the policy's architecture differs from this FastPolicy's")
        self.packed = packed
        if packed.modal_branch and (self._modal_q is None or not torch.equal(self._modal_q, packed.qt)):
            self._build_modal_rings(packed.qt)
        self._y9[9 * self._P + 1] = packed.b3
        self._generation += 1
        self._h_key = None

    def _build_modal_rings(self, qt: torch.Tensor) -> None:
        """The modal coefficients of every frame in the rings for this Q^T (m, n_act): at the first policy
        with the modal branch, and when Q changes (2k products of m x n_act, at an episode boundary)."""
        k, m = self.k, qt.shape[0]
        self._modal_q = qt
        self._mring_obs, self._mring_act = torch.zeros(k, m), torch.zeros(k, m)
        self._mtmp, self._c, self._csum, self._cnow = torch.zeros(k, m), torch.zeros(m), torch.zeros(m), torch.zeros(m)
        index = torch.as_tensor(self.arch["mask_index"], dtype=torch.long)
        centre = 4  # tap (0, 0): the frame itself at the grid cells
        for ring, mring in ((self._ring_obs, self._mring_obs), (self._ring_act, self._mring_act)):
            torch.mm(ring[:, centre].index_select(1, index), qt.T, out=mring)

    def _push_modal(self, mring: torch.Tensor, slot: int) -> None:
        if self._modal_q is not None:
            torch.mv(self._modal_q, self._ext[: self.n_act], out=mring[slot])

    def reset(self) -> None:
        """Zero history (as at start-up)."""
        self._ring_obs.zero_()
        self._ring_act.zero_()
        self._mring_obs.zero_()
        self._mring_act.zero_()
        self._head_obs = self._head_act = 0
        self._n_obs += 1
        self._n_act += 1
        self._h_key = None

    def push_obs(self, obs: np.ndarray) -> None:
        """o_t (n_act,) enters the observation ring [raw units]."""
        self._head_obs = h = (self._head_obs - 1) % self.k
        self._ext_np[: self.n_act] = obs
        torch.index_select(self._ext, 0, self._src, out=self._ring_obs_slots[h])
        self._push_modal(self._mring_obs, h)
        self._n_obs += 1

    def push_action(self, action: np.ndarray) -> None:
        """a_t (n_act,) as applied enters the action ring [raw units]."""
        self._head_act = h = (self._head_act - 1) % self.k
        self._ext_np[: self.n_act] = action
        torch.index_select(self._ext, 0, self._src, out=self._ring_act_slots[h])
        self._push_modal(self._mring_act, h)
        self._n_act += 1

    def correct_action(self, action: np.ndarray) -> None:
        """Replace the newest action in the ring (the DM did not take the one pushed); a history part
        prepared from the old one is invalid from now on (act() recomputes it) [raw units]."""
        self._ext_np[: self.n_act] = action
        torch.index_select(self._ext, 0, self._src, out=self._ring_act_slots[self._head_act])
        self._push_modal(self._mring_act, self._head_act)
        self._n_act += 1

    def load_history(self, state: torch.Tensor | np.ndarray) -> None:
        """Take a raw-unit state (1 or none, 2k, n, n) as PO4AOController's reference path keeps it."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float32)).reshape(2 * self.k, self._P)
        index = torch.as_tensor(self.arch["mask_index"], dtype=torch.long)
        self._head_obs = self._head_act = 0
        for c in range(self.k):
            self._ext[: self.n_act] = s[c, index]
            torch.index_select(self._ext, 0, self._src, out=self._ring_obs_slots[c])
            self._ext[: self.n_act] = s[self.k + c, index]
            torch.index_select(self._ext, 0, self._src, out=self._ring_act_slots[c])
        if self._modal_q is not None:
            self._build_modal_rings(self._modal_q)
        self._n_obs += 1
        self._n_act += 1
        self._h_key = None

    def history_state(self) -> torch.Tensor:
        """The raw-unit state (1, 2k, n, n) the reference path would hold (outside-pupil cells zero)."""
        k, n = self.k, self.n
        out = torch.zeros(1, 2 * k, n * n)
        centre = 4  # tap (0, 0)
        mask = torch.zeros(n * n, dtype=torch.bool)
        mask[torch.as_tensor(self.arch["mask_index"], dtype=torch.long)] = True
        for r in range(k):
            out[0, r] = self._ring_obs[(self._head_obs + r) % k, centre] * mask
            out[0, k + r] = self._ring_act[(self._head_act + r) % k, centre] * mask
        return out.view(1, 2 * k, n, n)

    # -- the history part of layer 1 ---------------------------------------------------------------
    def _accumulate(self, w: torch.Tensor, ring: torch.Tensor, head: int, start: int, m: int) -> None:
        """H += w[:, 9j : 9j+9] @ ring[slot of recency start + j], j < m (two GEMMs where the ring wraps)."""
        if m <= 0:
            return
        k, P = self.k, self._P
        s = (head + start) % k
        n1 = min(m, k - s)
        self._H.addmm_(w[:, : 9 * n1], ring[s : s + n1].view(9 * n1, P))
        if m > n1:
            self._H.addmm_(w[:, 9 * n1 : 9 * m], ring[: m - n1].view(9 * (m - n1), P))

    def _modal_accumulate(self, w: torch.Tensor, mring: torch.Tensor, head: int, start: int, m: int) -> None:
        """c += sum_j w[j] * mring[slot of recency start + j], j < m (the modal branch's `_accumulate`)."""
        if m <= 0:
            return
        s = (head + start) % self.k
        n1 = min(m, self.k - s)
        torch.mul(w[:n1], mring[s : s + n1], out=self._mtmp[:n1])
        if m > n1:
            torch.mul(w[n1:m], mring[: m - n1], out=self._mtmp[n1:m])
        torch.sum(self._mtmp[:m], 0, out=self._csum)
        self._c.add_(self._csum)

    def _compute_history_part(self, obs_start: int) -> None:
        p = self.packed
        assert p is not None  # load() came first
        self._H.copy_(p.b1.expand_as(self._H))
        self._accumulate(p.w_obs, self._ring_obs, self._head_obs, obs_start, self.k - 1)
        self._accumulate(p.w_act, self._ring_act, self._head_act, 0, self.k)
        if p.modal_branch:
            self._c.zero_()
            self._modal_accumulate(p.mw_obs[1:], self._mring_obs, self._head_obs, obs_start, self.k - 1)
            self._modal_accumulate(p.mw_act, self._mring_act, self._head_act, 0, self.k)
        # valid for the act() made once the obs ring holds (n_obs + 1 - obs_start) frames
        self._h_key = (self._n_obs + 1 - obs_start, self._n_act, self._generation)

    def prepare_next(self) -> bool:
        """Between frames: the layer-1 contribution of everything the next frame's state holds except
        o_(t+1) (o_t .. o_(t-k+2), a_t .. a_(t-k+1)). False (nothing done) without a policy or when done."""
        if self.packed is None:
            return False
        if self._h_key == (self._n_obs + 1, self._n_act, self._generation):
            return False
        self._compute_history_part(0)
        return True

    @property
    def prepared(self) -> bool:
        """Whether act() will find the history part ready."""
        return self._h_key == (self._n_obs, self._n_act, self._generation)

    # -- the critical path -------------------------------------------------------------------------
    def act(self) -> np.ndarray:
        """a_t for the state whose newest observation is the last one pushed [command units].

        Returns a view of an internal buffer (overwritten by the next call)."""
        p = self.packed
        assert p is not None, "no policy set"
        if self._h_key != (self._n_obs, self._n_act, self._generation):
            self._compute_history_part(1)  # o_t is in the ring already: skip it
        torch.addmm(self._H, p.w_now, self._ring_obs_cols[self._head_obs], out=self._z1)
        torch._C._nn.leaky_relu(self._z1_grid, 0.01, out=self._zpad_in)
        if self.winograd:
            z2 = torch._nnpack_spatial_convolution(self._zpad_4d, p.w2_4d, p.b2, [0, 0, 0, 0])
            self._z2.copy_(z2.view(self.f, self._P))
        else:
            self._cols2.copy_(self._cols2_src)
            torch.addmm(p.b2_col, p.w2, self._cols2_mat, out=self._z2)
        torch._C._nn.leaky_relu_(self._z2, 0.01)
        torch.mm(p.w3, self._z2, out=self._y9_mat)
        torch.index_select(self._y9, 0, self._idx3, out=self._g3_flat)
        torch.sum(self._g3, 0, out=self._y)
        if p.modal_branch:  # + Q (c + w_0 * Q^T o_t) / a_max, before the clip
            torch.addcmul(self._c, p.mw_obs[0], self._mring_obs[self._head_obs], out=self._cnow)
            self._y.addmv_(p.q_branch, self._cnow)
        self._y.tanh_()
        if p.thin:
            torch.mv(p.qt, self._y, out=self._u[: p.qt.shape[0]])
            torch.mv(p.q_scaled, self._u[: p.qt.shape[0]], out=self._a)
        else:
            torch.mv(p.out_mv, self._y, out=self._a)
        return self._a_np
