"""`po4ao-plant`: the simulated telescope + SCAO system as a service (or a standalone closed loop).

Over the bus, every frame the plant publishes `Obs` on `plant/obs` and takes the answering `Cmd` from
`actor/cmd`:
- lockstep (default): it waits for the command of frame t before stepping (deterministic for a seed;
  `plant.paced` also holds it to loop_hz, so a learner beside it trains as much per frame as on sky;
  with lockstep training, `po4ao.cycles_per_episode`, it waits up to po4ao.sync_timeout_s + 5 s for
  a live actor, which may be waiting for the learner's weights); no command within
  `plant.cmd_timeout_s` (or no live actor) and the internal integrator takes the
  frame (safe mode), which it leaves as soon as an actor's command for the current frame arrives;
- realtime: it ticks on the wall clock at `loop.loop_hz`; a command that misses its tick is a dropped
  frame (the last command is held, at most `plant.cmd_timeout_s`), and with no live actor, or past
  that, the internal integrator takes over.
Each frame is counted as the actor's, held or safe mode (`accounting.PlantCounters`); the loops read
time and wait only through their clock (`clock.Clock`), so tests run them on simulated time.
Every Obs says which command the DM took at the previous step (`applied_command`, `applied_source`,
`applied_frame`: the stepper's record of it). Fault injection (`plant.inject_drop_fraction`,
`injection.DropInjector`) discards the actor's command of a scheduled frame as if it were late: the
frame is held as on a missed realtime tick, in both modes.
Every Cmd goes through the frames link's gate (`po4ao.common.transport.frames_link.CmdGate`): schema,
version, loop, shape, dtype, finite values; a session that held one of the loop's actor liveliness
tokens when the Cmd arrived; the current frame. A rejected one is counted by reason ('publisher'
for a foreign session), logged, and never reaches the DM. The loop is one (`PlantService._run`);
what lockstep and realtime do differently is its timing (`Lockstep`, `Realtime`).
An operator console (`plant/control`, po4ao.common.transport.control_link) can put the plant in safe
mode: from the next frame the internal integrator answers every frame, in both modes (the actor's
commands still arrive, lockstep still waits for them, and they are counted in `overridden_cmds`, not
applied) until it is turned off; then the actor's commands are applied again from the next frame.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from po4ao.common import config as config_mod
from po4ao.common.rerun_log import ColumnBuffer, Recorder
from po4ao.common.service.affinity import lower_this_thread, try_realtime_priority
from po4ao.common.service.counting import merged
from po4ao.common.service.options import Invocation
from po4ao.common.telemetry import TelemetryWriter
from po4ao.common.transport.bus_types import BusLike
from po4ao.common.transport.control_link import ControlServer
from po4ao.common.transport.frames_link import CmdGate, ObsWriter
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import (
    OPTICAL_GAIN_RANGE,
    Calibration,
    Cmd,
    ControlRequest,
    OpticalGains,
    Science,
    Status,
    encode,
)

from .accounting import LoopTiming, PlantCounters
from .clock import Clock, SystemClock
from .injection import DropInjector
from .model import PlantModel
from .options import PlantOptions
from .stepper import SystemStepper, run_standalone

log = logging.getLogger("po4ao.plant")

LOCKSTEP_TRAINING_MARGIN_S = 5.0
"""Lockstep training: how much longer than po4ao.sync_timeout_s lockstep waits for a live actor's command [s]."""
RERUN_COLUMNS = ("residual_nm", "strehl", "saturated_actuators", "safe_mode", "dropped_frames")
"""Per-frame scalars the plant sends to rerun, as columns every RERUN_FLUSH frames."""
RERUN_FLUSH = 500
"""Frames per column send [frames]."""
RERUN_IMAGE_EVERY = 50
"""Decimation of the residual map, DM command and WFS images (10 Hz at 500 Hz) [frames]."""
RERUN_PSF_EVERY = 1000
"""Period of the long-exposure PSF image [frames]."""


@dataclass
class HeldCommand:
    """The actor's last command, applied again on each tick it misses (realtime) or whose command is
    discarded (fault injection), at most cmd_timeout_s."""

    command: np.ndarray | None = None
    version: int = 0
    """The policy version that made it (0: an integrator)."""
    frame: int = -1
    """The frame whose Obs it answered [frames]."""
    ticks: int = 0
    """Consecutive ticks it has been held [ticks]."""


class PlantService:
    """The plant on the bus: publishes observations, applies validated commands, falls back to safe mode.

    `keys_or_bus_cfg`: the loop's `Keys`, or the `BusConfig` naming the loop. `clock` (default: the
    real one) gives every time the loops read and every wait (paced sleep, tick, command deadline),
    so that a test can run the loops on simulated time. `stop` ends the run between frames.
    """

    def __init__(self, stepper: SystemStepper, bus: BusLike, keys_or_bus_cfg: Keys | config_mod.BusConfig,
                 opts: PlantOptions, *, clock: Clock | None = None, recorder: Recorder | None = None,
                 stop: threading.Event | None = None):
        self.stepper = stepper
        self.system = stepper.system
        self.cfg = stepper.system.cfg
        self.bus = bus
        self.keys = keys_or_bus_cfg if isinstance(keys_or_bus_cfg, Keys) else Keys(keys_or_bus_cfg.loop)
        self.opts = opts
        self.clock: Clock = clock or SystemClock()
        self.stop = stop or threading.Event()
        self.n_act = self.system.geometry.n_valid
        self.counts = PlantCounters()
        self.timing = LoopTiming(stepper.stats_from)
        self.safe_mode = False
        """The internal integrator drives the DM now (for any reason)."""
        self.operator_safe_mode = False
        """The operator asked for safe mode (`plant/control`): read once per frame, before its Obs."""
        self.control: ControlServer | None = None
        self._no_cmd = False
        """Lockstep: the last frame had no command in time (the next one waits only a short grace)."""
        p = self.cfg.plant
        self.injector = DropInjector(p.inject_drop_fraction, p.inject_drop_burst, p.seed)
        self.max_held = max(1, round(p.cmd_timeout_s * self.cfg.loop.loop_hz))
        """The most consecutive frames a command is held before safe mode [frames]."""
        self.state = "starting"
        self.cmd_gate = CmdGate(self.keys, self.n_act, self.counts, self.clock.perf_counter_ns, log)
        """The frames link's end here: which commands are applied, and which actors are alive."""
        self._seq = {"obs": 0, "status": 0, "science": 0, "optical_gains": 0}
        self._gains_sent = 0  # the stepper's optical-gain probes published so far
        self._last_status = -float("inf")
        self.rerun = recorder or Recorder("plant", None)
        self._rr = ColumnBuffer(RERUN_COLUMNS, RERUN_FLUSH)

    # -- set-up ------------------------------------------------------------------------------------
    def _calibration_payload(self) -> bytes:
        cal = self.system.calibration
        return encode(
            Calibration(
                loop=self.keys.loop_name,
                session=self.bus.zid,
                mask=np.asarray(self.system.geometry.mask),
                modal_basis=cal.modal_basis.astype(np.float32),
                n_controlled=cal.n_controlled,
                command_matrix=cal.command_matrix.astype(np.float32),
                loop_hz=float(self.cfg.loop.loop_hz),
                delay_frames=int(self.cfg.loop.delay_frames),
                config_toml=config_mod.to_toml(self.cfg),
            )
        )

    def run(self) -> dict[str, Any]:
        k, bus = self.keys, self.bus
        calibration = self._calibration_payload()
        self._obs_pub = bus.publisher(k.obs, kind="latest")
        # from the loop thread: dropped rather than waited for when a viewer's link is slow
        self._status_pub = bus.publisher(k.status("plant"), kind="lossy")
        self._science_pub = bus.publisher(k.science, kind="lossy")
        self._optical_gains_pub = bus.publisher(k.optical_gains, kind="lossy")
        self._cmd_sub = bus.subscribe(k.cmd, kind="latest", size=64)
        self._obs_writer = ObsWriter(loop=k.loop_name, session=bus.zid, n_act=self.n_act)
        bus.queryable(k.calibration, lambda _payload: calibration)
        self.control = ControlServer(bus, k, "plant", self._on_control, self.control_state, logger=log).start()
        bus.watch_liveliness(k.alive_any("actor"), self.cmd_gate.on_actor_token)
        bus.liveliness_token(k.alive("plant"))
        bus.liveliness_token(k.alive_token("plant", bus.zid))  # names this session: the actor takes Obs only from it
        log.info("plant up: loop %r, %s mode, scenario %s, %d actuators, %d controlled modes",
                 k.loop_name, self.cfg.plant.mode, self.cfg.name, self.n_act, self.system.calibration.n_controlled)
        self.stepper.reset()
        self.injector.reset(self.cfg.plant.seed)
        if self.injector.enabled:
            log.warning("fault injection: %.1f %% of the actor's commands discarded, in bursts of 1 .. %d frames",
                        100 * self.injector.fraction, self.injector.max_burst)
        try:
            if self.cfg.plant.mode == "lockstep":
                self._wait_for_actor()
                self.state = "running"
                self._run(Lockstep(self))
            else:
                self.state = "running"
                self._run(Realtime(self))
        finally:
            self.control.close()
        self.state = "stopped"
        self._flush_rerun()
        self._publish_status(force=True)
        return self.summary()

    def _wait_for_actor(self) -> None:
        wait_s = self.opts.wait_actor
        if self.cmd_gate.actor_alive.is_set() or wait_s <= 0:
            return
        log.info("lockstep: waiting up to %.0f s for an actor", wait_s)
        deadline = self.clock.perf_counter() + wait_s
        while not self.stop.is_set() and (left := deadline - self.clock.perf_counter()) > 0:
            if self.clock.wait(self.cmd_gate.actor_alive, min(left, 0.2)):
                return
            self._publish_status()
        if not self.cmd_gate.actor_alive.is_set():
            log.warning("no actor after %.0f s: starting on the internal integrator (safe mode)", wait_s)

    # -- one frame's parts ---------------------------------------------------------------------------
    def _done(self) -> bool:
        return self.stop.is_set() or (self.opts.frames is not None and self.stepper.n_recorded >= self.opts.frames)

    def _publish_obs(self) -> int:
        """Publish the current frame's Obs (and its science image, when it has one); when [clock ns]."""
        st = self.stepper
        f = st.frame
        # into the writer's preallocated payload (float64 obs written as float32 in place)
        self._obs_pub.put(self._obs_writer.encode(self._seq["obs"], self.clock.time_ns(), f.frame, f.obs, float(f.residual_nm),
                                                  self.safe_mode, st.applied_command, st.applied_source, st.applied_frame))
        self._seq["obs"] += 1
        if f.psf is not None:
            self._publish_science(f)
        return self.clock.perf_counter_ns()

    def _publish_science(self, f) -> None:
        """The science frame of `f`, with the residual map, the DM's command and the long exposure
        (from the system's state before `prefetch` moves it on; every science.decimation frames)."""
        system, sci = self.system, self.system.science
        peak, long_exposure = sci.peak_dl, sci.long_exposure()
        self._science_pub.put(encode(Science(
            loop=self.keys.loop_name, session=self.bus.zid, seq=self._seq["science"], frame=f.frame,
            strehl=float(sci.strehl(f.psf)), strehl_long=float(long_exposure.max() / peak),
            psf=(sci.cut(f.psf) / peak).astype(np.float32), residual_nm=float(f.residual_nm),
            residual_map=(system.last_residual * 1e9).astype(np.float32), command=self.stepper.applied_command,
            psf_long=(sci.cut(long_exposure) / peak).astype(np.float32))))
        self._seq["science"] += 1

    def _take_cmd(self, frame: int, deadline: float, until_token_goes: bool = False) -> tuple[Cmd | None, int]:
        """The first valid Cmd for `frame` that arrives by `deadline` [clock s], and when it arrived
        [clock ns; 0 with none]; everything else is counted and dropped. until_token_goes: give up when no actor
        token is left (a long wait: no command will come)."""
        while True:
            remaining = deadline - self.clock.perf_counter()
            # looked at least once: a command may have come while the plant was busy past the deadline
            sample = self.clock.recv(self._cmd_sub, min(max(remaining, 0.0), 0.25))
            if sample is None:
                if remaining <= 0 or self.stop.is_set() or (until_token_goes and not self.cmd_gate.actor_alive.is_set()):
                    return None, 0
                continue
            cmd = self.cmd_gate.accept(sample.payload, frame, sample.t_ns)
            if cmd is not None:
                return cmd, sample.t_ns

    def _accept(self, frame: int, cmd: Cmd, latency_ns: int) -> HeldCommand:
        """Frame `frame` goes to the actor's `cmd` (leaving safe mode): counted and timed."""
        version = _policy_in_loop(cmd)
        self.timing.frame(frame, latency_ns, False, version > 0)
        self.counts.cmd_frames += 1
        self._set_safe_mode(False)
        return HeldCommand(np.array(cmd.command, dtype=float), version, frame)  # a copy: it outlives the reader's buffer

    def _hold(self, frame: int, held: HeldCommand) -> None:
        """A live actor missed the tick of `frame` (realtime), or its command was discarded (fault
        injection): its last command once more (dropped, held)."""
        self.counts.dropped_frames += 1
        self.counts.held_frames += 1
        self.timing.frame(frame, None, True, held.version > 0)
        held.ticks += 1

    def _missed(self, frame: int, held: HeldCommand, alive: bool, why: str) -> tuple[np.ndarray, bool, HeldCommand]:
        """No command for `frame` to apply: the held one (a live actor, at most max_held frames), else
        safe mode (dropped when a live actor missed it). (command, safe, the held command after)."""
        if alive and held.command is not None and held.ticks < self.max_held:
            self._hold(frame, held)
            return held.command, False, held
        if not alive:
            why = "no live actor"
        elif held.command is not None:
            why = f"no command for {self.max_held} frames"
        return self._safe_frame(frame, why, dropped=alive), True, HeldCommand()

    def _advance(self, command: np.ndarray, safe: bool, held: HeldCommand, injected: bool) -> None:
        """Step with the chosen command: the actor's for the current frame, the held one, or safe mode's."""
        if safe:
            self.stepper.advance(command, safe_mode=True, injected=injected)
        else:
            source = "actor" if held.ticks == 0 else "held"
            self.stepper.advance(command, policy_version=held.version, source=source, answered=held.frame, injected=injected)
        if len(self.stepper.optical_gains) != self._gains_sent:
            self._publish_optical_gains()

    def _publish_optical_gains(self) -> None:
        """The stepper's new optical-gain probes, for the linear controllers' compensation (OpticalGains)."""
        probes = self.stepper.optical_gains
        if len(probes) < self._gains_sent:  # the stepper was reset
            self._gains_sent = 0
        for frame, gains in probes[self._gains_sent:]:
            self._optical_gains_pub.put(encode(OpticalGains(
                loop=self.keys.loop_name, session=self.bus.zid, seq=self._seq["optical_gains"], frame=int(frame),
                gains=np.clip(gains, *OPTICAL_GAIN_RANGE).astype(np.float32))))
            self._seq["optical_gains"] += 1
        self._gains_sent = len(probes)

    def _operator_frame(self, frame: int, cmd: Cmd | None, latency_ns: int | None) -> np.ndarray:
        """Frame `frame` in operator safe mode: the internal integrator's, the actor's `cmd` (timed) not applied."""
        self.counts.overridden_cmds += cmd is not None
        self.timing.frame(frame, latency_ns, False, False)
        self._set_safe_mode(True, "the operator asked for it")
        return self.stepper.internal_command()

    def _safe_frame(self, frame: int, why: str, dropped: bool = False) -> np.ndarray:
        """Frame `frame` goes to the internal integrator (safe mode); `dropped`: a live actor missed it."""
        self.counts.dropped_frames += dropped
        self.timing.frame(frame, None, dropped, False)
        self._set_safe_mode(True, why)
        return self.stepper.internal_command()

    def _set_safe_mode(self, on: bool, why: str = "") -> None:
        if on != self.safe_mode:
            self.safe_mode = on
            self.state = "safe_mode" if on else "running"
            if on:
                log.warning("safe mode: internal integrator in the loop (%s)", why)
            else:
                log.info("actor commands again: leaving safe mode")
            self._publish_status(force=True)

    def _lockstep_wait(self, period: float) -> float:
        """How long lockstep waits for the current frame's command [s]: a frame period with no live
        actor; after a frame without a command (safe mode) with a live actor a short grace (a slow
        actor can still catch up and take over again) instead of the full cmd_timeout_s every frame."""
        timeout = self.cfg.plant.cmd_timeout_s
        if not self.cmd_gate.actor_alive.is_set():
            return period
        if self._no_cmd:
            return min(timeout, max(10 * period, 0.02))
        if self.cfg.po4ao.cycles_per_episode > 0:  # lockstep training: the actor may wait for the learner first
            return max(timeout, self.cfg.po4ao.sync_timeout_s + LOCKSTEP_TRAINING_MARGIN_S)
        return timeout

    def _stepped(self, command: np.ndarray) -> None:
        self._to_rerun(command)
        self._publish_status()

    # -- the loop ----------------------------------------------------------------------------------
    def _run(self, timing: Lockstep | Realtime) -> None:
        """Frame after frame until done: Obs out, the frame's command in (by the timing's deadline),
        the DM stepped; `timing` is what lockstep and realtime do differently."""
        held = HeldCommand()  # the actor's last command: what a missed tick or a discarded command's frame holds
        ahead = timing.ahead and self.stepper.system.delay >= 2
        if ahead:
            log.info("%s: each next frame is measured while the actor computes (loop delay %d frames)",
                     self.cfg.plant.mode, self.stepper.system.delay)
        timing.start()
        while not self._done():
            timing.before_obs()
            frame = self.stepper.frame.frame
            operator = self.operator_safe_mode  # a request during the frame takes effect at the next one
            t_pub = self._publish_obs()
            if ahead:  # the same frames as without (the delay hides v_t from frame t + 1); the numba
                self.stepper.prefetch()  # kernels run without the GIL, so the Cmd is mostly stamped when it comes
            drop = self.injector.drop()  # drawn every frame, whatever the actor does: the schedule is the seed's
            deadline, why_none, until_token_goes = timing.deadline()
            cmd, t_cmd = self._take_cmd(frame, deadline, until_token_goes)
            if cmd is not None and timing.late(t_cmd, deadline):
                cmd = None  # it came after the tick (the plant only looked later): missed all the same
            self._no_cmd = cmd is None
            injected = cmd is not None and drop and not operator
            if operator:  # still paced by the actor's answers, which are not applied
                command, safe, held = self._operator_frame(frame, cmd, None if cmd is None else t_cmd - t_pub), True, HeldCommand()
            elif injected:  # discarded as if it had missed the frame
                self.counts.injected_drops += 1
                command, safe, held = timing.discarded(frame, held)
            elif cmd is not None:
                held = self._accept(frame, cmd, t_cmd - t_pub)
                command, safe = cast(np.ndarray, held.command), False
            else:
                command, safe, held = timing.missing(frame, held, why_none)
            timing.before_apply(deadline)
            self._advance(command, safe, held, injected)
            timing.after_apply(deadline)
            self._stepped(command)


    # -- rerun (buffered columns and decimated images; nothing when off) ---------------------------
    def _to_rerun(self, command: np.ndarray) -> None:
        """After a step: the recorded frame's scalars into the column buffer; every RERUN_IMAGE_EVERY
        frames the images of the new current frame; every RERUN_PSF_EVERY the long exposure."""
        rec = self.rerun
        if not rec.enabled:
            return
        f, s = self.stepper.frame, self.system
        now = self.clock.time_ns()
        row = self.stepper.last_figures
        self._rr.add(f.frame - 1, now, row["residual_nm"], row["strehl"], row["n_saturated"], row["safe_mode"],
                     self.counts.dropped_frames)
        if self._rr.full:
            rec.send(self._rr)
        if f.frame % RERUN_IMAGE_EVERY == 0:
            rec.image("residual_map", f.frame, now, s.last_residual * 1e9)
            rec.image("dm_command", f.frame - 1, now, s.geometry.to_grid(command))
            rec.image("wfs", f.frame, now, s.wfs_images())
        if f.frame % RERUN_PSF_EVERY == 0 and s.science.n_exposures:
            le = s.science.cut(s.science.long_exposure())
            rec.image("psf_long", f.frame, now, np.log10(np.maximum(le / s.science.peak_dl, 1e-6)))

    def _flush_rerun(self) -> None:
        if self.rerun.enabled:
            self.rerun.send(self._rr)

    # -- reporting -----------------------------------------------------------------------------------
    def counters(self) -> dict[str, float]:
        """The Status counters: frames applied (the stepper's), the plant's counts (rejected commands
        as `rejected_cmds`, `rejected_cmds_<reason>`), the current frame's gauges, the latency."""
        f = self.stepper.current
        return merged({"frames": self.stepper.n_recorded, "safe_mode_frames": self.stepper.safe_mode_frames,
                       "operator_safe_mode": int(self.operator_safe_mode)},
                      self.counts.status(),
                      {"residual_nm": float(f.residual_nm) if f is not None else 0.0,
                       "saturated_actuators": float(f.n_saturated) if f is not None else 0.0},
                      self.timing.recent.stats_us("latency_us"),
                      self.control.status() if self.control is not None else {})

    # -- control (on Zenoh's thread: sets a flag the loop reads once per frame) ----------------------
    def _on_control(self, req: ControlRequest) -> tuple[str, str]:
        """Action 'safe_mode' (the only one besides 'state', which ControlServer answers)."""
        self.operator_safe_mode = bool(req.on)
        what = ("the internal integrator answers every frame, the actor's commands are not applied" if req.on else
                "the actor's commands are applied again (safe mode goes on by itself without a live actor)")
        return "next frame", f"operator safe mode {'on' if req.on else 'off'}: {what}"

    def control_state(self) -> dict[str, Any]:
        """The plant's control state: the operator's safe mode, safe mode now (any reason), frames."""
        return {"safe_mode": self.operator_safe_mode, "safe_mode_active": self.safe_mode, "frames": self.stepper.n_recorded}

    def _publish_status(self, force: bool = False) -> None:
        now = self.clock.perf_counter()
        if not force and now - self._last_status < self.cfg.plant.status_period_s:
            return
        self._last_status = now
        msg = Status(loop=self.keys.loop_name, session=self.bus.zid, seq=self._seq["status"], service="plant", state=self.state,
                     counters=self.counters(), message=f"{self.cfg.name}, {self.cfg.plant.mode}")
        self._status_pub.put(encode(msg))
        self._seq["status"] += 1

    def summary(self) -> dict[str, Any]:
        extra: dict[str, Any] = {k: v for k, v in self.counters().items() if k not in ("residual_nm", "saturated_actuators")}
        extra.update(self.timing.summary())
        extra.update(mode=self.cfg.plant.mode, loop=self.keys.loop_name, paced=bool(self.cfg.plant.paced))
        return self.stepper.finish(extra)


class Lockstep:
    """Lockstep timing: each frame waits for its command (`PlantService._lockstep_wait`), at most
    loop_hz when `plant.paced`; no command in time: the internal integrator takes the frame; a
    discarded (injected) command's frame holds the last one."""

    def __init__(self, plant: PlantService):
        self.plant = plant
        self.period = 1.0 / plant.cfg.loop.loop_hz
        self.ahead = bool(plant.opts.lockstep_prefetch)
        self._next_step = 0.0

    def start(self) -> None:
        self._next_step = self.plant.clock.perf_counter()

    def before_obs(self) -> None:
        if self.plant.cfg.plant.paced:  # at most loop_hz; a frame that took longer is not made up by a burst
            clock = self.plant.clock
            self._next_step = max(self._next_step + self.period, clock.perf_counter())
            clock.sleep_until(self._next_step)

    def deadline(self) -> tuple[float, str, bool]:
        """(deadline [clock s], why a frame without a command goes to safe mode, give up when the actor's token goes)."""
        p = self.plant
        wait = p._lockstep_wait(self.period)
        return p.clock.perf_counter() + wait, f"no command within {wait:.3f} s", wait > p.cfg.plant.cmd_timeout_s

    def late(self, t_cmd_ns: int, deadline: float) -> bool:
        return False  # lockstep waits for the frame's command: never too late

    def discarded(self, frame: int, held: HeldCommand) -> tuple[np.ndarray, bool, HeldCommand]:
        p = self.plant
        return p._missed(frame, held, p.cmd_gate.actor_alive.is_set(), "a command discarded, none to hold")

    def missing(self, frame: int, held: HeldCommand, why: str) -> tuple[np.ndarray, bool, HeldCommand]:
        p = self.plant
        why = "no live actor" if not p.cmd_gate.actor_alive.is_set() else why
        return p._safe_frame(frame, why), True, HeldCommand()

    def before_apply(self, deadline: float) -> None:
        return None

    def after_apply(self, deadline: float) -> None:
        return None


class Realtime:
    """Realtime timing: a tick every period on the wall clock; a command that misses its tick (or is
    discarded) is a dropped frame: the last command is held, at most `max_held` ticks, then safe mode."""

    def __init__(self, plant: PlantService):
        self.plant = plant
        self.period = 1.0 / plant.cfg.loop.loop_hz
        self.ahead = True  # the next frame does not depend on this command: simulate it meanwhile
        self._next_tick = 0.0

    def start(self) -> None:
        self._next_tick = self.plant.clock.perf_counter()

    def before_obs(self) -> None:
        return None

    def deadline(self) -> tuple[float, str, bool]:
        return self._next_tick + self.period, "no command yet", False

    def late(self, t_cmd_ns: int, deadline: float) -> bool:
        return t_cmd_ns > deadline * 1e9

    def discarded(self, frame: int, held: HeldCommand) -> tuple[np.ndarray, bool, HeldCommand]:
        return self.missing(frame, held, "no command yet")

    def missing(self, frame: int, held: HeldCommand, why: str) -> tuple[np.ndarray, bool, HeldCommand]:
        p = self.plant
        return p._missed(frame, held, p.cmd_gate.actor_alive.is_set(), why)

    def before_apply(self, deadline: float) -> None:
        self.plant.clock.sleep_until(deadline)  # apply at the tick, not before: the frame rate is the clock's

    def after_apply(self, deadline: float) -> None:
        now = self.plant.clock.perf_counter()
        self._next_tick = deadline if now - deadline < self.period else now  # a period behind: no burst to catch up



def _policy_in_loop(cmd: Cmd) -> int:
    """The policy version that made `cmd`, 0 when an integrator did (warm-up, divergence guard)."""
    return int(cmd.policy_version) if cmd.controller == "po4ao" else 0


# ---------------------------------------------------------------------------------------------
# Command line

DESCRIPTION = ("The simulated telescope + single-conjugate AO system (PAPYRUS by default): publishes observations "
               "and applies commands over Zenoh, or runs its own integrator (--standalone).")


def serve(inv: Invocation, make_system: Callable[[config_mod.Config], PlantModel]) -> dict[str, Any]:
    """The plant's body (`po4ao.plant.main`, and `po4ao.plant.oopao.serve` on a user's own OOPAO
    objects): `make_system(cfg)` builds the model."""
    cfg, opts = inv.cfg, inv.opts
    if opts.backend is not None:
        cfg.plant.backend = opts.backend
        cfg.validate()
    if opts.rt_priority is not None and not try_realtime_priority(opts.rt_priority + 1):
        log.warning("--rt-priority %d: SCHED_FIFO not permitted here; normal scheduling", opts.rt_priority)
    if opts.out:
        opts.out.mkdir(parents=True, exist_ok=True)
        (opts.out / "config.toml").write_text(config_mod.to_toml(cfg))
        opts.summary_json = opts.summary_json or opts.out / "summary.json"
        opts.telemetry = opts.telemetry or opts.out / "telemetry.h5"
    elif opts.summary_json:
        opts.summary_json.parent.mkdir(parents=True, exist_ok=True)
        opts.summary_json.with_suffix(".config.toml").write_text(config_mod.to_toml(cfg))
    telemetry = TelemetryWriter(opts.telemetry, {"config_toml": config_mod.to_toml(cfg)}) if opts.telemetry else None
    try:
        if opts.standalone:
            return run_standalone(cfg, opts.frames or 10_000, telemetry, progress=opts.progress, stop=inv.stop,
                                  stats_from=opts.stats_from, system=make_system(cfg))
        from po4ao.common.transport.bus import Bus

        system = make_system(cfg)
        with Recorder("plant", inv.rerun) as recorder, Bus(inv.bus_cfg, role="plant") as bus:
            if opts.rt_priority is not None:
                lower_this_thread(opts.rt_priority)  # Zenoh's threads, started at +1, now preempt the loop
            # A probe stalls the loop for its push-pulls: realtime ticks would be missed.
            probes = 0 if cfg.plant.mode == "realtime" else None
            stepper = SystemStepper(system, frames=opts.frames, telemetry=telemetry, stats_from=opts.stats_from,
                                    optical_gain_every=probes)
            return PlantService(stepper, bus, inv.bus_cfg, opts, recorder=recorder, stop=inv.stop).run()
    finally:
        if telemetry is not None:
            telemetry.close()


def describe(summary: dict[str, Any]) -> str:
    """The plant's one-line summary of a run (the command line's last log line)."""
    return (f"{summary['scenario']}: {summary['frames']} frames at {summary['frames_per_s']:.0f} frames/s, "
            f"residual {summary['residual_nm_rms']:.1f} nm rms (open loop {summary['open_loop_nm_rms']:.1f}, "
            f"oracle {summary['oracle_nm_rms']:.1f}), Strehl at {summary['science_wavelength_nm']:.0f} nm "
            f"{summary['strehl_1450']:.3f}, "
            f"saturation {summary['saturation_fraction']:.2%}")


__all__ = ["DESCRIPTION", "PlantService", "describe", "run_standalone", "serve"]
