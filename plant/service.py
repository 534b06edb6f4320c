"""`po4ao-plant`: the simulated telescope + SCAO system as a service (or a standalone closed loop).

Over the bus, every frame the plant publishes `Obs` on `plant/obs` and takes the answering `Cmd` from
`actor/cmd`:
- lockstep (default): it waits for the command of frame t before stepping (deterministic for a seed;
  `plant.paced` also holds it to loop_hz, so a learner beside it trains as much per frame as on sky);
  no command within `plant.cmd_timeout_s` (or no live actor) and the internal integrator takes the
  frame (safe mode), which it leaves as soon as an actor's command for the current frame arrives;
- realtime: it ticks on the wall clock at `loop.loop_hz`; a command that misses its tick is a dropped
  frame (the last command is held), and with no live actor the internal integrator takes over.
Every Cmd is validated: its publisher must be the session that holds the loop's actor liveliness
token (`alive/actor/<zid>`), then schema, version, loop, shape, dtype, finite values, frame; a
rejected one is counted by reason ('publisher' for a foreign session), logged, and never reaches the DM.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from po4ao.common.service import cli
from po4ao.common import config as config_mod
from po4ao.common.service.affinity import lower_this_thread, try_realtime_priority
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Calibration, Cmd, MessageError, Obs, Science, Status, decode, encode
from po4ao.common.rerun_log import ColumnBuffer, Recorder, add_rerun_args, target_from_args
from po4ao.common.service.counting import Rejections
from po4ao.common.service.latency import LatencyRing
from po4ao.common.telemetry import TelemetryWriter

from .stepper import SystemStepper, run_standalone
from .sim.system import AOSystem

log = logging.getLogger("po4ao.plant")

RERUN_COLUMNS = ("residual_nm", "strehl", "saturated_actuators", "safe_mode", "dropped_frames")
"""Per-frame scalars the plant sends to rerun, as columns every RERUN_FLUSH frames."""
RERUN_FLUSH = 500
"""Frames per column send [frames]."""
RERUN_IMAGE_EVERY = 50
"""Decimation of the residual map, DM command and WFS images (10 Hz at 500 Hz) [frames]."""
RERUN_PSF_EVERY = 1000
"""Period of the long-exposure PSF image [frames]."""


class PlantService:
    """The plant on the bus: publishes observations, applies validated commands, falls back to safe mode."""

    def __init__(self, stepper: SystemStepper, bus: Any, bus_cfg: config_mod.BusConfig, frames: int | None, wait_actor_s: float,
                 recorder: Recorder | None = None):
        self.stepper = stepper
        self.system = stepper.system
        self.cfg = stepper.system.cfg
        self.bus = bus
        self.keys = Keys(bus_cfg.loop)
        self.frames = frames
        self.wait_actor_s = wait_actor_s
        self.n_act = self.system.geometry.n_valid
        self.stop = threading.Event()
        self.rejected = Rejections("Cmd", log)
        self.stale_cmds = 0
        self.dropped_frames = 0
        """Realtime ticks a live actor missed: on the held command or, past cmd_timeout_s, in safe mode."""
        self.held_frames = 0
        """Realtime ticks on the last command held (cmd_frames + held_frames + safe-mode frames = frames)."""
        self.cmd_frames = 0
        self.timing = LoopTiming(stepper.stats_from)
        self.safe_mode = False
        self.state = "starting"
        self._actor_alive = threading.Event()
        self._actor_zids: set[str] = set()
        """Zenoh sessions holding an actor token of this loop: the only publishers whose Cmd is applied."""
        self._seq = {"obs": 0, "status": 0, "science": 0}
        self._last_status = 0.0
        self.rerun = recorder or Recorder("plant", None)
        self._rr = ColumnBuffer(RERUN_COLUMNS, RERUN_FLUSH)

    # -- set-up ------------------------------------------------------------------------------------
    def _calibration_payload(self) -> bytes:
        cal = self.system.calibration
        return encode(
            Calibration(
                loop=self.keys.loop_name,
                mask=np.asarray(self.system.geometry.mask),
                modal_basis=cal.modal_basis.astype(np.float32),
                n_controlled=cal.n_controlled,
                command_matrix=cal.command_matrix.astype(np.float32),
                loop_hz=float(self.cfg.loop.loop_hz),
                delay_frames=int(self.cfg.loop.delay_frames),
                config_toml=config_mod.to_toml(self.cfg),
            )
        )

    def _on_actor(self, key: str, alive: bool) -> None:
        zid = self.keys.token_zid("actor", key)
        if alive:
            if zid is None:
                log.warning("an actor token without a session id (%s): its commands will be refused", key)
                return
            self._actor_zids.add(zid)
            self._actor_alive.set()
            log.info("actor is alive (%s)", key)
        else:
            self._actor_zids.discard(zid)
            if not self._actor_zids:
                self._actor_alive.clear()
            log.warning("actor's liveliness token is gone (%s)", key)

    def run(self) -> dict[str, Any]:
        k, bus = self.keys, self.bus
        calibration = self._calibration_payload()
        self._obs_pub = bus.publisher(k.obs, kind="latest")
        # from the loop thread: dropped rather than waited for when a viewer's link is slow
        self._status_pub = bus.publisher(k.status("plant"), kind="lossy")
        self._science_pub = bus.publisher(k.science, kind="lossy")
        self._cmd_sub = bus.subscribe(k.cmd, kind="latest", size=64)
        bus.queryable(k.calibration, lambda _payload: calibration)
        bus.watch_liveliness(k.alive_any("actor"), self._on_actor)
        bus.liveliness_token(k.alive("plant"))
        bus.liveliness_token(k.alive_token("plant", bus.zid))  # names this session: the actor takes Obs only from it
        log.info("plant up: loop %r, %s mode, scenario %s, %d actuators, %d controlled modes",
                 k.loop_name, self.cfg.plant.mode, self.cfg.name, self.n_act, self.system.calibration.n_controlled)
        self.stepper.reset()
        if self.cfg.plant.mode == "lockstep":
            self._wait_for_actor()
            self.state = "running"
            self._run_lockstep()
        else:
            self.state = "running"
            self._run_realtime()
        self.state = "stopped"
        self._flush_rerun()
        self._publish_status(force=True)
        return self.summary()

    def _wait_for_actor(self) -> None:
        if self._actor_alive.is_set() or self.wait_actor_s <= 0:
            return
        log.info("lockstep: waiting up to %.0f s for an actor", self.wait_actor_s)
        deadline = time.monotonic() + self.wait_actor_s
        while not self.stop.is_set() and time.monotonic() < deadline:
            if self._actor_alive.wait(0.2):
                return
            self._publish_status()
        if not self._actor_alive.is_set():
            log.warning("no actor after %.0f s: starting on the internal integrator (safe mode)", self.wait_actor_s)

    # -- the loop ----------------------------------------------------------------------------------
    def _done(self) -> bool:
        return self.stop.is_set() or (self.frames is not None and self.stepper.n_recorded >= self.frames)

    def _publish_obs(self) -> int:
        f = self.stepper.current
        t_ns = time.time_ns()
        self._obs_pub.put(encode(Obs(loop=self.keys.loop_name, seq=self._seq["obs"], t_ns=t_ns, frame=f.frame,
                                     obs=f.obs.astype(np.float32), residual_nm=float(f.residual_nm), safe_mode=self.safe_mode)))
        self._seq["obs"] += 1
        if f.psf is not None:
            self._publish_science(f)
        return time.perf_counter_ns()

    def _publish_science(self, f) -> None:
        sci = self.system.science
        img = (sci.cut(f.psf) / sci.peak_dl).astype(np.float32)
        self._science_pub.put(encode(Science(loop=self.keys.loop_name, seq=self._seq["science"], frame=f.frame,
                                             strehl=float(sci.strehl(f.psf)), strehl_long=float(sci.strehl()), psf=img)))
        self._seq["science"] += 1

    def _take_cmd(self, frame: int, timeout_s: float) -> tuple[Cmd, int] | tuple[None, None]:
        """The first valid Cmd for `frame` within `timeout_s` and when it arrived [perf_counter ns];
        everything else is counted and dropped."""
        deadline = time.perf_counter() + timeout_s
        while True:
            remaining = deadline - time.perf_counter()
            # looked at least once: a command may have come while the plant was busy past the deadline
            sample = self._cmd_sub.recv(timeout_s=min(max(remaining, 0.0), 0.25))
            if sample is None:
                if remaining <= 0 or self.stop.is_set():
                    return None, None
                continue
            if sample.source not in self._actor_zids:
                # not the loop's actor (another process on the key, a test tool, a stale actor)
                self.rejected.add("publisher", f"Cmd from session {sample.source} which holds no actor token of loop {self.keys.loop_name}")
                continue
            try:
                cmd = decode(sample.payload, Cmd, loop=self.keys.loop_name, n_act=self.n_act)
            except MessageError as exc:
                self.rejected.add(exc.reason, str(exc))
                continue
            if cmd.frame < frame:
                self.stale_cmds += 1  # an answer to an earlier frame: late, never applied out of order
                continue
            if cmd.frame > frame:
                self.rejected.add("frame", f"Cmd for frame {cmd.frame} while frame {frame} is current")
                continue
            return cmd, sample.t_ns

    def _set_safe_mode(self, on: bool, why: str = "") -> None:
        if on != self.safe_mode:
            self.safe_mode = on
            self.state = "safe_mode" if on else "running"
            if on:
                log.warning("safe mode: internal integrator in the loop (%s)", why)
            else:
                log.info("actor commands again: leaving safe mode")
            self._publish_status(force=True)

    def _run_lockstep(self) -> None:
        timeout = self.cfg.plant.cmd_timeout_s
        period = 1.0 / self.cfg.loop.loop_hz
        next_step = time.perf_counter()
        while not self._done():
            if self.cfg.plant.paced:
                # at most loop_hz; a frame that took longer is not made up by a burst
                next_step = max(next_step + period, time.perf_counter())
                _sleep_until(next_step)
            frame = self.stepper.current.frame
            t_pub = self._publish_obs()
            # No live actor: wait a frame period. Safe mode with a live actor: a short grace (a slow
            # actor can still catch up and take over again) instead of the full timeout every frame.
            if not self._actor_alive.is_set():
                wait = period
            else:
                wait = timeout if not self.safe_mode else min(timeout, max(10 * period, 0.02))
            cmd, t_cmd = self._take_cmd(frame, wait)
            if cmd is not None:
                self.timing.frame(frame, t_cmd - t_pub, False, _policy_in_loop(cmd) > 0)
                self.cmd_frames += 1
                self._set_safe_mode(False)
                command = np.asarray(cmd.command, dtype=float)
                self.stepper.advance(command, policy_version=_policy_in_loop(cmd))
            else:
                self.timing.frame(frame, None, False, False)
                self._set_safe_mode(True, "no live actor" if not self._actor_alive.is_set() else f"no command within {wait:.3f} s")
                command = self.stepper.internal_command()
                self.stepper.advance(command, safe_mode=True)
            self._to_rerun(command)
            self._publish_status()

    def _run_realtime(self) -> None:
        period = 1.0 / self.cfg.loop.loop_hz
        next_tick = time.perf_counter()
        held: np.ndarray | None = None
        held_version = 0
        max_held = max(1, round(self.cfg.plant.cmd_timeout_s * self.cfg.loop.loop_hz))
        n_held = 0  # consecutive ticks on a held command: a stalled actor keeps its token alive
        ahead = self.stepper.system.delay >= 2
        if ahead:
            log.info("realtime: each next frame is measured while the actor computes (loop delay %d frames)",
                     self.stepper.system.delay)
        while not self._done():
            frame = self.stepper.current.frame
            t_pub = self._publish_obs()
            if ahead:  # the next frame does not depend on this command: simulate it meanwhile
                self.stepper.prefetch()
            deadline = next_tick + period
            cmd, t_cmd = self._take_cmd(frame, max(deadline - time.perf_counter(), 0.0))
            if cmd is not None and t_cmd > deadline * 1e9:
                cmd = None  # it came after the tick (the plant only looked later): missed all the same
            if cmd is not None:
                self.timing.frame(frame, t_cmd - t_pub, False, _policy_in_loop(cmd) > 0)
                self.cmd_frames += 1
                self._set_safe_mode(False)
                held = np.asarray(cmd.command, dtype=float)
                held_version = _policy_in_loop(cmd)
                command, safe = held, False
                n_held = 0
            elif self._actor_alive.is_set() and held is not None and n_held < max_held:
                self.dropped_frames += 1  # missed its tick: hold the last command
                self.held_frames += 1
                self.timing.frame(frame, None, True, held_version > 0)
                command, safe = held, False
                n_held += 1
            else:
                missed = self._actor_alive.is_set()  # a live actor's command missed the tick: dropped too
                self.dropped_frames += missed
                self.timing.frame(frame, None, missed, False)
                why = "no live actor" if not self._actor_alive.is_set() else (
                    "no command yet" if held is None and n_held == 0 else f"no command for {max_held} ticks")
                self._set_safe_mode(True, why)
                command, safe = self.stepper.internal_command(), True
                held = None
            _sleep_until(deadline)  # apply at the tick, not before: the frame rate is the wall clock's
            self.stepper.advance(command, safe_mode=safe, policy_version=held_version)
            next_tick = deadline if time.perf_counter() - deadline < period else time.perf_counter()
            self._to_rerun(command)
            self._publish_status()

    # -- rerun (buffered columns and decimated images; nothing when off) ---------------------------
    def _to_rerun(self, command: np.ndarray) -> None:
        """After a step: the recorded frame's scalars into the column buffer; every RERUN_IMAGE_EVERY
        frames the images of the new current frame; every RERUN_PSF_EVERY the long exposure."""
        rec = self.rerun
        if not rec.enabled:
            return
        f, s = self.stepper.current, self.system
        now = time.time_ns()
        row = self.stepper.last
        self._rr.add(f.frame - 1, now, row["residual_nm"], row["strehl"], row["n_saturated"], row["safe_mode"], self.dropped_frames)
        if self._rr.full:
            rec.send(self._rr)
        if f.frame % RERUN_IMAGE_EVERY == 0:
            rec.image("residual_map", f.frame, now, s.last_residual * 1e9)
            rec.image("dm_command", f.frame - 1, now, s.geometry.to_grid(command))
            rec.image("wfs", f.frame, now, s.wfs.pupil_images(s.last_wfs))
        if f.frame % RERUN_PSF_EVERY == 0 and s.science.n_exposures:
            le = s.science.cut(s.science.long_exposure())
            rec.image("psf_long", f.frame, now, np.log10(np.maximum(le / s.science.peak_dl, 1e-6)))

    def _flush_rerun(self) -> None:
        if self.rerun.enabled:
            self.rerun.send(self._rr)

    # -- reporting -----------------------------------------------------------------------------------
    def timing_summary(self) -> dict[str, float]:
        """The loop's timing over the statistics window (the summary's `window_*`)."""
        t = self.timing
        out = {"window_frames": t.frames, "window_dropped_frames": t.dropped, "window_policy_frames": t.policy,
               "window_dropped_share": t.dropped / t.frames if t.frames else 0.0}
        out.update(t.window.stats_us("window_latency_us"))
        return out

    def counters(self) -> dict[str, float]:
        f = self.stepper.current
        c: dict[str, float] = {
            "frames": self.stepper.n_recorded,
            "cmd_frames": self.cmd_frames,
            "safe_mode_frames": self.stepper.safe_mode_frames,
            "dropped_frames": self.dropped_frames,
            "held_frames": self.held_frames,
            "stale_cmds": self.stale_cmds,
            "rejected_cmds": self.rejected.total,
            "residual_nm": float(f.residual_nm) if f is not None else 0.0,
            "saturated_actuators": float(f.n_saturated) if f is not None else 0.0,
        }
        c.update(self.timing.recent.stats_us("latency_us"))
        for reason, n in self.rejected.by_reason.items():
            c[f"rejected_{reason}"] = n
        return c

    def _publish_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_status < self.cfg.plant.status_period_s:
            return
        self._last_status = now
        msg = Status(loop=self.keys.loop_name, seq=self._seq["status"], service="plant", state=self.state,
                     counters=self.counters(), message=f"{self.cfg.name}, {self.cfg.plant.mode}")
        self._status_pub.put(encode(msg))
        self._seq["status"] += 1

    def summary(self) -> dict[str, Any]:
        extra: dict[str, Any] = {k: v for k, v in self.counters().items() if k not in ("residual_nm", "saturated_actuators")}
        extra.update(self.timing_summary())
        extra.update(mode=self.cfg.plant.mode, loop=self.keys.loop_name, paced=bool(self.cfg.plant.paced))
        return self.stepper.finish(extra)


class LoopTiming:
    """The loop's timing as the plant sees it: obs published -> valid command taken, per answered
    frame, and the frames dropped (realtime: no command by the tick), over the newest frames (the
    status) and over the statistics window (from `stats_from` on: the summary's `window_*`)."""

    def __init__(self, stats_from: int, window_size: int = 1 << 17):
        self.stats_from = stats_from
        self.recent = LatencyRing(1 << 16)
        self.window = LatencyRing(window_size)
        """Latencies of the window's answered frames [ns] (its newest `window_size` when longer)."""
        self.frames = 0
        self.dropped = 0
        self.policy = 0
        """Window frames whose command came from a learned policy (PO4AO in the loop) [frames]."""

    def frame(self, frame: int, latency_ns: int | None, dropped: bool, policy: bool) -> None:
        if latency_ns is not None:
            self.recent.add(latency_ns)
        if frame < self.stats_from:
            return
        self.frames += 1
        self.dropped += dropped
        self.policy += policy
        if latency_ns is not None:
            self.window.add(latency_ns)


def _sleep_until(t: float) -> None:
    """Sleep to perf_counter() == t: the OS sleep to 0.1 ms before, then spin (sleep overshoots)."""
    while (now := time.perf_counter()) < t:
        if t - now > 2e-4:
            time.sleep(t - now - 1e-4)


def _policy_in_loop(cmd: Cmd) -> int:
    """The policy version that made `cmd`, 0 when an integrator did (warm-up, divergence guard)."""
    return int(cmd.policy_version) if cmd.controller == "po4ao" else 0


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="po4ao-plant",
        description="The simulated telescope + single-conjugate AO system (PAPYRUS by default): "
        "publishes observations and applies commands over Zenoh, or runs its own integrator (--standalone).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=cli.config_epilog(),
    )
    cli.add_config_args(p)
    cli.add_bus_args(p)
    add_rerun_args(p)
    g = p.add_argument_group("run")
    g.add_argument("--standalone", action="store_true", help="closed loop on the internal integrator, no bus at all")
    g.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frames (default: standalone 10000, service: run until stopped)")
    g.add_argument("--realtime", action="store_true", help="tick on the wall clock (same as --set plant.mode=realtime)")
    g.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run the loop thread at SCHED_FIFO N and Zenoh's threads at N+1, so that they preempt it "
                        "(where permitted; default: normal scheduling). Pin the plant with taskset")
    g.add_argument("--wait-actor", type=float, default=60.0, metavar="S", help="lockstep: wait up to S seconds for a live actor before frame 0 (default 60)")
    g.add_argument("--stats-from", type=int, default=None, metavar="FRAME",
                   help="first frame of the summary statistics and the long-exposure PSF (default: half of --frames)")
    g.add_argument("--out", type=Path, default=None, metavar="DIR", help="write config.toml, summary.json and telemetry.h5 into DIR")
    g.add_argument("--summary-json", type=Path, default=None, metavar="PATH", help="write the run's summary (residual, Strehl, ...) as JSON")
    g.add_argument("--telemetry", type=Path, default=None, metavar="PATH", help="write per-frame telemetry (HDF5)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_log_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parsed = cli.service_config(build_parser(), argv, "plant")
    if isinstance(parsed, int):
        return parsed
    args, cfg = parsed
    try:
        rerun_target = target_from_args(args, args.loop)
    except ValueError as exc:
        print(f"po4ao-plant: {exc}", file=sys.stderr)
        return 2
    if args.realtime:
        cfg.plant.mode = "realtime"
    if args.rt_priority is not None and not try_realtime_priority(args.rt_priority + 1):
        print(f"po4ao-plant: --rt-priority {args.rt_priority}: SCHED_FIFO not permitted here; normal scheduling", file=sys.stderr)
    summary_path = args.summary_json or (args.out / "summary.json" if args.out else None)
    telemetry_path = args.telemetry or (args.out / "telemetry.h5" if args.out else None)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "config.toml").write_text(config_mod.to_toml(cfg))
    elif summary_path:
        summary_path.parent.mkdir(parents=True, exist_ok=True)
        summary_path.with_suffix(".config.toml").write_text(config_mod.to_toml(cfg))

    telemetry = TelemetryWriter(telemetry_path, {"config_toml": config_mod.to_toml(cfg)}) if telemetry_path else None
    try:
        with cli.stop_on_signals() as stop:
            if args.standalone:
                summary = run_standalone(cfg, args.frames or 10_000, telemetry, progress=not args.no_progress, stop=stop,
                                         stats_from=args.stats_from)
            else:
                bus_cfg = cli.bus_config_from_args(args)
                with Recorder("plant", rerun_target) as recorder:
                    summary = _service(cfg, bus_cfg, args.frames, args.wait_actor, telemetry, stop, args.stats_from, recorder,
                                       args.rt_priority)
    finally:
        if telemetry is not None:
            telemetry.close()
    print(f"{summary['scenario']}: {summary['frames']} frames at {summary['frames_per_s']:.0f} frames/s, "
          f"residual {summary['residual_nm_rms']:.1f} nm rms (open loop {summary['open_loop_nm_rms']:.1f}, "
          f"oracle {summary['oracle_nm_rms']:.1f}), Strehl at {cfg.science.wavelength_nm:.0f} nm "
          f"{summary['strehl_1450']:.3f}, saturation {summary['saturation_fraction']:.2%}")
    if summary_path:
        summary_path.parent.mkdir(parents=True, exist_ok=True)
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        log.info("summary written to %s", summary_path)
    return 0


def _service(cfg, bus_cfg, frames: int | None, wait_actor_s: float, telemetry, stop: threading.Event,
             stats_from: int | None = None, recorder: Recorder | None = None, rt_priority: int | None = None) -> dict[str, Any]:
    from po4ao.common.transport.bus import Bus

    system = AOSystem(cfg)
    with Bus(bus_cfg, role="plant") as bus:
        if rt_priority is not None:
            lower_this_thread(rt_priority)  # Zenoh's threads, started at +1, now preempt the loop
        service = PlantService(SystemStepper(system, frames=frames, telemetry=telemetry, stats_from=stats_from), bus, bus_cfg,
                               frames, wait_actor_s, recorder)
        service.stop = stop
        return service.run()


__all__ = ["PlantService", "main", "build_parser", "run_standalone"]
