"""Typed command-line options: one dataclass per command, one docstring per field = its `--help`.

A command's options are a dataclass (`PlantOptions`, `ActorOptions`, `LearnerOptions`, `RunOptions`,
...). `add_options` turns its fields into flags (`wait_plant` -> `--wait-plant`), `options_from_args`
reads them back, and `to_argv` writes an options object as the flags that rebuild it, so the
supervisor builds options objects and never strings. A field's metadata may give `choices`,
`metavar` or `flag` (a different flag name); a bool field that defaults to True gets `--no-<name>`.

`run_service` is the one `main()` of the three services: parser (configuration, bus, rerun, the
service's options, logging), the config, `--print-config`, the option checks, signals, the summary
line and `--summary-json`. A setting lives in one place: the config (`--set section.key=value`)
or an option, never both.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import threading
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from po4ao.common import config as config_mod
from po4ao.common.service import cli

_SCALARS = (int, float, str, Path)


def _field_kind(hint: Any) -> tuple[type, bool, bool]:
    """(scalar type, optional, list) of a field's type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list:
        return args[0], False, True
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        inner = [a for a in args if a is not type(None)][0]
        return inner, True, False
    return hint, False, False


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    raise TypeError(f"option {f.name} has no default")


def flag_of(f: dataclasses.Field) -> str:
    return "--" + f.metadata.get("flag", f.name.replace("_", "-"))


def add_options(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = (), title: str | None = None) -> None:
    """One flag per field of the options dataclass `cls`, in one argument group, its docstring as the help."""
    docs = config_mod.field_docs(cls)
    hints = typing.get_type_hints(cls)
    g = parser.add_argument_group(title or cls.__name__.removesuffix("Options").lower() or "options", cls.__doc__)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        scalar, optional, many = _field_kind(hints[f.name])
        default = _default(f)
        help_ = docs.get(f.name, "")
        kw: dict[str, Any] = {"dest": f.name}
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if scalar is bool:
            if default:
                g.add_argument(flag_of(f), action=argparse.BooleanOptionalAction, default=True, help=help_, **kw)
            else:
                g.add_argument(flag_of(f), action="store_true", default=False, help=help_, **kw)
            continue
        metavar = f.metadata.get("metavar", {int: "N", float: "X", Path: "PATH"}.get(scalar, "VALUE"))
        if "choices" in kw:
            metavar = None  # argparse shows {a,b}
        if many:
            g.add_argument(flag_of(f), type=scalar, action="append", default=None, metavar=metavar,
                           help=f"{help_} Repeatable.", **kw)
            continue
        shown = "" if default in ("", None) else f" (default: {default})"
        g.add_argument(flag_of(f), type=scalar, default=default, metavar=metavar, help=help_ + shown, **kw)


def options_from_args(args: argparse.Namespace, cls: type) -> Any:
    """The `cls` options the parsed arguments describe (fields not parsed keep their defaults)."""
    values = {}
    for f in dataclasses.fields(cls):
        if hasattr(args, f.name):
            v = getattr(args, f.name)
            values[f.name] = v if v is not None or not isinstance(_default(f), list) else _default(f)
    return cls(**values)


def to_argv(opts: Any) -> list[str]:
    """The flags that rebuild `opts` with `options_from_args` (fields at their default are left out)."""
    hints = typing.get_type_hints(type(opts))
    argv: list[str] = []
    for f in dataclasses.fields(opts):
        value, default = getattr(opts, f.name), _default(f)
        if value == default:
            continue
        scalar, _, many = _field_kind(hints[f.name])
        flag = flag_of(f)
        if scalar is bool:
            argv.append(flag if value else "--no-" + flag[2:])
        elif many:
            for v in value:
                argv += [flag, str(v)]
        elif value is None:
            raise ValueError(f"{flag}: None cannot be written as a flag (its default is {default!r})")
        else:
            argv += [flag, str(value)]
    return argv


def write_summary(path: Path | None, summary: dict[str, Any], logger: logging.Logger) -> None:
    """The summary as JSON at `path` (nothing when None)."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2) + "\n")
    logger.info("summary written to %s", path)


class OptionError(ValueError):
    """An option value the command cannot run with (exit code 2, the text on stderr)."""


def build_parser(prog: str, description: str, options_cls: type, *, bus: bool = True) -> argparse.ArgumentParser:
    """A service's parser: configuration, bus, rerun, its options ("run"), logging."""
    from po4ao.common.rerun_log import add_rerun_args

    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=cli.config_epilog())
    cli.add_config_args(p)
    if bus:
        cli.add_bus_args(p)
        add_rerun_args(p)
    add_options(p, options_cls, title="run")
    cli.add_log_args(p)
    return p


@dataclasses.dataclass
class Invocation:
    """What `run_service` hands a service's body."""

    cfg: config_mod.Config
    """The effective config (scenario + --set)."""
    opts: Any
    """The service's options."""
    bus_cfg: config_mod.BusConfig
    """How to join the Zenoh network."""
    rerun: Any
    """The rerun target (po4ao.common.rerun_log.RerunTarget)."""
    stop: threading.Event
    """Set by SIGINT / SIGTERM."""


def run_service(service: str, description: str, options_cls: type, body: Callable[[Invocation], dict | None],
                describe: Callable[[dict], str], argv: list[str] | None = None) -> int:
    """The `main()` of a service: parse, configure, run `body`, print `describe(summary)`, write
    the options' `summary_json`. `options_cls.check()` raises ValueError for bad values. Exit codes: 0 done (or stopped while waiting), 1 the body gave no
    summary without being stopped, 2 a configuration or option error."""
    from po4ao.common.rerun_log import target_from_args

    prog = f"po4ao-{service}"
    parsed = cli.service_config(build_parser(prog, description, options_cls), argv, service)
    if isinstance(parsed, int):
        return parsed
    args, cfg = parsed
    opts = options_from_args(args, options_cls)
    try:
        opts.check()
        rerun = target_from_args(args, args.loop)
    except (OptionError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    with cli.stop_on_signals() as stop:
        try:
            summary = body(Invocation(cfg, opts, cli.bus_config_from_args(args), rerun, stop))
        except (OptionError, config_mod.ConfigError) as exc:  # found once the body looked (no such core, no GPU, a model's sampling)
            print(f"{prog}: {exc}", file=sys.stderr)
            return 2
    if summary is None:
        return 0 if stop.is_set() else 1
    print(describe(summary))
    write_summary(getattr(opts, "summary_json", None), summary, logging.getLogger(f"po4ao.{service}"))
    return 0


@dataclasses.dataclass(frozen=True)
class ServiceCommand:
    """A service's command line in one object: `main` and `build_parser` for its module to export."""

    service: str
    """'plant', 'actor' or 'learner' (the program is po4ao-<service>)."""
    description: str
    """The --help's description."""
    options_cls: type
    """The service's options dataclass."""
    body: Callable[[Invocation], dict | None]
    """Runs the service; returns its summary (None: nothing ran)."""
    describe: Callable[[dict], str]
    """The one-line summary printed at the end."""

    def build_parser(self) -> argparse.ArgumentParser:
        return build_parser(f"po4ao-{self.service}", self.description, self.options_cls)

    def main(self, argv: list[str] | None = None) -> int:
        return run_service(self.service, self.description, self.options_cls, self.body, self.describe, argv)


__all__ = ["Invocation", "OptionError", "ServiceCommand", "add_options", "build_parser", "options_from_args",
           "run_service", "to_argv", "write_summary"]
