"""`po4ao-actor`: the controller in the loop, on one pinned core.

Wiring: the calibration link (the plant's mask, modal basis, rate), the frames link (`ObsGate` in,
`CommandOut` out, `po4ao.common.transport.frames_link`), the replay link's sending end (`ReplaySender`), the
policy link's receiving end (`PolicyClient`), the runner (`po4ao.actor.runner`: PO4AO's
`EpisodeRunner`, the plain `IntegratorRunner`, the baselines, behind `po4ao.actor.switching.SwitchingRunner`),
the control link's server (`actor/control`: the operator switches the controller and sets the
integrator law, applied at the runner's episode boundaries), the counters and the status.

Every frame it takes the newest `Obs` from `plant/obs` (older ones still waiting enter the runner's
history first, `Runner.observe`: a skipped frame's observation is part of the next state), the
runner computes the full DM command v_t from the DM's (`Runner.step`), and the `Cmd` goes out on
`actor/cmd`; obs-received -> cmd-published and the runner's step time go into preallocated rings
(`LatencyRing`). Off that timed path, between frames: the runner's work that does not need the
next observation, the episodes it closed (one `ReplayChunk` each, handed to the replay sender's
thread) and the weights that came (decoded on the bus's thread, built on the policy link's
builder thread, handed to the runner, which swaps them in only at an episode boundary, only if
newer; with lockstep training, `po4ao.cycles_per_episode`, the Obs that opens a policy episode
waits until the weights trained on the episode before last are in, `Runner.awaited_training`). With `spin_wait` (a core of its own) it then sleeps until shortly before the next Obs is
due and polls for it from there, so that the step starts on an awake core. At stop the open episode is closed and shipped, its last row MISSING. Status (~1 Hz)
comes from its own thread.
"""

from __future__ import annotations

import functools
import gc
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.rerun_log import Recorder
from po4ao.common.service.affinity import AffinityError, lower_this_thread
from po4ao.common.service.counting import merged
from po4ao.common.service.latency import LatencyRing
from po4ao.common.service.options import Invocation, OptionError, ServiceCommand
from po4ao.common.transport.bus_types import BusLike
from po4ao.common.transport.calibration_link import fetch_calibration
from po4ao.common.transport.control_link import ControlRefused, ControlServer
from po4ao.common.transport.frames_link import CommandOut, ObsGate
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.policy_link import PolicyClient
from po4ao.common.transport.replay_link import ReplaySender
from po4ao.common.transport.status_link import StatusPublisher

from .build import make_runner
from .counters import ActorCounters
from .frame_log import FrameLog
from .options import ActorOptions
from .placement import LOOP_PRIORITY, place_actor
from .runner import Runner
from .switching import SwitchingRunner

log = logging.getLogger("po4ao.actor")

STATUS_WINDOW = 5000
"""Frames the status latency percentiles are taken over (the newest) [frames]."""
LATENCY_RING = 1 << 16
"""Frames the latency rings keep (the summary's percentiles are over these) [frames]."""
SPIN_LEAD_NS = 300_000
"""With spin_wait, how long before the next Obs is due (a period after this one) the loop starts
polling, at most [ns]. Polling the whole gap kept the core busy past the kernel's real-time share
(sched_rt_runtime_us, 95 %): throttled, it took the plant's FIFO time with it (5 % dropped frames)."""
SPIN_LEAD_MAX_FRACTION = 0.15
"""... and at most this share of the period, so that at any loop rate polling plus the step stay
well inside that real-time share [-]."""
SPIN_PERIODS = 2
"""With spin_wait, how long after a frame the loop polls for the next before it sleeps in `recv` [periods]."""
WAIT_PLANT_TOKEN_S = 10.0
"""How long the actor waits for the plant's session token after its calibration came [s]."""
LINGER_S = 1.0
"""After its last frame (--frames), the longest the actor waits for the plant to take its last command [s]."""
LEARNER_LOOK_S = 1.0
"""Lockstep training: how often a wait for the learner's weights checks that a learner is alive [s]."""


class ActorService:
    """The actor on a bus (`Bus` or `FakeBus`). `run()` returns the summary, or None when no
    calibration came. `runner_factory(cfg, mask, modal_basis, n_controlled)` replaces
    `make_runner(opts.controller, ...)` for the runner it starts with (tests); the controllers the
    operator switches to are built with `make_runner`."""

    def __init__(self, cfg: config_mod.Config, bus: BusLike, keys: Keys, opts: ActorOptions, *,
                 stop: threading.Event | None = None, runner_factory: Callable[..., Runner] | None = None,
                 placement: dict | None = None, recorder: Recorder | None = None):
        self.cfg, self.bus, self.keys, self.opts = cfg, bus, keys, opts
        self.stop = stop or threading.Event()
        self.learning = opts.controller == "po4ao"
        """po4ao: replay is shipped and weights are taken; the integrator does neither."""
        path = None
        if self.learning and runner_factory is None:
            from .inference import choose  # torch: only for the learned controller

            path = choose(opts.inference, opts.precision, opts.device)
        self._path = path
        self._make_runner = runner_factory or functools.partial(make_runner, opts.controller, path=path)
        self.inference_path = "none"
        """The policy's inference path and why (the start-up log's "inference: ..." line)."""
        self.placement = placement or {}
        self.counters = ActorCounters()
        self.replay = ReplaySender(bus, keys, logger=log)
        self.policy = PolicyClient(bus, keys, build=self._build_policy, logger=log)
        self.frame_log = FrameLog(recorder or Recorder("actor", None), cfg.po4ao.episode_frames)
        self.latency = LatencyRing(LATENCY_RING)
        self.step_time = LatencyRing(LATENCY_RING)
        self.runner: SwitchingRunner | None = None
        self.control = ControlServer(bus, keys, "actor", self._control, self._control_state, logger=log)
        self.gate: ObsGate | None = None
        self.commands: CommandOut | None = None
        self.n_act = 0
        self.state = "starting"
        self._period_ns = 0
        self.spin_wait, why = spin_wanted(opts.spin_wait, self.placement)
        """The frame loop polls for the next Obs from SPIN_LEAD_NS before it is due to SPIN_PERIODS
        periods after the last (`poll_for_obs`) instead of sleeping in `recv` until it comes: a core
        woken by the Obs starts the step with cold caches and, on a VM, after the hypervisor's wake-up."""
        log.info("between frames: %s (%s)", "polling for the next Obs" if self.spin_wait else "sleeping until it comes", why)

    # -- run --------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any] | None:
        status = StatusPublisher(self.bus, self.keys, "actor", self._snapshot, self.cfg.plant.status_period_s).start()
        self.control.start()
        try:
            cal = fetch_calibration(self.bus, self.keys, timeout_s=self.opts.wait_plant, stop=self.stop, logger=log)
            if cal is None:
                return None
            self._set_up(cal)
            obs_sub, cmd_pub = self._join_loop()
            self.state = "running"
            status.publish()
            try:
                self._answer_frames(obs_sub, cmd_pub)
            finally:
                self.state = "stopping"
                self.policy.close()
                self.frame_log.close()
                self.replay.close()
            self.state = "stopped"
            return self.summary()
        finally:
            self.state = "stopped"
            self.control.close()
            status.stop(final=True)

    def _set_up(self, cal) -> None:
        """The runner and the frames link's ends, from the plant's calibration."""
        self._check_plant_config(cal)
        mask = np.array(cal.mask, dtype=bool)
        self.n_act = int(mask.sum())
        self._period_ns = int(1e9 / cal.loop_hz)
        basis, n_controlled = np.array(cal.modal_basis, dtype=np.float32), int(cal.n_controlled)
        first: Runner = self._make_runner(self.cfg, mask, basis, n_controlled)
        build = functools.partial(self._build_runner, mask=mask, basis=basis, n_controlled=n_controlled)
        self.runner = SwitchingRunner(first, self.opts.controller, build, self.cfg, learning=self.learning)
        self.n_controlled = n_controlled
        self.gate = ObsGate(self.keys, self.n_act, self.counters, log)
        self.commands = CommandOut(self.keys, self.bus.zid, self.n_act, self.counters)
        log.info("actor ready: loop %r, controller %s, %d actuators, %d controlled modes, %.0f Hz, delay %d frames",
                 self.keys.loop_name, self.opts.controller, self.n_act, cal.n_controlled, cal.loop_hz, cal.delay_frames)
        describe = getattr(first, "describe_inference", None)  # PO4AO's runner
        if describe is not None:
            self.inference_path = describe()
            log.info("inference: %s", self.inference_path)

    def _build_policy(self, arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Any | None:
        """Weights -> a policy (the policy link's builder thread): the runner's, once there is one."""
        return self.runner.build_policy(arch, tensors) if self.runner is not None else None

    @property
    def _loop(self) -> tuple[SwitchingRunner, ObsGate]:
        """The runner and the Obs gate, once set up (every step of the frame loop comes after `_set_up`)."""
        if self.runner is None or self.gate is None:
            raise RuntimeError("the actor is not set up: no calibration yet")
        return self.runner, self.gate

    def _build_runner(self, controller: str, *, mask: np.ndarray, basis: np.ndarray, n_controlled: int) -> Runner:
        """A runner the operator switches to (on the switching runner's builder thread)."""
        runner = make_runner(controller, self.cfg, mask, basis, n_controlled, path=self._path)
        log.info("built the %s runner: it takes the loop at the next episode boundary", controller)
        return runner

    # -- control (the control link's thread) ------------------------------------------------------
    def _control(self, req):
        if self.runner is None:
            raise ControlRefused("action", f"the actor is not in the loop yet ({self.state}: waiting for the plant)")
        return self.runner.handle(req)

    def _control_state(self) -> dict[str, Any]:
        r = self.runner
        if r is None:
            return {"controller": self.opts.controller, "controller_requested": self.opts.controller,
                    "gain": self.cfg.control.gain, "leak": self.cfg.control.leak, "hold": False,
                    "warmup_requested": False, "policy_version": 0, "episode": 0, "phase": self.state}
        return r.state()

    def _join_loop(self):
        """Start the links, then declare this session's actor token: the plant may start frame 0."""
        k, bus = self.keys, self.bus
        if self.learning:
            self.replay.start()
            if self.policy.start():
                self.policy.settle()  # built here, before the first frame: the runner resumes on it
                self.policy.deliver(self.runner.offer_policy)
            else:
                log.info("no policy from %s yet (no learner, or none published): starting on warm-up", k.policy_latest)
            if self.opts.wait_learner > 0:
                if bus.wait_alive(k.alive("learner"), timeout_s=self.opts.wait_learner):
                    log.info("learner is alive")
                else:
                    log.warning("no learner after %.0f s: starting anyway (its warm-up data will be missed "
                                "until it subscribes)", self.opts.wait_learner)
        else:
            self.policy.answer_held()  # version 0, for a learner numbering its versions
        bus.watch_liveliness(k.alive_any("plant"), self.gate.on_plant_token)
        if not self.gate.wait_for_plant(WAIT_PLANT_TOKEN_S):
            log.error("no plant session token (%s) after %.0f s: every Obs will be refused ('publisher'); "
                      "is the plant older than this actor?", k.alive_any("plant"), WAIT_PLANT_TOKEN_S)
        obs_sub = bus.subscribe(k.obs, kind="latest", size=4)
        # The plant's optical-gain probes (a few a minute): the newest few are enough.
        self._gains_sub = bus.subscribe(k.optical_gains, kind="latest", size=4)
        cmd_pub = bus.publisher(k.cmd, kind="latest")
        bus.liveliness_token(k.alive_token("actor", bus.zid))  # names this session: the plant applies only its commands
        return obs_sub, cmd_pub

    def _check_plant_config(self, cal) -> None:
        """Warn where the plant runs other settings than ours for what the control law depends on."""
        try:
            plant_cfg = config_mod.from_toml(cal.config_toml)
        except Exception as exc:  # noqa: BLE001 - informative only
            log.warning("cannot read the plant's config from its calibration: %s", exc)
            return
        for section, key in (("control", "gain"), ("control", "leak"), ("loop", "loop_hz"),
                             ("loop", "delay_frames"), ("dm", "n_valid"), ("control", "n_controlled_modes")):
            a, b = getattr(getattr(self.cfg, section), key), getattr(getattr(plant_cfg, section), key)
            if a != b:
                log.warning("%s.%s: the actor runs %r, the plant %r (the actor's value is used for its control law)",
                            section, key, a, b)

    # -- the frame loop ---------------------------------------------------------------------------
    def _answer_frames(self, obs_sub, cmd_pub) -> None:
        (runner, gate), commands, c, policy, rr = self._loop, self.commands, self.counters, self.policy, self.frame_log
        assert commands is not None  # set up with the gate
        offer, lat_add, step_add, clock = runner.offer_policy, self.latency.add, self.step_time.add, time.perf_counter_ns
        period_ns, limit, rr_on = self._period_ns, self.opts.frames, rr.enabled
        lockstep_training = self.learning and self.cfg.po4ao.cycles_per_episode > 0
        guard_events, in_loop, overwritten = runner.guard_events, runner.policy_version, obs_sub.dropped
        switches = runner.switches
        gains_sub = self._gains_sub
        spin, spin_from, spin_until = self.spin_wait, 0, 0
        spin_lead_ns = min(SPIN_LEAD_NS, int(SPIN_LEAD_MAX_FRACTION * period_ns))
        gc.collect()
        gc.freeze()  # everything built so far is permanent: later collections skip it
        while not self.stop.is_set() and (limit is None or c.frames < limit):
            sample = None
            if spin and not len(obs_sub):  # sleep until shortly before the next Obs is due, then poll
                if (lead_ns := spin_from - clock()) > 0:
                    sample = obs_sub.recv(timeout_s=lead_ns / 1e9)  # an early Obs still wakes it at once
                if sample is None:
                    poll_for_obs(obs_sub, spin_until, clock)
            if sample is None:
                sample = obs_sub.recv(timeout_s=0.25)
            if sample is None:
                policy.deliver(offer)  # no frame in flight: a good moment to take weights in
                continue
            t0 = clock()
            spin_from, spin_until = t0 + period_ns - spin_lead_ns, t0 + SPIN_PERIODS * period_ns
            while (newer := obs_sub.try_recv()) is not None:  # behind (realtime): answer the newest frame only,
                if (skipped := gate.accept(sample.payload)) is not None:  # the older ones enter the history first
                    runner.observe(skipped)
                    c.skipped_obs += 1  # (a refused one is counted by the gate, once)
                sample = newer
            if obs_sub.dropped != overwritten:  # the ring overwrote older ones before they were read: skipped too
                c.skipped_obs += obs_sub.dropped - overwritten
                overwritten = obs_sub.dropped
            obs = gate.accept(sample.payload)
            if obs is None:
                continue
            if lockstep_training and (episode := runner.awaited_training(obs)) >= 0:
                self._await_training(obs, episode)
                t0 = clock()  # the wait is the learner's, counted apart: the latency is the actor's own
            t1 = clock()
            v = runner.step(obs)
            t2 = clock()
            version, controller = runner.answered_version, runner.answered_by
            cmd_pub.put(commands.encode(c.frames, obs.frame, v, version, controller))
            t3 = clock()
            lat_add(t3 - t0)
            step_add(t2 - t1)
            if t3 - t0 > period_ns:
                c.late_frames += 1
            c.frames += 1
            # off the timed path: the policy's work that does not need the next observation (unless
            # that one is already waiting: then step does it), rerun, the episode closed, weights
            if not len(obs_sub):
                runner.prepare_next()
            if rr_on:
                rr.add(obs.frame, t3 - t0, t2 - t1, version, controller, runner.phase)
            if runner.guard_events != guard_events:
                guard_events = runner.guard_events
                self._log_guard(obs.frame)
            if runner.switches != switches:  # another runner took the loop: not a policy swap
                switches, in_loop = runner.switches, runner.policy_version
                self._log_switch()
            if runner.policy_version != in_loop:  # a new policy took over at this boundary
                in_loop = runner.policy_version
                c.policy_swaps += 1
            if len(gains_sub):
                self._take_optical_gains(gains_sub)
            shipped = self._ship_finished()
            if rr_on and (shipped or rr.full):
                rr.flush()
            if policy.waiting:
                policy.deliver(offer)
        gc.unfreeze()
        if limit is not None and c.frames >= limit:
            self._linger(obs_sub)
        runner.finish()  # the open episode, its last row missing: no Obs will finalise it
        self._ship_finished()

    def _take_optical_gains(self, sub) -> None:
        """The plant's optical-gain measurements that came, for the runners that compensate for them."""
        runner, gate = self._loop
        while (sample := sub.try_recv()) is not None:
            msg = gate.accept_optical_gains(sample.payload, self.n_controlled)
            if msg is not None:
                runner.offer_optical_gains(msg.frame, np.array(msg.gains, dtype=np.float64))

    def _await_training(self, obs, episode: int) -> None:
        """Lockstep training: before Obs t is answered, take weights in until the runner has a policy
        trained on `episode`, a stop, or po4ao.sync_timeout_s (then the policy it has answers; logged)."""
        c, (runner, _), policy = self.counters, self._loop, self.policy
        t0 = time.monotonic()
        deadline = t0 + self.cfg.po4ao.sync_timeout_s
        self.state = "waiting_learner"
        next_look = t0
        while not self.stop.is_set():
            policy.deliver(runner.offer_policy)
            if runner.awaited_training(obs) < 0:
                break
            now = time.monotonic()
            why = f"after {self.cfg.po4ao.sync_timeout_s:.0f} s" if now >= deadline else ""
            if not why and now >= next_look:  # a learner that is gone will not answer: do not wait out the timeout
                next_look = now + LEARNER_LOOK_S
                why = "" if self.bus.alive(self.keys.alive("learner"), timeout_s=0.2) else "with no learner alive"
            if why:
                c.learner_wait_timeouts += 1
                log.warning("lockstep training: no weights trained on episode %d %s; frame %d goes on with "
                            "policy version %d", episode, why, obs.frame, runner.policy_version)
                break
            time.sleep(0.005)
        waited = time.monotonic() - t0
        self.state = "running"
        c.learner_waits += 1
        c.learner_wait_s += waited
        log.log(logging.INFO if c.learner_waits <= 3 else logging.DEBUG,
                "lockstep training: frame %d waited %.2f s for weights trained on episode %d", obs.frame, waited, episode)

    def _linger(self, obs_sub) -> None:
        """After the last frame of --frames, before the token goes: wait for the next Obs, the plant's
        token to go, a stop, or LINGER_S (the protocol's leave rule). Zenoh does not order the token's
        removal after the Cmd put before it, and the plant applies a Cmd only from a session whose token
        it still saw when the Cmd arrived: leaving at once can lose the last command."""
        end = time.monotonic() + LINGER_S
        while self._loop[1].plant_zids and not self.stop.is_set() and (left := end - time.monotonic()) > 0:
            if obs_sub.recv(timeout_s=min(left, 0.05)) is not None:
                return

    def _ship_finished(self) -> int:
        n = 0
        runner = self.runner
        while runner is not None and (chunk := runner.take_finished()) is not None:
            self.replay.ship(chunk)
            n += 1
        return n

    def _log_switch(self) -> None:
        runner = self._loop[0]
        if runner.last_switch is None:
            return
        frame, episode, was, now = runner.last_switch
        log.info("controller switch at frame %d, episode %d: %s -> %s (switches: %d)", frame, episode, was, now,
                 runner.switches)

    def _log_guard(self, frame: int) -> None:
        # the guard that fired is the one of the runner in the loop: its episodes in its numbering
        switching = self._loop[0]
        r: Runner = switching.runner(switching.in_loop) or switching
        if switching.in_loop == "po4ao":
            log.warning("divergence guard at frame %d: %s; the integrator runs the rest of episode %d and policy "
                        "version %d stays out of the loop until a newer one trained on episode %d arrives (guard events: %d)",
                        frame, r.guard_reason, r.episode, r.suspended_version, r.episode, r.guard_events)
        else:
            log.warning("divergence guard at frame %d: %s; the integrator runs the rest of episode %d, %s answers "
                        "again from the next (guard events: %d)", frame, r.guard_reason, r.episode, switching.in_loop,
                        r.guard_events)

    # -- status -----------------------------------------------------------------------------------
    def status(self, last: int | None = STATUS_WINDOW) -> dict[str, float]:
        """The Status counters: the frame loop's, the links', the runner's and the latencies [us]."""
        r = self.runner
        runner = {"episodes": r.episode if r else 0, "policy_phase": int(r is not None and r.phase == "policy"),
                  "policy_version": r.policy_version if r else 0, "guard_events": r.guard_events if r else 0,
                  **(r.counters if r else {})}
        times = {**self.latency.stats_us("latency_us", last), **self.step_time.stats_us("step_us", last)}
        if self.latency.n:
            times["latency_us_max_ever"] = self.latency.max_ns / 1e3
        return merged(self.counters.status(), self.replay.status(), self.policy.counters.status(), runner, times,
                      self.control.status())

    def _snapshot(self) -> tuple[str, dict, str]:
        r = self.runner
        state = self.state if self.state != "running" or r is None else r.phase
        if r is None:
            msg = f"{self.cfg.name}, controller {self.opts.controller}"
        else:
            s = r.state()
            msg = (f"{self.cfg.name}, controller {s['controller_requested']}, {s['controller']} in the loop, "
                   f"policy {r.policy_version}, {r.controller} answering")
        return state, self.status(), msg

    def summary(self) -> dict[str, Any]:
        r = self.runner
        out: dict[str, Any] = {
            "scenario": self.cfg.name,
            "loop": self.keys.loop_name,
            "controller": self.opts.controller,
            "controller_at_stop": r.in_loop if r is not None else "none",
            "phase": r.phase if r is not None else "none",
            "in_loop": r.controller if r is not None else "none",
            "n_act": self.n_act,
            "cpus": self.placement.get("cpus"),
            "realtime_priority": self.placement.get("realtime"),
            "inference_path": self.inference_path,
            "spin_wait": self.spin_wait,
        }
        out.update(self.status(last=None))
        return out


# ---------------------------------------------------------------------------------------------
# Command line

DESCRIPTION = ("The controller in the loop: takes the plant's observations, publishes DM commands (PO4AO after "
               "warm-up, or the plain integrator), ships replay to the learner and swaps in its policy weights at "
               "episode boundaries.")


def poll_for_obs(obs_sub, until_ns: int, clock: Callable[[], int] = time.perf_counter_ns) -> bool:
    """Poll `obs_sub` until a sample is buffered (True) or `clock()` passes `until_ns` [ns] (False),
    yielding the core (and the GIL, for Zenoh's callback thread) between looks."""
    yield_core = os.sched_yield
    while not len(obs_sub):
        if clock() >= until_ns:
            return False
        yield_core()
    return True


def spin_wanted(mode: str, placement: dict) -> tuple[bool, str]:
    """Whether the frame loop polls for the next Obs (`ActorOptions.spin_wait`), and why (the log)."""
    if mode != "auto":
        return mode == "on", f"--spin-wait {mode}"
    own_core = len(placement.get("cpus") or ()) == 1 and bool(placement.get("realtime"))
    return own_core, ("a core of its own at SCHED_FIFO" if own_core else "not pinned to one core at SCHED_FIFO: "
                      "polling would take the time of whatever shares the core")


def _serve(inv: Invocation) -> dict[str, Any] | None:
    opts: ActorOptions = inv.opts
    try:
        placement = place_actor(opts.cpu, realtime=opts.realtime)
    except AffinityError as exc:
        raise OptionError(str(exc)) from None
    from po4ao.common.transport.bus import Bus

    with Bus(inv.bus_cfg, role="actor") as bus, Recorder("actor", inv.rerun) as recorder:
        lower_this_thread(LOOP_PRIORITY)  # Zenoh's threads, started at +1, now preempt the loop
        service = ActorService(inv.cfg, bus, Keys(inv.bus_cfg.loop), opts, stop=inv.stop, placement=placement,
                               recorder=recorder)
        return service.run()


def _describe(summary: dict[str, Any]) -> str:
    lat = (f"latency {summary['latency_us_p50']:.0f} / {summary['latency_us_p99']:.0f} / "
           f"{summary['latency_us_max']:.0f} us (p50/p99/max)") if "latency_us_p50" in summary else "no frames"
    return (f"actor ({summary['controller']}): {summary['frames']} frames, {summary['episodes']} episodes, "
            f"phase {summary['phase']}, policy {summary['policy_version']}, guard events {summary['guard_events']}, "
            f"{lat}, rejected obs {summary['rejected_obs']}")


COMMAND = ServiceCommand("actor", DESCRIPTION, ActorOptions, _serve, _describe)
main, build_parser = COMMAND.main, COMMAND.build_parser


__all__ = ["ActorService", "build_parser", "main"]
