"""`po4ao bench`: the controller benchmark, every controller on every scenario and seed.

Each scenario x plant seed (plant.seed = 1..N) is one `po4ao run`-style run folder inside the bench
folder, made by `po4ao.compose.run.Experiment`: the integrator at `reference_gain` and its gain
scan (best-gain: the best of the scan), modal gains, the predictor and PO4AO, each as fresh
plant/actor(/learner) processes on identical turbulence, all judged on the same evaluation window.
Then `po4ao.analysis.bench` writes the tables and figures at the bench folder's top:

    bench.json, bench.md, figures/*.png       the tables (one per scenario) and figures
    <scenario>-seed<N>/                        one run folder per scenario x seed (see po4ao.compose.run)

Resumable: run again with the same --out (and the same protocol: config, frames, reference gain,
pacing, learner device) and a run folder whose summary has every controller is not rerun; one
interrupted keeps its phases that ran to the end with the planned controller and gain, and runs the
rest afresh (`Experiment.run_phase` deletes a rerun phase's old checkpoint, summaries, telemetry,
logs). `--rerun NAME` runs controllers again in finished folders; the request is kept in
`rerun.json` at the bench folder's top until every run folder has had it, so that an interrupted
rerun carries on when resumed (with or without --rerun) and no folder gets it twice.
`--linear-from DIR` starts new run folders from DIR's finished linear runs. Ctrl-C (or SIGTERM)
stops everything cleanly and exits 130; a child dying exits 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import sys
import threading
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from po4ao.analysis.bench import BEST_GAIN, LINEAR_ROWS, ROWS, RunResult, load_run, write_bench
from po4ao.common import config as config_mod
from po4ao.common.service import cli
from po4ao.common.service.options import add_options, options_from_args

from .children import STOP_TIMEOUT_S, ChildFailed
from .run import DEFAULT_SCAN, INTEGRATOR, PO4AO, Experiment, Phase, RunOptions, phases, plan_frames

log = logging.getLogger("po4ao.compose")

DEFAULT_SCENARIOS = ("papyrus-night1-vega", "papyrus-night2-vega", "papyrus-night2-hd177809", "papyrus-night2-cygni",
                     "papyrus-night3-alphacas", "nominal")
"""The paper's five nights (its table 3) and the nominal PAPYRUS scenario."""


@dataclass
class BenchOptions:
    """`po4ao bench`: every controller on every scenario and seed (identical turbulence within a seed), then the tables."""

    scenarios: list[str] = field(default_factory=lambda: list(DEFAULT_SCENARIOS))
    """Scenarios to bench, presets or TOML files (default: the paper's five nights and nominal)."""
    controllers: list[str] = field(default_factory=lambda: list(ROWS))
    """Controllers (rows): integrator (at reference_gain), best-gain (the best of the gain scan), modal-gains, predictive, po4ao."""
    seeds: int = 3
    """Plant seeds per scenario: plant.seed = 1..N, the same turbulence for every controller of a seed [-]."""
    train_episodes: int = 40
    """PO4AO's episodes after warm-up and before the evaluation window (pre-training and training) [episodes]."""
    eval_episodes: int = 10
    """Episodes of the evaluation window, the last of every controller's run [episodes]."""
    reference_gain: float = 0.4
    """Gain of the reference integrator (the paper's on-sky setting) [-]."""
    gain_scan: list[float] = field(default_factory=lambda: list(DEFAULT_SCAN))
    """Gains of best-gain's scan besides reference_gain (--gain-scan with none: the reference alone) [-]."""
    paced: bool = True
    """Hold PO4AO's lockstep loop to loop.loop_hz, as on sky (the linear controllers run unpaced)."""
    learner_device: str = "auto"
    """Where PO4AO's learner trains: auto (CUDA if present), cpu or cuda."""
    start_timeout_s: float = 180.0
    """Longest wait for the services' liveliness tokens [s]."""
    stop_timeout_s: float = STOP_TIMEOUT_S
    """Longest wait for a service to exit after SIGTERM (a learner finishes its cycle, then writes its checkpoint and summary) before it is killed [s]."""
    in_plant: bool = True
    """Integrator phases run as the plant's own integrator, no actor, no bus (the same residual sequence, ~2.5x the frames/s); --no-in-plant: over the bus."""
    rerun: list[str] = field(default_factory=list)
    """Controllers to run again in the run folders that have them (after a change of their code that the config does not show; best-gain: every gain of the scan and the reference integrator); an interrupted rerun carries on when resumed."""
    linear_from: str = ""
    """An earlier bench folder whose linear controllers' finished runs a new run folder takes (same scenario, seed, frames, reference gain and config but for PO4AO's own hyperparameters, po4ao.* less episode_frames and warmup_episodes): only PO4AO runs, to try its options on the same baselines."""

    def check(self) -> None:
        """Raise ValueError for values the bench cannot run with."""
        if self.seeds < 1:
            raise ValueError("--seeds must be >= 1")
        if not self.scenarios or not self.controllers:
            raise ValueError("--scenarios and --controllers need at least one name each")
        unknown = [c for c in [*self.controllers, *self.rerun] if c not in ROWS]
        if unknown:
            raise ValueError(f"unknown controller {', '.join(unknown)}; expected {', '.join(ROWS)}")
        benched = set(self.controllers) | ({INTEGRATOR} if BEST_GAIN in self.controllers else set())
        if outside := [c for c in self.rerun if c not in benched]:
            raise ValueError(f"--rerun {' '.join(outside)}: not among --controllers {' '.join(self.controllers)}")
        if self.train_episodes < 0 or self.eval_episodes < 1:
            raise ValueError("--train-episodes must be >= 0 and --eval-episodes >= 1")


def run_options(opts: BenchOptions) -> RunOptions:
    """The `po4ao run` options of every run folder: the actor controllers behind the bench's rows
    (integrator and best-gain: the integrator with the scan), in table order."""
    wanted = set(opts.controllers)
    actor = ([INTEGRATOR] if wanted & {INTEGRATOR, BEST_GAIN} else []) + [c for c in ROWS if c in wanted and c not in (INTEGRATOR, BEST_GAIN)]
    return RunOptions(train_episodes=opts.train_episodes, eval_episodes=opts.eval_episodes, reference_gain=opts.reference_gain,
                      gain_scan=list(opts.gain_scan) if BEST_GAIN in wanted else [], controllers=actor, paced=opts.paced,
                      learner_device=opts.learner_device, start_timeout_s=opts.start_timeout_s,
                      stop_timeout_s=opts.stop_timeout_s, in_plant=opts.in_plant)


@dataclass
class Planned:
    """One scenario x seed of the bench."""

    scenario: str
    seed: int
    cfg: config_mod.Config
    run_dir: Path
    frames: int
    """Frames of each controller's run [frames]."""
    eval_from: int
    """First frame of the evaluation window [frames]."""


def plan(opts: BenchOptions, out: Path, overrides: Sequence[str] = ()) -> list[Planned]:
    """Every scenario x seed, in order (raises ConfigError for a bad scenario or override)."""
    ropts = run_options(opts)
    runs = []
    for scenario in opts.scenarios:
        for seed in range(1, opts.seeds + 1):
            cfg = config_mod.load(scenario, [*overrides, f"plant.seed={seed}"])
            frames, eval_from = plan_frames(cfg, ropts)
            runs.append(Planned(cfg.name, seed, cfg, out / f"{cfg.name}-seed{seed}", frames, eval_from))
    return runs


@dataclass
class Resume:
    """What to do with a run folder: status new (nothing there), done (a complete summary: not
    rerun), partial (rerun, keeping `keep`: the phases that ran to the end), reuse (new, taking
    `keep` from the --linear-from folder's run) or conflict (another protocol: stop, `reason` says
    why)."""

    status: str
    keep: dict[str, dict[str, Any]] = field(default_factory=dict)
    reason: str = ""


def _flat_toml(text: str) -> dict[str, Any]:
    """A config TOML text as {dotted key: value} (raises tomllib.TOMLDecodeError)."""
    def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v}
        return out

    return flat(tomllib.loads(text))


def config_differences(a: str, b: str, *, new_defaults: bool = False) -> list[str]:
    """The dotted keys whose values differ between two config TOML texts (present in one only
    included). new_defaults: leave out the keys only `b` has that hold there the value the run of
    `a` had without them (an option a later po4ao added, off by default: its default, or for an
    option made the default later, its value before, `config.FORMER_DEFAULTS`)."""
    try:
        fa, fb = _flat_toml(a), _flat_toml(b)
    except tomllib.TOMLDecodeError:
        return ["its text (not TOML)"]
    keys = {k for k in fa.keys() | fb.keys() if fa.get(k, ...) != fb.get(k, ...)}
    if new_defaults:
        before = {**_flat_toml(config_mod.to_toml(config_mod.Config())), **config_mod.FORMER_DEFAULTS}
        keys = {k for k in keys if k in fa or k not in before or fb[k] != before[k]}
    return sorted(keys)


RESUME_OPTIONS = ("reference_gain", "paced", "learner_device")
"""The run options (RunOptions fields) a run folder's phases depend on beyond its config, frames and
labels: a folder that ran with other values is another protocol."""


def resume_state(run_dir: Path, config_toml: str, planned: Sequence[Phase], frames: int, eval_from: int,
                 options: Mapping[str, Any], rerun: Sequence[str] = ()) -> Resume:
    """Whether the run folder `run_dir` is to be run, rerun in part, left as it is, or is another protocol.

    Parameters
    ----------
    config_toml : the effective config the run is to have (its config.toml) [TOML text]
    planned : the phases the run is to have (`po4ao.compose.run.phases`)
    frames, eval_from : frames per controller and first frame of the evaluation window [frames]
    options : the run options it is to have (dataclasses.asdict of its RunOptions); those of
        RESUME_OPTIONS must equal run.json's
    rerun : labels of phases to run again even where they ran to the end (a folder with any of
        them is then 'partial' without them)
    """
    record_path = run_dir / "run.json"
    if not record_path.is_file():
        return Resume("new")
    try:
        record = json.loads(record_path.read_text())
        written = (run_dir / "config.toml").read_text()
    except (OSError, ValueError) as exc:
        return Resume("new", reason=f"unreadable run record ({exc})")
    keys = config_differences(written, config_toml, new_defaults=True) if written != config_toml else []
    shared = [k for k in keys if key_owner(k) is None]
    if shared:
        return Resume("conflict", reason=f"{run_dir / 'config.toml'} is not this bench's config for it "
                      f"(differs in {', '.join(shared[:6]) + (' ...' if len(shared) > 6 else '')}: "
                      "another --set, or a po4ao version with other config keys)")
    # keys that one controller alone reads (its own section): its phase may run again with them, the
    # rest of the folder standing, but only when asked (--rerun): it overwrites that phase's run
    changed = [ph.label for ph in planned if ph.controller in {key_owner(k) for k in keys}]
    if unasked := [label for label in changed if label not in rerun]:
        return Resume("conflict", reason=f"{run_dir / 'config.toml'} differs in {', '.join(keys)}, which only "
                      f"{', '.join(unasked)} reads: --rerun {' '.join(unasked)} to run it again with them "
                      "(the other controllers kept), or another --out")
    if (record.get("frames"), record.get("eval_from")) != (frames, eval_from):
        return Resume("conflict", reason=f"{record_path}: {record.get('frames')} frames, evaluation from "
                      f"{record.get('eval_from')}; this bench: {frames}, from {eval_from}")
    ran = record.get("options") or {}
    differ = [f"--{k.replace('_', '-')} {ran.get(k, 'unrecorded')} (this bench: {options.get(k)})"
              for k in RESUME_OPTIONS if ran.get(k, ...) != options.get(k)]
    if differ:
        return Resume("conflict", reason=f"{record_path} ran with other options: {', '.join(differ)}")
    labels = [ph.label for ph in planned]
    phases_rec = record.get("phases", {})
    again = [label for label in labels if label in rerun and label in phases_rec]
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        if set(labels) <= set(summary.get("controllers", {})) and summary.get("frames") == frames \
                and summary.get("stats_from") == eval_from and not again:
            return Resume("done", reason="its summary has every controller")
    except (OSError, ValueError):
        pass
    keep = {ph.label: phases_rec[ph.label] for ph in planned
            if ph.label not in rerun and phase_finished(run_dir, phases_rec.get(ph.label), ph)}
    said = [f"{label} to run again ({'its settings changed: ' + ', '.join(keys) if label in changed else '--rerun'})"
            for label in again]
    return Resume("partial", keep, reason=", ".join([f"{len(keep)} of {len(labels)} controllers ran to the end", *said]))


def phase_finished(run_dir: Path, rec: Mapping[str, Any] | None, ph: Phase) -> bool:
    """Whether run.json's record `rec` of a phase in `run_dir` says it ran `ph` (its controller and
    gain) to the end, every child exiting cleanly, and its telemetry is there."""
    return bool(rec and rec.get("exits") and not any(rec["exits"].values())
                and rec.get("controller") == ph.controller and rec.get("gain") is not None
                and abs(float(rec["gain"]) - ph.gain) < 1e-9
                and (run_dir / "telemetry" / f"{ph.label}.h5").is_file())


def key_owner(key: str) -> str | None:
    """The one controller (actor --controller) that reads a dotted config key, or None for a key
    that more than one reads (the plant's, the loop's, control.*, PO4AO's episode length ...)."""
    section = key.split(".", 1)[0]
    if section in ("modal_gains", "predictive"):
        return section.replace("_", "-")
    return PO4AO if po4ao_only(key) else None


def po4ao_only(key: str) -> bool:
    """Whether a dotted config key is read by PO4AO alone: its hyperparameters, less the episode
    length and warm-up that set every controller's frames and the linear ones' tuning schedules."""
    return key.startswith("po4ao.") and key not in ("po4ao.episode_frames", "po4ao.warmup_episodes")


def linear_from(base_dir: Path, config_toml: str, planned: Sequence[Phase], frames: int, eval_from: int,
                options: Mapping[str, Any], rerun: Sequence[str] = ()) -> Resume:
    """What a new run folder takes from `base_dir`, a run folder of an earlier bench: Resume('reuse',
    keep={label: its record there}) for every planned phase without a learner and not in `rerun`
    (labels that run afresh), or 'conflict' with the reason when `base_dir` is not the same protocol
    for them (see BenchOptions.linear_from)."""
    try:
        record = json.loads((base_dir / "run.json").read_text())
        written = (base_dir / "config.toml").read_text()
    except (OSError, ValueError) as exc:
        return Resume("conflict", reason=f"--linear-from: {base_dir}: no readable run record ({exc})")
    keys = [k for k in config_differences(written, config_toml, new_defaults=True) if not po4ao_only(k)]
    if keys:
        return Resume("conflict", reason=f"--linear-from: {base_dir / 'config.toml'} differs beyond PO4AO's options "
                      f"(in {', '.join(keys[:6]) + (' ...' if len(keys) > 6 else '')})")
    if (record.get("frames"), record.get("eval_from")) != (frames, eval_from):
        return Resume("conflict", reason=f"--linear-from: {base_dir}: {record.get('frames')} frames, evaluation from "
                      f"{record.get('eval_from')}; this bench: {frames}, from {eval_from}")
    ran = (record.get("options") or {}).get("reference_gain")
    if ran != options.get("reference_gain"):
        return Resume("conflict", reason=f"--linear-from: {base_dir} ran with --reference-gain {ran} "
                      f"(this bench: {options.get('reference_gain')})")
    linear = [ph for ph in planned if not ph.learns and ph.label not in rerun]
    recs = record.get("phases", {})
    missing = [ph.label for ph in linear if not phase_finished(base_dir, recs.get(ph.label), ph)]
    if missing:
        return Resume("conflict", reason=f"--linear-from: {base_dir} has no finished run of {', '.join(missing)}")
    keep = {ph.label: dict(recs[ph.label]) | {"reused_from": recs[ph.label].get("reused_from", str(base_dir))}
            for ph in linear}  # the folder that ran it, through any chain of reuses
    return Resume("reuse", keep, reason=f"{', '.join(keep)} taken from {base_dir}")


def take_phases(base_dir: Path, run_dir: Path, labels: Sequence[str]) -> None:
    """Put the files of phases `labels` of run folder `base_dir` into `run_dir`: telemetry, the
    services' summaries and logs (hard links where the file system allows: they are never written
    again, and a telemetry file is hundreds of MB)."""
    for label in labels:
        names = [f"telemetry/{label}.h5"] + [f"{d}/{s}-{label}.{ext}" for d, ext in (("services", "json"), ("logs", "log"))
                                             for s in Experiment.SERVICES]
        for name in names:
            src, dst = base_dir / name, run_dir / name
            if not src.is_file():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.unlink(missing_ok=True)
            try:
                os.link(src, dst)
            except OSError:
                shutil.copy2(src, dst)


class Bench:
    """Runs the planned run folders one after the other with one progress bar, then the tables."""

    def __init__(self, opts: BenchOptions, out: Path, overrides: Sequence[str] = (), progress: bool = True,
                 argv: list[str] | None = None):
        self.opts, self.out, self.progress, self.argv = opts, out, progress, argv
        self.ropts = run_options(opts)
        self.phases = phases(self.ropts)
        self.labels = [ph.label for ph in self.phases]
        self.planned = plan(opts, out, list(overrides))
        self.stop: threading.Event | None = None
        self.results: dict[Path, RunResult] = {}

    def decisions(self) -> list[tuple[Planned, Resume]]:
        options = dataclasses.asdict(self.ropts)
        out = []
        labels, had = self.rerun_request()
        for p in self.planned:
            toml = config_mod.to_toml(p.cfg)
            rerun = [] if p.run_dir.name in had else labels
            r = resume_state(p.run_dir, toml, self.phases, p.frames, p.eval_from, options, rerun)
            if r.status == "new" and self.opts.linear_from:
                r = linear_from(Path(self.opts.linear_from) / p.run_dir.name, toml, self.phases, p.frames, p.eval_from,
                                options, rerun)
            out.append((p, r))
        return out

    RERUN_FILE = "rerun.json"
    """At the bench folder's top while a --rerun has run folders left: {"labels": [...], "had": [run
    folder names done since the request]}."""

    def rerun_request(self) -> tuple[list[str], set[str]]:
        """The rerun in force: (its phase labels, the run folders that have had it). --rerun given:
        that one (carried on when it is the one in rerun.json, else a new one); not given: the one
        in rerun.json, if a rerun was interrupted; else none."""
        try:
            state = json.loads((self.out / self.RERUN_FILE).read_text())
            kept = (list(state["labels"]), set(state["had"]))
        except (OSError, ValueError, KeyError, TypeError):
            kept = None
        asked = self.rerun_labels()
        if asked:
            return (asked, kept[1]) if kept is not None and kept[0] == asked else (asked, set())
        return kept if kept is not None else ([], set())

    def _note_rerun(self, labels: list[str], had: set[str]) -> None:
        """Keep the rerun request and the folders that have had it (rerun.json; removed when all have)."""
        path = self.out / self.RERUN_FILE
        if not labels or {p.run_dir.name for p in self.planned} <= had:
            path.unlink(missing_ok=True)
            return
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"labels": labels, "had": sorted(had)}, indent=2) + "\n")
        tmp.replace(path)

    def rerun_labels(self) -> list[str]:
        """The phase labels of the --rerun controllers (best-gain: the scan's gains and the reference,
        which best-gain also picks from)."""
        rows = set(self.opts.rerun)
        if BEST_GAIN in rows:
            rows.add(INTEGRATOR)
        return [ph.label for ph in self.phases
                if (ph.label if ph.controller != INTEGRATOR else (INTEGRATOR if ph.label == INTEGRATOR else BEST_GAIN)) in rows]

    def meta(self) -> dict[str, Any]:
        return {"command": " ".join(self.argv or []), "scenarios": list(dict.fromkeys(p.scenario for p in self.planned)),
                "seeds": self.opts.seeds, "controllers": list(self.opts.controllers), "labels": self.labels,
                "reference_gain": self.opts.reference_gain, "gain_scan": self.ropts.gain_scan,
                "frames": {p.scenario: p.frames for p in self.planned},
                "eval_frames": {p.scenario: p.frames - p.eval_from for p in self.planned},
                "episode_frames": {p.scenario: p.cfg.po4ao.episode_frames for p in self.planned}, "paced_po4ao": self.opts.paced,
                "learner_device": self.opts.learner_device,
                **({"linear_from": self.opts.linear_from} if self.opts.linear_from else {})}

    def write_tables(self) -> dict[str, Any]:
        for p in self.planned:
            if p.run_dir not in self.results and (p.run_dir / "summary.json").is_file():
                self.results[p.run_dir] = load_run(p.run_dir, self.out)
        done = [self.results[p.run_dir] for p in self.planned if p.run_dir in self.results]
        return write_bench(self.out, done, self.meta(), [c for c in ROWS if c in self.opts.controllers])

    def run(self) -> dict[str, Any] | None:
        """Run what is not done; the bench.json content, or None if stopped. Raises ValueError for a
        run folder of another protocol, ChildFailed / RuntimeError / TimeoutError from a run."""
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        self.out.mkdir(parents=True, exist_ok=True)
        todo = self.decisions()
        conflicts = [f"{p.run_dir}: {r.reason}" for p, r in todo if r.status == "conflict"]
        if conflicts:
            raise ValueError("run folders of another protocol (use another --out):\n  " + "\n  ".join(conflicts))
        labels, had = self.rerun_request()
        if labels:
            log.info("rerun of %s: %d of %d run folders have had it", ", ".join(labels),
                     len(had & {p.run_dir.name for p in self.planned}), len(self.planned))
        self._note_rerun(labels, had)
        n = len(self.labels)
        total = sum(p.frames * n for p, _ in todo)
        done = sum(p.frames * (n if r.status == "done" else len(r.keep)) for p, r in todo)
        with tqdm(total=total, initial=done, desc="bench", unit="frame", disable=not self.progress, mininterval=1.0,
                  dynamic_ncols=True) as bar, logging_redirect_tqdm():
            for p, r in todo:
                if self.stop is not None and self.stop.is_set():
                    return None
                where = f"{p.scenario} seed {p.seed}"
                if r.status == "done":
                    log.info("%s: %s is complete (%s): not rerun", where, p.run_dir, r.reason)
                    had.add(p.run_dir.name)
                    self._note_rerun(labels, had)
                    continue
                if r.status == "partial":
                    log.info("%s: resuming %s: %s (%s kept)", where, p.run_dir, r.reason, ", ".join(r.keep) or "none")
                    (p.run_dir / "summary.json").unlink(missing_ok=True)
                elif r.status == "reuse":
                    if p.run_dir.exists():
                        shutil.rmtree(p.run_dir)  # nothing of this bench in it (its decision was 'new')
                    take_phases(Path(self.opts.linear_from) / p.run_dir.name, p.run_dir, list(r.keep))
                    log.info("%s: %s", where, r.reason)
                elif p.run_dir.exists() and r.reason:
                    log.info("%s: %s has %s: run afresh", where, p.run_dir, r.reason)
                    shutil.rmtree(p.run_dir)

                def tick(label: str, frames: int, text: str, where: str = where) -> None:
                    bar.update(frames)
                    bar.set_postfix_str(f"{where}, {label}: {text}", refresh=False)

                self.results.pop(p.run_dir, None)  # read before it ran again (an earlier folder's tables): stale
                exp = Experiment(p.cfg, self.ropts, p.run_dir, progress=False, argv=self.argv, on_frames=tick, keep=r.keep)
                if self.stop is not None:
                    exp.stop = self.stop
                t0 = time.monotonic()
                if exp.run() is None:
                    return None
                log.info("%s: run folder %s written in %.0f s", where, p.run_dir, time.monotonic() - t0)
                had.add(p.run_dir.name)
                self._note_rerun(labels, had)
                self.write_tables()  # the tables so far: a long bench shows its results as it goes
        return self.write_tables()


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    docs = config_mod.field_docs(BenchOptions)
    p = argparse.ArgumentParser(
        prog="po4ao bench",
        description="The controller benchmark: the integrator at gain 0.4, the best gain of a scan, optimised modal "
        "gains, the predictive controller and PO4AO on each scenario and plant seed, on identical turbulence within "
        "a seed, each scenario x seed a `po4ao run`-style run folder; then bench.json, bench.md and figures at the "
        "bench folder's top. Resumable: the same command with the same --out runs only what is not done.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=cli.config_epilog(),
    )
    g = p.add_argument_group("what to bench")
    g.add_argument("--scenarios", nargs="+", default=None, metavar="NAME|PATH",
                   help=f"{docs['scenarios']} Presets: {', '.join(config_mod.scenario_names())}.")
    g.add_argument("--controllers", nargs="+", choices=ROWS, default=None, metavar="NAME",
                   help=f"{docs['controllers']} (default: all)")
    g.add_argument("--gain-scan", nargs="*", type=float, default=None, metavar="GAIN",
                   help=f"{docs['gain_scan']} (default: {' '.join(map(str, DEFAULT_SCAN))})")
    add_options(p, BenchOptions, skip=("scenarios", "controllers", "gain_scan", "rerun"), title="bench")
    p.add_argument("--rerun", nargs="+", choices=ROWS, default=None, metavar="NAME", help=docs["rerun"])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value in every scenario (repeatable; TOML syntax for the value, e.g. "
                        "--set po4ao.episode_frames=200); plant.seed is the bench's; keys below")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="bench folder (default: runs/bench-<date>-<time>); an earlier bench's folder resumes it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_log_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[2:] if argv is None else argv
    args = build_parser().parse_args(argv)
    cli.setup_logging(args.log_level, "bench")
    opts = options_from_args(args, BenchOptions)
    for name in ("scenarios", "controllers", "gain_scan", "rerun"):
        value = getattr(args, name)
        if value is not None:
            setattr(opts, name, list(value))
    try:
        opts.check()
    except ValueError as exc:
        print(f"po4ao bench: {exc}", file=sys.stderr)
        return 2
    if any(o.split("=", 1)[0].strip() == "plant.seed" for o in args.overrides):
        print("po4ao bench: plant.seed is set by the bench (1..--seeds)", file=sys.stderr)
        return 2
    if BEST_GAIN in opts.controllers and not opts.gain_scan:
        log.warning("best-gain without a gain scan: it is the integrator at %g", opts.reference_gain)
    out = args.out or Path("runs") / f"bench-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        bench = Bench(opts, out, args.overrides, progress=not args.no_progress, argv=["po4ao", "bench", *argv])
    except config_mod.ConfigError as exc:
        print(f"po4ao bench: {exc}", file=sys.stderr)
        return 2
    if not set(opts.controllers) & set(LINEAR_ROWS):
        log.warning("no linear controller: the ratios to the best linear controller stay empty")
    log.info("bench folder %s: %d scenario(s) x %d seed(s), %s; %d frames per controller, evaluation from frame %d",
             out, len(opts.scenarios), opts.seeds, ", ".join(bench.labels), bench.planned[0].frames, bench.planned[0].eval_from)
    with cli.stop_on_signals() as stop:
        bench.stop = stop
        try:
            result = bench.run()
        except ValueError as exc:
            print(f"po4ao bench: {exc}", file=sys.stderr)
            return 2
        except ChildFailed as exc:
            print(f"po4ao bench: {exc}", file=sys.stderr)
            print(f"po4ao bench: stopped; resume with --out {out}", file=sys.stderr)
            return 1
        except (TimeoutError, RuntimeError) as exc:
            print(f"po4ao bench: {exc}", file=sys.stderr)
            return 1
    if result is None or stop.is_set():
        print(f"po4ao bench: interrupted; the services are stopped; resume with --out {out}", file=sys.stderr)
        return 130
    print((out / "bench.md").read_text())
    print(f"bench: {out / 'bench.md'}")
    return 0


__all__ = ["BenchOptions", "Bench", "DEFAULT_SCENARIOS", "RESUME_OPTIONS", "Resume", "build_parser", "key_owner", "linear_from", "main",
           "phase_finished", "plan", "po4ao_only", "resume_state", "run_options", "take_phases"]
