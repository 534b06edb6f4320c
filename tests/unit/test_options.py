"""Typed service options: every field is a flag with its docstring as the help, and `to_argv` writes
an options object as the flags that parse back into an equal object (what the supervisor relies on)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from po4ao.actor.options import ActorOptions
from po4ao.common.config import field_docs
from po4ao.common.service.options import (
    add_options,
    build_parser,
    options_from_args,
    to_argv,
)
from po4ao.compose.run import RunOptions
from po4ao.learner.options import LearnerOptions
from po4ao.plant.options import PlantOptions

ALL = (PlantOptions, ActorOptions, LearnerOptions)


def _parse(cls, argv):
    p = argparse.ArgumentParser()
    add_options(p, cls)
    return options_from_args(p.parse_args(argv), cls)


@pytest.mark.parametrize("cls", ALL)
def test_every_option_has_a_docstring_that_is_its_help(cls):
    docs = field_docs(cls)
    text = build_parser("prog", "d", cls).format_help()
    for f in dataclasses.fields(cls):
        assert docs.get(f.name), f"{cls.__name__}.{f.name} has no docstring"
        assert "--" + f.name.replace("_", "-") in text
        assert docs[f.name].split()[0] in text


@pytest.mark.parametrize("opts", [
    PlantOptions(),
    PlantOptions(standalone=True, frames=500, rt_priority=20, wait_actor=3.5, stats_from=100, out=Path("o"),
                 summary_json=Path("s.json"), telemetry=Path("t.h5"), progress=False),
    ActorOptions(controller="integrator", cpu=1, realtime=False, frames=7, wait_plant=2.0, wait_learner=9.0),
    LearnerOptions(device="cpu", cpu="0-1", threads=3, precision="bf16", checkpoint=Path("c.ckpt"), checkpoint_every=0.0, max_versions=4),
    RunOptions(gain_scan=[0.2, 0.5], skip_integrator=True, paced=False, loop="x-1", connect=["tcp/127.0.0.1:1"]),
])
def test_to_argv_round_trips(opts):
    argv = to_argv(opts)
    assert _parse(type(opts), argv) == opts
    changed = {f.name for f in dataclasses.fields(opts) if getattr(opts, f.name) != getattr(type(opts)(), f.name)}
    assert len(changed) == 0 or argv, "changed fields must appear on the command line"


def test_defaults_write_no_flags_and_choices_are_enforced():
    assert to_argv(ActorOptions()) == []
    with pytest.raises(SystemExit):
        _parse(ActorOptions, ["--controller", "pid"])


@pytest.mark.parametrize("opts, text", [
    (ActorOptions(frames=0), "--frames"),
    (LearnerOptions(max_versions=0), "--max-versions"),
    (PlantOptions(stats_from=-1), "--stats-from"),
])
def test_checks_name_the_bad_option(opts, text):
    with pytest.raises(ValueError, match=text):
        opts.check()
