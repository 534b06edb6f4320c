"""Controllers behind one small interface: `step(obs, previous_command) -> action a_t`.

The runner forms v_t = clip(leak v_(t-1) + a_t) and records the action actually applied. The
integrator is the plant's law (po4ao.common.integrator); PO4AO keeps history ring buffers on the DM
grid and runs the policy with one torch thread, in inference mode, on preallocated tensors.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from po4ao.common.networks import Policy, load_policy, same_architecture


class IntegratorController:
    """a_t = -g o_t (the leak is applied by the runner: v_t = leak v_(t-1) + a_t)."""

    name = "integrator"

    def __init__(self, gain: float):
        self.gain = gain

    def step(self, obs: np.ndarray) -> np.ndarray:
        return -self.gain * obs


class PO4AOController:
    """The learned policy a_t = pi_theta(s_t), with the state kept as ring buffers on the DM grid.

    The history is fed every frame (`push`), whoever controls, so the policy can take over at any
    episode boundary with a full, true history.
    """

    name = "po4ao"

    def __init__(self, arch: dict[str, Any]):
        self.arch = dict(arch)
        self.k = arch["history"]
        n = arch["n_across"]
        self.index = torch.as_tensor(arch["mask_index"], dtype=torch.long)
        self._state = torch.zeros(1, 2 * self.k, n, n)  # raw units; scaled at inference
        self._flat = self._state.view(1, 2 * self.k, n * n)
        self._scaled = torch.zeros_like(self._state)
        self._obs = torch.zeros(arch["n_act"])
        self.policy: Policy | None = None
        self.version = 0

    def prepare(self, arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Policy | None:
        """Build a policy from weights (milliseconds: off the per-frame path); None if of another architecture."""
        if not same_architecture(arch, self.arch):
            return None
        policy = load_policy(arch, tensors)
        policy.eval()
        return policy

    def install(self, policy: Policy, version: int) -> bool:
        """Swap in a prepared policy if it is newer (microseconds: done at an episode boundary)."""
        if version <= self.version:
            return False
        self.policy = policy
        self._inv_obs = 1.0 / float(policy.obs_scale)
        self._inv_act = 1.0 / float(policy.act_scale)
        self._act_scale = float(policy.act_scale)
        self.version = version
        return True

    def load(self, arch: dict[str, Any], tensors: dict[str, np.ndarray], version: int) -> bool:
        """prepare + install: take weights if newer and of the same architecture."""
        policy = self.prepare(arch, tensors) if version > self.version else None
        return policy is not None and self.install(policy, version)

    def push_obs(self, obs: np.ndarray) -> None:
        """o_t enters the history (channels 0..k-1 shift by one)."""
        k = self.k
        self._state[0, 1:k] = self._state[0, 0 : k - 1].clone()
        self._obs.copy_(torch.from_numpy(np.asarray(obs, dtype=np.float32)))
        self._flat[0, 0].index_copy_(0, self.index, self._obs)

    def push_action(self, action: np.ndarray) -> None:
        """a_t (as applied) enters the history (channels k..2k-1 shift by one)."""
        k = self.k
        self._state[0, k + 1 : 2 * k] = self._state[0, k : 2 * k - 1].clone()
        self._flat[0, k].index_copy_(0, self.index, torch.from_numpy(np.asarray(action, dtype=np.float32)))

    def step(self, obs: np.ndarray) -> np.ndarray:
        """The policy's action for the current state (push_obs(o_t) first) [command units]."""
        assert self.policy is not None, "no policy loaded"
        with torch.inference_mode():
            k = self.k
            self._scaled[:, :k] = self._state[:, :k] * self._inv_obs
            self._scaled[:, k:] = self._state[:, k:] * self._inv_act
            a = self.policy(self._scaled)[0]
        return a.numpy().astype(float) * self._act_scale
