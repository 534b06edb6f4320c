"""The policy's per-frame inference on a GPU as captured CUDA graphs (`--device cuda`).

`CudaGraphPolicy` has CompiledPolicy's interface (po4ao.actor.compiled: push_obs, act, step,
push_action, correct_action, prepare_next, reset, set_policy, history_state, load_history) and
computes the same function as FastPolicy (po4ao.actor.fastpolicy: im2col'd history, layer 1 split
into the history part H, prepared between frames, and o_t's own part on the critical path).

Per frame (`step`): o_t, c_(t-1) and the leak are written into one pinned host buffer, sent by one
non_blocking host-to-device copy, the captured critical path is replayed (o_t into the history,
z1 = H + W1_now cols(o_t), layers 2-3, tanh, the modal filter, v_t = clip(leak c_(t-1) + a_t, -1, 1)
and the DM's action v_t - leak c_(t-1)), and a_t, v_t and that action come back by one
non_blocking copy into a pinned buffer; then the stream is synchronised. The action enters the
history by a third replay once a_t is known to be finite (off the critical path). `prepare_next()`
replays the history part's graph.

Graphs capture device addresses, so every tensor they touch is allocated once: the history is
kept in recency order and shifted on the device each frame (two copies of k x 9 x n^2 floats:
microseconds on a GPU) instead of a ring whose head would move the addresses; new weights are
copied into the static weight tensors (no re-capture), unless the modal filter's shape changes.

fp32 on the device: equal to the reference to float32 rounding, provided TF32 is off for matmuls
(`torch.backends.cuda.matmul.allow_tf32`, torch's default). `capture=False` runs the same ops
eagerly, on any device (what the CPU tests run).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from po4ao.common.control.networks import Policy

from .fastpolicy import PackedPolicy, gather_tables, pack_for_engine


def cuda_device_name() -> str:
    """The first CUDA device's name, or "" where torch sees none."""
    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else ""


class CudaGraphPolicy:
    """History + split inference of one policy on a torch device (see the module's docstring).

    Per frame: `step(o_t, c_(t-1), leak, v, e)` (or `push_obs`, `act`, `push_action`), then
    optionally (between frames) `prepare_next()`.
    """

    def __init__(self, arch: dict[str, Any], policy: Policy | PackedPolicy | None = None,
                 device: str | torch.device = "cuda", capture: bool | None = None):
        """capture: replay captured CUDA graphs (default: on a CUDA device); False: the same ops eagerly."""
        self.arch = dict(arch)
        self.k = k = int(arch["history"])
        self.f = f = int(arch["filters"])
        self.n = n = int(arch["n_across"])
        self.n_act = n_act = int(arch["n_act"])
        self.device = dev = torch.device(device)
        cuda = dev.type == "cuda"
        self.capture = cuda if capture is None else bool(capture)
        if self.capture and not cuda:
            raise ValueError("CUDA graphs need a CUDA device")
        self.tf32 = bool(cuda and torch.backends.cuda.matmul.allow_tf32)
        """Whether torch lets matmuls round to TF32 (then fp32 is not the reference's to 1e-5)."""
        P = self._P = n * n
        index = np.asarray(arch["mask_index"], dtype=np.int64)
        self._index = torch.as_tensor(index)
        src, idx3 = gather_tables(n, index)

        z = lambda *shape: torch.zeros(*shape, device=dev)  # noqa: E731
        self._src = torch.as_tensor(src, device=dev)
        self._idx3 = torch.as_tensor(idx3, device=dev)
        # the history in recency order: [0] newest (o_t after push_obs, a_(t-1) before push_action)
        self._hist_obs, self._hist_act = z(k, 9, P), z(k, 9, P)
        self._shift = z(max(k - 1, 1), 9, P)
        self._ext = z(n_act + 1)  # a frame being pushed, then a zero
        # per-frame input (o_t, c_(t-1), leak) and output (a_t, v_t, the DM's action), one copy each way
        self._d_in = z(2 * n_act + 1)
        self._d_obs, self._d_c, self._d_leak = self._d_in[:n_act], self._d_in[n_act : 2 * n_act], self._d_in[2 * n_act]
        self._d_out = z(3, n_act)
        self._d_a, self._d_v, self._d_e = self._d_out[0], self._d_out[1], self._d_out[2]
        self._lc = z(n_act)
        pin = cuda and torch.cuda.is_available()
        self._h_in = torch.zeros(2 * n_act + 1, pin_memory=pin)
        self._h_out = torch.zeros(3, n_act, pin_memory=pin)
        self._h_act = torch.zeros(n_act, pin_memory=pin)
        self._in_np, self._out_np, self._act_np = self._h_in.numpy(), self._h_out.numpy(), self._h_act.numpy()
        self._a = np.zeros(n_act, np.float32)
        # work buffers (as FastPolicy's)
        self._H, self._z1, self._z2 = z(f, P), z(f, P), z(f, P)
        self._zpad = z(f, n + 2, n + 2)
        self._zpad_in = self._zpad[:, 1 : n + 1, 1 : n + 1]
        self._z1_grid = self._z1.view(f, n, n)
        s0 = self._zpad.stride(0)
        self._cols2_src = self._zpad.as_strided((f, 3, 3, n, n), (s0, n + 2, 1, n + 2, 1))
        self._cols2 = z(f, 3, 3, n, n)
        self._cols2_mat = self._cols2.view(f * 9, P)
        self._y9 = z(9 * P + 2)
        self._y9_mat = self._y9[: 9 * P].view(9, P)
        self._g3 = z(10, n_act)
        self._g3_flat = self._g3.view(-1)
        self._y = z(n_act)
        # static weights (allocated at the first set_policy; the modal filter's by its shape)
        self._w: dict[str, torch.Tensor] = {}
        self._thin: bool | None = None
        self._u: torch.Tensor | None = None

        self._stream = torch.cuda.Stream(dev) if cuda else None
        self._in_done = torch.cuda.Event() if cuda else None  # the last upload left the pinned buffers
        self._graphs: dict[str, Any] = {}
        self._ops: dict[str, Callable[[], None]] = {
            "hist_next": lambda: self._op_history(0), "hist_now": lambda: self._op_history(1),
            "push_obs": self._op_push_obs, "act": self._op_critical, "step": self._op_step,
            "push_e": self._op_push_e, "correct_e": self._op_correct_e}
        self._n_obs = self._n_acts = self._generation = 0
        self._h_key: tuple[int, int, int] | None = None
        self.packed: PackedPolicy | None = None
        if policy is not None:
            self.set_policy(policy)

    # -- the device ops (each one graph, or run eagerly) ----------------------------------------------
    def _im2col(self, vec: torch.Tensor, out: torch.Tensor) -> None:
        self._ext[: self.n_act].copy_(vec)
        torch.index_select(self._ext, 0, self._src, out=out.view(-1))

    def _shift_in(self, hist: torch.Tensor) -> None:
        if self.k > 1:  # through a buffer: overlapping copies are not allowed
            self._shift.copy_(hist[:-1])
            hist[1:].copy_(self._shift)

    def _op_push_obs(self) -> None:
        self._shift_in(self._hist_obs)
        self._im2col(self._d_obs, self._hist_obs[0])

    def _op_push_e(self) -> None:
        self._shift_in(self._hist_act)
        self._im2col(self._d_e, self._hist_act[0])

    def _op_correct_e(self) -> None:
        self._im2col(self._d_e, self._hist_act[0])

    def _op_history(self, start: int) -> None:
        """H = b1 + W1_obs @ o's from recency `start` (1: o_t is in already) + W1_act @ a's."""
        w, k, P = self._w, self.k, self._P
        if k > 1:
            torch.addmm(w["b1"], w["w_obs"], self._hist_obs[start : start + k - 1].view(9 * (k - 1), P), out=self._H)
        else:
            self._H.copy_(w["b1"].expand_as(self._H))
        self._H.addmm_(w["w_act"], self._hist_act.view(9 * k, P))

    def _op_critical(self) -> None:
        w = self._w
        torch.addmm(self._H, w["w_now"], self._hist_obs[0], out=self._z1)
        torch._C._nn.leaky_relu(self._z1_grid, 0.01, out=self._zpad_in)
        self._cols2.copy_(self._cols2_src)
        torch.addmm(w["b2_col"], w["w2"], self._cols2_mat, out=self._z2)
        torch._C._nn.leaky_relu_(self._z2, 0.01)
        torch.mm(w["w3"], self._z2, out=self._y9_mat)
        torch.index_select(self._y9, 0, self._idx3, out=self._g3_flat)
        torch.sum(self._g3, 0, out=self._y)
        self._y.tanh_()
        if self._thin:
            torch.mv(w["qt"], self._y, out=self._u)
            torch.mv(w["q_scaled"], self._u, out=self._d_a)
        else:
            torch.mv(w["out_mv"], self._y, out=self._d_a)

    def _op_step(self) -> None:
        self._op_push_obs()
        self._op_critical()
        # v_t = clip(leak c + a, -1, 1); the DM's action v_t - leak c, in float32 as rows.dm_action forms it
        torch.mul(self._d_c, self._d_leak, out=self._lc)
        torch.add(self._lc, self._d_a, out=self._d_v)
        self._d_v.clamp_(-1.0, 1.0)
        torch.sub(self._d_v, self._lc, out=self._d_e)

    def _run(self, name: str) -> None:
        g = self._graphs.get(name)
        if g is not None:
            g.replay()
        else:
            self._ops[name]()

    def _on_stream(self) -> contextlib.AbstractContextManager:
        return torch.cuda.stream(self._stream) if self._stream is not None else contextlib.nullcontext()

    def _capture_graphs(self) -> None:
        """Warm up on a side stream, then capture every op (the state is restored after the warm-up)."""
        self._graphs = {}
        state = [t.clone() for t in (self._hist_obs, self._hist_act, self._H, self._d_out)]
        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            for _ in range(3):
                for op in self._ops.values():
                    op()
        torch.cuda.current_stream(self.device).wait_stream(side)
        pool = torch.cuda.graph_pool_handle()
        graphs = {}
        for name, op in self._ops.items():
            g = torch.cuda.CUDAGraph()
            with torch.cuda.graph(g, pool=pool):
                op()
            graphs[name] = g
        torch.cuda.synchronize(self.device)
        for t, saved in zip((self._hist_obs, self._hist_act, self._H, self._d_out), state):
            t.copy_(saved)
        self._graphs = graphs

    # -- host side -----------------------------------------------------------------------------------
    def _sync(self) -> None:
        if self._stream is not None:
            self._stream.synchronize()

    def _upload_wait(self) -> None:
        """Before writing a pinned input buffer: the previous non_blocking upload has read it."""
        if self._in_done is not None:
            self._in_done.synchronize()

    def _uploaded(self) -> None:
        if self._in_done is not None:
            self._in_done.record(self._stream)

    def _send_action(self, action: np.ndarray, op: str) -> None:
        self._upload_wait()
        np.copyto(self._act_np, action)
        with self._on_stream():
            self._d_e.copy_(self._h_act, non_blocking=True)
            self._uploaded()
            self._run(op)

    def set_policy(self, policy: Policy | PackedPolicy) -> None:
        """Use this policy from the next act() on (the history is kept); its weights are copied into
        the static tensors the graphs read (captured again only if the modal filter's shape changes)."""
        p = pack_for_engine(policy, self.arch, self.f, self.k, "CudaGraphPolicy")
        src = {"w_now": p.w_now, "w_obs": p.w_obs, "w_act": p.w_act, "b1": p.b1, "w2": p.w2,
               "b2_col": p.b2_col, "w3": p.w3}
        src.update({"qt": p.qt, "q_scaled": p.q_scaled} if p.thin else {"out_mv": p.out_mv})
        layout = {name: tuple(t.shape) for name, t in src.items()}
        fresh = layout != {name: tuple(t.shape) for name, t in self._w.items()}
        with self._on_stream():
            if fresh:
                self._w = {name: torch.empty(shape, device=self.device) for name, shape in layout.items()}
                self._thin = p.thin
                self._u = torch.zeros(p.qt.shape[0], device=self.device) if p.thin else None
            for name, t in src.items():
                self._w[name].copy_(t)
            self._y9[9 * self._P + 1].fill_(p.b3)
        self._sync()
        if fresh and self.capture:
            self._capture_graphs()
        self.packed = p
        self._generation += 1
        self._h_key = None

    def reset(self) -> None:
        """Zero history (as at start-up)."""
        with self._on_stream():
            self._hist_obs.zero_()
            self._hist_act.zero_()
        self._sync()
        self._n_obs += 1
        self._n_acts += 1
        self._h_key = None

    def push_obs(self, obs: np.ndarray) -> None:
        """o_t (n_act,) enters the observation history [raw units]."""
        self._upload_wait()
        np.copyto(self._in_np[: self.n_act], obs)
        with self._on_stream():
            self._d_in.copy_(self._h_in, non_blocking=True)
            self._uploaded()
            self._run("push_obs")
        self._n_obs += 1

    def push_action(self, action: np.ndarray) -> None:
        """a_t (n_act,) as applied enters the action history [raw units]."""
        self._send_action(action, "push_e")
        self._n_acts += 1

    def correct_action(self, action: np.ndarray) -> None:
        """Replace the newest action (the DM did not take the one pushed); a prepared history part is
        invalid from now on (the next act() recomputes it) [raw units]."""
        self._send_action(action, "correct_e")
        self._n_acts += 1

    def prepare_next(self) -> bool:
        """Between frames: the next frame's history part of layer 1 (one graph replay, not waited for).
        False without a policy or when done."""
        if self.packed is None or self._h_key == (self._n_obs + 1, self._n_acts, self._generation):
            return False
        with self._on_stream():
            self._run("hist_next")
        self._h_key = (self._n_obs + 1, self._n_acts, self._generation)
        return True

    @property
    def prepared(self) -> bool:
        """Whether act() will find the history part ready."""
        return self._h_key == (self._n_obs, self._n_acts, self._generation)

    def act(self) -> np.ndarray:
        """a_t for the state whose newest observation is the last one pushed [command units] (a view
        of an internal buffer, overwritten by the next call)."""
        assert self.packed is not None, "no policy set"
        with self._on_stream():
            if not self.prepared:
                self._run("hist_now")  # o_t is in already: from o_(t-1) on
                self._h_key = (self._n_obs, self._n_acts, self._generation)
            self._run("act")
            self._h_out[0].copy_(self._d_a, non_blocking=True)
        self._sync()
        np.copyto(self._a, self._out_np[0])
        return self._a

    def step(self, obs: np.ndarray, c_prev: np.ndarray, leak: float, v_out: np.ndarray, expected: np.ndarray) -> bool:
        """The frame: push o_t; a_t (`last_action`); v_t = clip(leak c_(t-1) + a_t, -1, 1) into v_out;
        the DM's action v_t - leak c_(t-1) into `expected` and the action history (float32 (n_act,)
        each). False if a_t is not finite: then only o_t went in (push the action taken)."""
        assert self.packed is not None, "no policy set"
        n = self.n_act
        self._upload_wait()
        self._in_np[:n] = obs
        self._in_np[n : 2 * n] = c_prev
        self._in_np[2 * n] = leak
        with self._on_stream():
            self._d_in.copy_(self._h_in, non_blocking=True)
            self._uploaded()
            if self._h_key != (self._n_obs + 1, self._n_acts, self._generation):
                self._run("hist_next")  # before o_t goes in: the same H
            self._run("step")
            self._h_out.copy_(self._d_out, non_blocking=True)
        self._sync()
        self._n_obs += 1
        self._h_key = (self._n_obs, self._n_acts, self._generation)
        out = self._out_np
        np.copyto(self._a, out[0])
        np.copyto(v_out, out[1])
        np.copyto(expected, out[2])
        if not np.isfinite(self._a).all():
            return False
        with self._on_stream():
            self._run("push_e")  # the DM's action is on the device already
        self._n_acts += 1
        return True

    def last_action(self) -> np.ndarray:
        """a_t of the last act() or step() [command units] (an internal buffer)."""
        return self._a

    def load_history(self, state: torch.Tensor | np.ndarray) -> None:
        """Take a raw-unit state (1 or none, 2k, n, n) as the reference path keeps it."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float32)).reshape(2 * self.k, self._P)
        vals = s[:, self._index].to(self.device)
        with self._on_stream():
            for c in range(self.k):
                self._im2col(vals[c], self._hist_obs[c])
                self._im2col(vals[self.k + c], self._hist_act[c])
        self._sync()
        self._n_obs += 1
        self._n_acts += 1
        self._h_key = None

    def history_state(self) -> torch.Tensor:
        """The raw-unit state (1, 2k, n, n) the reference path would hold (outside-pupil cells zero), on the CPU."""
        self._sync()
        centre = 4  # tap (0, 0): the cell itself (zero outside the pupil)
        both = torch.cat([self._hist_obs[:, centre], self._hist_act[:, centre]]).cpu()
        return both.view(1, 2 * self.k, self.n, self.n)
