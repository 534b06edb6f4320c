"""Controllers behind one small interface: `step(obs) -> action a_t`.

The runner forms v_t = clip(leak v_(t-1) + a_t), v_(t-1) the DM's command, and records the DM's
action (`po4ao.actor.rows`); it corrects the history's last action when the DM did not take the
command as sent (`correct_action`). The
integrator is the plant's law (po4ao.common.control.integrator); PO4AO keeps history ring buffers on the DM
grid and runs the policy with one torch thread, in inference mode, on preallocated tensors.

PO4AOController has three paths computing the same function (po4ao.actor.inference chooses):
the compiled one (`po4ao.actor.compiled`: the C++ kernel, one call on the critical path, o_t in ->
v_t out, and one between frames), the Python fast one (`po4ao.actor.fastpolicy`: im2col'd history
rings, the first layer's history part computed between frames by `prepare_next()`, GEMMs on
preallocated buffers; the fallback where the kernel is not built) and the reference one
(`fast=False`: the whole state shifted every frame and `Policy.forward` on it), kept for tests.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from po4ao.common.control.integrator import integrator_action
from po4ao.common.control.networks import Policy, load_policy, same_architecture

from .compiled import CompiledPolicy
from .cuda_graph import CudaGraphPolicy
from .fastpolicy import FastPolicy, PackedPolicy, modal_filter_thin
from .inference import InferencePath, choose


class IntegratorController:
    """The integrator's action a_t = -g o_t (`po4ao.common.control.integrator`; the runner applies
    the leaky command law v_t = clip(leak v_(t-1) + a_t))."""

    name = "integrator"

    def __init__(self, gain: float):
        self.gain = gain

    def step(self, obs: np.ndarray) -> np.ndarray:
        return integrator_action(obs, self.gain)


class PO4AOController:
    """The learned policy a_t = pi_theta(s_t), with the state kept as ring buffers on the DM grid.

    The history is fed every frame (`push`), whoever controls, so the policy can take over at any
    episode boundary with a full, true history.
    """

    name = "po4ao"

    def __init__(self, arch: dict[str, Any], fast: bool = True, winograd: bool = False,
                 path: InferencePath | None = None):
        """path: the inference path (default: compiled where built, fp32; the actor's --precision auto
        picks bf16 where native); fast=False or path.kind == "reference": the reference path."""
        self.arch = dict(arch)
        self.path = path or choose("python" if winograd else "auto", "fp32")
        if self.path.kind == "reference":
            fast = False
        if self.arch.get("modal_branch") and self.path.kind in ("compiled", "cuda"):
            self.path = InferencePath("python", "fp32", f"the {self.path.kind} path has no modal branch (option modal_branch)")
        self.k = arch["history"]
        n = arch["n_across"]
        self.index = torch.as_tensor(arch["mask_index"], dtype=torch.long)
        self.policy: Policy | None = None
        self.version = 0
        self.trained_on = -1
        """The policy's PolicyWeights.trained_on_episode (-1: none or unknown) [-]."""
        self.fast = bool(fast)
        self.winograd = bool(winograd)
        # fast path: im2col'd history rings + split inference (compiled, or po4ao.actor.fastpolicy)
        self._fast: FastPolicy | CompiledPolicy | CudaGraphPolicy | None = self._make_fast() if self.fast else None
        # reference path: the state as one (1, 2k, n, n) tensor, shifted every frame
        self._state = torch.zeros(1, 2 * self.k, n, n)  # raw units; scaled at inference
        self._flat = self._state.view(1, 2 * self.k, n * n)
        self._scaled = torch.zeros_like(self._state)
        self._obs = torch.zeros(arch["n_act"])

    def _make_fast(self) -> FastPolicy | CompiledPolicy | CudaGraphPolicy:
        if self.path.kind == "compiled":
            return CompiledPolicy(self.arch, bf16=self.path.precision == "bf16")
        if self.path.kind == "cuda":
            return CudaGraphPolicy(self.arch, device="cuda")
        return FastPolicy(self.arch, winograd=self.winograd)

    @property
    def fused(self) -> bool:
        """Whether `step_command` serves a frame in one call (the compiled and the CUDA paths)."""
        return isinstance(self._fast, (CompiledPolicy, CudaGraphPolicy))

    def describe(self, n_modes: int | None = None) -> str:
        """The path that runs, e.g. "compiled C++ (fp32, no native bf16 on this CPU), modal filter
        dense 241x241" (the filter's form from the installed policy, else from n_modes)."""
        if not self.fast:
            return InferencePath("reference", "fp32", "asked for").describe()
        p = self._fast.packed if self._fast is not None else None
        n_act = int(self.arch["n_act"])
        modal = p.modal if p is not None else "" if n_modes is None else (
            f"modal filter thin {n_act}x{n_modes} + {n_modes}x{n_act}" if modal_filter_thin(n_act, n_modes)
            else f"modal filter dense {n_act}x{n_act}")
        return self.path.describe(modal)

    def prepare(self, arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Policy | None:
        """Build a policy from weights (milliseconds: off the per-frame path); None if of another architecture."""
        if not same_architecture(arch, self.arch):
            return None
        policy = load_policy(arch, tensors)
        policy.eval()
        if self.fast:
            policy.fast_pack = PackedPolicy(policy)  # the fast path's layout, built here too
        return policy

    def install(self, policy: Policy, version: int, trained_on: int = -1) -> bool:
        """Swap in a prepared policy if it is newer (microseconds: done at an episode boundary)."""
        if version <= self.version:
            return False
        self.policy = policy
        self.trained_on = int(trained_on)
        self._inv_obs = 1.0 / float(policy.obs_scale)
        self._inv_act = 1.0 / float(policy.act_scale)
        self._act_scale = float(policy.act_scale)
        if self._fast is not None:
            self._fast.set_policy(getattr(policy, "fast_pack", None) or PackedPolicy(policy))
        self.version = version
        return True

    def load(self, arch: dict[str, Any], tensors: dict[str, np.ndarray], version: int, trained_on: int = -1) -> bool:
        """prepare + install: take weights if newer and of the same architecture."""
        policy = self.prepare(arch, tensors) if version > self.version else None
        return policy is not None and self.install(policy, version, trained_on)

    def set_fast(self, fast: bool) -> None:
        """Switch between the fast path and the reference path, carrying the history over."""
        fast = bool(fast)
        if fast == self.fast:
            return
        if fast:
            self._fast = self._make_fast()
            self._fast.load_history(self._state)
            if self.policy is not None:
                self._fast.set_policy(getattr(self.policy, "fast_pack", None) or PackedPolicy(self.policy))
        else:
            assert self._fast is not None
            self._state.copy_(self._fast.history_state())
            self._fast = None
        self.fast = fast

    def reset_history(self) -> None:
        """Zero history (as at start-up)."""
        self._state.zero_()
        if self._fast is not None:
            self._fast.reset()

    def push_obs(self, obs: np.ndarray) -> None:
        """o_t enters the history (channels 0..k-1 shift by one)."""
        if self._fast is not None:
            self._fast.push_obs(obs)
            return
        k = self.k
        self._state[0, 1:k] = self._state[0, 0 : k - 1].clone()
        self._obs.copy_(torch.from_numpy(np.asarray(obs, dtype=np.float32)))
        self._flat[0, 0].index_copy_(0, self.index, self._obs)

    def push_action(self, action: np.ndarray) -> None:
        """a_t (as applied) enters the history (channels k..2k-1 shift by one)."""
        if self._fast is not None:
            self._fast.push_action(action)
            return
        k = self.k
        self._state[0, k + 1 : 2 * k] = self._state[0, k : 2 * k - 1].clone()
        self._flat[0, k].index_copy_(0, self.index, torch.from_numpy(np.asarray(action, dtype=np.float32)))

    def correct_action(self, action: np.ndarray) -> None:
        """The newest action in the history was not the DM's (a held or safe frame): replace it, in
        place (no shift). Whatever was prepared from it is recomputed by the next step."""
        if self._fast is not None:
            self._fast.correct_action(action)
            return
        self._flat[0, self.k].index_copy_(0, self.index, torch.from_numpy(np.asarray(action, dtype=np.float32)))

    def prepare_next(self) -> bool:
        """Between frames (after push_action): precompute the next frame's history part of the
        policy's first layer. Optional: step() does it itself when it was not called. True if done."""
        if self._fast is None or self.policy is None:
            return False
        with torch.inference_mode():
            return self._fast.prepare_next()

    def history_state(self) -> torch.Tensor:
        """The raw-unit state (1, 2k, n, n): [o_t .. o_(t-k+1), a_(t-1) .. a_(t-k)]."""
        return self._fast.history_state() if self._fast is not None else self._state.clone()

    def step(self, obs: np.ndarray) -> np.ndarray:
        """The policy's action for the current state (push_obs(o_t) first) [command units]."""
        assert self.policy is not None, "no policy loaded"
        if self._fast is not None:
            with torch.inference_mode():
                return self._fast.act().astype(float)
        return self.reference_step()

    def step_command(self, obs: np.ndarray, c_prev: np.ndarray, leak: float, v_out: np.ndarray,
                     expected: np.ndarray) -> bool:
        """The compiled path's whole frame in one call (`fused` only; do not push_obs first): o_t
        into the history, v_t = clip(leak c_(t-1) + a_t, -1, 1) into v_out, the DM's action
        v_t - leak c_(t-1) into `expected` and the history. False if a_t is not finite (then only
        o_t went in). a_t: `last_action()` [command units, float32 (n_act,) each]."""
        assert self.policy is not None and self.fused
        return self._fast.step(obs, c_prev, leak, v_out, expected)  # type: ignore[union-attr]  # fused: a compiled or CUDA engine

    def last_action(self) -> np.ndarray:
        """a_t of the last step_command (an internal buffer) [command units]."""
        assert self.fused
        return self._fast.last_action()  # type: ignore[union-attr]  # fused: a compiled or CUDA engine

    def reference_step(self) -> np.ndarray:
        """The reference path: Policy.forward on the whole scaled state [command units]."""
        assert self.policy is not None, "no policy loaded"
        with torch.inference_mode():
            k = self.k
            state = self._state if self._fast is None else self._fast.history_state()
            self._scaled[:, :k] = state[:, :k] * self._inv_obs
            self._scaled[:, k:] = state[:, k:] * self._inv_act
            a = self.policy(self._scaled)[0]
        return a.numpy().astype(float) * self._act_scale
