"""`po4ao-learner`: trains the dynamics ensemble and the policy on the streamed replay, beside the loop.

Wiring: the calibration link (the plant's mask and modal basis), the replay link's receiving end
(`ReplayReceiver`: sequence tracking and recovery of what a link lost), the policy link's sending
end (`PolicyPublisher`: versions, `learner/policy/latest`, numbering after the loop's newest), the
`Trainer`, the checkpoint, the counters and the status.

Flow: subscribe to the replay first (chunks shipped meanwhile wait), fetch the calibration, build
the `Trainer`, resume from `--checkpoint` if it exists (its replay, its version, and its place in
the actor's replay sequence: what was shipped since shows as a gap and is fetched again), announce
a resumed version, number after the newest version on the loop; then the main thread moves the
accepted chunks into the Trainer before every cycle and, once the warm-up episodes are in, runs
training cycles back to back (new data or not: the model and the policy keep improving on the
replay); after each it publishes `PolicyWeights` (version = trainer.version, increasing across
restarts) and checkpoints every `--checkpoint-every` seconds and at exit (the models in the file, each
replay episode once in `<checkpoint>.episodes/`: a periodic save writes a few MB). With lockstep training
(`po4ao.cycles_per_episode` N > 0) it runs N cycles on each state of the replay, publishes the N-th
only and waits for the next episode; the actor waits for those weights at its episode boundaries. Status (~1 Hz: replay,
version, losses, cycle time, gaps, rejections) comes from its own thread.

An operator console (`learner/control`, po4ao.common.transport.control_link) can pause training
(after the current cycle: no further cycles, the replay still received and added; state 'paused'),
resume it (now), and ask for a checkpoint (after the current cycle; only with --checkpoint).

`--device auto` trains on CUDA when torch sees a GPU, else on the CPU; `--cpu N` (or a set: 0-3,
0,2,5) pins the process to those cores (on the CPU: the training threads, one torch thread per core
unless --threads; with CUDA: the host thread); `--precision auto` trains under bf16 autocast where
the hardware has native bf16 (`po4ao.learner.precision`). The log names placement and precision. Nothing received is ever
unpickled: weights travel as named float32 arrays, and the only `torch.load` is of our own local
checkpoint file (`po4ao.learner.checkpoint`).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.rerun_log import Recorder
from po4ao.common.service.affinity import (
    AffinityError,
    describe_cpus,
    pin_to_cpus,
    single_torch_thread,
)
from po4ao.common.service.counting import Counters, merged
from po4ao.common.service.options import Invocation, OptionError, ServiceCommand
from po4ao.common.transport.bus_types import BusLike
from po4ao.common.transport.calibration_link import fetch_calibration
from po4ao.common.transport.control_link import ControlRefused, ControlServer
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import REPLAY_FLAGS, ControlRequest, ReplayChunk
from po4ao.common.transport.policy_link import PolicyPublisher
from po4ao.common.transport.replay_link import ReplayReceiver
from po4ao.common.transport.status_link import StatusPublisher

from . import checkpoint as ckpt
from .options import LearnerOptions

log = logging.getLogger("po4ao.learner")

HISTORY_CYCLES = 100_000
"""Training cycles the summary's learning curve keeps (the newest) [cycles]."""
RERUN_COLUMNS = ("dynamics_loss", "policy_loss", "cycle_s", "replay_frames", "data_age_s", "version")
"""Per-cycle values logged to rerun, at the frame just after the newest replay data."""


def resolve_device(choice: str) -> str:
    """'auto' -> 'cuda' if torch sees a GPU, else 'cpu'; 'cuda' without a GPU is an error."""
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device cuda: torch sees no CUDA device (torch {torch.__version__})")
    return choice


@dataclass
class LearnerCounters(Counters):
    """What the learner counts (its links count the replay received and the versions published)."""

    replay_episodes: int = 0
    """Accepted chunks added to the Trainer's replay [episodes]."""
    warmup_episodes: int = 0
    """Of those, warm-up episodes [episodes]."""
    policy_episodes: int = 0
    """Of those, policy-phase episodes [episodes]."""
    episodes_refused: int = 0
    """Accepted chunks the Trainer refused (e.g. shorter than a training window) [episodes]."""
    cycles: int = 0
    """Training cycles run in this process (pre-training included) [cycles]."""
    resumed_version: int = 0
    """Policy version the checkpoint held at start (0: started fresh) [-]."""
    checkpoints: int = 0
    """Checkpoints saved [-]."""
    windows_valid: int = 0
    """Training window positions (k + 2 consecutive rows, every flag policy or integrator) in the episodes added [windows]."""
    windows_rejected: int = 0
    """Window positions left out of training in the episodes added (the sum of the four below) [windows]."""
    windows_rejected_held: int = 0
    """... whose first offending row is flagged held (the DM held an earlier command) [windows]."""
    windows_rejected_safe: int = 0
    """... whose first offending row is flagged safe (the plant's internal integrator) [windows]."""
    windows_rejected_missing: int = 0
    """... whose first offending row is flagged missing (its Obs never reached the actor) [windows]."""
    windows_rejected_gap: int = 0
    """... whose first offending row's frame does not follow the previous row's [windows]."""


class TrainerLike(Protocol):
    """What the learner service drives: PO4AO's `po4ao.learner.training.Trainer`, or a test's stand-in
    (`trainer_factory`)."""

    version: int
    """The newest policy version trained [-]."""
    trained_on_episode: int
    """The newest replay episode its policy was trained on (-1: none) [-]."""

    @property
    def warmup_done(self) -> bool:
        """Whether the warm-up episodes are in (training may start)."""
        ...

    @property
    def pretraining(self) -> bool:
        """Whether the next cycle is a pre-training one."""
        ...

    def add_episode(self, obs: np.ndarray, actions: np.ndarray, warmup: bool, *, frames: np.ndarray | None = None,
                    flags: np.ndarray | None = None, episode: int = -1) -> Any:
        """One replay episode in; its training-window counts out (ValueError: too short)."""
        ...

    def train_cycle(self) -> dict[str, float]:
        """One training cycle (dynamics, then policy); its figures."""
        ...

    def policy_message(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """The policy to publish: (architecture, named float32 arrays)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything a checkpoint keeps."""
        ...

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Resume from a checkpoint's state (ValueError: other networks)."""
        ...


class LearnerService:
    """The learner on a bus (`Bus` or `FakeBus`). `run()` returns the summary, or None when no
    calibration came. `trainer_factory(cfg, mask, modal_basis, n_controlled, device)` replaces the
    `Trainer` (tests)."""

    def __init__(self, cfg: config_mod.Config, bus: BusLike, keys: Keys, opts: LearnerOptions, *,
                 stop: threading.Event | None = None, trainer_factory: Callable[..., TrainerLike] | None = None,
                 recorder: Recorder | None = None, device: str = "cpu"):
        self.cfg, self.bus, self.keys, self.opts, self.device = cfg, bus, keys, opts, device
        self.stop = stop or threading.Event()
        self._make_trainer = trainer_factory
        self.counters = LearnerCounters()
        self.replay = ReplayReceiver(bus, keys, logger=log)
        self.policy = PolicyPublisher(bus, keys, logger=log)
        self.rerun = recorder or Recorder("learner", None)
        self.trainer: TrainerLike | None = None
        self.n_act = 0
        self.state = "starting"
        self.last_stats: dict[str, float] = {}
        self.cycle_s_total = 0.0
        self.history: collections.deque[dict[str, Any]] = collections.deque(maxlen=HISTORY_CYCLES)
        """One row per training cycle (the learning curve of the run's summary)."""
        self.episodes: collections.deque[dict[str, Any]] = collections.deque(maxlen=HISTORY_CYCLES)
        """One row per episode added to the replay (the summary's `episodes`: where its windows went)."""
        self.paused = False
        """The operator paused training (`learner/control`): no cycle starts while it holds."""
        self.checkpoint_requested = False
        """The operator asked for a checkpoint: saved between cycles, then cleared."""
        self._wake = threading.Event()
        """Set by a control request: a paused loop looks again at once."""
        self.control = ControlServer(bus, keys, "learner", self._on_control, self.control_state, logger=log)
        self.newest_frame = -1
        """Plant frame just after the newest replay frame received (the `frame` of the learner's rerun logs)."""
        self._t_start = self._newest_at = self._last_checkpoint = time.monotonic()
        self._lockstep: tuple[int, int] = (-2, 0)
        """Lockstep training: (the newest replay episode the last versions were trained on, cycles on it since it came)."""

    # -- run ----------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any] | None:
        k = self.keys
        status = StatusPublisher(self.bus, k, "learner", self._snapshot, self.cfg.plant.status_period_s).start()
        self.control.start()
        try:
            self.replay.subscribe()  # first: chunks shipped while the Trainer is set up wait in the FIFO
            if self._make_trainer is None:
                from .training import Trainer  # noqa: F401 - imports torch now, before the data flows

            cal = fetch_calibration(self.bus, k, timeout_s=self.opts.wait_plant, stop=self.stop, logger=log)
            if cal is None:
                return None
            mask = np.array(cal.mask, dtype=bool)
            self.n_act = int(mask.sum())
            self.trainer = self._build_trainer(mask, np.array(cal.modal_basis, dtype=np.float32), int(cal.n_controlled))
            self._resume()
            self.policy.start()
            if self.counters.resumed_version:  # resumed: serve (and announce) the policy we have
                self._publish(reannounce=True)
            self._number_after_the_loop()
            self.replay.start(self.n_act)
            self.bus.liveliness_token(k.alive("learner"))
            self.state = "waiting_warmup"
            log.info("learner ready: loop %r, device %s, precision %s (%s), %d actuators, %d controlled modes, version %d",
                     k.loop_name, self.device, getattr(self.trainer, "precision", "?"),
                     getattr(self.trainer, "precision_why", "?"), self.n_act, cal.n_controlled, self._t.version)
            try:
                self._train()
            finally:
                self.state = "stopping"
                self.stop.set()
                self.replay.close()
                if self.counters.cycles:
                    try:
                        self._save("exit")
                    except Exception:  # noqa: BLE001 - report, do not mask the exit
                        log.exception("final checkpoint failed")
            self.state = "stopped"
            return self.summary()
        finally:
            self.state = "stopped"
            self.control.close()
            status.stop(final=True)

    def _number_after_the_loop(self) -> None:
        """Continue the version numbers after the newest on the loop (the actors' held versions,
        the other learners' latest): a learner killed after publishing a version but before
        checkpointing it (or one started without its checkpoint) would otherwise publish numbers
        the actor refuses as not newer."""
        seen = self.policy.newest_on_loop(stop=self.stop)
        if seen > self._t.version:
            log.warning("policy version %d is on the loop, newer than ours (%d): numbering continues after it",
                        seen, self._t.version)
            self._t.version = seen

    @property
    def _t(self) -> TrainerLike:
        """The trainer, once the calibration came (everything but the status runs after it)."""
        if self.trainer is None:
            raise RuntimeError("the learner is not set up: no calibration yet")
        return self.trainer

    def _build_trainer(self, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int) -> TrainerLike:
        if self._make_trainer is not None:
            return self._make_trainer(self.cfg, mask, modal_basis, n_controlled, self.device)
        from .training import Trainer

        return Trainer(self.cfg.po4ao, mask, modal_basis, n_controlled, self.cfg.control.leak,
                       device=self.device, seed=self.cfg.po4ao.seed, precision=self.opts.precision)

    # -- training -----------------------------------------------------------------------------------
    def _train(self) -> None:
        t, c, max_versions = self._t, self.counters, self.opts.max_versions
        announced = False
        while not self.stop.is_set():
            self._add(self.replay.take())
            if self.checkpoint_requested:
                self.checkpoint_requested = False
                self._save("operator request")
            if self.paused:  # the replay still comes in and is added; no cycle starts
                self.state = "paused"
                self._wake.wait(0.1)
                self._wake.clear()
                continue
            if not t.warmup_done:
                self.state = "waiting_warmup"
                self.replay.wait(0.2)
                continue
            if not announced:
                announced = True
                log.info("warm-up data in (%d warm-up episodes): %s", c.warmup_episodes,
                         "training" if c.cycles or t.version else
                         f"pre-training ({self.cfg.po4ao.pretrain_cycles} cycles) before the first policy")
            if self._lockstep_done(t):  # lockstep training: this data has had its cycles; wait for the next episode
                self.state = "waiting_data"
                self.replay.wait(0.2)
                continue
            self.state = "pretraining" if t.pretraining else "training"
            before, pretraining = t.version, t.pretraining
            stats = t.train_cycle()  # one cycle a call (pre-training too), so a stop request is seen between cycles
            c.cycles += 1
            self.last_stats = dict(stats)
            self.cycle_s_total += float(stats.get("cycle_s", 0.0))
            row: dict[str, Any] = {"cycle": c.cycles, "version": int(t.version), "t_s": time.monotonic() - self._t_start,
                                   "pretraining": bool(pretraining), "data_age_s": time.monotonic() - self._newest_at,
                                   **{k: float(stats[k]) for k in ("dynamics_loss", "policy_loss", "cycle_s", "replay_frames") if k in stats}}
            self.history.append(row)
            self._to_rerun(row)
            if t.version == before:
                continue  # still pre-training: nothing to publish yet
            if not self._lockstep_count(t):
                continue  # lockstep training: only the last cycle on this data is published (the loop waits for it)
            self._publish()
            published = self.policy.counters.versions_published
            if published <= 3 or published % 50 == 0:
                log.info("policy version %d published: dynamics loss %.4g, policy loss %.4g, cycle %.2f s, replay %d frames",
                         t.version, stats.get("dynamics_loss", float("nan")), stats.get("policy_loss", float("nan")),
                         stats.get("cycle_s", float("nan")), int(stats.get("replay_frames", 0)))
            self.state = "training"
            if self.opts.checkpoint is not None and time.monotonic() - self._last_checkpoint >= self.opts.checkpoint_every:
                self._save("periodic")
            if max_versions is not None and published >= max_versions:
                log.info("%d versions published (--max-versions): stopping", published)
                break

    def _lockstep_done(self, t: Any) -> bool:
        """Lockstep training (po4ao.cycles_per_episode = N > 0): N cycles have run on the replay as it
        is (its newest episode unchanged since), pre-training over: no further cycle until an episode comes."""
        n = self.cfg.po4ao.cycles_per_episode
        return n > 0 and not t.pretraining and self._lockstep[0] == t.replay.newest_episode and self._lockstep[1] >= n

    def _lockstep_count(self, t: Any) -> bool:
        """After a cycle that made a version: count it on its data; whether to publish it (always
        without lockstep training; with it, the N-th cycle on the data only, the one the loop waits for)."""
        n = self.cfg.po4ao.cycles_per_episode
        if n <= 0:
            return True
        on, done = self._lockstep
        self._lockstep = (t.trained_on_episode, done + 1 if on == t.trained_on_episode else 1)
        return self._lockstep[1] >= n

    def _add(self, chunks: list[ReplayChunk]) -> None:
        """Accepted chunks into the Trainer's replay (main thread)."""
        c = self.counters
        for chunk in chunks:
            try:
                windows = self._t.add_episode(
                    np.asarray(chunk.obs, np.float32), np.asarray(chunk.actions, np.float32), bool(chunk.warmup),
                    frames=np.asarray(chunk.frames, np.int64), flags=np.asarray(chunk.flags, np.uint8),
                    episode=int(chunk.episode))
            except (ValueError, RuntimeError) as exc:  # e.g. an episode shorter than the history
                c.episodes_refused += 1
                log.warning("episode %d (seq %d, %d frames) not added to the replay: %s",
                            chunk.episode, chunk.seq, chunk.obs.shape[0], exc)
                continue
            c.replay_episodes += 1
            flags = np.bincount(np.asarray(chunk.flags, np.int64), minlength=len(REPLAY_FLAGS))
            self.episodes.append({"episode": int(chunk.episode), "first_frame": int(chunk.first_frame),
                                  "last_frame": int(chunk.frames[-1]), "rows": int(chunk.obs.shape[0]),
                                  "warmup": bool(chunk.warmup), "windows_valid": windows.valid,
                                  "windows_rejected": windows.total_rejected,
                                  **{f"rows_{name}": int(n) for name, n in zip(REPLAY_FLAGS, flags)}})
            c.windows_valid += windows.valid
            c.windows_rejected += windows.total_rejected
            for reason, n in windows.rejected.items():
                setattr(c, f"windows_rejected_{reason}", getattr(c, f"windows_rejected_{reason}") + n)
            self.newest_frame = max(self.newest_frame, int(chunk.first_frame) + int(chunk.obs.shape[0]))
            self._newest_at = time.monotonic()
            if chunk.warmup:
                c.warmup_episodes += 1
            else:
                c.policy_episodes += 1

    def _publish(self, reannounce: bool = False) -> None:
        arch, tensors = self._t.policy_message()
        self.policy.publish(int(self._t.version), arch, tensors,
                            trained_on_episode=int(self._t.trained_on_episode), reannounce=reannounce)

    def _to_rerun(self, row: dict[str, Any]) -> None:
        if not self.rerun.enabled:
            return
        names = [n for n in RERUN_COLUMNS if n in row]
        self.rerun.columns(np.array([max(self.newest_frame, 0)]), np.array([time.time_ns()]), names,
                           np.array([[float(row[n]) for n in names]]))

    # -- checkpoint ------------------------------------------------------------------------------------
    def _resume(self) -> None:
        p = self.opts.checkpoint
        if p is None or not p.exists():
            if p is not None:
                log.info("no checkpoint at %s yet: starting fresh", p)
            return
        try:
            state, meta = ckpt.load(p)
        except ckpt.CheckpointError as exc:  # an old or foreign file: say so, never train on top of it
            raise OptionError(f"--checkpoint: {exc}") from None
        try:
            self._t.load_state_dict(state)
        except ValueError as exc:  # made with other networks: say so, never train on top of it
            raise OptionError(f"--checkpoint {p}: {exc}") from None
        self.counters.resumed_version = int(self._t.version)
        self.replay.resume(meta.get("replay_seq"))
        log.info("resumed from %s: policy version %d, warm-up done %s (saved %s)", p, self.counters.resumed_version,
                 self._t.warmup_done, time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(meta.get("saved_unix_s", 0)))
                 if "saved_unix_s" in meta else "?")

    def _save(self, why: str) -> None:
        if self.opts.checkpoint is None:
            return
        t0 = time.perf_counter()
        chunks, position = self.replay.take_with_position()  # the replay saved and the sequence position agree
        self._add(chunks)
        ckpt.save(self.opts.checkpoint, self._t.state_dict(),
                  {"loop": self.keys.loop_name, "scenario": self.cfg.name, "version": int(self._t.version),
                   "saved_unix_s": time.time(), "replay_seq": position})
        self.counters.checkpoints += 1
        self._last_checkpoint = time.monotonic()
        log.info("checkpoint (%s): version %d saved to %s in %.2f s", why, self._t.version,
                 self.opts.checkpoint, time.perf_counter() - t0)

    # -- control (on Zenoh's thread: sets flags the training loop reads between cycles) -------------------
    def _on_control(self, req: ControlRequest) -> tuple[str, str]:
        """Actions 'pause', 'resume', 'checkpoint' ('state' is answered by the ControlServer)."""
        between = "after the current cycle" if self.state in ("training", "pretraining") else "now"
        if req.action == "pause":
            self.paused = True
            self._wake.set()
            return between, "training paused: no further cycles (the replay is still received and stored)"
        if req.action == "resume":
            self.paused = False
            self._wake.set()
            return "now", "training resumed"
        if self.opts.checkpoint is None:  # 'checkpoint'
            raise ControlRefused("action", "no checkpoint file: the learner runs without --checkpoint")
        self.checkpoint_requested = True
        self._wake.set()
        return between, f"checkpoint to {self.opts.checkpoint}"

    def control_state(self) -> dict[str, Any]:
        """The learner's control state."""
        t = self.trainer
        return {"paused": self.paused, "cycles": self.counters.cycles, "checkpoints": self.counters.checkpoints,
                "version": int(t.version) if t is not None else 0, "checkpoint_requested": self.checkpoint_requested}

    # -- status ------------------------------------------------------------------------------------------
    def status(self) -> dict[str, float]:
        """The Status counters: the learner's, its links', the Trainer's version and last cycle's figures."""
        t = self.trainer
        trainer = {"policy_version": int(t.version) if t is not None else 0,
                   "warmup_done": int(bool(t.warmup_done)) if t is not None else 0}
        c = merged(self.counters.status(), self.replay.status(), self.policy.counters.status(), trainer,
                   self.control.status(), {"paused": int(self.paused)})
        for k, v in self.last_stats.items():  # the Trainer's: dynamics_loss, policy_loss, cycle_s, replay_frames
            if k not in c and k != "version" and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                c[k] = v
        return c

    def _snapshot(self) -> tuple[str, dict, str]:
        msg = f"{self.cfg.name}, device {self.device}"
        if self.last_stats and self.trainer is not None:
            msg += f", version {self.trainer.version}"
        return self.state, self.status(), msg

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"scenario": self.cfg.name, "loop": self.keys.loop_name, "device": self.device,
                               "n_act": self.n_act}
        out.update(self.status())
        if self.counters.cycles:
            out["cycle_s_mean"] = self.cycle_s_total / self.counters.cycles
        out["history"] = list(self.history)
        out["episodes"] = list(self.episodes)
        return out


# ---------------------------------------------------------------------------------------------
# Command line

DESCRIPTION = ("Trains PO4AO's dynamics ensemble and policy on the replay the actor streams, publishes versioned "
               "policy weights, checkpoints and resumes.")


def _serve(inv: Invocation) -> dict[str, Any] | None:
    opts: LearnerOptions = inv.opts
    try:
        device = resolve_device(opts.device)
        cpus = pin_to_cpus(opts.cpu)
    except (AffinityError, RuntimeError) as exc:
        raise OptionError(str(exc)) from None
    where = f"cores {describe_cpus(cpus)}" + (" (pinned)" if opts.cpu is not None else " (not pinned)")
    if device == "cpu":
        import torch

        threads = opts.threads or (len(cpus) if opts.cpu is not None else None)
        if threads is not None:
            single_torch_thread(threads)
        where += f", {torch.get_num_threads()} torch thread(s)"
    log.info("training on %s: %s", device, where)
    from po4ao.common.transport.bus import Bus

    with Bus(inv.bus_cfg, role="learner") as bus, Recorder("learner", inv.rerun) as recorder:
        service = LearnerService(inv.cfg, bus, Keys(inv.bus_cfg.loop), opts, stop=inv.stop, recorder=recorder,
                                 device=device)
        return service.run()


def _describe(summary: dict[str, Any]) -> str:
    return (f"learner ({summary['device']}): {summary['replay_episodes']} episodes ({summary['received_frames']} frames), "
            f"version {summary['policy_version']} ({summary['versions_published']} published this run), "
            f"seq gaps {summary['seq_gaps']}, rejected chunks {summary['rejected_chunks']}, "
            f"training windows {summary['windows_valid']} valid / {summary['windows_rejected']} left out")


COMMAND = ServiceCommand("learner", DESCRIPTION, LearnerOptions, _serve, _describe)
main, build_parser = COMMAND.main, COMMAND.build_parser


__all__ = ["LearnerService", "resolve_device", "build_parser", "main"]
