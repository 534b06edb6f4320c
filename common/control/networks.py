"""PO4AO's networks, built from the architecture config that travels with the weights.

Both services build them: the actor runs the policy, the learner trains policy and dynamics.

State s_t (2k channels on the DM grid, outside-pupil cells zero), in units normalised by the
warm-up standard deviations:  [o_t, o_(t-1), ..., o_(t-k+1), a_(t-1), ..., a_(t-k)].

- Policy: 3 conv layers 3x3 (F filters, leaky ReLU), output soft-clipped to +-a_max
  (a_max tanh(y / a_max)), then the modal filter F = M M^+ on the valid actuators, which keeps the
  action in the span of the controlled KL modes. F is an orthogonal projector, kept as Q (n_act x m,
  orthonormal columns spanning the m controlled modes: F = Q Q^T) and applied as two thin products:
  2 n_act m multiply-adds and n_act m numbers instead of n_act^2 (what lets ELT-size DMs fit).
- Modal branch (option `modal_branch`, off by default): beside the convolutions, a per-mode linear
  filter of the whole state, y += Q (sum_c w_c * (Q^T s_c)), with k taps on o and k on a for each of
  the m controlled modes (2k m weights; the learner starts the policy's as the warm-up's integrator
  law, the model's at zero), added before the soft clip. The convolutions
  see a 7x7-actuator neighbourhood and apply one law to every spatial frequency; the branch lets the
  policy give each pupil-wide mode its own temporal filter, as a per-mode linear predictor does. The
  dynamics gets the same branch (per member, with one more tap on the candidate action): the
  policy can only filter a mode as well as the model predicts it.
- Dynamics: an ensemble of E networks of the same kind with the candidate action a_t as one more
  input channel, predicting o_(t+1) as o_t plus a learned increment; the members run batched
  (grouped convolutions), one stack for the whole ensemble.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch
from torch import nn

ARCH_KEYS = ("kind", "n_across", "n_act", "history", "filters", "action_clip", "modal_branch")
"""What must match for weights to be loadable into a policy (checked by `same_architecture`)."""
ARCH_DEFAULTS = {"modal_branch": False}
"""Keys added to the architecture later, as older configs (without them) meant them."""


def modal_filter(modal_basis: np.ndarray, n_controlled: int) -> np.ndarray:
    """F = M M^+ (n_act, n_act): the projector onto the span of the first n_controlled modes."""
    q = modal_projection(modal_basis, n_controlled)
    return q @ q.T


def modal_projection(modal_basis: np.ndarray, n_controlled: int) -> np.ndarray:
    """Q (n_act, m), orthonormal columns spanning the first n_controlled modes (m: their rank), so
    that the modal filter M M^+ = Q Q^T (float64; a reduced QR, the columns' rank from R's diagonal)."""
    M = np.asarray(modal_basis, dtype=float)[:, :n_controlled]
    q, r = np.linalg.qr(M, mode="reduced")
    d = np.abs(np.diag(r))
    keep = d > (d.max() if d.size else 0.0) * max(M.shape) * np.finfo(float).eps
    if keep.all():
        return q
    return np.linalg.svd(M, full_matrices=False)[0][:, : int(keep.sum())]  # rank-deficient: exact span


def check_orthonormal(q: np.ndarray | torch.Tensor, tol: float = 1e-3) -> None:
    """Raise ValueError unless q's columns are orthonormal: Q^T Q x = x and |Q x| = |x| for a random x
    (O(n_act m): cheap enough for weights off the network at any DM size)."""
    q = torch.tensor(np.asarray(q, dtype=np.float64))  # a copy: arrays off the wire are read-only
    x = torch.randn(q.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    qx = q @ x
    err = max(float((q.T @ qx - x).abs().max()), abs(float(qx.norm()) - float(x.norm())) / float(x.norm()))
    if not err < tol:  # NaN fails too
        raise ValueError(f"modal_q's columns are not orthonormal (error {err:.3g} > {tol})")


def make_arch(mask: np.ndarray, history: int, filters: int, action_clip: float,
              modal_branch: bool = False) -> dict[str, Any]:
    """The policy's architecture config (a plain msgpack-able dict)."""
    mask = np.asarray(mask, dtype=bool)
    return {
        "kind": "po4ao-policy/1",
        "n_across": int(mask.shape[0]),
        "n_act": int(mask.sum()),
        "history": int(history),
        "filters": int(filters),
        "action_clip": float(action_clip),
        "modal_branch": bool(modal_branch),
        "mask_index": [int(i) for i in np.flatnonzero(mask)],
    }


def same_architecture(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """True when weights made for `a` load into a network built for `b`."""
    return all(a.get(k, ARCH_DEFAULTS.get(k)) == b.get(k, ARCH_DEFAULTS.get(k)) for k in ARCH_KEYS) and list(a.get("mask_index", [])) == list(b.get("mask_index", []))


def _conv_stack(c_in: int, filters: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, filters, 3, padding=1),
        nn.LeakyReLU(0.01),
        nn.Conv2d(filters, filters, 3, padding=1),
        nn.LeakyReLU(0.01),
        nn.Conv2d(filters, 1, 3, padding=1),
    )


class Policy(nn.Module):
    """pi_theta: normalised state (B, 2k, n, n) -> normalised action (B, n_act) in the controlled modes."""

    index: torch.Tensor
    modal_q: torch.Tensor
    obs_scale: torch.Tensor
    act_scale: torch.Tensor

    def __init__(self, arch: dict[str, Any], modal_q: np.ndarray | torch.Tensor):
        """modal_q: Q (n_act, m) of `modal_projection` (the modal filter is Q Q^T)."""
        super().__init__()
        self.arch = dict(arch)
        k, f = arch["history"], arch["filters"]
        self.net = _conv_stack(2 * k, f)
        self.a_max = float(arch["action_clip"])
        self.register_buffer("index", torch.as_tensor(arch["mask_index"], dtype=torch.long))
        self.register_buffer("modal_q", torch.tensor(np.asarray(modal_q, dtype=np.float32)).contiguous())
        self.register_buffer("obs_scale", torch.ones(()))
        self.register_buffer("act_scale", torch.ones(()))
        self.modal_w: nn.Parameter | None = None
        """The modal branch's taps (2k, m): w_c for state channel c (o_t .. o_(t-k+1), a_(t-1) .. a_(t-k))."""
        if arch.get("modal_branch", False):
            self.modal_w = nn.Parameter(torch.zeros(2 * k, self.modal_q.shape[1]))

    def forward(self, state: torch.Tensor, coeff: torch.Tensor | None = None) -> torch.Tensor:
        """coeff: the state's modal coefficients (`modal_coefficients`), where the caller has them."""
        y = self.net(state).flatten(1)[:, self.index]
        if self.modal_w is not None:
            if coeff is None:
                coeff = modal_coefficients(state, self.index, self.modal_q)
            y = y + modal_output(coeff, self.modal_q, self.modal_w)
        y = self.a_max * torch.tanh(y / self.a_max)
        return (y @ self.modal_q) @ self.modal_q.T  # y F, F = Q Q^T symmetric


def modal_coefficients(state: torch.Tensor, index: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Q^T s_c for every channel c of a state (B, C, n, n) at the valid actuators `index`: (B, C, m)."""
    b, c = state.shape[:2]
    s = state.permute(0, 2, 3, 1).reshape(b, -1, c)[:, index]  # (B, n_act, C): a view of channels-last memory
    return s.transpose(1, 2) @ q.to(s.dtype)


def modal_output(coeff: torch.Tensor, q: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Q (sum_c w_c * coeff_c), Q (n_act, m), coefficients (B, C, m): (B, n_act) for taps w (C, m),
    (E, B, n_act) for E members' taps w (E, C, m)."""
    w = w.to(coeff.dtype)
    summed = (coeff * w).sum(1) if w.dim() == 2 else (coeff.unsqueeze(0) * w.unsqueeze(1)).sum(2)  # (B | E B, m)
    return summed @ q.T.to(coeff.dtype)


class Dynamics(nn.Module):
    """p_omega: (normalised state, normalised action (B, n_act)) -> predicted o_(t+1), (E, B, n_act).

    The E members run batched, as one stack: layer 1 is one conv with E F outputs (the members share
    its input), layers 2 and 3 are grouped convs (groups=E). Member e owns output channels
    e F .. (e + 1) F - 1 of layers 1-2 and channel e of layer 3; its weights are those of a
    separate `_conv_stack` (`member`, `load_members`), initialised alike (same fan-in per member).
    """

    index: torch.Tensor
    modal_q: torch.Tensor

    def __init__(self, arch: dict[str, Any], ensemble: int, modal_q: np.ndarray | torch.Tensor | None = None):
        """modal_q: Q (n_act, m), needed with the modal branch (arch "modal_branch")."""
        super().__init__()
        k, f = arch["history"], arch["filters"]
        if ensemble < 1:
            raise ValueError(f"the dynamics ensemble needs >= 1 member, not {ensemble}")
        self.n_across, self.ensemble, self.filters = arch["n_across"], int(ensemble), int(f)
        e = self.ensemble
        self.net = nn.Sequential(
            nn.Conv2d(2 * k + 1, e * f, 3, padding=1),
            nn.LeakyReLU(0.01),
            nn.Conv2d(e * f, e * f, 3, padding=1, groups=e),
            nn.LeakyReLU(0.01),
            nn.Conv2d(e * f, e, 3, padding=1, groups=e),
        )
        self.register_buffer("index", torch.as_tensor(arch["mask_index"], dtype=torch.long))
        self.modal_w: nn.Parameter | None = None
        """The modal branch's taps (E, 2k + 1, m): member e, state channel c (the action last)."""
        if arch.get("modal_branch", False):
            if modal_q is None:
                raise ValueError("the modal branch needs the modal factor modal_q")
            self.register_buffer("modal_q", torch.tensor(np.asarray(modal_q, dtype=np.float32)).contiguous())
            self.modal_w = nn.Parameter(torch.zeros(e, 2 * k + 1, self.modal_q.shape[1]))

    def forward(self, state: torch.Tensor, action: torch.Tensor, coeff: torch.Tensor | None = None) -> torch.Tensor:
        """coeff: the state's modal coefficients (`modal_coefficients`), where the caller has them."""
        a = to_grid(action.to(state.dtype), self.index, self.n_across).unsqueeze(1)
        if state.is_contiguous(memory_format=torch.channels_last):  # stay channels-last (the faster conv layout)
            x = torch.cat([state.permute(0, 2, 3, 1), a.permute(0, 2, 3, 1)], dim=3).permute(0, 3, 1, 2)
        else:
            x = torch.cat([state, a], dim=1)
        o_t = state[:, 0].flatten(1)[:, self.index]
        y = self.net(x).flatten(2)[:, :, self.index].transpose(0, 1)  # (E, B, n_act)
        if self.modal_w is not None:
            if coeff is None:
                coeff = modal_coefficients(state, self.index, self.modal_q)
            coeff = torch.cat([coeff, (action.to(coeff.dtype) @ self.modal_q.to(coeff.dtype)).unsqueeze(1)], dim=1)
            y = y + modal_output(coeff, self.modal_q, self.modal_w)
        return o_t.unsqueeze(0) + y

    def _slices(self, e: int) -> list[slice]:
        f = self.filters
        return [slice(e * f, (e + 1) * f), slice(e * f, (e + 1) * f), slice(e, e + 1)]

    def member(self, e: int) -> nn.Sequential:
        """Member e as a separate `_conv_stack` (a copy of its weights)."""
        first = cast(nn.Conv2d, self.net[0])
        out = _conv_stack(first.in_channels, self.filters).to(first.weight.device)
        with torch.no_grad():
            for (w, b), (mw, mb), s in zip(_layers(out), _layers(self.net), self._slices(e)):
                w.copy_(mw[s])
                b.copy_(mb[s])
        return out

    def load_members(self, members: list[nn.Sequential]) -> None:
        """Take the weights of E separate `_conv_stack`s (member e from members[e])."""
        if len(members) != self.ensemble:
            raise ValueError(f"{len(members)} members for an ensemble of {self.ensemble}")
        with torch.no_grad():
            for e, m in enumerate(members):
                for (w, b), (mw, mb), s in zip(_layers(m), _layers(self.net), self._slices(e)):
                    mw[s].copy_(w)
                    mb[s].copy_(b)


def _layers(stack: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight, bias) of each convolution of a `_conv_stack` (or the ensemble's stack), in order."""
    out = []
    for m in list(stack)[::2]:
        conv = cast(nn.Conv2d, m)
        assert conv.bias is not None  # every convolution of the stacks has one
        out.append((conv.weight, conv.bias))
    return out


def to_grid(values: torch.Tensor, index: torch.Tensor, n_across: int) -> torch.Tensor:
    """(..., n_act) -> (..., n, n) with zeros outside the valid actuators."""
    out = values.new_zeros(values.shape[:-1] + (n_across * n_across,))
    out[..., index] = values
    return out.reshape(values.shape[:-1] + (n_across, n_across))


def policy_tensors(policy: Policy) -> dict[str, np.ndarray]:
    """The policy's parameters and buffers as named float32 arrays (what PolicyWeights carries)."""
    return {k: v.detach().cpu().to(torch.float32).numpy() for k, v in policy.state_dict().items() if k != "index"}


def load_policy(arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Policy:
    """Build a policy from an architecture config and named arrays (raises ValueError on a mismatch)."""
    n_act = arch["n_act"]
    q = tensors.get("modal_q")
    if q is None or np.ndim(q) != 2 or np.shape(q)[0] != n_act or not 1 <= np.shape(q)[1] <= n_act:
        raise ValueError("policy weights lack a (n_act, m) modal_q, m <= n_act")
    check_orthonormal(q)
    policy = Policy(arch, np.asarray(q))
    state = {k: torch.as_tensor(np.array(v)) for k, v in tensors.items()}
    state["index"] = policy.index
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(f"policy weights do not match the architecture: {exc}") from None
    if missing or unexpected:
        raise ValueError(f"policy weights do not match the architecture (missing {missing}, unexpected {unexpected})")
    return policy
