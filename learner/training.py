"""PO4AO training, top to bottom: replay -> dynamics ensemble (MSE) -> policy (H-step model rollouts).

Windows are k + 2 consecutive frames t-k .. t+1 of one episode: the state s_t needs o_(t-k+1..t) and
a_(t-k..t-1); the dynamics also needs the candidate a_t and the target o_(t+1).

- dynamics: minimise mean (p_omega(s_t, a_t) - o_(t+1))^2 over every ensemble member;
- policy: from sampled s_t, roll the policy and the frozen dynamics (ensemble mean) H steps and
  minimise sum_h mean(o~_(t+h+1)^2) + lambda mean(a_(t+h)^2); backpropagate through the dynamics;
- everything in units normalised by the warm-up standard deviations of o and a (fixed once warm-up
  ends; they travel with the policy weights);
- Adam, gradient-norm clipping; after warm-up, `pretrain_cycles` cycles run before the first policy
  version (each call of `train_cycle` is one cycle, so a service can stop between them).

Options under trial (`PO4AOConfig.bootstrap` .. `policy_lr_after_pretrain`; all off by default, and
off the algorithm above is bit for bit what it was; their draws come from `option_rng`, not `rng`):

- bootstrap: member e's dynamics loss is over its own resample (with replacement) of the step's
  batch, an (E, B) index into the one batched forward's predictions (an online bootstrap, PETS);
- rollout_member: "random" takes each sample's next state from a member drawn per sample and step
  (PETS TS-1); "mean-penalty" adds disagreement_penalty x the members' variance to the loss;
- policy_ema: the published weights are an exponential moving average of the raw ones (Polyak),
  updated every policy step; policy_lr_after_pretrain: the policy's lr after pre-training.

Speed (the algorithm is unchanged by any of it): the ensemble runs batched (`Dynamics`); states are
channels-last (the layout oneDNN's convolutions run fastest in on the CPU), built by one gather
into preallocated buffers, and the rollout shifts them in that layout; with precision "bf16" the
forward passes run under bf16 autocast (master weights, optimiser and losses fp32).
"""

from __future__ import annotations

import contextlib
import copy
import time
from typing import Any

import numpy as np
import torch

from po4ao.common.config import PO4AOConfig
from po4ao.common.control.networks import (
    Dynamics,
    Policy,
    make_arch,
    modal_coefficients,
    modal_projection,
    policy_tensors,
    same_architecture,
    to_grid,
)

from .precision import resolve_precision
from .replay import Replay, WindowCounts


class Trainer:
    def __init__(
        self,
        hp: PO4AOConfig,
        mask: np.ndarray,
        modal_basis: np.ndarray,
        n_controlled: int,
        leak: float,
        device: str = "cpu",
        seed: int | None = None,
        precision: str = "fp32",
    ):
        """precision: "fp32", "bf16" (autocast) or "auto" (bf16 where native: `resolve_precision`)."""
        self.hp = hp
        self.leak = leak
        self.device = torch.device(device)
        seed = hp.seed if seed is None else seed
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.arch = make_arch(mask, hp.history, hp.filters, hp.action_clip, hp.modal_branch)
        q = modal_projection(modal_basis, n_controlled)
        self.policy = Policy(self.arch, q).to(self.device)
        self.dynamics = Dynamics(self.arch, hp.ensemble, q).to(self.device)
        self.precision, self.precision_why = resolve_precision(precision, self.device.type)
        self.policy.to(memory_format=torch.channels_last)
        self.dynamics.to(memory_format=torch.channels_last)
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=hp.learning_rate)
        self.dynamics_opt = torch.optim.Adam(self.dynamics.parameters(), lr=hp.learning_rate)
        self.replay = Replay(hp.replay_episodes, hp.history + 2)
        self.option_rng = np.random.default_rng([seed, 1])
        """The options' draws (bootstrap indices, rollout members): `rng`'s stream stays the one without them."""
        self.policy_ema: Policy | None = copy.deepcopy(self.policy).requires_grad_(False) if hp.policy_ema > 0 else None
        """The published policy when policy_ema > 0: beta ema + (1 - beta) theta after every policy step."""
        self.last_rollout_members: list[torch.Tensor] = []
        """rollout_member "random": the member index (B,) each step of the last rollout took its next state from."""
        self.version = 0
        self.trained_on_episode = -1
        """The newest actor episode in the replay at the start of the cycle that made `version` (-1: none)."""
        self.cycles = 0
        self.scales_set = False
        self._index = self.policy.index
        self._n = self.arch["n_across"]
        self._buffers: dict[str, Any] = {}

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # -- data --------------------------------------------------------------------------------------
    def add_episode(self, obs: np.ndarray, actions: np.ndarray, warmup: bool, *, frames: np.ndarray | None = None,
                    flags: np.ndarray | None = None, episode: int = -1) -> WindowCounts:
        """Add one episode (ReplayChunk rows: `Replay.add`); returns its valid and rejected window
        counts. Raises ValueError when it is shorter than a training window (k + 2 frames)."""
        if len(obs) < self.hp.history + 2:
            raise ValueError(f"episode of {len(obs)} frames is shorter than a training window ({self.hp.history + 2})")
        return self.replay.add(obs, actions, warmup, frames=frames, flags=flags, episode=episode)

    @property
    def warmup_done(self) -> bool:
        """All warm-up episodes are in, or (some were lost or came before this learner started) at least
        one is and the actor has moved on to policy episodes. Only episodes holding a valid training
        window count (one the DM spent held or in safe mode teaches nothing)."""
        n = sum(1 for e in self.replay.warmup if len(e.starts))
        return n >= self.hp.warmup_episodes or (n >= 1 and len(self.replay.policy) >= 1)

    def _set_scales(self) -> None:
        obs, act = self.replay.warmup_rows()  # the rows of valid windows only: what training sees
        self.policy.obs_scale.fill_(float(obs.std()) or 1.0)
        self.policy.act_scale.fill_(float(act.std()) or 1.0)
        if self.policy.modal_w is not None:
            self._start_modal_branch(obs, act)
        if self.policy_ema is not None:
            self.published_policy()  # the average's buffers are the raw policy's

    def _start_modal_branch(self, obs: np.ndarray, act: np.ndarray) -> None:
        """The policy's modal branch starts as the warm-up's control law: a_t = -g o_t, g the gain
        least squares fits to the warm-up rows (the integrator's, the exploration noise being
        independent of o_t), in normalised units on the o_t tap of every mode."""
        o, a = np.asarray(obs, np.float64), np.asarray(act, np.float64)
        g = -float(np.sum(o * a) / np.sum(o * o)) if np.sum(o * o) > 0 else 0.0
        scale = float(self.policy.obs_scale) / float(self.policy.act_scale)
        with torch.no_grad():
            self.policy.modal_w.zero_()
            self.policy.modal_w[0].fill_(-g * scale)
            if self.policy_ema is not None and self.policy_ema.modal_w is not None:
                self.policy_ema.modal_w.copy_(self.policy.modal_w)

    def _batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(state s_t, action a_t, target o_(t+1)), normalised, from windows of k + 2 frames.

        The state is channels-last, filled in place into a buffer the next call reuses (the same
        rows `state_from_rows` takes, gridded as `to_grid` does: a test holds them equal)."""
        k, B, n = self.hp.history, self.hp.batch_size, self._n
        b = self._buffers
        if not b:
            n_act = len(self._index)
            b["o"] = np.empty((B, k + 2, n_act), np.float32)
            b["a"] = np.empty((B, k + 2, n_act), np.float32)
            # state channels: o_t .. o_(t-k+1) (rows k .. 1), then a_(t-1) .. a_(t-k) (rows k-1 .. 0)
            b["o_rows"] = torch.arange(k, 0, -1, device=self.device)
            b["a_rows"] = torch.arange(k - 1, -1, -1, device=self.device)
            b["grid"] = torch.zeros(B, n * n, 2 * k, device=self.device)  # cells outside the pupil stay 0
        o_np, a_np = self.replay.sample(B, self.rng, self.hp.warmup_share, out=(b["o"], b["a"]))
        o = torch.from_numpy(o_np).to(self.device, non_blocking=True)
        a = torch.from_numpy(a_np).to(self.device, non_blocking=True)
        inv_o, inv_a = 1.0 / self.policy.obs_scale, 1.0 / self.policy.act_scale
        grid = b["grid"]
        grid[:, :, :k].index_copy_(1, self._index, o.index_select(1, b["o_rows"]).transpose(1, 2) * inv_o)
        grid[:, :, k:].index_copy_(1, self._index, a.index_select(1, b["a_rows"]).transpose(1, 2) * inv_a)
        state = grid.view(B, n, n, 2 * k).permute(0, 3, 1, 2)
        return state, a[:, k] * inv_a, o[:, k + 1] * inv_o

    # -- the two losses ------------------------------------------------------------------------------
    def bootstrap_index(self, batch: int) -> torch.Tensor:
        """(E, batch) window indices drawn with replacement: member e's bootstrap resample of a batch."""
        draw = self.option_rng.integers(batch, size=(self.dynamics.ensemble, batch))
        return torch.from_numpy(draw).to(self.device)

    def dynamics_loss(self, state: torch.Tensor, action: torch.Tensor, target: torch.Tensor,
                      index: torch.Tensor | None = None) -> torch.Tensor:
        """mean (p_omega(s_t, a_t) - o_(t+1))^2 over members, windows and actuators; with index (E, B),
        member e's part is over the windows index[e] only (repeats count), from one batched forward."""
        with self._autocast():
            pred = self.dynamics(state, action, self._coefficients(state))
        if index is None:
            return ((pred.float() - target) ** 2).mean()
        err = ((pred.float() - target) ** 2).mean(2)  # (E, B): every member on every window
        return err.gather(1, index).mean()

    def _dynamics_step(self) -> float:
        state, action, target = self._batch()
        index = self.bootstrap_index(target.shape[0]) if self.hp.bootstrap else None
        loss = self.dynamics_loss(state, action, target, index)
        self.dynamics_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.dynamics.parameters(), self.hp.grad_clip)
        self.dynamics_opt.step()
        return float(loss.detach())

    def rollout_loss(self, state: torch.Tensor) -> torch.Tensor:
        """sum over the horizon of mean(o~^2) + lambda mean(a^2), next state = ensemble mean (or as
        `rollout_member` says: `_next_obs`).

        The state is shifted as (B, n*n, 2k) cell rows (a channels-last state's own memory): the
        new o and a enter at channels 0 and k, the oldest of each drops out."""
        k, lam, n, H = self.hp.history, self.hp.action_penalty, self._n, self.hp.horizon
        B = state.shape[0]
        rows = state.permute(0, 2, 3, 1).reshape(B, n * n, 2 * k)  # a view when channels-last
        loss = state.new_zeros((), dtype=torch.float32)
        self.last_rollout_members = []
        with self._autocast():  # one context for the whole rollout: the weights are cast once, not per step
            coeff = self._coefficients(state)
            for h in range(H):
                s = rows.view(B, n, n, 2 * k).permute(0, 3, 1, 2)
                a = self.policy(s, coeff).float()
                o_next, penalty = self._next_obs(self.dynamics(s, a, coeff).float())
                loss = loss + (o_next**2).mean() + lam * (a**2).mean()
                if penalty is not None:
                    loss = loss + penalty
                if h + 1 < H:  # the last step's next state is never used
                    rows = torch.cat([to_grid(o_next, self._index, n).view(B, n * n, 1), rows[:, :, : k - 1],
                                      to_grid(a, self._index, n).view(B, n * n, 1), rows[:, :, k : 2 * k - 1]], dim=2)
                    if coeff is not None:  # the same shift, in modal coefficients: two thin products, not 2k
                        q = self.policy.modal_q.to(coeff.dtype)
                        coeff = torch.cat([(o_next.to(q.dtype) @ q).unsqueeze(1), coeff[:, : k - 1],
                                           (a.to(q.dtype) @ q).unsqueeze(1), coeff[:, k : 2 * k - 1]], dim=1)
        return loss

    def _coefficients(self, state: torch.Tensor) -> torch.Tensor | None:
        """The state's modal coefficients (B, 2k, m) with the modal branch (computed once per batch and
        shifted through the rollout like the state), else None."""
        if self.policy.modal_w is None:
            return None
        return modal_coefficients(state, self._index, self.policy.modal_q)

    def _next_obs(self, pred: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The rollout's o~_(t+h+1) (B, n_act) from the members' predictions (E, B, n_act), and the
        loss term it adds (None: none). "random": sample b takes member m_b, drawn per sample and per
        step (PETS TS-1: the batched forward computes every member anyway, and no member can be
        exploited on a whole batch); "mean-penalty": the mean, plus the disagreement penalty x the
        members' variance (mean over samples and actuators)."""
        mode = self.hp.rollout_member
        if mode == "random":
            members = torch.from_numpy(self.option_rng.integers(pred.shape[0], size=pred.shape[1])).to(pred.device)
            self.last_rollout_members.append(members)
            return pred[members, torch.arange(pred.shape[1], device=pred.device)], None
        o_next = pred.mean(0)
        if mode == "mean-penalty":
            return o_next, self.hp.disagreement_penalty * pred.var(0, unbiased=False).mean()
        return o_next, None

    def _policy_step(self) -> float:
        state, _, _ = self._batch()
        self.dynamics.requires_grad_(False)  # frozen: gradients flow through it into theta only
        try:
            loss = self.rollout_loss(state)
            self.policy_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.hp.grad_clip)
            self.policy_opt.step()
            if self.policy_ema is not None:
                self.update_ema()
        finally:
            self.dynamics.requires_grad_(True)
        return float(loss.detach())

    def update_ema(self) -> None:
        """One step of the policy-weight average: ema <- beta ema + (1 - beta) theta (parameters only;
        the buffers, the warm-up scales and the modal filter, are the raw policy's: `published_policy`)."""
        beta = self.hp.policy_ema
        if self.policy_ema is None:
            raise RuntimeError("update_ema without an average (po4ao.policy_ema = 0)")
        with torch.no_grad():
            for pe, p in zip(self.policy_ema.parameters(), self.policy.parameters()):
                pe.lerp_(p, 1.0 - beta)

    def published_policy(self) -> Policy:
        """The policy PolicyWeights carry: the average when policy_ema > 0, else the raw weights."""
        if self.policy_ema is None:
            return self.policy
        with torch.no_grad():
            for be, b in zip(self.policy_ema.buffers(), self.policy.buffers()):
                be.copy_(b)
        return self.policy_ema

    # -- a cycle -------------------------------------------------------------------------------------
    @property
    def pretraining(self) -> bool:
        """True until `pretrain_cycles` cycles have run after warm-up (no policy version before)."""
        return self.cycles < self.hp.pretrain_cycles

    @property
    def policy_lr(self) -> float:
        """The policy's learning rate in the next cycle: policy_lr_after_pretrain (if > 0) once pre-training is over."""
        after = self.hp.policy_lr_after_pretrain
        return after if after > 0 and not self.pretraining else self.hp.learning_rate

    def train_cycle(self) -> dict[str, float]:
        """One training cycle; the policy version increases once pre-training is over."""
        if not self.warmup_done:
            raise RuntimeError(f"warm-up not done: {len(self.replay.warmup)} of {self.hp.warmup_episodes} episodes "
                               "(with a valid training window)")
        t0 = time.perf_counter()
        newest = self.replay.newest_episode  # what this cycle's version is trained on
        if not self.scales_set:
            self._set_scales()
            self.scales_set = True
        d_losses = [self._dynamics_step() for _ in range(self.hp.dynamics_steps)]
        if self.hp.policy_lr_after_pretrain > 0:
            for group in self.policy_opt.param_groups:
                group["lr"] = self.policy_lr
        p_losses = [self._policy_step() for _ in range(self.hp.policy_steps)]
        self.cycles += 1
        if not self.pretraining:
            self.version += 1
            self.trained_on_episode = newest
        return {
            "dynamics_loss": float(np.mean(d_losses)) if d_losses else float("nan"),
            "policy_loss": float(np.mean(p_losses)) if p_losses else float("nan"),
            "cycle_s": time.perf_counter() - t0,
            "replay_frames": float(self.replay.n_frames),
            "version": float(self.version),
        }

    def policy_message(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(arch, tensors) for a PolicyWeights message."""
        return dict(self.arch), {k: np.ascontiguousarray(v) for k, v in policy_tensors(self.published_policy()).items()}

    # -- checkpoints (the learner's own files; never from the network) --------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "policy_ema": self.published_policy().state_dict() if self.policy_ema is not None else None,
            "option_rng": self.option_rng.bit_generator.state,
            "dynamics": self.dynamics.state_dict(),
            "policy_opt": self.policy_opt.state_dict(),
            "dynamics_opt": self.dynamics_opt.state_dict(),
            "replay": self.replay.state_dict(),
            "version": self.version,
            "trained_on_episode": self.trained_on_episode,
            "cycles": self.cycles,
            "scales_set": self.scales_set,
            "rng": self.rng.bit_generator.state,
            "arch": dict(self.arch),
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Raises ValueError for a checkpoint of another architecture (history, filters, modal branch, DM ...)."""
        if "arch" in d and not same_architecture(d["arch"], self.arch):
            diff = sorted(k for k in set(d["arch"]) | set(self.arch) if d["arch"].get(k) != self.arch.get(k))
            raise ValueError(f"the checkpoint's networks differ from this config's ({', '.join(diff)})")
        self.policy.load_state_dict(d["policy"])
        if self.policy_ema is not None:  # a checkpoint without the average (written with it off) restarts it
            self.policy_ema.load_state_dict(d.get("policy_ema") or d["policy"])
        if "option_rng" in d:
            self.option_rng.bit_generator.state = d["option_rng"]
        self.dynamics.load_state_dict(d["dynamics"])
        self.policy_opt.load_state_dict(d["policy_opt"])
        self.dynamics_opt.load_state_dict(d["dynamics_opt"])
        self.replay.load_state_dict(d["replay"])
        self.version = int(d["version"])
        self.trained_on_episode = int(d["trained_on_episode"])
        self.cycles = int(d["cycles"])
        self.scales_set = bool(d["scales_set"])
        self.rng.bit_generator.state = d["rng"]
