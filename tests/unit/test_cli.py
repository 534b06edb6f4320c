"""Smoke tests of the real entry points: --help, the config round trip, the standalone plant's summary."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from po4ao.common import config

BIN = Path(sys.executable).parent


@pytest.mark.parametrize("script", ["po4ao", "po4ao-plant", "po4ao-actor", "po4ao-learner"])
def test_every_command_has_help(script):
    out = subprocess.run([str(BIN / script), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "usage:" in out.stdout
    if script != "po4ao":
        assert "--scenario" in out.stdout and "--set" in out.stdout and "--loop" in out.stdout
        assert "atmosphere.seeing_arcsec" in out.stdout  # the config keys and their docs are the epilog


@pytest.mark.parametrize("command", ["run", "up", "bench"])
def test_supervisor_commands_document_every_option(command):
    from po4ao.compose import bench, run, up

    out = subprocess.run([str(BIN / "po4ao"), command, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith(f"usage: po4ao {command}")
    cls = {"run": run.RunOptions, "up": up.UpOptions, "bench": bench.BenchOptions}[command]
    docs = config.field_docs(cls)
    flat = " ".join(out.stdout.split())
    for name, doc in docs.items():  # every option, with its docstring as the help
        assert "--" + name.replace("_", "-") in out.stdout, name
        assert " ".join(doc.split())[:40] in flat, name
    assert "--scenario" in out.stdout and "--out" in out.stdout and "atmosphere.seeing_arcsec" in out.stdout


def test_print_config_round_trips_and_bad_overrides_fail_clearly():
    out = subprocess.run([str(BIN / "po4ao"), "config", "--scenario", "papyrus-night2-hd177809", "--set", "control.gain=0.55"],
                         capture_output=True, text=True, timeout=60, check=True)
    cfg = config.from_toml(out.stdout)
    assert cfg.name == "papyrus-night2-hd177809" and cfg.star.magnitude == 5.72 and cfg.control.gain == 0.55
    bad = subprocess.run([str(BIN / "po4ao-plant"), "--set", "dm.stroke=1", "--print-config"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown config key 'dm.stroke'" in bad.stderr


def test_standalone_plant_writes_the_summary_the_issue_names(tmp_path):
    out = subprocess.run([str(BIN / "po4ao-plant"), "--scenario", "tiny", "--standalone", "--frames", "600", "--no-progress",
                          "--set", "control.gain=0.5", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("frames", "frames_per_s", "residual_nm_rms", "open_loop_nm_rms", "oracle_nm_rms", "strehl_1450", "saturation_fraction"):
        assert key in s
    assert s["frames"] == 600 and s["oracle_nm_rms"] < s["residual_nm_rms"] < s["open_loop_nm_rms"]
    assert 0 < s["strehl_1450"] <= 1 and s["gain"] == 0.5
    assert config.from_toml((tmp_path / "config.toml").read_text()).control.gain == 0.5  # saved with the run
    assert "residual" in out.stdout and "Strehl" in out.stdout


def test_the_readme_lists_every_command():
    """Every console script and every `po4ao` subcommand has its row in the README's command table."""
    import tomllib

    from po4ao.compose.cli import COMMANDS, SERVICES

    root = Path(__file__).resolve().parents[2]
    readme = (root / "README.md").read_text()
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    for name in scripts:
        if name != "po4ao":
            assert f"`{name}`" in readme, name
    for name in [*COMMANDS, *SERVICES, "scenarios", "config"]:
        assert f"`po4ao {name}" in readme, name


def test_run_passes_fault_injection_through_to_the_plant(tmp_path):
    """`po4ao run --set plant.inject_drop_fraction=...`: the run's config (config.toml in its folder, which
    every service is started with) carries the injection keys, and the plant reads them from it."""
    from po4ao.common.service import cli
    from po4ao.compose import run

    argv = ["--scenario", "tiny", "--set", "plant.inject_drop_fraction=0.05", "--set", "plant.inject_drop_burst=3"]
    _args, cfg = cli.service_config(run.build_parser(), argv, "run")
    path = tmp_path / "config.toml"
    path.write_text(config.to_toml(cfg))  # as the run writes it
    out = subprocess.run([str(BIN / "po4ao-plant"), "--scenario", str(path), "--print-config"], capture_output=True,
                         text=True, timeout=60, check=True)
    plant = config.from_toml(out.stdout).plant
    assert (plant.inject_drop_fraction, plant.inject_drop_burst) == (0.05, 3)
    bad = subprocess.run([str(BIN / "po4ao"), "run", "--scenario", "tiny", "--set", "plant.inject_drop_fraction=1.5",
                          "--out", str(tmp_path / "never")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "inject_drop_fraction" in bad.stderr and not (tmp_path / "never").exists()
