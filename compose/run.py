"""`po4ao run`: the paper's comparison in one command.

For each controller, a fresh plant, actor (and, for PO4AO, learner) run as separate processes on a
free loopback port under the run's own loop name, on identical turbulence: the same config and seed,
the same frames. The integrator runs at `reference_gain` (and, with --gain-scan, at each scan gain);
PO4AO runs its warm-up, pre-training and training, then the evaluation frames with the policy still
adapting; any other actor controller (--controllers: modal-gains, predictive) runs as the integrator
does, its own tuning inside its frames. Every controller is judged on the same evaluation window: the
last `eval_frames` frames. The integrator phases run by default inside the plant's process
(--in-plant: one `po4ao-plant --standalone` child on its internal integrator, the same law, config
and files, the same residual sequence bit for bit, no actor and no bus: ~2.5x the frames/s;
`po4ao.compose.in_plant`); --no-in-plant runs them over the bus like the others.

The run folder:
    config.toml            the effective config every service ran
    run.json               the protocol: frames, window, loop, children's command lines and exits; per
                           phase in_plant, wall_s (its frames [s]: from every service alive, in the
                           plant from its start) and total_s (first child's start to exit [s])
    telemetry/<label>.h5   per controller: observations, commands, residuals, modes, PSFs (HDF5)
    services/*.json        each service's own summary (counters, latencies, the learning history;
                           an in-plant phase has its plant's only)
    logs/*.log             each service's log
    summary.json, report.md, figures/*.png   the comparison (po4ao.analysis.report)
    recording.rrd          every service's rerun recording, merged (--rerun save, the default; the
                           in-plant phases are not in it)

Any child dying makes the run stop everything and exit 1, naming the child and quoting its log;
Ctrl-C (or SIGTERM) stops everything cleanly and exits 130.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import shutil
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from po4ao.actor.options import CONTROLLERS, ActorOptions
from po4ao.common import config as config_mod
from po4ao.common.rerun_log import Fleet, RerunTarget, parse_target
from po4ao.common.service import cli
from po4ao.common.service.options import add_options, options_from_args
from po4ao.learner.checkpoint import episode_dir
from po4ao.learner.options import LearnerOptions
from po4ao.plant.options import PlantOptions

from .children import STOP_TIMEOUT_S, Child, ChildFailed, Children, describe_exit
from .in_plant import LogProgress, can_run_in_plant
from .launch import Watch, core_plan, new_loop_name, plant_endpoint, service_argv, start_services

log = logging.getLogger("po4ao.compose")

INTEGRATOR = "integrator"
PO4AO = "po4ao"


@dataclass
class RunOptions:
    """`po4ao run`: the integrator and PO4AO on identical turbulence, then the report."""

    train_episodes: int = 40
    """PO4AO's episodes after warm-up and before the evaluation window (pre-training and training) [episodes]."""
    eval_episodes: int = 10
    """Episodes of the evaluation window, the last of every controller's run [episodes]."""
    reference_gain: float = 0.4
    """Gain of the reference integrator (the paper's on-sky setting) [-]."""
    gain_scan: list[float] = field(default_factory=list)
    """Extra integrator gains to run, besides the reference (--gain-scan alone: 0.2 0.3 0.5 0.6 0.7 0.8 0.9 1.0 1.2 1.4) [-]."""
    controllers: list[str] = field(default_factory=list)
    """Actor controllers to run, in this order (integrator: with its gain scan; modal-gains, predictive, po4ao); default: integrator, po4ao."""
    skip_integrator: bool = False
    """Run PO4AO only (no comparison in the report)."""
    skip_po4ao: bool = False
    """Run the integrator(s) only."""
    paced: bool = True
    """Hold PO4AO's lockstep loop to loop.loop_hz, as on sky (off: as fast as the processes go)."""
    learner_device: str = "auto"
    """Where the learner trains: auto (CUDA if present), cpu or cuda."""
    loop: str = ""
    """Loop name (default: a fresh run-XXXXXXXX, so runs on one network never mix)."""
    connect: list[str] = field(default_factory=list)
    """Extra Zenoh endpoints every service connects to (e.g. a router shared with a viewer)."""
    start_timeout_s: float = 180.0
    """Longest wait for the services' liveliness tokens [s]."""
    stop_timeout_s: float = STOP_TIMEOUT_S
    """Longest wait for a service to exit after SIGTERM (a learner finishes its cycle, then writes its checkpoint and summary) before it is killed [s]."""
    in_plant: bool = True
    """Integrator phases run as the plant's own integrator, no actor, no bus (the same residual sequence, ~2.5x the frames/s; lockstep, no fault injection); --no-in-plant: over the bus."""


DEFAULT_SCAN = [0.2, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.4]
"""The best-gain scan's gains [-]. Above 1: the pyramid's optical gains (0.5-0.7 on the paper's nights)
lower the loop's effective gain to g x g_opt, and on night 3 the residual still fell at 0.9."""


@dataclass
class Phase:
    """One controller's run."""

    label: str
    controller: str
    """The actor's --controller."""
    gain: float
    """control.gain: the integrator's gain, the starting gain of modal-gains and predictive [-]."""

    @property
    def learns(self) -> bool:
        """With a learner (PO4AO): its loop is paced to loop_hz, its actor waits for the learner."""
        return self.controller == "po4ao"


def plan_frames(cfg: config_mod.Config, opts: RunOptions) -> tuple[int, int]:
    """(frames per controller, first frame of the evaluation window)."""
    ep = cfg.po4ao.episode_frames
    train = (cfg.po4ao.warmup_episodes + opts.train_episodes) * ep
    return train + opts.eval_episodes * ep, train


def phases(opts: RunOptions) -> list[Phase]:
    """The controllers' runs, in order: each of `opts.controllers` once (default: integrator, po4ao),
    less the skipped ones; the gain scan right after the integrator. Each is labelled by its
    controller's name ("integrator-gX.XX" for a scan gain). Raises ValueError for an unknown controller."""
    out = []
    for name in dict.fromkeys(opts.controllers or [INTEGRATOR, PO4AO]):
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")
        if (name == INTEGRATOR and opts.skip_integrator) or (name == PO4AO and opts.skip_po4ao):
            continue
        out.append(Phase(name, name, opts.reference_gain))
        if name == INTEGRATOR:
            out += [Phase(f"{INTEGRATOR}-g{g:.2f}", "integrator", g) for g in opts.gain_scan if abs(g - opts.reference_gain) > 1e-9]
    return out


class Experiment:
    """Runs the phases one after the other, then the analysis.

    `on_frames(label, frames, text)` (optional) hears of each phase's progress: the frames run since
    the last call and the progress bar's text. `keep` {label: that phase's record in an earlier
    run.json of this folder} names phases already run to the end on this config: they are not run
    again, their telemetry enters the analysis as it is (`po4ao bench` resuming)."""

    def __init__(self, cfg: config_mod.Config, opts: RunOptions, out: Path, progress: bool = True, argv: list[str] | None = None,
                 rerun: RerunTarget | None = None, on_frames: Callable[[str, int, str], None] | None = None,
                 keep: Mapping[str, dict[str, Any]] | None = None):
        self.cfg = cfg
        self.on_frames = on_frames
        self.keep = dict(keep or {})
        self.opts = opts
        self.out = out
        self.progress = progress
        self.loop = opts.loop or new_loop_name()
        self.frames, self.eval_from = plan_frames(cfg, opts)
        self.cores = core_plan()
        self.stop = threading.Event()
        self.rerun = rerun or RerunTarget()
        self.rerun.recording_id = self.rerun.recording_id or self.loop
        self.fleet: Fleet | None = None
        self.record: dict[str, Any] = {
            "scenario": cfg.name, "loop": self.loop, "frames": self.frames, "eval_from": self.eval_from,
            "eval_frames": self.frames - self.eval_from, "episode_frames": cfg.po4ao.episode_frames,
            "warmup_episodes": cfg.po4ao.warmup_episodes, "options": dataclasses.asdict(opts),
            "cores": self.cores, "command": argv, "phases": {},
        }

    # -- files ------------------------------------------------------------------------------------
    def _write_record(self) -> None:
        (self.out / "run.json").write_text(json.dumps(self.record, indent=2) + "\n")

    def telemetry_path(self, label: str) -> Path:
        return self.out / "telemetry" / f"{label}.h5"

    # -- one controller ------------------------------------------------------------------------------
    SERVICES = ("plant", "actor", "learner")
    """The services whose files a phase writes under services/ (summary_json <service>-<label>.json)."""

    def clear_phase(self, label: str) -> None:
        """Delete what an earlier run of phase `label` left in this folder: its learner checkpoint
        (the learner would resume from it: PO4AO trained on top of the interrupted run), the
        services' summaries, logs and its telemetry, so that the phase starts afresh and nothing of
        the old run is read as the new one's (a log is appended to: its old progress lines would be
        read as the new run's). Unlinking, never writing: a file that `po4ao bench --linear-from`
        hard-linked from another folder stays as it is there."""
        svc, logs = self.out / "services", self.out / "logs"
        for path in (svc / f"learner-{label}.ckpt", *(svc / f"{s}-{label}.json" for s in self.SERVICES),
                     *(logs / f"{s}-{label}.log" for s in self.SERVICES),
                     *svc.glob(f".learner-{label}.ckpt.*.tmp"), self.telemetry_path(label)):
            path.unlink(missing_ok=True)
        shutil.rmtree(episode_dir(svc / f"learner-{label}.ckpt"), ignore_errors=True)  # its replay episodes

    def in_plant(self, ph: Phase) -> bool:
        """Whether phase `ph` runs inside the plant's process (--in-plant, and the standalone plant
        reproduces its bus run: `can_run_in_plant`)."""
        return self.opts.in_plant and can_run_in_plant(self.cfg, ph.controller)

    def _sets(self, ph: Phase) -> list[str]:
        """The phase's --set overrides: its gain, and the pacing. PO4AO's loop is paced to loop_hz: the
        learner then gets the training time per frame it would have on sky. The linear controllers
        have no learner (their tuning is in the actor's step) and run as fast as lockstep goes."""
        return [f"control.gain={ph.gain}", f"plant.paced={'true' if ph.learns and self.opts.paced else 'false'}"]

    def run_phase(self, ph: Phase) -> dict[str, Any]:
        """Run one controller as fresh processes (the phase's files of an earlier run deleted first:
        done here, where the files are named, so that `po4ao run` into a used folder and a resumed
        bench both get it): the services over the bus, or an integrator phase in the plant's process
        when `in_plant` says so. Followed until the plant has run its frames, then stopped."""
        self.clear_phase(ph.label)
        in_plant = self.in_plant(ph)
        rec: dict[str, Any] = {"controller": ph.controller, "gain": ph.gain, "in_plant": in_plant, "children": {}}
        self.record["phases"][ph.label] = rec
        started = time.monotonic()
        with Children(self.opts.stop_timeout_s) as children, contextlib.ExitStack() as context:
            started_phase = self._start_in_plant(ph, children, rec) if in_plant else self._start_on_bus(ph, children, rec, context)
            if started_phase is None:
                return rec
            plant, watch, frames_now, text_of = started_phase
            t0 = time.monotonic()
            self._follow(ph, plant, children, watch, frames_now, text_of)
            rec["wall_s"] = time.monotonic() - t0
            if self.stop.is_set():
                return rec
            rec["exits"] = {"plant": plant.wait(5)} | children.stop_all()
            rec["total_s"] = time.monotonic() - started
            self._check_exits(ph, rec)
        self._write_record()
        return rec

    def _start_on_bus(self, ph: Phase, children: Children, rec: dict[str, Any],
                      context: contextlib.ExitStack) -> tuple[Child, Watch, None, None] | None:
        """The phase's services on a fresh loop, and a Watch on it (held open by `context`); None when
        they did not all come up (stopped, or past start_timeout_s)."""
        out, loop = self.out, self.loop
        ep = plant_endpoint()
        connect = [ep, *self.opts.connect]
        fleet = self.fleet
        if fleet is None:
            raise RuntimeError("run_phase before the rerun fleet is set up")
        rec["endpoint"] = ep
        watch = context.enter_context(Watch(loop, connect))
        svc = out / "services"
        wanted = start_services(
            children, config_path=out / "config.toml", loop=loop, endpoint=ep, connect=self.opts.connect,
            logs=out / "logs", label=ph.label, cores=self.cores, sets=self._sets(ph),
            plant=PlantOptions(frames=self.frames, stats_from=self.eval_from, wait_actor=self.opts.start_timeout_s,
                               telemetry=self.telemetry_path(ph.label), summary_json=svc / f"plant-{ph.label}.json"),
            actor=ActorOptions(controller=ph.controller, wait_plant=self.opts.start_timeout_s,
                               wait_learner=self.opts.start_timeout_s if ph.learns else 0.0,
                               summary_json=svc / f"actor-{ph.label}.json"),
            learner=LearnerOptions(device=self.opts.learner_device, wait_plant=self.opts.start_timeout_s,
                                   summary_json=svc / f"learner-{ph.label}.json",
                                   checkpoint=svc / f"learner-{ph.label}.ckpt") if ph.learns else None,
            rerun=lambda service: fleet.argv(service, ph.label))
        plant = children.running[0]
        rec["children"] = {c.name: {"pid": c.pid, "argv": c.argv} for c in children.running}
        self._write_record()
        log.info("%s: services starting (loop %s, plant on %s)", ph.label, loop, ep)
        if not watch.wait_alive(wanted, children, self.stop, self.opts.start_timeout_s):
            return None
        log.info("%s: %s alive", ph.label, ", ".join(wanted))
        return plant, watch, None, None

    def _start_in_plant(self, ph: Phase, children: Children,
                        rec: dict[str, Any]) -> tuple[Child, None, Callable[[], int], Callable[[int], str]]:
        """Phase `ph` (an integrator) as one `po4ao-plant --standalone` child: the bus phase's config,
        overrides, frames, statistics window, telemetry and summary files, on the plant's core; its
        progress from the progress lines of its log (it has no bus)."""
        svc, log_path = self.out / "services", self.out / "logs" / f"plant-{ph.label}.log"
        opts = PlantOptions(standalone=True, frames=self.frames, stats_from=self.eval_from, progress=False,
                            telemetry=self.telemetry_path(ph.label), summary_json=svc / f"plant-{ph.label}.json")
        argv = service_argv("plant", self.out / "config.toml", self.loop, None, [], opts, self._sets(ph))
        plant = children.start("plant", argv, log_path, cpu=self.cores["plant"])
        rec["children"] = {"plant": {"pid": plant.pid, "argv": plant.argv}}
        self._write_record()
        log.info("%s: in the plant's process (its own integrator, no actor, no bus)", ph.label)
        progress = LogProgress(log_path)

        def text(frames: int) -> str:
            parts = ["evaluation"] if frames >= self.eval_from else []
            return ", ".join([*parts, "in-plant", f"{progress.residual_nm:.0f} nm"])

        return plant, None, progress.poll, text

    def _check_exits(self, ph: Phase, rec: dict[str, Any]) -> None:
        """Raise RuntimeError for a child of the phase that did not exit cleanly."""
        for name, code in rec["exits"].items():
            if code != 0:
                raise RuntimeError(f"{ph.label}: {name} {describe_exit(code)} when asked to stop; see {self.out / 'logs'}")

    def _follow(self, ph: Phase, plant, children: Children, watch: Watch | None,
                frames_now: Callable[[], int] | None = None, text_of: Callable[[int], str] | None = None) -> None:
        """Until the plant has run its frames: a progress bar from `frames_now()`, the frames the plant
        has run (default: its status messages on `watch`; an in-plant phase: its log), and
        `text_of(frames)` (default: the services' states on `watch`)."""
        from tqdm import tqdm

        if watch is not None:
            on_bus = watch
            if frames_now is None:
                frames_now = lambda: int(on_bus.counter("plant", "frames"))  # noqa: E731
            if text_of is None:
                text_of = lambda frames: self._phase_text(ph, on_bus, frames)  # noqa: E731
        if frames_now is None or text_of is None:
            raise ValueError("_follow: without a Watch, frames_now and text_of are needed")

        with tqdm(total=self.frames, desc=ph.label, unit="frame", disable=not self.progress, mininterval=0.5,
                  dynamic_ncols=True) as bar:
            done = 0
            while plant.poll() is None:
                if self.stop.wait(0.25):
                    return
                children.check(f"during the {ph.label} run", allow=(plant,))
                frames = min(frames_now(), self.frames)
                text = text_of(frames)
                done = self._advance(bar, ph, done, frames, text)
                bar.set_postfix_str(text, refresh=False)
            children.check(f"during the {ph.label} run", allow=(plant,))
            self._advance(bar, ph, done, self.frames, "done")

    def _advance(self, bar: Any, ph: Phase, done: int, frames: int, text: str) -> int:
        """The bar and `on_frames` from `done` to `frames` frames of the phase; returns the new count.
        (Counted here: a disabled tqdm bar does not count.)"""
        if frames > done:
            bar.update(frames - done)
            if self.on_frames is not None:
                self.on_frames(ph.label, frames - done, text)
        return max(done, frames)

    def _phase_text(self, ph: Phase, watch: Watch, frames: int) -> str:
        parts = []
        if frames >= self.eval_from:
            parts.append("evaluation")
        actor = watch.latest("actor")
        if actor is not None:
            parts.append(actor.state)
            if ph.learns:
                parts.append(f"policy v{int(actor.counters.get('policy_version', 0))}")
        learner = watch.latest("learner")
        if learner is not None and ph.learns:
            parts.append(f"learner {learner.state}")
        plant = watch.latest("plant")
        if plant is not None:
            parts.append(f"{plant.counters.get('residual_nm', 0.0):.0f} nm")
        return ", ".join(parts)

    # -- everything ---------------------------------------------------------------------------------
    def run(self) -> dict[str, Any] | None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(config_mod.to_toml(self.cfg))
        self._write_record()
        # an in-plant phase sends nothing to rerun (the standalone plant has no recorder)
        over_bus = [ph.label for ph in phases(self.opts) if not self.in_plant(ph)]
        if self.rerun.mode != "off" and len(over_bus) < len(phases(self.opts)):
            log.info("rerun: the in-plant integrator phases are not recorded (--no-in-plant to have them)")
        self.fleet = Fleet(self.rerun, over_bus)
        try:
            for ph in phases(self.opts):
                if ph.label in self.keep:
                    self.record["phases"][ph.label] = self.keep[ph.label]
                    self._write_record()
                    log.info("%s: run to the end before (%s), not run again", ph.label, self.telemetry_path(ph.label))
                    continue
                self.run_phase(ph)
                if self.stop.is_set():
                    return None
            recording = self.fleet.finish()
            if recording is not None:
                self.record["recording"] = str(recording)
                self._write_record()
            return self.analyse()
        finally:
            self.fleet.close()

    def learner_summaries(self) -> dict[str, dict[str, Any]]:
        """{label: its learner's summary (services/learner-<label>.json)} for the phases that had one
        that could be read (the report's learning curve and rejected training windows)."""
        out = {}
        for label in self.record["phases"]:
            path = self.out / "services" / f"learner-{label}.json"
            try:
                out[label] = json.loads(path.read_text())
            except FileNotFoundError:
                continue
            except (OSError, ValueError) as exc:  # a learner killed while writing: the report goes on without it
                log.warning("%s: not read (%s)", path, exc)
        return out

    def analyse(self) -> dict[str, Any]:
        from po4ao.analysis.report import write_report

        telemetry = {label: self.telemetry_path(label) for label in self.record["phases"]}
        learners = self.learner_summaries()
        history = learners.get(PO4AO, {}).get("history")
        meta = {k: self.record[k] for k in ("scenario", "loop", "frames", "eval_from", "eval_frames", "episode_frames", "warmup_episodes")}
        meta["command"] = " ".join(self.record["command"] or [])
        in_plant = [label for label, rec in self.record["phases"].items() if rec.get("in_plant")]
        if in_plant:  # the plant's own integrator, no actor or bus: no latency to report for them
            meta["in_plant"] = ", ".join(in_plant)
        if "recording" in self.record:
            meta["recording"] = self.record["recording"]
        summary = write_report(self.out, telemetry, learner_history=history, meta=meta, learner_summaries=learners)
        summary["run"] = meta
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        return summary


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="po4ao run",
        description="Run the paper's comparison on one scenario: the integrator at gain 0.4 (optionally a gain "
        "scan) and PO4AO (warm-up, training, evaluation) on identical turbulence, each as plant + actor "
        "(+ learner) processes over Zenoh on loopback; then write the run folder with telemetry, "
        "summary.json and report.md.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=cli.config_epilog(),
    )
    cli.add_config_args(p)
    add_options(p, RunOptions, skip=("gain_scan", "controllers"))
    p.add_argument("--gain-scan", nargs="*", type=float, default=None, metavar="GAIN",
                   help=config_mod.field_docs(RunOptions)["gain_scan"])
    p.add_argument("--controllers", nargs="+", choices=CONTROLLERS, default=None, metavar="NAME",
                   help=config_mod.field_docs(RunOptions)["controllers"] + f" Choices: {', '.join(CONTROLLERS)}.")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default: runs/<scenario>-<date>-<time>)")
    p.add_argument("--rerun", nargs="+", default=None, metavar="MODE",
                   help="the services' rerun recording: save [PATH.rrd] (default: recording.rrd in the run folder), "
                        "off, spawn (a viewer), serve (gRPC from this process), connect URL")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_log_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[2:] if argv is None else argv
    parsed = cli.service_config(build_parser(), argv, "run")
    if isinstance(parsed, int):
        return parsed
    args, cfg = parsed
    opts = options_from_args(args, RunOptions)
    if args.gain_scan is not None:
        opts.gain_scan = list(args.gain_scan) or list(DEFAULT_SCAN)
    if args.controllers:
        opts.controllers = list(args.controllers)
    if not phases(opts):
        print(f"po4ao run: {nothing_to_run(opts)}", file=sys.stderr)
        return 2
    if opts.loop:
        try:
            from po4ao.common.transport.keys import check_loop

            check_loop(opts.loop)
        except ValueError as exc:
            print(f"po4ao run: --loop: {exc}", file=sys.stderr)
            return 2
    out = args.out or Path("runs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    rerun_args = list(args.rerun or ["save"])
    if rerun_args == ["save"]:
        rerun_args.append(str(out / "recording.rrd"))
    try:
        rerun = parse_target(rerun_args, opts.loop or None)
    except ValueError as exc:
        print(f"po4ao run: {exc}", file=sys.stderr)
        return 2
    exp = Experiment(cfg, opts, out, progress=not args.no_progress, argv=["po4ao", "run", *argv], rerun=rerun)
    log.info("run folder %s: %s, %d frames per controller, evaluation from frame %d, loop %s",
             out, ", ".join(ph.label for ph in phases(opts)), exp.frames, exp.eval_from, exp.loop)
    with cli.stop_on_signals() as stop:
        exp.stop = stop
        try:
            summary = exp.run()
        except ChildFailed as exc:
            print(f"po4ao run: {exc}", file=sys.stderr)
            print(f"po4ao run: stopped; logs in {out / 'logs'}", file=sys.stderr)
            return 1
        except (TimeoutError, RuntimeError) as exc:
            print(f"po4ao run: {exc}", file=sys.stderr)
            return 1
    if summary is None:
        print(f"po4ao run: interrupted; the services are stopped, partial run in {out}", file=sys.stderr)
        return 130
    print(format_summary(summary))
    print(f"report: {out / 'report.md'}")
    return 0


def nothing_to_run(opts: RunOptions) -> str:
    """Why `phases(opts)` is empty, in the options' own terms."""
    skips = [f"--skip-{name}" for name, on in ((INTEGRATOR, opts.skip_integrator), (PO4AO, opts.skip_po4ao)) if on]
    if opts.controllers:
        return f"--controllers {' '.join(opts.controllers)} with {' and '.join(skips)} leaves nothing to run"
    return f"{' and '.join(skips)} leave nothing to run"


def format_summary(summary: dict[str, Any]) -> str:
    lines = []
    for label, c in summary.get("controllers", {}).items():
        lines.append(f"{label:18s} Strehl {100 * (c.get('strehl_1450') or 0):6.2f} %   residual {c.get('residual_nm_rms') or float('nan'):6.1f} nm rms"
                     + (f"   dropped {c['dropped_frames']} (injected {c.get('injected_drops') or 0})"
                        if c.get("dropped_frames") else ""))
    if summary.get("oracle_nm_rms") is not None:
        lines.append(f"{'oracle':18s}                   residual {summary['oracle_nm_rms']:6.1f} nm rms")
    for key in ("strehl_ratio", "relative_peak_intensity", "gap_closed"):
        if summary.get(key) is not None:
            lines.append(f"{key}: {summary[key]:.3f}")
    return "\n".join(lines)


__all__ = ["DEFAULT_SCAN", "INTEGRATOR", "PO4AO", "Phase", "RunOptions", "Experiment", "build_parser", "main", "nothing_to_run", "plan_frames", "phases"]
