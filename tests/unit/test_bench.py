"""`po4ao bench`'s decisions and tables on synthetic summaries whose answers are known: the
frames-to-beat rule, the best linear pick, the ratios and gaps, the mean and spread over seeds, the
markdown table, which run folders are rerun, and the phases each run folder gets."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from po4ao.analysis.bench import (
    ON_SKY,
    RunResult,
    aggregate,
    frames_to_beat,
    markdown,
    row_labels,
    scenario_table,
    seed_rows,
    table_head,
    write_bench,
)
from po4ao.analysis.compare import best_of, is_linear, table_order
from po4ao.common import config as config_mod
from po4ao.compose.bench import (
    BenchOptions,
    Resume,
    linear_from,
    plan,
    po4ao_only,
    resume_state,
    run_options,
    take_phases,
)
from po4ao.compose.run import Phase, RunOptions, phases

STARTS = [0, 200, 400, 600, 800, 1000]


@pytest.mark.parametrize("residuals, threshold, expected", [
    ([10, 9, 5, 6, 4, 4], 5.5, 800),    # below from episode 2, above again at 3, below for good from 4
    ([4, 4, 4, 4, 4, 4], 5.0, 0),       # below from the start
    ([10, 9, 4, 4, 4, 6], 5.0, None),   # the last episode is above: not within the run
    ([10, 9, 8, 7, 6, 5], 5.0, None),   # equal is not below
    ([10, 9, 4, float("nan"), 4, 4], 5.0, 800),  # a NaN episode is not below
    ([], 5.0, None),
])
def test_frames_to_beat_is_the_first_frame_from_which_the_residual_stays_below(residuals, threshold, expected):
    assert frames_to_beat(STARTS[:len(residuals)], residuals, threshold) == expected


def test_frames_to_beat_episode_by_episode_against_another_controllers_episodes():
    """PO4AO against the best linear controller over the same frames: below in episode 0, 1, above in
    2 (3.4 vs 3.0), below from 3 on (3.6 vs 3.7, ...): 600. Against that controller's mean of the
    last three episodes (3.37) it would be 800 (3.6 above it)."""
    po4ao, linear = [6.0, 5.0, 3.4, 3.6, 3.2, 3.0], [7.0, 6.0, 3.0, 3.7, 3.3, 3.1]
    assert frames_to_beat(STARTS, po4ao, linear) == 600
    assert frames_to_beat(STARTS, po4ao, sum(linear[3:]) / 3) == 800
    assert frames_to_beat(STARTS, po4ao, [*linear[:5], float("nan")]) is None  # NaN is not beaten
    with pytest.raises(ValueError, match="thresholds"):
        frames_to_beat(STARTS, po4ao, linear[:5])


def _m(residual: float, strehl: float, peak: float | None = None, modes: list[float] | None = None) -> dict:
    return {"residual_nm_rms": residual, "strehl_1450": strehl, "peak_intensity": peak if peak is not None else strehl / 5,
            "modal_variance": modes or [residual**2 / 2, residual**2 / 2]}


def _run(seed: int = 1, *, scale: float = 1.0, episodes: list[float] | None = None, drop: tuple[str, ...] = (),
         scenario: str = "papyrus-night2-hd177809", linear: dict[str, list[float]] | None = None,
         reference_gain: float = 0.4) -> RunResult:
    """Each linear controller's episodes at its evaluation residual unless `linear` gives them."""
    per = {"integrator": _m(5.0 * scale, 0.30, 0.04), "integrator-g0.60": _m(4.0 * scale, 0.40),
           "modal-gains": _m(3.5 * scale, 0.45), "predictive": _m(3.8 * scale, 0.42), "po4ao": _m(3.0 * scale, 0.50, 0.08)}
    per = {k: v for k, v in per.items() if k not in drop}
    summary = {"controllers": per, "oracle_nm_rms": 2.0 * scale, "open_loop_nm_rms": 50.0, "frames": 1200, "stats_from": 800}
    eps = {k: {"start": STARTS, "residual_nm_rms": (linear or {}).get(k, [m["residual_nm_rms"]] * len(STARTS))}
           for k, m in per.items() if k != "po4ao"}
    if "po4ao" in per:
        eps["po4ao"] = {"start": STARTS, "residual_nm_rms": episodes or [6.0, 5.0, 3.4, 3.6, 3.2, 3.0]}
    return RunResult(scenario=scenario, seed=seed, summary=summary, gains={"integrator": reference_gain, "integrator-g0.60": 0.6,
                     "modal-gains": reference_gain, "predictive": reference_gain, "po4ao": reference_gain},
                     episodes=eps, n_controlled=2, run_dir=f"{scenario}-seed{seed}")


def test_one_seed_best_linear_pick_ratios_gaps_and_frames_to_beat():
    s = seed_rows(_run())
    rows = s["rows"]
    assert list(rows) == ["integrator", "best-gain", "modal-gains", "predictive", "po4ao"]
    assert rows["best-gain"]["label"] == "integrator-g0.60" and rows["best-gain"]["gain"] == 0.6
    assert s["best_linear"] == "modal-gains" and s["best_linear_rows"] == ["modal-gains"]
    p = rows["po4ao"]
    assert p["variance_ratio_best_linear"] == pytest.approx(9 / 12.25)
    assert p["gap_closed_integrator"] == pytest.approx((25 - 9) / (25 - 4))
    assert p["gap_closed_best_linear"] == pytest.approx((12.25 - 9) / (12.25 - 4))
    assert p["strehl_ratio_integrator"] == pytest.approx(0.5 / 0.3)
    # episodes 3.4 (<3.5), 3.6 (above), then 3.2, 3.0: below for good from the episode at frame 800
    assert p["frames_to_beat"] == 800
    assert rows["integrator"]["gap_closed_integrator"] == pytest.approx(0.0)
    assert rows["modal-gains"]["variance_ratio_best_linear"] == pytest.approx(1.0)
    assert rows["integrator"]["frames_to_beat"] is None  # only PO4AO's learning is timed
    assert s["relative_peak_intensity"] == pytest.approx(0.04 / 0.08)  # paper table 3: integrator / PO4AO
    assert p["frames_to_beat_reason"] is None


def test_frames_to_beat_compares_with_the_best_linear_controllers_own_episodes():
    """modal-gains (the best linear, 3.5 nm over the window) ran the same frames: its episodes
    7, 6, 3.0, 3.7, 3.3, 3.1 against PO4AO's 6, 5, 3.4, 3.6, 3.2, 3.0: below for good from episode 3."""
    run = _run(linear={"modal-gains": [7.0, 6.0, 3.0, 3.7, 3.3, 3.1]})
    p = seed_rows(run)["rows"]["po4ao"]
    assert p["frames_to_beat"] == 600 and p["frames_to_beat_reason"] is None


def test_the_reference_integrator_fills_its_columns_when_only_best_gain_is_asked():
    """best-gain runs the integrator at the reference gain too: the gaps and ratios against it are there."""
    s = seed_rows(_run(), ["best-gain", "po4ao"])
    assert list(s["rows"]) == ["best-gain", "po4ao"]
    p = s["rows"]["po4ao"]
    assert p["gap_closed_integrator"] == pytest.approx((25 - 9) / (25 - 4))
    assert p["strehl_ratio_integrator"] == pytest.approx(0.5 / 0.3)
    assert s["rows"]["best-gain"]["gap_closed_integrator"] == pytest.approx((25 - 16) / (25 - 4))
    assert s["relative_peak_intensity"] == pytest.approx(0.04 / 0.08) and s["reference_gain"] == 0.4
    md = markdown({"scenarios": {"tiny": scenario_table([_run(scenario="tiny")], ["best-gain", "po4ao"])}, "figures": {}})
    assert all(c != "-" for c in _cells(md, "po4ao")[:8]) and "PO4AO / integrator 0.4: Strehl ratio 1.67" in md


def test_the_tables_name_the_reference_integrator_by_its_gain():
    t = scenario_table([_run(reference_gain=0.3)])
    assert t["reference_gain"] == 0.3
    md = markdown({"bench": {"reference_gain": 0.3}, "scenarios": {"papyrus-night2-hd177809": t}, "figures": {}})
    assert table_head(0.3) in md and "vs integrator 0.3 [%]" in md and "Strehl ratio to integrator 0.3 |" in md
    assert "0.4" not in table_head(0.3) and "integrator 0.4" not in md.replace("Python integrator, gain 0.4", "")


def test_best_gain_is_the_reference_when_it_is_the_best_of_the_scan_and_only_asked_rows_compete():
    run = _run()
    run.summary["controllers"]["integrator-g0.60"]["residual_nm_rms"] = 6.0
    labels = row_labels(run.summary["controllers"], ["integrator", "best-gain", "po4ao"])
    assert labels == {"integrator": "integrator", "best-gain": "integrator", "po4ao": "po4ao"}
    # modal-gains is in the summary but not asked for: the best linear is the integrator's best gain
    s = seed_rows(run, ["integrator", "best-gain", "po4ao"])
    assert s["best_linear"] == "integrator" and s["best_linear_rows"] == ["integrator", "best-gain"]
    assert s["rows"]["po4ao"]["variance_ratio_best_linear"] == pytest.approx(9 / 25)
    assert "modal-gains" not in s["rows"]


def test_without_a_linear_controller_the_ratios_are_none_not_a_crash():
    s = seed_rows(_run(drop=("integrator", "integrator-g0.60", "modal-gains", "predictive")), ["po4ao"])
    p = s["rows"]["po4ao"]
    assert s["best_linear"] is None
    assert p["variance_ratio_best_linear"] is None and p["gap_closed_integrator"] is None and p["frames_to_beat"] is None
    assert p["frames_to_beat_reason"] == "no linear controller to beat"


def test_frames_to_beat_is_a_dash_with_its_reason_when_there_is_nothing_to_beat():
    alone = _run(drop=("integrator", "integrator-g0.60", "modal-gains", "predictive"))
    no_telemetry = _run()
    no_telemetry.episodes = None
    for run, reason in ((alone, "no linear controller to beat"), (no_telemetry, "no PO4AO telemetry")):
        t = scenario_table([run], ["modal-gains", "po4ao"])
        assert t["rows"]["po4ao"]["frames_to_beat_reason"] == [reason]
        assert _cells(markdown({"scenarios": {"tiny": t}, "figures": {}}), "po4ao")[6] == "-"
    # one seed judged (not beaten), one with nothing to compare: "not within the run", of the judged seed
    t = scenario_table([_run(1, episodes=[9] * 6), no_telemetry])
    assert _cells(markdown({"scenarios": {"tiny": t}, "figures": {}}), "po4ao")[6] == "not within the run"


def test_mean_and_spread_over_seeds():
    a = aggregate([1.0, 2.0, 3.0, None])
    assert (a["mean"], a["std"], a["n"]) == (pytest.approx(2.0), pytest.approx(1.0), 3)
    assert a["values"] == [1.0, 2.0, 3.0, None]
    assert aggregate([4.0])["std"] is None and aggregate([None])["mean"] is None
    # seed 2: every residual 2x, so the ratios are the same and the residuals double; PO4AO never
    # stays below the best linear controller there
    t = scenario_table([_run(1), _run(2, scale=2.0, episodes=[20, 10, 8, 7, 7.5, 7.1])])
    p = t["rows"]["po4ao"]
    assert p["residual_nm_rms"]["mean"] == pytest.approx(4.5) and p["residual_nm_rms"]["std"] == pytest.approx(math.sqrt(4.5))
    assert p["variance_ratio_best_linear"]["mean"] == pytest.approx(9 / 12.25) and p["variance_ratio_best_linear"]["std"] == pytest.approx(0)
    assert p["frames_to_beat"]["values"] == [800, None] and p["frames_to_beat"]["n"] == 1
    assert t["seeds"] == [1, 2] and t["best_linear"] == ["modal-gains", "modal-gains"]
    assert t["rows"]["integrator"]["modal_variance"] == pytest.approx([(12.5 + 50) / 2] * 2)
    sky = ON_SKY["papyrus-night2-hd177809"]
    assert t["on_sky"]["strehl_ratio"] == pytest.approx(0.2245 / 0.1286) == pytest.approx(sky.strehl_ratio)


def _cells(md: str, row: str) -> list[str]:
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {row}"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_markdown_table_has_every_column_of_po4ao_filled():
    t = scenario_table([_run(1), _run(2, scale=2.0, episodes=[20, 10, 8, 7, 7.5, 7.1])])
    md = markdown({"bench": {"command": "po4ao bench"}, "scenarios": {"papyrus-night2-hd177809": t}, "figures": {}})
    head = _cells(md, "controller")
    po4ao = _cells(md, "po4ao")
    assert len(po4ao) == len(head) == 9
    assert all(c and c != "-" for c in po4ao), po4ao
    assert po4ao[1] == "4.5 ± 2.1" and po4ao[8] == f"{0.2245 / 0.1286:.2f}"
    assert po4ao[6] == "800 (1 of 2 seeds: not within the run)"
    assert _cells(md, "best-gain")[0] == "best-gain (g = 0.60)"
    for row in ("integrator", "best-gain", "modal-gains", "predictive"):
        cells = _cells(md, row)
        assert all(c != "-" for i, c in enumerate(cells) if i not in (6, 8)), (row, cells)
    one = scenario_table([_run(1, scenario="tiny", episodes=[9, 9, 9, 9, 9, 9])])
    md = markdown({"scenarios": {"tiny": one}, "figures": {}})
    assert _cells(md, "po4ao")[6] == "not within the run" and _cells(md, "po4ao")[8] == "no on-sky night"


def test_write_bench_writes_the_json_markdown_and_figures(tmp_path):
    out = write_bench(tmp_path, [_run(1), _run(2, scale=1.5), _run(1, scenario="tiny")], {"command": "po4ao bench"})
    assert set(out["scenarios"]) == {"papyrus-night2-hd177809", "tiny"}
    assert json.loads((tmp_path / "bench.json").read_text())["scenarios"]["tiny"]["seeds"] == [1]
    md = (tmp_path / "bench.md").read_text()
    for name in ("modes-papyrus-night2-hd177809.png", "modes-tiny.png", "summary.png"):
        assert (tmp_path / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"(figures/{name})" in md
    assert "figures_failed" not in out


def test_compare_knows_the_linear_labels():
    assert all(is_linear(k) for k in ("integrator", "integrator-g0.60", "modal-gains", "predictive"))
    assert not is_linear("po4ao")
    assert best_of({"integrator": 5.0, "predictive": 3.0, "po4ao": 1.0, "modal-gains": None}, is_linear) == "predictive"
    assert best_of({"po4ao": 1.0}, is_linear) is None
    order = table_order({k: k for k in ("predictive", "x", "modal-gains", "integrator-g0.60", "integrator", "po4ao")},
                        "integrator", "po4ao")
    assert list(order) == ["po4ao", "integrator", "integrator-g0.60", "modal-gains", "predictive", "x"]


def test_run_phases_default_unchanged_and_any_actor_controller():
    assert [(p.label, p.controller, p.gain) for p in phases(RunOptions(gain_scan=[0.4, 0.6]))] == [
        ("integrator", "integrator", 0.4), ("integrator-g0.60", "integrator", 0.6), ("po4ao", "po4ao", 0.4)]
    assert [p.label for p in phases(RunOptions(skip_integrator=True))] == ["po4ao"]
    ph = phases(RunOptions(controllers=["integrator", "modal-gains", "predictive", "po4ao"], gain_scan=[0.6]))
    assert [p.label for p in ph] == ["integrator", "integrator-g0.60", "modal-gains", "predictive", "po4ao"]
    assert [p.learns for p in ph] == [False, False, False, False, True]
    assert ph[2].gain == 0.4  # the tuners start from the reference gain
    with pytest.raises(ValueError, match="unknown controller"):
        phases(RunOptions(controllers=["lqg"]))


def test_bench_rows_map_to_the_run_phases():
    r = run_options(BenchOptions(controllers=["best-gain", "po4ao"], gain_scan=[0.3, 0.6]))
    assert r.controllers == ["integrator", "po4ao"] and r.gain_scan == [0.3, 0.6]
    r = run_options(BenchOptions(controllers=["po4ao", "predictive", "integrator"], gain_scan=[0.3]))
    assert r.controllers == ["integrator", "predictive", "po4ao"] and r.gain_scan == []  # no best-gain: no scan
    tmp = Path("/nonexistent")
    planned = plan(BenchOptions(scenarios=["tiny"], seeds=2), tmp, ["po4ao.episode_frames=200", "po4ao.warmup_episodes=3"])
    assert [(p.run_dir, p.cfg.plant.seed) for p in planned] == [(tmp / "tiny-seed1", 1), (tmp / "tiny-seed2", 2)]
    assert planned[0].frames == (3 + 40 + 10) * 200 and planned[0].eval_from == (3 + 40) * 200


LABELS = ["integrator", "integrator-g0.60", "po4ao"]
ROPTS = RunOptions(gain_scan=[0.6])
PHASES = phases(ROPTS)
OPTIONS = dataclasses.asdict(ROPTS)
assert [ph.label for ph in PHASES] == LABELS


def _folder(path, cfg_toml: str, *, frames=1200, eval_from=800, summary_labels=LABELS, exits=None, telemetry=LABELS,
            options=OPTIONS, ran=None):
    """A run folder as Experiment leaves it; `ran` {label: (controller, gain)} where it differs from PHASES."""
    path.mkdir(parents=True)
    (path / "config.toml").write_text(cfg_toml)
    exits = exits if exits is not None else {k: {"plant": 0, "actor": 0} for k in LABELS}
    ran = {ph.label: (ph.controller, ph.gain) for ph in PHASES} | (ran or {})
    (path / "run.json").write_text(json.dumps({"frames": frames, "eval_from": eval_from, "options": options, "phases": {
        k: ({"controller": ran[k][0], "gain": ran[k][1]} | ({"exits": e} if e is not None else {})) for k, e in exits.items()}}))
    if summary_labels is not None:
        (path / "summary.json").write_text(json.dumps({"controllers": {k: {} for k in summary_labels},
                                                       "frames": frames, "stats_from": eval_from}))
    (path / "telemetry").mkdir()
    for k in telemetry:
        (path / "telemetry" / f"{k}.h5").write_bytes(b"x")
    return path


def test_resume_decisions(tmp_path):
    toml = config_mod.to_toml(config_mod.load("tiny"))
    state = lambda p: resume_state(p, toml, PHASES, 1200, 800, OPTIONS)  # noqa: E731
    assert state(tmp_path / "absent") == Resume("new")
    assert state(_folder(tmp_path / "done", toml)).status == "done"
    # interrupted in PO4AO: the integrators ran to the end and are kept; PO4AO (no exits) is rerun
    r = state(_folder(tmp_path / "cut", toml, summary_labels=None,
                      exits={"integrator": {"plant": 0}, "integrator-g0.60": {"plant": 0}, "po4ao": None}))
    assert r.status == "partial" and set(r.keep) == {"integrator", "integrator-g0.60"}
    # a summary without every controller asked for (predictive added): rerun, keeping what ran
    more = phases(RunOptions(gain_scan=[0.6], controllers=["integrator", "predictive", "po4ao"]))
    r = resume_state(_folder(tmp_path / "more", toml), toml, more, 1200, 800, OPTIONS)
    assert r.status == "partial" and set(r.keep) == set(LABELS)
    # a phase that failed, or whose telemetry is gone, is not kept
    r = state(_folder(tmp_path / "bad", toml, summary_labels=None, telemetry=["integrator"],
                      exits={"integrator": {"plant": 0}, "integrator-g0.60": {"plant": 1}, "po4ao": {"plant": 0}}))
    assert r.status == "partial" and set(r.keep) == {"integrator"}
    # another protocol: another config, or other frames
    r = state(_folder(tmp_path / "cfg", toml.replace("seed = 1", "seed = 5")))
    assert r.status == "conflict" and "plant.seed" in r.reason
    assert state(_folder(tmp_path / "frames", toml, frames=2400)).status == "conflict"


def test_rerun_runs_the_named_phases_again_in_a_finished_folder_and_keeps_the_rest(tmp_path):
    """--rerun (a controller's code changed; its config did not): a complete folder becomes partial
    without that phase; best-gain names the scan's gains and the reference integrator."""
    toml = config_mod.to_toml(config_mod.load("tiny"))
    done = _folder(tmp_path / "done", toml)
    r = resume_state(done, toml, PHASES, 1200, 800, OPTIONS, rerun=["po4ao"])
    assert r.status == "partial" and set(r.keep) == {"integrator", "integrator-g0.60"} and "po4ao to run again" in r.reason
    assert resume_state(done, toml, PHASES, 1200, 800, OPTIONS, rerun=["predictive"]).status == "done"  # not in it
    from po4ao.compose.bench import Bench
    bench = Bench(BenchOptions(scenarios=["tiny"], seeds=1, gain_scan=[0.6], rerun=["best-gain"]), tmp_path, [])
    assert bench.rerun_labels() == ["integrator", "integrator-g0.60"]  # best-gain picks among both
    bench.opts.rerun = ["integrator", "modal-gains"]
    assert bench.rerun_labels() == ["integrator", "modal-gains"]
    with pytest.raises(ValueError, match="unknown controller"):
        BenchOptions(rerun=["pid"]).check()
    with pytest.raises(ValueError, match="not among --controllers"):
        BenchOptions(controllers=["integrator", "po4ao"], rerun=["predictive"]).check()
    BenchOptions(controllers=["best-gain", "po4ao"], rerun=["integrator"]).check()  # best-gain runs the reference


def test_an_interrupted_rerun_carries_on_without_rerunning_the_folders_that_had_it(tmp_path):
    """rerun.json keeps the request: resumed with or without --rerun, only the folders that have
    not had it get it; once all have, the file is gone and a plain resume reruns nothing."""
    from po4ao.compose.bench import Bench

    sets = ["po4ao.episode_frames=100", "po4ao.warmup_episodes=2"]  # (2 + 6 + 4) x 100 = 1200 frames, eval from 800
    for seed in (1, 2):
        _folder(tmp_path / f"tiny-seed{seed}", config_mod.to_toml(config_mod.load("tiny", [*sets, f"plant.seed={seed}"])))

    def bench(rerun):
        return Bench(BenchOptions(scenarios=["tiny"], seeds=2, controllers=["integrator", "best-gain", "po4ao"],
                                  gain_scan=[0.6], train_episodes=6, eval_episodes=4, rerun=rerun), tmp_path, sets)

    b = bench(["po4ao"])
    assert [r.status for _, r in b.decisions()] == ["partial", "partial"]
    b._note_rerun(["po4ao"], {"tiny-seed1"})  # as Bench.run leaves it, stopped after seed 1
    for again in (bench([]), bench(["po4ao"])):
        assert [(p.run_dir.name, r.status) for p, r in again.decisions()] == [("tiny-seed1", "done"), ("tiny-seed2", "partial")]
    bench([])._note_rerun(["po4ao"], {"tiny-seed1", "tiny-seed2"})
    assert not (tmp_path / "rerun.json").exists()
    assert [r.status for _, r in bench([]).decisions()] == ["done", "done"]
    assert [r.status for _, r in bench(["po4ao"]).decisions()] == ["partial", "partial"]  # a new request


def test_a_controllers_own_settings_changed_rerun_that_controller_when_asked_and_keep_the_rest(tmp_path):
    """A key of one controller's own section (modal_gains.*, predictive.*, PO4AO's hyperparameters)
    differs: refused, naming the --rerun that takes it; with that --rerun, partial without that
    phase. A key more than one controller reads (control.*, po4ao.episode_frames) stays a conflict."""
    cfg = config_mod.load("tiny")
    more = phases(RunOptions(gain_scan=[0.6], controllers=["integrator", "modal-gains", "po4ao"]))
    labels = [ph.label for ph in more]
    done = _folder(tmp_path / "done", config_mod.to_toml(cfg), summary_labels=labels, telemetry=labels,
                   exits={k: {"plant": 0} for k in labels}, ran={ph.label: (ph.controller, ph.gain) for ph in more})
    cfg.modal_gains.gain_margin = 1.2
    toml = config_mod.to_toml(cfg)
    r = resume_state(done, toml, more, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "modal_gains.gain_margin" in r.reason and "--rerun modal-gains" in r.reason
    r = resume_state(done, toml, more, 1200, 800, OPTIONS, rerun=["modal-gains"])
    assert r.status == "partial" and set(r.keep) == {"integrator", "integrator-g0.60", "po4ao"}
    assert "modal-gains to run again" in r.reason
    cfg.control.leak = 0.98
    assert resume_state(done, config_mod.to_toml(cfg), more, 1200, 800, OPTIONS, rerun=["modal-gains"]).status == "conflict"
    from po4ao.compose.bench import key_owner
    assert [key_owner(k) for k in ("modal_gains.psd_segment", "predictive.history", "po4ao.ensemble",
                                   "po4ao.episode_frames", "control.gain", "plant.seed")] == [
        "modal-gains", "predictive", "po4ao", None, None, None]


def test_resume_takes_a_folder_from_before_an_option_was_added_only_if_it_is_at_its_default(tmp_path):
    """A later po4ao adds config keys (off by default): a run folder written before them is still this
    bench's run when the new keys hold their defaults, not when one is set."""
    cfg = config_mod.load("tiny")
    toml = config_mod.to_toml(cfg)
    older = "\n".join(line for line in toml.splitlines() if not line.startswith("dither_sigma"))
    assert older != toml
    assert resume_state(_folder(tmp_path / "old", older), toml, PHASES, 1200, 800, OPTIONS).status == "done"
    cfg.po4ao.dither_sigma = 0.01
    r = resume_state(tmp_path / "old", config_mod.to_toml(cfg), PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "po4ao.dither_sigma" in r.reason and "--rerun po4ao" in r.reason
    # a key the folder has and this config lacks (an option since removed) is another protocol
    r = resume_state(_folder(tmp_path / "newer", toml + "\n[extra]\nkey = 1\n"), toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "extra.key" in r.reason
    r = resume_state(_folder(tmp_path / "garbled", "not = [toml"), toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "not TOML" in r.reason


def test_a_folder_from_before_an_option_became_the_default_resumes_only_with_the_option_off(tmp_path):
    """policy_ema was added off (0) and later made 0.95 by default: a folder written before the key
    existed ran without the average, so it is not this bench's run at today's default, and it is
    with --set po4ao.policy_ema=0."""
    cfg = config_mod.load("tiny")
    assert cfg.po4ao.policy_ema == 0.95 and config_mod.FORMER_DEFAULTS["po4ao.policy_ema"] == 0.0
    toml = config_mod.to_toml(cfg)
    older = "\n".join(line for line in toml.splitlines() if not line.startswith("policy_ema"))
    r = resume_state(_folder(tmp_path / "old", older), toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "po4ao.policy_ema" in r.reason and "--rerun po4ao" in r.reason
    cfg.po4ao.policy_ema = 0.0
    assert resume_state(tmp_path / "old", config_mod.to_toml(cfg), PHASES, 1200, 800, OPTIONS).status == "done"


def test_linear_from_takes_the_linear_phases_of_a_run_that_differs_only_in_po4aos_options(tmp_path):
    cfg = config_mod.load("tiny")
    base = _folder(tmp_path / "base", config_mod.to_toml(cfg))
    cfg.po4ao.policy_ema, cfg.po4ao.ensemble = 0.9, 3
    toml = config_mod.to_toml(cfg)
    r = linear_from(base, toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "reuse" and set(r.keep) == {"integrator", "integrator-g0.60"}  # not po4ao: it learns
    assert all(rec["reused_from"] == str(base) and rec["exits"] for rec in r.keep.values())
    # what the linear controllers read, or another protocol, is refused with the reason
    for key, value, named in (("episode_frames", 500, "po4ao.episode_frames"), ("warmup_episodes", 2, "po4ao.warmup_episodes")):
        other = config_mod.load("tiny")
        setattr(other.po4ao, key, value)
        r = linear_from(base, config_mod.to_toml(other), PHASES, 1200, 800, OPTIONS)
        assert r.status == "conflict" and named in r.reason, r
    assert "plant.seed" in linear_from(base, toml.replace("seed = 1", "seed = 2", 1), PHASES, 1200, 800, OPTIONS).reason
    r = linear_from(base, toml, PHASES, 2400, 800, OPTIONS)
    assert r.status == "conflict" and "1200 frames" in r.reason and "this bench: 2400" in r.reason
    assert "--reference-gain" in linear_from(base, toml, PHASES, 1200, 800, OPTIONS | {"reference_gain": 0.5}).reason
    cut = _folder(tmp_path / "cut", config_mod.to_toml(config_mod.load("tiny")), telemetry=["integrator", "po4ao"])
    r = linear_from(cut, toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "no finished run of integrator-g0.60" in r.reason
    assert linear_from(tmp_path / "absent", toml, PHASES, 1200, 800, OPTIONS).status == "conflict"
    assert po4ao_only("po4ao.bootstrap") and not po4ao_only("control.gain") and not po4ao_only("po4ao.episode_frames")
    # a phase named by --rerun is not taken: it runs afresh
    r = linear_from(base, toml, PHASES, 1200, 800, OPTIONS, rerun=["integrator-g0.60"])
    assert r.status == "reuse" and set(r.keep) == {"integrator"}


def test_take_phases_links_the_telemetry_summaries_and_logs_of_the_phases_named(tmp_path):
    base = tmp_path / "base"
    for name in ("telemetry/integrator.h5", "services/plant-integrator.json", "logs/plant-integrator.log",
                 "telemetry/po4ao.h5", "services/learner-po4ao.json"):
        (base / name).parent.mkdir(parents=True, exist_ok=True)
        (base / name).write_text(name)
    new = tmp_path / "new"
    take_phases(base, new, ["integrator"])
    assert sorted(str(p.relative_to(new)) for p in new.rglob("*") if p.is_file()) == [
        "logs/plant-integrator.log", "services/plant-integrator.json", "telemetry/integrator.h5"]
    assert (new / "telemetry/integrator.h5").read_text() == "telemetry/integrator.h5"
    assert (new / "telemetry/integrator.h5").stat().st_ino == (base / "telemetry/integrator.h5").stat().st_ino
    # the phase run again in the new folder: its files there are unlinked, the base's stay as they were
    import po4ao.compose.run as run_mod

    before = {f: (f.stat().st_mtime_ns, f.read_text()) for f in base.rglob("*") if f.is_file()}
    run_mod.Experiment(config_mod.load("tiny"), RunOptions(), new, progress=False).clear_phase("integrator")
    assert not [f for f in new.rglob("*") if f.is_file()]
    assert {f: (f.stat().st_mtime_ns, f.read_text()) for f in base.rglob("*") if f.is_file()} == before
    # PO4AO's phase run again: its learner checkpoint and the checkpoint's replay episodes go (a
    # learner left with them would resume on top of the old run)
    for name in ("services/learner-po4ao.ckpt", "services/learner-po4ao.ckpt.episodes/policy-3-ab.npz",
                 "services/learner-seed2.ckpt.episodes/policy-3-ab.npz"):
        (new / name).parent.mkdir(parents=True, exist_ok=True)
        (new / name).write_text(name)
    run_mod.Experiment(config_mod.load("tiny"), RunOptions(), new, progress=False).clear_phase("po4ao")
    assert sorted(str(p.relative_to(new / "services")) for p in (new / "services").rglob("*")) == [
        "learner-seed2.ckpt.episodes", "learner-seed2.ckpt.episodes/policy-3-ab.npz"]  # another phase's stay


@pytest.mark.parametrize("option, value, named", [
    ("reference_gain", 0.5, "--reference-gain"), ("paced", False, "--paced"), ("learner_device", "cuda", "--learner-device")])
def test_resume_refuses_a_folder_run_with_other_run_options(tmp_path, option, value, named):
    """Another --reference-gain / --paced / --learner-device is another protocol, even with a complete summary."""
    toml = config_mod.to_toml(config_mod.load("tiny"))
    r = resume_state(_folder(tmp_path / "f", toml, options=OPTIONS | {option: value}), toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and named in r.reason, r
    # the folder's own options: done
    assert resume_state(tmp_path / "f", toml, PHASES, 1200, 800, OPTIONS | {option: value}).status == "done"
    # a record without options (made before they were recorded) is not taken for this protocol
    r = resume_state(_folder(tmp_path / "old", toml, options=None), toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "conflict" and "unrecorded" in r.reason


def test_resume_keeps_a_phase_only_if_it_ran_the_planned_controller_and_gain(tmp_path):
    toml = config_mod.to_toml(config_mod.load("tiny"))
    r = resume_state(_folder(tmp_path / "f", toml, summary_labels=None,
                             ran={"integrator": ("integrator", 0.5), "integrator-g0.60": ("modal-gains", 0.6)}),
                     toml, PHASES, 1200, 800, OPTIONS)
    assert r.status == "partial" and set(r.keep) == {"po4ao"}


def test_a_rerun_phase_starts_without_the_interrupted_runs_checkpoint_and_summaries(tmp_path, monkeypatch):
    """Experiment.run_phase deletes the phase's learner checkpoint (the learner would resume PO4AO from
    it), its services' summaries and telemetry before it starts anything; other phases' files stay."""
    import po4ao.compose.run as run_mod

    svc = tmp_path / "services"
    (tmp_path / "telemetry").mkdir()
    svc.mkdir()
    stale = [svc / "learner-po4ao.ckpt", svc / ".learner-po4ao.ckpt.abc.tmp", svc / "learner-po4ao.json",
             svc / "plant-po4ao.json", svc / "actor-po4ao.json", tmp_path / "telemetry" / "po4ao.h5"]
    other = [svc / "plant-integrator.json", svc / "actor-integrator.json", tmp_path / "telemetry" / "integrator.h5"]
    for f in stale + other:
        f.write_text("old")
    seen = {}

    class Started(Exception):
        pass

    def endpoint():  # the first thing run_phase starts: stop there, noting what is left
        seen.update({f.name: f.exists() for f in stale + other})
        raise Started

    monkeypatch.setattr(run_mod, "plant_endpoint", endpoint)
    exp = run_mod.Experiment(config_mod.load("tiny"), RunOptions(), tmp_path, progress=False)
    with pytest.raises(Started):
        exp.run_phase(Phase("po4ao", "po4ao", 0.4))
    assert seen == {f.name: f in other for f in stale + other}


def test_po4ao_run_says_what_leaves_nothing_to_run(capsys):
    from po4ao.compose import run as run_mod

    assert run_mod.main(["--scenario", "tiny", "--controllers", "po4ao", "--skip-po4ao"]) == 2
    err = capsys.readouterr().err
    assert "--controllers po4ao with --skip-po4ao leaves nothing to run" in err, err
    assert run_mod.main(["--scenario", "tiny", "--skip-integrator", "--skip-po4ao"]) == 2
    assert "--skip-integrator and --skip-po4ao leave nothing to run" in capsys.readouterr().err


def test_a_resumed_run_folder_keeps_its_finished_phases_and_the_bench_reads_it(tmp_path):
    """Every phase ran to the end before: the Experiment starts no process, writes the summary from the
    kept telemetry, and the bench reads PO4AO's episodes from it: below the best integrator (4 nm)
    in episode 4, above in 5, below for good from episode 6 (frame 6 x 200)."""
    import sys

    import numpy as np

    sys.path.insert(0, str(Path(__file__).parent))  # pytest imports with importlib: the sibling module by its folder
    from test_analysis import EPISODE, T, _config_toml, write_synthetic

    from po4ao.analysis.bench import load_run
    from po4ao.compose.run import Experiment

    out = tmp_path / "synthetic-seed7"
    (out / "telemetry").mkdir(parents=True)
    po4ao = np.repeat([6.0, 6.0, 6.0, 6.0, 3.0, 5.0, 3.0, 3.0, 3.0, 3.0], EPISODE)
    assert po4ao.size == T
    for label, residual in (("integrator", 5.0), ("integrator-g0.60", 4.0), ("po4ao", po4ao)):
        write_synthetic(out / "telemetry" / f"{label}.h5", residual)
    cfg = config_mod.from_toml(_config_toml())
    cfg.po4ao.warmup_episodes = 1
    opts = RunOptions(gain_scan=[0.6], train_episodes=4, eval_episodes=5)  # (1 + 4 + 5) x 200 = T frames, eval from 1000
    toml = config_mod.to_toml(cfg)
    (out / "config.toml").write_text(toml)
    done = {"exits": {"plant": 0, "actor": 0}}
    (out / "run.json").write_text(json.dumps({"frames": T, "eval_from": 1000, "phases": {
        "integrator": {"controller": "integrator", "gain": 0.4, **done},
        "integrator-g0.60": {"controller": "integrator", "gain": 0.6, **done},
        "po4ao": {"controller": "po4ao", "gain": 0.4, **done}}}))
    labels = ["integrator", "integrator-g0.60", "po4ao"]
    ropts = dataclasses.asdict(opts)
    (out / "run.json").write_text(json.dumps(json.loads((out / "run.json").read_text()) | {"options": ropts}))
    r = resume_state(out, toml, phases(opts), T, 1000, ropts)
    assert r.status == "partial" and set(r.keep) == set(labels)  # no summary yet
    summary = Experiment(cfg, opts, out, progress=False, keep=r.keep).run()
    assert set(summary["controllers"]) == set(labels) and summary["best_linear"] == "integrator-g0.60"
    assert resume_state(out, toml, phases(opts), T, 1000, ropts).status == "done"
    run = load_run(out, tmp_path)
    assert (run.scenario, run.seed, run.run_dir, run.gains["integrator-g0.60"]) == ("synthetic", 7, "synthetic-seed7", 0.6)
    row = seed_rows(run, ["integrator", "best-gain", "po4ao"])["rows"]["po4ao"]
    assert row["frames_to_beat"] == 6 * EPISODE
    assert row["variance_ratio_best_linear"] == pytest.approx((5**2 + 4 * 3**2) / 5 / 4**2, rel=1e-5)  # window: episodes 5-9


def test_the_bench_hears_every_frame_of_a_phase_once_with_its_own_bar_off():
    """Experiment._follow with the phase's bar disabled (as in the bench) reports the frames since the
    last report, from the plant's counter, and the rest when the plant exits: they add up to the phase."""
    from po4ao.compose.run import Experiment, Phase

    heard: list[tuple[str, int]] = []
    exp = Experiment(config_mod.load("tiny"), RunOptions(), Path("/nonexistent"), progress=False,
                     on_frames=lambda label, n, text: heard.append((label, n)))
    counts = iter([100, 250, 250, 900])

    class Plant:
        polls = 0

        def poll(self):
            self.polls += 1
            return None if self.polls <= 4 else 0

    class Watch:
        def counter(self, service, name):
            return next(counts)

        def latest(self, service):
            return None

    class Children:
        def check(self, *args, **kw):
            pass

    exp._follow(Phase("integrator", "integrator", 0.4), Plant(), Children(), Watch())
    assert heard == [("integrator", 100), ("integrator", 150), ("integrator", 650), ("integrator", exp.frames - 900)]


def test_the_tables_read_a_folder_again_after_it_ran_not_what_an_earlier_table_read(tmp_path, monkeypatch):
    """The tables written after seed 1 read seed 2's old summary; seed 2 then runs again: the final
    tables hold its new result."""
    import po4ao.compose.bench as bench_mod

    sets = ["po4ao.episode_frames=100", "po4ao.warmup_episodes=2"]
    for seed in (1, 2):
        _folder(tmp_path / f"tiny-seed{seed}", config_mod.to_toml(config_mod.load("tiny", [*sets, f"plant.seed={seed}"])))
        (tmp_path / f"tiny-seed{seed}" / "summary.json").write_text(json.dumps({"v": "old"}))

    class FakeExperiment:
        def __init__(self, cfg, opts, out, **kw):
            self.out = out

        def run(self):
            (self.out / "summary.json").write_text(json.dumps({"v": "new"}))
            return {}

    written = []
    monkeypatch.setattr(bench_mod, "Experiment", FakeExperiment)
    monkeypatch.setattr(bench_mod, "load_run", lambda run_dir, out: json.loads((run_dir / "summary.json").read_text())["v"])
    monkeypatch.setattr(bench_mod, "write_bench", lambda out, done, meta, rows: written.append(list(done)) or {})
    b = bench_mod.Bench(BenchOptions(scenarios=["tiny"], seeds=2, controllers=["integrator", "best-gain", "po4ao"],
                                     gain_scan=[0.6], train_episodes=6, eval_episodes=4, rerun=["po4ao"]),
                        tmp_path, sets, progress=False)
    b.run()
    assert written[0] == ["new", "old"] and written[-1] == ["new", "new"], written
