"""`po4ao-learner`: trains the dynamics ensemble and the policy on the streamed replay, beside the loop.

Flow: fetch the plant's calibration (`plant/calibration`, retried), build the `Trainer`, resume from
`--checkpoint` if it exists, then:
- a receive thread takes `ReplayChunk`s from `actor/replay` (FIFO subscription: the actor's
  publisher is reliable/BLOCK, nothing is lost), validates them (rejects are counted by reason and
  logged), checks the sequence numbers (a gap means chunks were lost (or rejected): counted in `seq_gaps`, logged;
  a new publisher or a restarted actor starts a new sequence, counted in `seq_restarts`) and queues
  the decoded chunks;
- a recovery thread asks the actor again for every missing chunk (`actor/replay/resend/<zid>`, which
  keeps the actor's last 32): Zenoh loses what is in flight when a link expires under starvation,
  and a reliable publisher alone does not bring it back. The actor's status (its count of chunks
  shipped) shows a loss after the newest chunk too. Recovered, late and abandoned chunks are
  counted;
- the main thread drains that queue into the Trainer before every cycle and, once the warm-up
  episodes are in, runs training cycles back to back (new data or not: the model and the policy keep
  improving on the replay); after each cycle it publishes `PolicyWeights` (version = trainer.version,
  increasing across restarts) on `learner/policy` and keeps the encoded bytes for the
  `learner/policy/latest` queryable; it checkpoints every `--checkpoint-every` seconds and at exit;
- a status thread publishes `Status` about once a second (replay, version, losses, cycle time,
  gaps, rejections).

`--device auto` trains on CUDA when torch sees a GPU, else on the CPU; `--cpu N` pins the process
to core N (on the CPU: the training threads; with CUDA: the host thread). Nothing received is ever
unpickled: weights travel as named float32 arrays, and the only `torch.load` is of our own local
checkpoint file (`po4ao.learner.checkpoint`).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from po4ao.common.service import cli
from po4ao.common import config as config_mod
from po4ao.common.service.affinity import AffinityError, pin_to_cpu, single_torch_thread
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import MessageError, PolicyWeights, ReplayChunk, Status, decode, encode
from po4ao.common.rerun_log import Recorder, add_rerun_args, target_from_args
from po4ao.common.service.counting import Rejections
from po4ao.common.transport.calibration_link import fetch_calibration
from po4ao.common.transport.status_link import StatusPublisher

from . import checkpoint as ckpt

log = logging.getLogger("po4ao.learner")

DEVICES = ("auto", "cpu", "cuda")
"""Values of --device."""
RECOVER_PERIOD_S = 1.0
"""How often missing replay chunks are asked for again, from the actor's resend queryable [s]."""
RECOVER_GIVE_UP_S = 30.0
"""A missing chunk not recovered this long after it was found missing is given up [s] (the actor
keeps its last 32 chunks: a minute of PAPYRUS episodes)."""
TAIL_GRACE_S = 2.0
"""The actor's status says it shipped chunk n: if chunk n is not here this long after that status,
it is missing (lost after the last chunk received, so no later chunk shows the gap) [s]."""
HISTORY_CYCLES = 100_000
"""Training cycles the summary's learning curve keeps (the newest) [cycles]."""


def resolve_device(choice: str) -> str:
    """'auto' -> 'cuda' if torch sees a GPU, else 'cpu'; 'cuda' without a GPU is an error."""
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: torch sees no CUDA device (torch %s)" % torch.__version__)
    return choice


class SeqTracker:
    """Sequence numbers of one key: gaps, restarts (a new publisher, or seq going back), duplicates,
    and the missing numbers of the current publisher until they are recovered, arrive late or are
    given up."""

    def __init__(self) -> None:
        self.source: str | None = None
        self.last: int | None = None
        self.gaps = 0
        """Sequence numbers found missing (between accepted chunks, or after the last one when the
        publisher's status says it sent more): lost on the way, or rejected here (an undecodable
        chunk's seq cannot be read) [chunks]."""
        self.gap_events = 0
        self.restarts = 0
        self.duplicates = 0
        self.late = 0
        """Missing numbers that arrived after all, out of order [chunks]."""
        self.recovered = 0
        """Missing numbers fetched from the publisher's resend queryable [chunks]."""
        self.abandoned = 0
        """Missing numbers given up: not recovered in time, or their publisher went away [chunks]."""
        self.missing: dict[int, float] = {}
        """seq -> when it was found missing [monotonic s], of the current publisher."""
        self._fetched: set[int] = set()

    def check(self, seq: int, source: str | None, now: float | None = None) -> tuple[str, int]:
        """(verdict, missing): verdict 'ok', 'gap' (missing > 0 chunks lost before this one),
        'late' (a missing one after all), 'restart' (a new publisher, or seq back to an earlier
        value) or 'duplicate'."""
        now = time.monotonic() if now is None else now
        if self.last is None or (source is not None and source != self.source):
            fresh = self.last is None
            self._new_sequence(seq, source)
            if fresh:
                return "ok", 0  # a stream joined under way: what came before was not ours to see
            self.restarts += 1
            return "restart", 0
        if seq == self.last or seq in self._fetched:
            self.duplicates += 1
            return "duplicate", 0
        if seq < self.last:
            if self.missing.pop(seq, None) is not None:
                self.late += 1
                return "late", 0
            self.restarts += 1
            self._new_sequence(seq, source)
            return "restart", 0
        missing = self._mark_missing(seq, now)
        self.last = seq
        return ("gap", missing) if missing else ("ok", 0)

    def note_sent(self, n_sent: int, source: str | None, now: float | None = None) -> int:
        """The publisher `source` reports seqs 0..n_sent-1 sent: the ones after `last` are missing
        (call it with a report old enough for those chunks to have arrived). Returns how many."""
        if source is None or source != self.source or self.last is None or n_sent - 1 <= self.last:
            return 0
        missing = self._mark_missing(n_sent, time.monotonic() if now is None else now)
        self.last = n_sent - 1
        return missing

    def resume(self, source: str | None, last: int, missing: list[int] = ()) -> None:
        """Continue a sequence saved with a checkpoint: `last` the newest seq in its replay, `missing`
        the ones still looked for then (looked for again from now)."""
        self.source, self.last = source, last
        now = time.monotonic()
        self.missing = dict.fromkeys(missing, now)
        self._fetched.clear()

    def take_recovered(self, seq: int) -> bool:
        """A fetched chunk of seq: True if it was still missing (then it counts as recovered)."""
        if self.missing.pop(seq, None) is None:
            return False
        self._fetched.add(seq)
        self.recovered += 1
        return True

    def give_up(self, older_than: float) -> list[int]:
        """Stop looking for the missing numbers found before `older_than` [monotonic s]."""
        gone = [q for q, t in self.missing.items() if t < older_than]
        for q in gone:
            del self.missing[q]
        self.abandoned += len(gone)
        return gone

    def _mark_missing(self, upto: int, now: float) -> int:
        n = upto - self.last - 1
        if n > 0:
            self.missing.update(dict.fromkeys(range(self.last + 1, upto), now))
            self.gaps += n
            self.gap_events += 1
        return max(n, 0)

    def _new_sequence(self, seq: int, source: str | None) -> None:
        self.abandoned += len(self.missing)  # the old sequence's publisher cannot be asked any more
        self.missing.clear()
        self._fetched.clear()
        self.source, self.last = source, seq


class LearnerService:
    """The learner on a bus (`Bus` or `FakeBus`). `run()` returns the summary, or None when no
    calibration came."""

    def __init__(self, cfg: config_mod.Config, bus: Any, keys: Keys, device: str = "cpu",
                 checkpoint_path: Path | None = None, checkpoint_every_s: float = 30.0,
                 max_versions: int | None = None, wait_plant_s: float = 60.0,
                 stop: threading.Event | None = None, trainer_factory: Callable[..., Any] | None = None,
                 recorder: Recorder | None = None):
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.device = device
        self.checkpoint_path = checkpoint_path
        self.checkpoint_every_s = checkpoint_every_s
        self.max_versions = max_versions
        self.wait_plant_s = wait_plant_s
        self.stop = stop or threading.Event()
        self._make_trainer = trainer_factory
        self.trainer: Any = None
        self.n_act = 0
        self.state = "starting"
        self.rejected = Rejections("ReplayChunk", log)
        self.seq = SeqTracker()
        self._seq_lock = threading.Lock()
        self._queue: collections.deque = collections.deque()
        self._queue_cv = threading.Condition()
        self._latest: bytes | None = None
        self._latest_lock = threading.Lock()
        self._policy_seq = 0
        # counters
        self.chunks_received = 0
        self.chunks_added = 0
        self.chunks_refused = 0
        self.frames_received = 0
        self.warmup_chunks = 0
        self.policy_chunks = 0
        self.versions_published = 0
        self.cycles = 0
        self.resumed_version = 0
        self.checkpoints_saved = 0
        self.last_stats: dict[str, float] = {}
        self.cycle_s_total = 0.0
        self.history: collections.deque[dict[str, Any]] = collections.deque(maxlen=HISTORY_CYCLES)
        """One row per training cycle (the learning curve of the run's summary)."""
        self._t_start = time.monotonic()
        self.newest_frame = -1
        """Plant frame just after the newest replay frame received (the `frame` of the learner's rerun logs)."""
        self._newest_at = time.monotonic()
        self.rerun = recorder or Recorder("learner", None)
        self._last_checkpoint = time.monotonic()

    # -- receive thread -----------------------------------------------------------------------------
    def _receive(self, sub) -> None:
        while True:
            sample = sub.recv(timeout_s=0.5)
            if sample is None:
                if sub.closed or self.stop.is_set():
                    return
                continue
            try:
                chunk = decode(sample.payload, ReplayChunk, loop=self.keys.loop_name, n_act=self.n_act)
            except MessageError as exc:
                self.rejected.add(exc.reason, str(exc))
                continue
            with self._seq_lock:  # checked and queued at once: a checkpoint sees both or neither
                verdict, missing = self.seq.check(chunk.seq, sample.source)
                if verdict != "duplicate":
                    self._accept(chunk)
            if verdict == "gap":
                log.warning("replay: %d chunk(s) missing before seq %d (episode %d; lost on the way or rejected "
                            "here; asking the actor again); %d missing so far",
                            missing, chunk.seq, chunk.episode, self.seq.gaps)
            elif verdict == "late":
                log.info("replay: missing seq %d arrived late", chunk.seq)
            elif verdict == "restart":
                log.info("replay: new sequence from %s at seq %d (actor restarted?)", sample.source, chunk.seq)
            elif verdict == "duplicate":
                self.rejected.add("duplicate", f"ReplayChunk seq {chunk.seq} received twice")

    def _accept(self, chunk: ReplayChunk) -> None:
        self.chunks_received += 1
        self.frames_received += int(chunk.obs.shape[0])
        with self._queue_cv:
            self._queue.append(chunk)
            self._queue_cv.notify()

    # -- recovery thread ----------------------------------------------------------------------------
    def _recover(self, status_sub) -> None:
        """Every RECOVER_PERIOD_S: turn the actor's older shipped counts into missing numbers (tail
        losses), ask its resend queryable for each missing chunk, give up on old ones."""
        reports: collections.deque[tuple[float, int, str]] = collections.deque()
        while not self.stop.wait(RECOVER_PERIOD_S):
            now = time.monotonic()
            while (sample := status_sub.try_recv()) is not None:
                try:
                    st = decode(sample.payload, Status, loop=self.keys.loop_name)
                except MessageError:
                    continue  # a status is informative here: the actor's own decoders reject bad ones
                if sample.source is not None and "replay_chunks" in st.counters:
                    reports.append((now, int(st.counters["replay_chunks"]), sample.source))
            with self._seq_lock:
                while reports and reports[0][0] <= now - TAIL_GRACE_S:
                    _, n_sent, source = reports.popleft()
                    if (n := self.seq.note_sent(n_sent, source, now)):
                        log.warning("replay: the actor shipped %d chunk(s) after seq %d that never came; asking again",
                                    n, n_sent - 1 - n)
                wanted, source = sorted(self.seq.missing), self.seq.source
            for seq in wanted:
                self._fetch(seq, source)
            with self._seq_lock:
                gone = self.seq.give_up(now - RECOVER_GIVE_UP_S)
            if gone:
                log.error("replay: %d chunk(s) lost for good (seq %s): not recovered in %.0f s", len(gone),
                          ", ".join(map(str, gone[:10])), RECOVER_GIVE_UP_S)

    def _fetch(self, seq: int, source: str | None) -> None:
        if source is None or self.stop.is_set():
            return
        try:
            replies = self.bus.get(self.keys.replay_resend(source), payload=str(seq).encode(), timeout_s=2.0)
        except ValueError:  # a source that cannot name a key: nothing to ask
            return
        for payload in replies:
            try:
                chunk = decode(payload, ReplayChunk, loop=self.keys.loop_name, n_act=self.n_act)
            except MessageError as exc:
                self.rejected.add(exc.reason, f"resent seq {seq}: {exc}")
                continue
            if chunk.seq != seq:
                self.rejected.add("resend_seq", f"asked for seq {seq}, got {chunk.seq}")
                continue
            with self._seq_lock:
                fresh = self.seq.take_recovered(seq)
                if fresh:
                    self._accept(chunk)
            if fresh:
                log.info("replay: seq %d (episode %d) recovered from the actor", seq, chunk.episode)
            return

    def _drain(self) -> int:
        """Move the queued chunks into the Trainer (main thread); returns how many were added."""
        with self._queue_cv:
            chunks = list(self._queue)
            self._queue.clear()
        added = 0
        for c in chunks:
            try:
                self.trainer.add_episode(np.asarray(c.obs, np.float32), np.asarray(c.actions, np.float32), bool(c.warmup))
            except (ValueError, RuntimeError) as exc:  # e.g. an episode shorter than the history
                self.chunks_refused += 1
                log.warning("episode %d (seq %d, %d frames) not added to the replay: %s",
                            c.episode, c.seq, c.obs.shape[0], exc)
                continue
            added += 1
            self.chunks_added += 1
            self.newest_frame = max(self.newest_frame, int(c.first_frame) + int(c.obs.shape[0]))
            self._newest_at = time.monotonic()
            if c.warmup:
                self.warmup_chunks += 1
            else:
                self.policy_chunks += 1
        return added

    def _wait_for_data(self, timeout_s: float) -> None:
        with self._queue_cv:
            if not self._queue:
                self._queue_cv.wait(timeout_s)

    # -- weights --------------------------------------------------------------------------------------
    def _publish_policy(self, pub, trained: bool = True) -> None:
        """Publish the Trainer's policy; `trained` False for re-announcing a resumed version (not
        counted in versions_published, which --max-versions limits)."""
        arch, tensors = self.trainer.policy_message()
        tensors = {name: np.ascontiguousarray(np.asarray(t), dtype=np.float32) for name, t in tensors.items()}
        payload = encode(PolicyWeights(loop=self.keys.loop_name, seq=self._policy_seq,
                                       policy_version=int(self.trainer.version), arch=arch, tensors=tensors))
        pub.put(payload)
        self._policy_seq += 1
        with self._latest_lock:
            self._latest = payload
        if trained:
            self.versions_published += 1

    def _answer_latest(self, _payload: bytes | None) -> bytes | None:
        with self._latest_lock:
            return self._latest  # None: no reply before the first policy

    # -- checkpoint ------------------------------------------------------------------------------------
    def _resume(self) -> None:
        p = self.checkpoint_path
        if p is None or not p.exists():
            if p is not None:
                log.info("no checkpoint at %s yet: starting fresh", p)
            return
        state, meta = ckpt.load(p)
        self.trainer.load_state_dict(state)
        self.resumed_version = int(self.trainer.version)
        replay = meta.get("replay_seq")
        if isinstance(replay, dict) and replay.get("last") is not None:
            # continue the actor's sequence where the checkpoint's replay ends: the chunks it shipped
            # since (received after that checkpoint, or while this learner was down) show as a gap
            # at the next chunk and are fetched again from the actor (its last 32)
            self.seq.resume(replay.get("source"), int(replay["last"]), [int(q) for q in replay.get("missing", [])])
        log.info("resumed from %s: policy version %d, warm-up done %s (saved %s)", p, self.resumed_version,
                 self.trainer.warmup_done, time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(meta.get("saved_unix_s", 0)))
                 if "saved_unix_s" in meta else "?")

    def _save(self, why: str) -> None:
        if self.checkpoint_path is None:
            return
        t0 = time.perf_counter()
        with self._seq_lock:  # the replay saved and the sequence position saved agree
            self._drain()
            replay = {"source": self.seq.source, "last": self.seq.last, "missing": sorted(self.seq.missing)}
        ckpt.save(self.checkpoint_path, self.trainer.state_dict(),
                  {"loop": self.keys.loop_name, "scenario": self.cfg.name, "version": int(self.trainer.version),
                   "saved_unix_s": time.time(), "replay_seq": replay})
        self.checkpoints_saved += 1
        self._last_checkpoint = time.monotonic()
        log.info("checkpoint (%s): version %d saved to %s in %.2f s", why, self.trainer.version,
                 self.checkpoint_path, time.perf_counter() - t0)

    # -- status ------------------------------------------------------------------------------------------
    def counters(self) -> dict[str, float]:
        t = self.trainer
        c: dict[str, float] = {
            "replay_chunks": self.chunks_received,
            "received_frames": self.frames_received,
            "replay_episodes": self.chunks_added,
            "warmup_episodes": self.warmup_chunks,
            "policy_episodes": self.policy_chunks,
            "episodes_refused": self.chunks_refused,
            "queued_chunks": len(self._queue),
            "policy_version": int(t.version) if t is not None else 0,
            "versions_published": self.versions_published,
            "cycles": self.cycles,
            "resumed_version": self.resumed_version,
            "checkpoints": self.checkpoints_saved,
            "seq_gaps": self.seq.gaps,
            "seq_gap_events": self.seq.gap_events,
            "seq_restarts": self.seq.restarts,
            "chunks_recovered": self.seq.recovered,
            "chunks_late": self.seq.late,
            "chunks_abandoned": self.seq.abandoned,
            "chunks_missing": len(self.seq.missing),
            "warmup_done": int(bool(t.warmup_done)) if t is not None else 0,
        }
        for k, v in self.last_stats.items():  # the Trainer's: dynamics_loss, policy_loss, cycle_s, replay_frames
            if k in c or k == "version":
                continue
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                c[k] = v
        c.update(self.rejected.counters("rejected_chunks"))
        return c

    def _snapshot(self) -> tuple[str, dict, str]:
        msg = f"{self.cfg.name}, device {self.device}"
        if self.last_stats:
            msg += f", version {self.trainer.version}"
        return self.state, self.counters(), msg

    # -- run ------------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any] | None:
        k, bus = self.keys, self.bus
        status = StatusPublisher(bus, k, "learner", self._snapshot, self.cfg.plant.status_period_s).start()
        try:
            # Subscribe first: chunks the actor ships while the calibration and the Trainer are
            # being set up wait in the FIFO (decoded once n_act is known) instead of being missed.
            sub = bus.subscribe(k.replay, kind="fifo")
            if self._make_trainer is None:
                from .training import Trainer  # noqa: F401 - imports torch now, before the data flows

            cal = fetch_calibration(bus, k, timeout_s=self.wait_plant_s, stop=self.stop, logger=log)
            if cal is None:
                self.state = "stopped"
                return None
            mask = np.array(cal.mask, dtype=bool)
            self.n_act = int(mask.sum())
            self.trainer = self._build_trainer(mask, np.array(cal.modal_basis, dtype=np.float32), int(cal.n_controlled))
            self._resume()
            policy_pub = bus.publisher(k.policy, kind="reliable")
            bus.queryable(k.policy_latest, self._answer_latest)
            self._number_after_the_loop()
            if self.trainer.version > 0:  # resumed: serve (and announce) the policy we have
                self._publish_policy(policy_pub, trained=False)
            receiver = threading.Thread(target=self._receive, args=(sub,), name="learner-receive", daemon=True)
            receiver.start()
            recoverer = threading.Thread(target=self._recover, args=(bus.subscribe(k.status("actor"), kind="latest", size=8),),
                                         name="learner-recover", daemon=True)
            recoverer.start()
            bus.liveliness_token(k.alive("learner"))
            self.state = "waiting_warmup"
            log.info("learner ready: loop %r, device %s, %d actuators, %d controlled modes, version %d",
                     k.loop_name, self.device, self.n_act, cal.n_controlled, self.trainer.version)
            try:
                self._train(policy_pub)
            finally:
                self.state = "stopping"
                self.stop.set()
                sub.close()
                receiver.join(timeout=5)
                recoverer.join(timeout=5)
                if self.trainer is not None and self.cycles:
                    try:
                        self._save("exit")
                    except Exception:  # noqa: BLE001 - report, do not mask the exit
                        log.exception("final checkpoint failed")
            self.state = "stopped"
            return self.summary()
        finally:
            self.state = "stopped"
            status.stop(final=True)

    def _number_after_the_loop(self, timeout_s: float = 2.5) -> None:
        """Continue the version numbers after the newest policy the running actor has: a learner
        killed after publishing a version but before checkpointing it (or one started without its
        checkpoint) would otherwise publish numbers the actor refuses as not newer."""
        k = self.keys
        if not self.bus.alive(k.alive_any("actor"), timeout_s=0.5):
            return
        sub = self.bus.subscribe(k.status("actor"), kind="latest", size=4)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and not self.stop.is_set():
                sample = sub.recv(timeout_s=0.25)
                if sample is None:
                    continue
                try:
                    st = decode(sample.payload, Status, loop=k.loop_name)
                except MessageError:
                    continue
                seen = int(st.counters.get("policy_version", 0))
                if seen > self.trainer.version:
                    log.warning("the actor runs policy version %d, newer than ours (%d): numbering continues after it",
                                seen, self.trainer.version)
                    self.trainer.version = seen
                return
        finally:
            sub.close()

    def _build_trainer(self, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int):
        if self._make_trainer is not None:
            return self._make_trainer(self.cfg, mask, modal_basis, n_controlled, self.device)
        from .training import Trainer

        return Trainer(self.cfg.po4ao, mask, modal_basis, n_controlled, self.cfg.control.leak,
                       device=self.device, seed=self.cfg.po4ao.seed)

    def _train(self, policy_pub) -> None:
        t = self.trainer
        announced = False
        while not self.stop.is_set():
            self._drain()
            if not t.warmup_done:
                self._wait_for_data(0.2)
                continue
            if not announced:
                announced = True
                log.info("warm-up data in (%d warm-up episodes): %s", self.warmup_chunks,
                         "training" if self.cycles or t.version else
                         f"pre-training ({self.cfg.po4ao.pretrain_cycles} cycles) before the first policy")
            self.state = "pretraining" if t.pretraining else "training"
            before, pretraining = t.version, t.pretraining
            stats = t.train_cycle()  # one cycle a call (pre-training too), so a stop request is seen between cycles
            self.cycles += 1
            self.last_stats = dict(stats)
            self.cycle_s_total += float(stats.get("cycle_s", 0.0))
            row = {"cycle": self.cycles, "version": int(t.version), "t_s": time.monotonic() - self._t_start,
                   "pretraining": bool(pretraining), "data_age_s": time.monotonic() - self._newest_at,
                   **{k: float(stats[k]) for k in ("dynamics_loss", "policy_loss", "cycle_s", "replay_frames") if k in stats}}
            self.history.append(row)
            self._to_rerun(row)
            if t.version == before:
                continue  # still pre-training: nothing to publish yet
            self._publish_policy(policy_pub)
            if self.versions_published <= 3 or self.versions_published % 50 == 0:
                log.info("policy version %d published: dynamics loss %.4g, policy loss %.4g, cycle %.2f s, replay %d frames",
                         t.version, stats.get("dynamics_loss", float("nan")), stats.get("policy_loss", float("nan")),
                         stats.get("cycle_s", float("nan")), int(stats.get("replay_frames", 0)))
            self.state = "training"
            if self.checkpoint_path is not None and time.monotonic() - self._last_checkpoint >= self.checkpoint_every_s:
                self._save("periodic")
            if self.max_versions is not None and self.versions_published >= self.max_versions:
                log.info("%d versions published (--max-versions): stopping", self.versions_published)
                break

    RERUN_COLUMNS = ("dynamics_loss", "policy_loss", "cycle_s", "replay_frames", "data_age_s", "version")
    """Per-cycle values logged to rerun, at the frame just after the newest replay data."""

    def _to_rerun(self, row: dict[str, Any]) -> None:
        if not self.rerun.enabled:
            return
        names = [n for n in self.RERUN_COLUMNS if n in row]
        self.rerun.columns(np.array([max(self.newest_frame, 0)]), np.array([time.time_ns()]), names,
                           np.array([[float(row[n]) for n in names]]))

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"scenario": self.cfg.name, "loop": self.keys.loop_name, "device": self.device,
                               "n_act": self.n_act}
        out.update(self.counters())
        if self.cycles:
            out["cycle_s_mean"] = self.cycle_s_total / self.cycles
        out["history"] = list(self.history)
        return out


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="po4ao-learner",
        description="Trains PO4AO's dynamics ensemble and policy on the replay the actor streams, "
        "publishes versioned policy weights, checkpoints and resumes.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=cli.config_epilog(),
    )
    cli.add_config_args(p)
    cli.add_bus_args(p)
    add_rerun_args(p)
    g = p.add_argument_group("run")
    g.add_argument("--device", choices=DEVICES, default="auto", help="where to train: auto = cuda if available, else cpu (default auto)")
    g.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="pin the learner to core N (sched_setaffinity); on the CPU it then trains with one thread")
    g.add_argument("--threads", type=int, default=None, metavar="N", help="torch threads on the CPU (default: 1 when pinned, torch's default otherwise)")
    g.add_argument("--checkpoint", type=Path, default=None, metavar="PATH",
                   help="resume from PATH if it exists; save there every --checkpoint-every seconds and at exit "
                        "(a local file of ours only: it is unpickled when loaded)")
    g.add_argument("--checkpoint-every", type=float, default=30.0, metavar="S", help="seconds between checkpoints (0: after every cycle; default 30)")
    g.add_argument("--max-versions", type=int, default=None, metavar="N", help="stop after publishing N policy versions in this run")
    g.add_argument("--wait-plant", type=float, default=60.0, metavar="S", help="wait up to S seconds for the plant's calibration (default 60)")
    g.add_argument("--summary-json", type=Path, default=None, metavar="PATH", help="write the run's counters as JSON")
    cli.add_log_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parsed = cli.service_config(build_parser(), argv, "learner")
    if isinstance(parsed, int):
        return parsed
    args, cfg = parsed
    if args.max_versions is not None and args.max_versions < 1:
        print("po4ao-learner: --max-versions must be >= 1", file=sys.stderr)
        return 2
    try:
        device = resolve_device(args.device)
        pin_to_cpu(args.cpu)
    except (AffinityError, RuntimeError) as exc:
        print(f"po4ao-learner: {exc}", file=sys.stderr)
        return 2
    if device == "cpu":
        import torch

        if args.threads is not None:
            torch.set_num_threads(max(1, args.threads))
        elif args.cpu is not None:
            single_torch_thread()
    log.info("training on %s", device)

    try:
        rerun_target = target_from_args(args, args.loop)
    except ValueError as exc:
        print(f"po4ao-learner: {exc}", file=sys.stderr)
        return 2

    bus_cfg = cli.bus_config_from_args(args)
    with cli.stop_on_signals() as stop:
        from po4ao.common.transport.bus import Bus

        with Bus(bus_cfg, role="learner") as bus, Recorder("learner", rerun_target) as recorder:
            service = LearnerService(cfg, bus, Keys(bus_cfg.loop), device=device, checkpoint_path=args.checkpoint,
                                     checkpoint_every_s=args.checkpoint_every, max_versions=args.max_versions,
                                     wait_plant_s=args.wait_plant, stop=stop, recorder=recorder)
            summary = service.run()
    if summary is None:
        return 0 if stop.is_set() else 1  # stopped while waiting for the plant: a clean exit
    print(f"learner ({summary['device']}): {summary['replay_episodes']} episodes ({summary['received_frames']} frames), "
          f"version {summary['policy_version']} ({summary['versions_published']} published this run), "
          f"seq gaps {summary['seq_gaps']}, rejected chunks {summary['rejected_chunks']}")
    if args.summary_json:
        args.summary_json.parent.mkdir(parents=True, exist_ok=True)
        args.summary_json.write_text(json.dumps(summary, indent=2) + "\n")
        log.info("summary written to %s", args.summary_json)
    return 0


__all__ = ["LearnerService", "SeqTracker", "resolve_device", "build_parser", "main"]
