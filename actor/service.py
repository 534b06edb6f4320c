"""`po4ao-actor`: the controller in the loop, on one pinned core.

Every frame it takes the plant's `Obs` from `plant/obs`, computes the full DM command v_t with its
runner and publishes `Cmd` on `actor/cmd`; at each episode end it ships the episode's observations
and actions as one `ReplayChunk` on `actor/replay` (reliable; the last `REPLAY_KEEP` stay fetchable
by seq from `actor/replay/resend/<zid>`, so a chunk lost with an expired link is not lost to the
learner) and it takes new policy
weights from `learner/policy` (or, at start, from the `learner/policy/latest` queryable), which the
runner swaps in only at an episode boundary, only if newer and of the same architecture.

Controllers (`--controller`):
- `po4ao` (default): `po4ao.actor.episodes.EpisodeRunner`: warm-up (integrator + exploration
  noise), then the policy, with the divergence guard;
- `integrator`: `IntegratorRunner` below, the plain leaky integrator forever (the law of
  `po4ao.common.control.integrator`, the plant's internal one: v_t = leak v_(t-1) - gain o_t, clamped to
  +-1), no learning and no replay. It is the reference for the bus-vs-internal equivalence test.

The per-frame path does no logging and no allocation-heavy work: obs-received -> cmd-published and
the runner's step time go into preallocated rings (`LatencyRing`); weights are decoded on the bus's
callback thread and handed to the runner between frames, after the command is out; replay chunks
are encoded and published by a sender thread; status (~1 Hz) comes from its own thread.

Every Obs is validated (schema, version, loop, actuator count, dtype, finite values) and must come
from a session holding a plant token of the loop (`alive/plant/<zid>`; 'publisher' otherwise); a
bad one is counted by reason and logged (sparsely) and never reaches the controller; duplicate or
out-of-order frames of the plant's session are skipped and counted, however far back. Obs from
another plant session than the last one mean the plant restarted: the actor follows the new one.
"""

from __future__ import annotations

import argparse
import collections
import gc
import json
import logging
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from po4ao.common.service import cli
from po4ao.common import config as config_mod
from po4ao.common.service.affinity import AffinityError, lower_this_thread
from po4ao.common.control.integrator import Integrator
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Cmd, MessageError, Obs, PolicyWeights, ReplayChunk, decode, encode
from po4ao.common.rerun_log import ColumnBuffer, Recorder, add_rerun_args, target_from_args
from po4ao.common.service.counting import Rejections
from po4ao.common.service.latency import LatencyRing
from po4ao.common.transport.calibration_link import fetch_calibration
from po4ao.common.transport.status_link import StatusPublisher

from .placement import LOOP_PRIORITY, place_actor

log = logging.getLogger("po4ao.actor")

CONTROLLERS = ("po4ao", "integrator")
"""Values of --controller."""
STATUS_WINDOW = 5000
"""Frames the status latency percentiles are taken over (the newest) [frames]."""
LATENCY_RING = 1 << 16
"""Frames the latency rings keep (the summary's percentiles are over these) [frames]."""
PENDING_WEIGHTS = 8
"""Received PolicyWeights waiting for the frame loop to offer them; older ones beyond are dropped [-]."""
WAIT_PLANT_TOKEN_S = 10.0
"""How long the actor waits for the plant's session token after its calibration came [s]."""
RERUN_COLUMNS = ("latency_us", "step_us", "policy_version", "po4ao_in_loop", "warmup")
"""Per-frame values the actor buffers for rerun (sent as columns between episodes, plus jitter_us)."""
REPLAY_KEEP = 32
"""Shipped replay chunks kept for the `actor/replay/resend/<zid>` queryable: a learner that missed
one (a link that expired drops what was in flight) fetches it from here. 32 PAPYRUS episodes are
~60 MiB and a minute of loop at 500 Hz [chunks]."""
RESEND_QUERY_MAX = 20
"""Longest accepted resend query (a seq in ASCII digits) [bytes]."""
RERUN_MAX_FRAMES = 4000
"""Frames buffered at most before a send when episodes are longer [frames]."""


# ---------------------------------------------------------------------------------------------
# The integrator-only runner (same interface as EpisodeRunner)


class IntegratorRunner:
    """The plain leaky integrator, forever: the plant's internal law (`po4ao.common.control.integrator`)
    with the actor's `control.gain` / `control.leak`. No learning: `take_finished` never returns
    an episode (no replay is shipped) and `offer_weights` refuses every policy. Episodes are still
    counted every `po4ao.episode_frames` frames for the status."""

    phase = "integrator"
    controller = "integrator"
    policy_version = 0
    guard_events = 0

    def __init__(self, cfg: config_mod.Config, n_act: int):
        self.integrator = Integrator(n_act, cfg.control.gain, cfg.control.leak)
        self.episode_frames = max(int(cfg.po4ao.episode_frames), 1)
        self.episode = 0
        self._in_episode = 0

    def step(self, obs: np.ndarray) -> np.ndarray:
        v = self.integrator.step(np.asarray(obs, dtype=float))
        self._in_episode += 1
        if self._in_episode == self.episode_frames:
            self._in_episode = 0
            self.episode += 1
        return v

    def take_finished(self) -> None:
        return None

    def offer_weights(self, arch: dict, tensors: dict, version: int) -> bool:
        return False


def make_runner(controller: str, cfg: config_mod.Config, mask: np.ndarray, modal_basis: np.ndarray, n_controlled: int):
    """The runner for `--controller`."""
    if controller == "integrator":
        return IntegratorRunner(cfg, int(np.count_nonzero(mask)))
    if controller == "po4ao":
        from .episodes import EpisodeRunner

        return EpisodeRunner(cfg, mask, modal_basis, n_controlled)
    raise ValueError(f"unknown controller {controller!r}; expected one of {', '.join(CONTROLLERS)}")


# ---------------------------------------------------------------------------------------------
# The service


class ActorService:
    """The actor on a bus (`Bus` or `FakeBus`). `run()` returns the summary, or None when no
    calibration came."""

    def __init__(self, cfg: config_mod.Config, bus: Any, keys: Keys, controller: str = "po4ao",
                 frames: int | None = None, wait_plant_s: float = 60.0, wait_learner_s: float = 0.0, stop: threading.Event | None = None,
                 runner_factory: Callable[..., Any] | None = None, placement: dict | None = None,
                 recorder: Recorder | None = None):
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.controller = controller
        self.frames = frames
        self.wait_plant_s = wait_plant_s
        self.wait_learner_s = wait_learner_s
        self.stop = stop or threading.Event()
        self._make_runner = runner_factory or (lambda c, m, b, n: make_runner(controller, c, m, b, n))
        self.placement = placement or {}
        self.runner: Any = None
        self.n_act = 0
        self.state = "starting"
        # counters (plain ints: read by the status thread while the loop updates them)
        self.frames_done = 0
        self.stale_obs = 0
        self.missed_frames = 0
        self.skipped_obs = 0
        self.plant_safe_mode_obs = 0
        self.late_frames = 0
        self.nonfinite_cmds = 0
        self.replay_sent = 0
        self.replay_frames_sent = 0
        self.replay_unsendable = 0
        self.weights_received = 0
        self.weights_offered = 0
        self.plant_restarts = 0
        self._plant_zids: set[str] = set()
        """Zenoh sessions holding a plant token of this loop: the only publishers whose Obs are answered."""
        self._plant_token = threading.Event()
        self.weights_refused = 0
        self.weights_superseded = 0
        self.weights_from_query = 0
        self.policy_swaps = 0
        self.rejected_obs = Rejections("Obs", log)
        self.rejected_weights = Rejections("PolicyWeights", log, first=20, every=100)
        self.latency = LatencyRing(LATENCY_RING)
        self.step_time = LatencyRing(LATENCY_RING)
        self._period_ns = 0
        self._pending: collections.deque[PolicyWeights] = collections.deque(maxlen=PENDING_WEIGHTS)
        self._pending_lock = threading.Lock()
        self._replay_q: queue.Queue = queue.Queue()
        self._replay_seq = 0
        self._kept: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._kept_lock = threading.Lock()
        self.replay_resent = 0
        self.replay_resend_misses = 0
        self.rejected_resend = Rejections("replay resend query", log)
        self.rerun = recorder or Recorder("actor", None)
        self._rr = ColumnBuffer(RERUN_COLUMNS, min(max(int(cfg.po4ao.episode_frames), 1), RERUN_MAX_FRAMES))
        self._rr_q: queue.Queue = queue.Queue()

    def _on_plant(self, key: str, alive: bool) -> None:
        zid = self.keys.token_zid("plant", key)
        if zid is None:
            return  # the plant's plain token (for watchers): it names no session
        if alive:
            self._plant_zids.add(zid)
            self._plant_token.set()
        else:
            self._plant_zids.discard(zid)

    # -- weights (bus callback thread: decode here, off the per-frame path) ----------------------
    def _on_weights(self, sample) -> None:
        self._take_weights_payload(sample.payload, source="learner/policy")

    def _take_weights_payload(self, payload: bytes, source: str) -> bool:
        try:
            w = decode(payload, PolicyWeights, loop=self.keys.loop_name)
        except MessageError as exc:
            self.rejected_weights.add(exc.reason, f"from {source}: {exc}")
            return False
        with self._pending_lock:
            self.weights_received += 1
            if len(self._pending) == self._pending.maxlen:
                self.weights_superseded += 1  # the oldest waiting one is dropped: newer ones came first
            self._pending.append(w)
        return True

    def _apply_pending(self) -> None:
        """Offer the received weights to the runner, in arrival order (main thread, between frames):
        it keeps the newest of its architecture for the next episode boundary. Every one is offered
        (not only the newest): a newer one of another architecture must not hide a good one."""
        with self._pending_lock:
            ws = list(self._pending)
            self._pending.clear()
        for w in ws:
            self._offer(w)

    def _offer(self, w: PolicyWeights) -> None:
        if self.runner.offer_weights(w.arch, w.tensors, w.policy_version):
            self.weights_offered += 1
            log.log(logging.INFO if self.weights_offered <= 3 or self.weights_offered % 50 == 0 else logging.DEBUG,
                    "policy version %d received; it takes over at the next episode boundary", w.policy_version)
        else:
            self.weights_refused += 1
            if self.controller != "integrator":
                log.warning("policy version %d refused (not newer than %d, or another architecture: %s)",
                            w.policy_version, self.runner.policy_version, w.arch)

    # -- replay (sender thread: encoding ~2 MB and a BLOCK put stay off the per-frame path) ------
    def _replay_sender(self, pub) -> None:
        while True:
            rec = self._replay_q.get()
            if rec is None:
                return
            try:
                payload = encode(ReplayChunk(
                    loop=self.keys.loop_name, seq=self._replay_seq, episode=int(rec.episode),
                    first_frame=int(rec.first_frame), obs=np.asarray(rec.obs, np.float32),
                    actions=np.asarray(rec.actions, np.float32), warmup=bool(rec.warmup),
                    policy_version=int(rec.policy_version)))
            except MessageError as exc:
                # not sent, so no seq consumed: the learner's gap count stays a count of bus losses
                self.replay_unsendable += 1
                log.error("episode %s not shipped: %s", getattr(rec, "episode", "?"), exc)
                continue
            try:
                pub.put(payload)
            except Exception:  # noqa: BLE001 - a closed bus at shutdown
                log.exception("replay chunk of episode %s not published", rec.episode)
                continue
            with self._kept_lock:
                self._kept[self._replay_seq] = payload
                while len(self._kept) > REPLAY_KEEP:
                    self._kept.popitem(last=False)
            self._replay_seq += 1
            self.replay_sent += 1
            self.replay_frames_sent += int(rec.obs.shape[0])
            log.debug("episode %d shipped: %d frames from frame %d, warm-up %s, policy %d, guard %s",
                      rec.episode, rec.obs.shape[0], rec.first_frame, rec.warmup, rec.policy_version,
                      getattr(rec, "guard_fired", False))

    def _answer_resend(self, query: bytes | None) -> bytes | None:
        """A learner asks for the chunk of one seq (bus thread): its bytes as shipped, or no reply
        when it is no longer kept (or never was)."""
        if query is None or not 0 < len(query) <= RESEND_QUERY_MAX or not query.isdigit():
            self.rejected_resend.add("query", f"not a sequence number: {bytes(query or b'')[:40]!r}")
            return None
        seq = int(query)
        with self._kept_lock:
            payload = self._kept.get(seq)
        if payload is None:
            self.replay_resend_misses += 1
            log.warning("replay seq %d asked again but not kept (the last %d are)", seq, REPLAY_KEEP)
            return None
        self.replay_resent += 1
        log.info("replay seq %d sent again on request", seq)
        return payload

    # -- rerun (sender thread: the per-frame path only stores into a preallocated buffer) ---------
    def _rerun_sender(self) -> None:
        while (batch := self._rr_q.get()) is not None:
            frames, wall, values = batch
            lat = values[:, 0]
            jitter = lat - np.median(lat)  # obs->cmd latency about this batch's median [us]
            try:
                self.rerun.columns(frames, wall, (*RERUN_COLUMNS, "jitter_us"), np.column_stack([values, jitter]))
            except Exception:  # noqa: BLE001 - the viewer going away must not stop the loop
                log.exception("rerun: %d frames not sent", len(frames))

    def _rerun_flush(self) -> None:
        if self._rr.n:
            self._rr_q.put(self._rr.take())

    def _episode_closed(self, rec) -> None:
        self._replay_q.put(rec)

    # -- status -----------------------------------------------------------------------------------
    def counters(self, last: int | None = STATUS_WINDOW) -> dict[str, float]:
        r = self.runner
        c: dict[str, float] = {
            "frames": self.frames_done,
            "episodes": int(r.episode) if r is not None else 0,
            "policy_phase": int(r is not None and r.phase == "policy"),
            "policy_version": int(r.policy_version) if r is not None else 0,
            "guard_events": int(r.guard_events) if r is not None else 0,
            "replay_chunks": self.replay_sent,
            "replay_frames": self.replay_frames_sent,
            "replay_unsendable": self.replay_unsendable,
            "replay_queued": self._replay_q.qsize(),
            "replay_resent": self.replay_resent,
            "replay_resend_misses": self.replay_resend_misses,
            "weights_received": self.weights_received,
            "weights_offered": self.weights_offered,
            "plant_restarts": self.plant_restarts,
            "weights_refused": self.weights_refused,
            "weights_superseded": self.weights_superseded,
            "weights_from_query": self.weights_from_query,
            "policy_swaps": self.policy_swaps,
            "stale_obs": self.stale_obs,
            "missed_frames": self.missed_frames,
            "skipped_obs": self.skipped_obs,
            "plant_safe_mode_obs": self.plant_safe_mode_obs,
            "late_frames": self.late_frames,
            "nonfinite_cmds": self.nonfinite_cmds,
        }
        c.update(self.rejected_obs.counters("rejected_obs"))
        c.update(self.rejected_weights.counters("rejected_weights"))
        c.update(self.rejected_resend.counters("rejected_resend"))
        c.update(self.latency.stats_us("latency_us", last))
        c.update(self.step_time.stats_us("step_us", last))
        if self.latency.n:
            c["latency_us_max_ever"] = self.latency.max_ns / 1e3
        return c

    def _snapshot(self) -> tuple[str, dict, str]:
        r = self.runner
        state = self.state if self.state != "running" or r is None else r.phase
        msg = f"{self.cfg.name}, controller {self.controller}"
        if r is not None:
            msg += f", {r.controller} in the loop, policy {r.policy_version}"
        return state, self.counters(), msg

    # -- run --------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any] | None:
        k, bus = self.keys, self.bus
        status = StatusPublisher(bus, k, "actor", self._snapshot, self.cfg.plant.status_period_s).start()
        try:
            cal = fetch_calibration(bus, k, timeout_s=self.wait_plant_s, stop=self.stop, logger=log)
            if cal is None:
                self.state = "stopped"
                return None
            self._check_plant_config(cal)
            mask = np.array(cal.mask, dtype=bool)
            self.n_act = int(mask.sum())
            self._period_ns = int(1e9 / cal.loop_hz)
            self.runner = self._make_runner(self.cfg, mask, np.array(cal.modal_basis, dtype=np.float32), int(cal.n_controlled))
            log.info("actor ready: loop %r, controller %s, %d actuators, %d controlled modes, %.0f Hz, delay %d frames",
                     k.loop_name, self.controller, self.n_act, cal.n_controlled, cal.loop_hz, cal.delay_frames)

            replay_pub = bus.publisher(k.replay, kind="reliable")
            sender = threading.Thread(target=self._replay_sender, args=(replay_pub,), name="actor-replay", daemon=True)
            sender.start()
            if self.controller != "integrator":
                bus.queryable(k.replay_resend(bus.zid), self._answer_resend)
            rr_sender = threading.Thread(target=self._rerun_sender, name="actor-rerun", daemon=True)
            if self.rerun.enabled:
                rr_sender.start()
            if self.controller != "integrator":
                bus.subscribe_callback(k.policy, self._on_weights)
                for payload in bus.get(k.policy_latest, timeout_s=2.0):  # a late learner is not an error
                    if self._take_weights_payload(payload, source="learner/policy/latest"):
                        self.weights_from_query += 1
                if self.weights_from_query:
                    self._apply_pending()
                else:
                    log.info("no policy from %s yet (no learner, or none published): starting on warm-up", k.policy_latest)
            if self.wait_learner_s > 0 and self.controller != "integrator":
                if bus.wait_alive(k.alive("learner"), timeout_s=self.wait_learner_s):
                    log.info("learner is alive")
                else:
                    log.warning("no learner after %.0f s: starting anyway (its warm-up data will be missed "
                                "until it subscribes)", self.wait_learner_s)
            bus.watch_liveliness(k.alive_any("plant"), self._on_plant)
            if not self._plant_token.wait(WAIT_PLANT_TOKEN_S):
                log.error("no plant session token (%s) after %.0f s: every Obs will be refused ('publisher'); "
                          "is the plant older than this actor?", k.alive_any("plant"), WAIT_PLANT_TOKEN_S)
            obs_sub = bus.subscribe(k.obs, kind="latest", size=4)
            cmd_pub = bus.publisher(k.cmd, kind="latest")
            # ready to answer: the plant may start frame 0; the token names this session, the only
            # publisher whose commands the plant applies
            bus.liveliness_token(k.alive_token("actor", bus.zid))
            self.state = "running"
            status.publish()
            try:
                self._answer_frames(obs_sub, cmd_pub)
            finally:
                self.state = "stopping"
                self._replay_q.put(None)
                if self.rerun.enabled:
                    self._rerun_flush()
                    self._rr_q.put(None)
                    rr_sender.join(timeout=30)
                sender.join(timeout=60)
                if sender.is_alive():
                    log.error("replay sender still busy after 60 s: %d chunks not shipped", self._replay_q.qsize())
            self.state = "stopped"
            return self.summary()
        finally:
            if self.state != "stopped":
                self.state = "stopped"
            status.stop(final=True)

    def _check_plant_config(self, cal) -> None:
        """Warn where the plant runs other settings than ours for what the control law depends on."""
        try:
            plant_cfg = config_mod.from_toml(cal.config_toml)
        except Exception as exc:  # noqa: BLE001 - informative only
            log.warning("cannot read the plant's config from its calibration: %s", exc)
            return
        mine = self.cfg
        for section, key in (("control", "gain"), ("control", "leak"), ("loop", "loop_hz"),
                             ("loop", "delay_frames"), ("dm", "n_valid"), ("control", "n_controlled_modes")):
            a, b = getattr(getattr(mine, section), key), getattr(getattr(plant_cfg, section), key)
            if a != b:
                log.warning("%s.%s: the actor runs %r, the plant %r (the actor's value is used for its control law)",
                            section, key, a, b)

    def _answer_frames(self, obs_sub, cmd_pub) -> None:
        runner, loop_name, n_act = self.runner, self.keys.loop_name, self.n_act
        lat_add, step_add = self.latency.add, self.step_time.add
        period_ns, frames = self._period_ns, self.frames
        clock = time.perf_counter_ns
        cmd_buf = np.zeros(n_act, np.float32)
        last_good = np.zeros(n_act, np.float32)
        last_frame = -1
        plant = None  # the plant session answered so far
        plant_zids = self._plant_zids
        last_version = runner.policy_version
        guard_events = runner.guard_events
        seq = 0
        rr_on, rr_buf, wall = self.rerun.enabled, self._rr, time.time_ns
        prepare_next = getattr(runner, "prepare_next", None)  # the PO4AO runner's between-frames work
        gc.collect()
        gc.freeze()  # everything built so far is permanent: later collections skip it
        while not self.stop.is_set():
            if frames is not None and self.frames_done >= frames:
                break
            sample = obs_sub.recv(timeout_s=0.25)
            if sample is None:
                if self._pending:  # no frame in flight: a good moment to take weights in
                    self._apply_pending()
                continue
            while len(obs_sub):  # behind (realtime): answer the newest frame only
                newer = obs_sub.try_recv()
                if newer is None:
                    break
                sample = newer
                self.skipped_obs += 1
            t0 = clock()
            try:
                obs = decode(sample.payload, Obs, loop=loop_name, n_act=n_act)
            except MessageError as exc:
                self.rejected_obs.add(exc.reason, str(exc))
                continue
            frame = obs.frame
            if sample.source != plant:
                if sample.source not in plant_zids:
                    self.rejected_obs.add("publisher", f"Obs from session {sample.source}, which holds no plant token of loop {loop_name}")
                    continue
                if plant is not None:
                    log.warning("Obs from a new plant session (%s, frame %d; the last was %s, frame %d): the plant "
                                "restarted, following it", sample.source, frame, plant, last_frame)
                    self.plant_restarts += 1
                plant, last_frame = sample.source, frame - 1
            if frame <= last_frame:
                self.stale_obs += 1  # duplicate or out of order: never answered twice
                continue
            if last_frame >= 0 and frame != last_frame + 1:
                self.missed_frames += frame - last_frame - 1
            last_frame = frame
            if obs.safe_mode:
                self.plant_safe_mode_obs += 1
            o = obs.obs.copy()  # writable and the runner's to keep (decoded arrays are read-only views)
            # who answers this frame: read before the step, which may end the episode and switch
            # the policy for the next one
            version, controller = runner.policy_version, runner.controller
            t1 = clock()
            v = runner.step(o)
            t2 = clock()
            np.copyto(cmd_buf, v, casting="same_kind")
            try:
                payload = encode(Cmd(loop=loop_name, seq=seq, frame=frame, command=cmd_buf,
                                     policy_version=version, controller=controller))
                last_good[:] = cmd_buf
            except MessageError:
                self.nonfinite_cmds += 1  # hold the last good command; never send a bad one
                payload = encode(Cmd(loop=loop_name, seq=seq, frame=frame, command=last_good,
                                     policy_version=version, controller=controller))
            cmd_pub.put(payload)
            t3 = clock()
            lat_add(t3 - t0)
            step_add(t2 - t1)
            if t3 - t0 > period_ns:
                self.late_frames += 1
            seq += 1
            self.frames_done += 1
            # the policy's work that does not need the next observation (layer 1 on the history),
            # unless that observation is already waiting: then step does it on the next frame
            if prepare_next is not None and not len(obs_sub):
                prepare_next()
            if rr_on:  # a few array stores; rerun itself is called from its own thread
                rr_buf.add(frame, wall(), (t3 - t0) / 1e3, (t2 - t1) / 1e3, version, controller == "po4ao", runner.phase == "warmup")
            if runner.guard_events != guard_events:  # said at once, and why
                guard_events = runner.guard_events
                log.warning("divergence guard at frame %d: %s; the integrator runs the rest of episode %d and policy "
                            "version %d stays out of the loop until a newer one arrives (guard events: %d)",
                            frame, runner.guard_reason, runner.episode, runner.suspended_version, guard_events)
            if runner.policy_version != last_version:  # a new policy took over at this boundary
                last_version = runner.policy_version
                self.policy_swaps += 1
            # off the timed path: the episode that step closed, and weights that came meanwhile
            rec = runner.take_finished()
            if rec is not None:
                self._episode_closed(rec)
            if rr_on and (rec is not None or rr_buf.full):
                self._rerun_flush()
            if self._pending:
                self._apply_pending()
        gc.unfreeze()

    def summary(self) -> dict[str, Any]:
        r = self.runner
        out: dict[str, Any] = {
            "scenario": self.cfg.name,
            "loop": self.keys.loop_name,
            "controller": self.controller,
            "phase": r.phase if r is not None else "none",
            "in_loop": r.controller if r is not None else "none",
            "n_act": self.n_act,
            "cpus": self.placement.get("cpus"),
            "realtime_priority": self.placement.get("realtime"),
        }
        out.update(self.counters(last=None))
        return out


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="po4ao-actor",
        description="The controller in the loop: takes the plant's observations, publishes DM commands "
        "(PO4AO after warm-up, or the plain integrator), ships replay to the learner and swaps in its "
        "policy weights at episode boundaries.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=cli.config_epilog(),
    )
    cli.add_config_args(p)
    cli.add_bus_args(p)
    add_rerun_args(p)
    g = p.add_argument_group("run")
    g.add_argument("--controller", choices=CONTROLLERS, default="po4ao",
                   help="po4ao: warm-up, then the learned policy (default); integrator: the plain leaky "
                        "integrator forever (control.gain, control.leak), no learning")
    g.add_argument("--cpu", type=int, default=None, metavar="N", help="pin the actor to core N (sched_setaffinity)")
    g.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO")
    g.add_argument("--frames", type=int, default=None, metavar="N", help="stop after answering N observations (default: run until stopped)")
    g.add_argument("--wait-plant", type=float, default=60.0, metavar="S", help="wait up to S seconds for the plant's calibration (default 60)")
    g.add_argument("--wait-learner", type=float, default=0.0, metavar="S",
                   help="po4ao: wait up to S seconds for a live learner before answering the plant, so that it "
                        "gets the warm-up episodes (default 0: a late learner is not an error)")
    g.add_argument("--summary-json", type=Path, default=None, metavar="PATH", help="write the run's counters and latencies as JSON")
    cli.add_log_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parsed = cli.service_config(build_parser(), argv, "actor")
    if isinstance(parsed, int):
        return parsed
    args, cfg = parsed
    if args.frames is not None and args.frames < 1:
        print("po4ao-actor: --frames must be >= 1", file=sys.stderr)
        return 2
    try:
        placement = place_actor(args.cpu, realtime=not args.no_realtime)
    except AffinityError as exc:
        print(f"po4ao-actor: {exc}", file=sys.stderr)
        return 2

    try:
        rerun_target = target_from_args(args, args.loop)
    except ValueError as exc:
        print(f"po4ao-actor: {exc}", file=sys.stderr)
        return 2

    bus_cfg = cli.bus_config_from_args(args)
    with cli.stop_on_signals() as stop:
        from po4ao.common.transport.bus import Bus

        with Bus(bus_cfg, role="actor") as bus, Recorder("actor", rerun_target) as recorder:
            lower_this_thread(LOOP_PRIORITY)  # Zenoh's threads, started at +1, now preempt the loop
            service = ActorService(cfg, bus, Keys(bus_cfg.loop), controller=args.controller, frames=args.frames,
                                   wait_plant_s=args.wait_plant, wait_learner_s=args.wait_learner, stop=stop, placement=placement,
                                   recorder=recorder)
            summary = service.run()
    if summary is None:
        return 0 if stop.is_set() else 1  # stopped while waiting for the plant: a clean exit
    lat = (f"latency {summary['latency_us_p50']:.0f} / {summary['latency_us_p99']:.0f} / "
           f"{summary['latency_us_max']:.0f} us (p50/p99/max)") if "latency_us_p50" in summary else "no frames"
    print(f"actor ({summary['controller']}): {summary['frames']} frames, {summary['episodes']} episodes, "
          f"phase {summary['phase']}, policy {summary['policy_version']}, guard events {summary['guard_events']}, "
          f"{lat}, rejected obs {summary['rejected_obs']}")
    if args.summary_json:
        args.summary_json.parent.mkdir(parents=True, exist_ok=True)
        args.summary_json.write_text(json.dumps(summary, indent=2) + "\n")
        log.info("summary written to %s", args.summary_json)
    return 0


__all__ = ["ActorService", "IntegratorRunner", "make_runner", "build_parser", "main"]
